"""Several drones at once, one process each: every drone runs the ``fgslam run`` pipeline, a merger places them.

:class:`FleetProcesses` starts one process per drone (``multiprocessing`` spawn). Each runs exactly what
``fgslam run`` runs (:func:`fgslam.commands.online_session.online`: the driver thread, the estimator thread, the
smoother in a child process of its own when live, the RUN folder ``OUT/<drone>/`` at the end), with two more outputs
on its own pipe to the merger (this process; :class:`DroneLink`):

- every fused pose (:class:`QueuePoseSink`, batched every ~20 ms), stamped with ``time.monotonic()`` when the
  pipeline published it (CLOCK_MONOTONIC is the machine's, so the merger's hop is measured across processes);
- every ``snapshot_every_s`` its current map (:class:`SnapshotViewer`: the estimator's keyframes and landmarks with
  their front-end descriptors, :meth:`~fgslam.backend.estimator.Estimator.map_data`, taken in the pipeline's
  estimator thread between two steps), and one last snapshot when the stream ends.

The merger keeps each drone's newest snapshot; every ``merge_every_s`` (wall time) it verifies each drone not yet
in the shared frame (the first drone's) against the placed ones (:class:`~fgslam.maps.fleet.SharedFrame`, in a
verification process of its own: a verification takes ~0.5-6 s, which in a thread would hold the merger's GIL
while the poses wait), when a snapshot has changed
since the last try. Once placed, the drone's latest pose and each pose it publishes after are also published in
the shared frame (``on_pose``, :class:`~fgslam.maps.fleet.FleetPose`).
When every drone has ended, a drone still unplaced gets one last try with the final snapshots.

A drone process that fails (its pipeline raised: the error's type and text come over its pipe) or dies (killed,
crashed: no message, a non-zero exit code) is reported as a :class:`DroneProcessError` in
:attr:`FleetProcessResult.errors`; the other drones keep running.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fgslam.errors import FgslamError
from fgslam.maps.fleet import FleetConfig, FleetPose, MergeEvent, SharedFrame, _snapshot

# a pose batch goes to the merger at least this often
POSE_FLUSH_S = 0.02
# a drone process found dead with its pipe still open: wait this long for what is still in the pipe
DEAD_GRACE_S = 1.0


class DroneProcessError(FgslamError):
    """A drone's process failed (its pipeline raised) or died (no report, exit code); the others run on."""

    def __init__(self, drone: str, message: str, exitcode: int | None = None, kind: str | None = None) -> None:
        super().__init__(f"drone {drone}: {message}")
        self.drone = drone
        self.exitcode = exitcode
        self.kind = kind  # the child's exception type name, when it could report it


@dataclass(frozen=True)
class DroneSpec:
    """One drone: its name (its sub-folder of OUT), driver name and options (as ``fgslam run --driver``)."""

    name: str
    driver: str
    options: dict[str, Any]


@dataclass(frozen=True)
class RunSettings:
    """The ``fgslam run`` options every drone's pipeline gets."""

    duration_s: float | None = None
    config: Path | None = None
    method: str | None = None
    speed: float | None = None
    camera_from: Path | None = None
    overwrite: bool = False
    max_idle_s: float = 10.0
    snapshot_every_s: float = 1.0
    min_keyframes: int = 5


class DroneLink:
    """A drone process's end of its own pipe to the merger (``put``: one message, pickled, from any of its threads).

    One pipe per drone, not one queue for all: a ``multiprocessing.Queue`` shares one write lock between its
    writers, and a drone killed while holding it would block every other drone's messages for good."""

    def __init__(self, conn: Any) -> None:
        self.conn = conn
        self._lock = threading.Lock()
        self.broken = False

    def put(self, msg: tuple[Any, ...]) -> None:
        """Send ``msg``; once the merger is gone (a broken pipe) nothing more is sent and the drone's run goes on
        (its RUN folder is still written)."""
        with self._lock:
            if self.broken:
                return
            try:
                self.conn.send(msg)
            except OSError:  # BrokenPipeError, ConnectionResetError: the merger ended
                self.broken = True

    def close(self) -> None:
        with self._lock:
            self.conn.close()


class QueuePoseSink:
    """A pose sink of a drone's pipeline: its poses to the merger (a :class:`DroneLink`), batched
    (``POSE_FLUSH_S``)."""

    def __init__(self, q: Any, drone: str) -> None:
        self.q, self.drone = q, drone
        self._batch: list[tuple[int, np.ndarray, float]] = []
        self._last = time.monotonic()

    def write(self, pose: Any) -> None:
        now = time.monotonic()
        self._batch.append((int(pose.t_ns), np.asarray(pose.T_world_body, dtype=float), now))
        if now - self._last >= POSE_FLUSH_S:
            self._flush(now)

    def _flush(self, now: float) -> None:
        if self._batch:
            self.q.put(("poses", self.drone, self._batch))
            self._batch = []
        self._last = now

    def close(self) -> None:
        self._flush(time.monotonic())


class SnapshotViewer:
    """The drone pipeline's viewer: every ``every_s`` (wall; at the first step after that with no frame in the
    front-end's child, ``frontend.process``), the estimator's current map to the merger; one last one when the run
    closes its viewer (the stream ended, before the final adjustment)."""

    def __init__(self, q: Any, drone: str, every_s: float, min_keyframes: int) -> None:
        self.q, self.drone, self.every_s, self.min_keyframes = q, drone, every_s, min_keyframes
        self._est: Any = None
        self._next = time.monotonic() + every_s
        self.sent = 0
        self.failed = 0
        self.snapshot_ms: list[float] = []

    def step(self, m: Any, step: Any, estimate: Any) -> None:
        self._est = estimate
        # (frontend.process: the front-end's map cannot be read while its child tracks a frame)
        if time.monotonic() >= self._next and not getattr(estimate, "frame_in_flight", False):
            try:
                self._send()
            except Exception as exc:  # noqa: BLE001 - a snapshot is skipped, the drone's run goes on
                self.failed += 1
                if self.failed <= 3:
                    self.q.put(("warning", self.drone, f"map snapshot skipped: {type(exc).__name__}: {exc}"))
                self._next = time.monotonic() + self.every_s

    def _send(self) -> None:
        t0 = time.monotonic()
        snap = _snapshot(self._est, self.min_keyframes) if self._est is not None else None
        if snap is not None:
            self.q.put(("map", self.drone, snap, time.monotonic()))
            self.sent += 1
        self.snapshot_ms.append(1e3 * (time.monotonic() - t0))
        self._next = time.monotonic() + self.every_s

    def close(self) -> None:
        try:
            self._send()
        except Exception as exc:  # noqa: BLE001 - the last snapshot is a nicety; the run's end is not
            self.q.put(("warning", self.drone, f"last map snapshot failed: {type(exc).__name__}: {exc}"))


def _drone_main(spec: DroneSpec, out: Path, settings: RunSettings, conn: Any) -> None:
    """A drone's process: ``fgslam run`` with the merger's sink and viewer; its metrics (or error) to the merger."""
    import sys

    q = DroneLink(conn)

    from fgslam.commands.online_session import online

    viewer = SnapshotViewer(q, spec.name, settings.snapshot_every_s, settings.min_keyframes)
    try:
        metrics = online(spec.driver, dict(spec.options), out, duration=settings.duration_s, config=settings.config,
                         speed=settings.speed, method=settings.method, camera_from=settings.camera_from,
                         camera_source=None, overwrite=settings.overwrite, max_idle=settings.max_idle_s, quiet=True,
                         rerun=None, prior_map=None, rosbag2=None, rosbag2_storage="sqlite3",
                         extra_sinks=[QueuePoseSink(q, spec.name)], viewer=viewer)
    except BaseException as exc:  # noqa: BLE001 - reported to the merger, then this process ends with 1
        q.put(("error", spec.name, type(exc).__name__, str(exc)))
        q.close()
        sys.exit(1)
    keep = {k: v for k, v in metrics.items() if isinstance(v, (int, float, str, bool, type(None)))}
    keep["driver_stats"] = metrics.get("driver_stats")
    keep["snapshots_sent"] = viewer.sent
    keep["snapshot_ms_max"] = max(viewer.snapshot_ms, default=0.0)
    q.put(("done", spec.name, keep))
    q.close()


@dataclass
class SharedPose:
    """A pose as the merger received it: the drone's pose (own and shared frame), when the drone's pipeline
    published it and when the merger published it in the shared frame (``time.monotonic()``, both)."""

    pose: FleetPose
    t_published: float
    t_merged: float


@dataclass
class FleetProcessResult:
    """The run: every pose received, the shared frame (each drone's ``T``, when placed: wall seconds since the
    start, the attempts), each drone's ``fgslam run`` metrics, the failures, when the run started (monotonic)."""

    poses: list[SharedPose]
    frame: SharedFrame
    metrics: dict[str, dict[str, Any]]
    errors: list[DroneProcessError]
    warnings: list[str]
    wall_s: float
    first_pose_s: dict[str, float] = field(default_factory=dict)  # wall seconds to each drone's first pose
    snapshots: dict[str, int] = field(default_factory=dict)  # map snapshots received, by drone


def _try_place(names: list[str], placed: dict[str, np.ndarray], snapshots: dict[str, Any], t_s: float,
               config: FleetConfig) -> tuple[dict[str, np.ndarray], list[MergeEvent]]:
    """:meth:`SharedFrame.try_merge` in the merger's verification process: the drones placed now (their ``T``) and
    the attempts, for the merger to apply."""
    frame = SharedFrame(names, config)
    frame.T = dict(placed)
    before = set(frame.T)
    frame.try_merge(snapshots, t_s)
    return {n: T for n, T in frame.T.items() if n not in before}, frame.events


class FleetProcesses:
    """One ``fgslam run`` process per drone (``OUT/<drone>/`` its RUN folder) and the merger (:meth:`run`, here)."""

    def __init__(self, specs: list[DroneSpec], out: Path, settings: RunSettings | None = None,
                 config: FleetConfig | None = None, on_pose: Callable[[SharedPose], None] | None = None,
                 on_merge: Callable[[MergeEvent], None] | None = None,
                 say: Callable[[str], None] | None = None) -> None:
        if len(specs) < 2:
            raise FgslamError(f"a fleet needs at least two drones, got {len(specs)}")
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise FgslamError(f"drone names must differ: {names}")
        self.specs, self.out = list(specs), Path(out)
        self.settings = settings or RunSettings()
        self.config = config or FleetConfig()
        self.on_pose, self.on_merge, self.say = on_pose, on_merge, say or (lambda line: None)
        self._ctx = multiprocessing.get_context("spawn")
        self.links: dict[str, Any] = {}  # drone -> the merger's end of its pipe, while open
        self.procs: dict[str, Any] = {}
        self._stop = threading.Event()
        self._grace: dict[str, float] = {}
        self._last_pose: dict[str, tuple[int, np.ndarray, float]] = {}  # drone -> its latest (t_ns, T, t_pub)

    def stop(self) -> None:
        """End every drone's run cleanly (SIGTERM: each pipeline writes its RUN folder), then the merger's."""
        self._stop.set()
        for p in self.procs.values():
            if p.is_alive():
                p.terminate()

    def run(self) -> FleetProcessResult:
        """Start the drones, merge until every one has ended (or :meth:`stop`); the result."""
        names = [s.name for s in self.specs]
        frame = SharedFrame(names, self.config)
        self.out.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        for s in self.specs:
            reader, writer = self._ctx.Pipe(duplex=False)
            p = self._ctx.Process(target=_drone_main, args=(s, self.out / s.name, self.settings, writer),
                                  name=f"fgslam-drone-{s.name}")
            p.start()
            writer.close()  # the drone's process holds the only write end: its end is this pipe's EOF
            self.procs[s.name] = p
            self.links[s.name] = reader
        owner = {id(c): n for n, c in self.links.items()}
        snaps: dict[str, Any] = {}
        ended: dict[str, str] = {}  # drone -> "done" | "error"
        res = FleetProcessResult([], frame, {}, [], [], 0.0)
        # the verifications in a process of their own: in a thread they would hold the merger's GIL for seconds
        # while the poses wait to be re-published
        worker = ProcessPoolExecutor(max_workers=1, mp_context=self._ctx)
        pending: Future[tuple[dict[str, np.ndarray], list[MergeEvent]]] | None = None
        next_try = t0 + self.config.merge_every_s
        n_events = 0
        next_check = t0
        snap_version = tried_version = 0
        try:
            while len(ended) < len(names):
                for conn in multiprocessing.connection.wait(list(self.links.values()), timeout=0.05):
                    name = owner[id(conn)]
                    for _ in range(100):  # what is there now, then the others' turn
                        try:
                            msg = conn.recv()
                        except (EOFError, OSError):  # the process ended (its report, if any, came before)
                            del self.links[name]
                            conn.close()
                            break
                        self._handle(msg, frame, snaps, ended, res, t0)
                        snap_version += msg[0] == "map"
                        if not conn.poll():
                            break
                now = time.monotonic()
                if pending is not None and pending.done():
                    placed, events = pending.result()
                    frame.events.extend(events)
                    for name, T in placed.items():
                        self._place(frame, name, T, now - t0, res)  # wall time of the run (not the try's start)
                    pending = None
                if now >= next_try and pending is None and frame.unmerged() and snap_version != tried_version:
                    # (only when a snapshot changed since the last try: a verification costs ~0.5-4 s of CPU
                    # that the drones' pipelines would lose for nothing)
                    next_try = now + self.config.merge_every_s
                    tried_version = snap_version
                    pending = worker.submit(_try_place, names, dict(frame.T),
                                            {n: v for n, v in snaps.items()}, now - t0, self.config)
                n_events = self._report_events(frame, n_events)
                if now >= next_check:
                    next_check = now + 0.2
                    self._check_dead(ended, res)
            if pending is not None:
                placed, events = pending.result()
                frame.events.extend(events)
                for name, T in placed.items():
                    self._place(frame, name, T, time.monotonic() - t0, res)
            if frame.unmerged():  # every drone ended: one last try with their last snapshots
                for name in frame.try_merge(dict(snaps), time.monotonic() - t0):
                    self._place(frame, name, frame.T[name], time.monotonic() - t0, res)
            self._report_events(frame, n_events)
        finally:
            worker.shutdown(wait=True)
            for conn in self.links.values():
                conn.close()
            self.links.clear()
            for p in self.procs.values():
                p.join(timeout=30)
                if p.is_alive():
                    p.kill()
                    p.join()
        res.wall_s = time.monotonic() - t0
        return res

    def _place(self, frame: SharedFrame, name: str, T: np.ndarray, wall_s: float, res: FleetProcessResult) -> None:
        """Place ``name``'s frame and publish its latest pose in the shared frame at once (its next pose may be
        a while away, or never come: a drone whose run ended before the verification finished)."""
        frame.T[name] = T
        frame.merged_at_s[name] = wall_s
        last = self._last_pose.get(name)
        if last is not None:
            t_ns, T_own, t_pub = last
            sp = SharedPose(FleetPose(name, t_ns, T_own, frame.to_shared(name, T_own)), t_pub, time.monotonic())
            res.poses.append(sp)
            if self.on_pose is not None:
                self.on_pose(sp)

    def _report_events(self, frame: SharedFrame, n_events: int) -> int:
        events = list(frame.events)
        for ev in events[n_events:]:
            if self.on_merge is not None:
                self.on_merge(ev)
            v = ev.verification
            self.say(f"{ev.t_s:6.1f} s  {ev.drone} against {ev.against}: " +
                     (f"placed ({v.inliers} shared landmarks, {ev.wall_ms:.0f} ms)" if v.accepted
                      else f"not yet ({v.reason})"))
        return len(events)

    def _handle(self, msg: tuple[Any, ...], frame: SharedFrame, snaps: dict[str, Any], ended: dict[str, str],
                res: FleetProcessResult, t0: float) -> None:
        kind, name = msg[0], msg[1]
        if kind == "poses":
            for t_ns, T, t_pub in msg[2]:
                self._last_pose[name] = (t_ns, T, t_pub)
                fp = FleetPose(name, t_ns, T, frame.to_shared(name, T))
                sp = SharedPose(fp, t_pub, time.monotonic())
                res.poses.append(sp)
                res.first_pose_s.setdefault(name, sp.t_merged - t0)
                if self.on_pose is not None:
                    self.on_pose(sp)
        elif kind == "map":
            snaps[name] = msg[2]
            res.snapshots[name] = res.snapshots.get(name, 0) + 1
        elif kind == "done":
            res.metrics[name] = msg[2]
            ended[name] = "done"
            self.say(f"{name}: run ended ({msg[2].get('end_reason')})")
        elif kind == "error":
            err = DroneProcessError(name, f"{msg[2]}: {msg[3]}", kind=msg[2])
            res.errors.append(err)
            ended[name] = "error"
            self.say(f"{name}: FAILED - {msg[2]}: {msg[3]} (the other drones run on)")
        elif kind == "warning":
            res.warnings.append(f"{name}: {msg[2]}")

    def _check_dead(self, ended: dict[str, str], res: FleetProcessResult) -> None:
        """A drone that ended without its report (killed, crashed): an error. Its pipe's end (EOF) comes after
        everything it sent; a process found dead with its pipe still open gets ``DEAD_GRACE_S`` for the rest."""
        now = time.monotonic()
        for name, p in self.procs.items():
            if name in ended:
                continue
            if name in self.links:
                if p.is_alive():
                    continue
                if now < self._grace.setdefault(name, now + DEAD_GRACE_S):
                    continue
            p.join(timeout=2.0)
            err = DroneProcessError(name, f"its process died without a report (exit code {p.exitcode})",
                                    exitcode=p.exitcode)
            res.errors.append(err)
            ended[name] = "error"
            self.say(f"{name}: DIED - exit code {p.exitcode} (the other drones run on)")
