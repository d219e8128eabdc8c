"""Several drones at once, one shared frame: one estimator per drone, their maps merged as they start to overlap.

:func:`run_fleet` steps one :class:`~fgslam.backend.estimator.Estimator` per drone on that drone's stream, all
streams merged in time order (``heapq.merge``: the Driver protocol's streams, a log or a live driver alike). The
shared frame is the first drone's estimate frame. Every ``merge_every_s`` of stream time, each drone not yet in the
shared frame has its map snapshot (the smoother's current keyframes and landmarks with their front-end
descriptors: :meth:`~fgslam.backend.estimator.Estimator.map_data`) verified against the drones already in it
(:func:`~fgslam.maps.verify.verify_maps`); once one verifies, the drone's frame is placed in the shared frame
(``T_shared_drone``) and from then on each pose it publishes is also published in the shared frame
(:class:`FleetPose`). At the end the drones' final maps are merged into one (:func:`~fgslam.maps.merge.merge_maps`).

What it does not do (yet): re-estimate ``T_shared_drone`` after the first verification (the drones' frames are each
one smoother's, which drifts little over minutes but does drift), feed one drone's landmarks to the other's
smoother, or run the drones' estimators in parallel processes (one loop steps all of them: for that, one
``fgslam run`` pipeline process per drone and a merger, see :mod:`fgslam.maps.fleet_proc`, ``fgslam run --drone``).
"""

from __future__ import annotations

import heapq
import logging
import time
import traceback
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fgslam.maps.verify import Verification, VerifyConfig, verify_maps
from fgslam.types import Measurement, Sensor


@dataclass(frozen=True)
class FleetConfig:
    """How often (stream time) an unmerged drone's map is tried against the shared frame, from how many
    keyframes on, and the verification's thresholds."""

    merge_every_s: float = 1.0
    min_keyframes: int = 5
    verify: VerifyConfig = field(default_factory=VerifyConfig)


@dataclass(frozen=True)
class FleetPose:
    """A pose a drone published: in its own frame and, once its frame is placed, in the shared frame."""

    drone: str
    t_ns: int
    T_own_body: np.ndarray
    T_shared_body: np.ndarray | None


@dataclass
class MergeEvent:
    """A merge attempt of one drone's map: when (stream time), against which drone, the verification, its cost."""

    drone: str
    t_s: float
    against: str
    verification: Verification
    wall_ms: float


log = logging.getLogger(__name__)


def _log_failed(e: Exception) -> None:
    """Log a verification that raised (the frame where it did), so the merger can go on."""
    where = traceback.extract_tb(e.__traceback__)[-1]
    log.warning("map verification raised %s: %s (%s:%d)", type(e).__name__, e, where.filename, where.lineno)


class SharedFrame:
    """Each drone's frame in the shared frame (the first drone's), once verified."""

    def __init__(self, names: list[str], config: FleetConfig) -> None:
        self.names = list(names)
        self.config = config
        self.T: dict[str, np.ndarray] = {names[0]: np.eye(4)}
        self.merged_at_s: dict[str, float] = {names[0]: 0.0}
        self.events: list[MergeEvent] = []

    def unmerged(self) -> list[str]:
        return [n for n in self.names if n not in self.T]

    def try_merge(self, snapshots: dict[str, Any], t_s: float) -> list[str]:
        """Verify each unmerged drone's snapshot against the merged ones' (in order); the drones placed now."""
        placed = []
        for name in self.unmerged():
            snap = snapshots.get(name)
            if snap is None:
                continue
            for ref in [n for n in self.names if n in self.T]:
                ref_snap = snapshots.get(ref)
                if ref_snap is None:
                    continue
                t0 = time.perf_counter()
                try:
                    v = verify_maps(ref_snap, snap, self.config.verify)
                except Exception as e:  # noqa: BLE001 - a live map mid-update must not stop the merger: log, go on
                    _log_failed(e)
                    v = Verification(False, f"verification failed: {type(e).__name__}: {e}")
                self.events.append(MergeEvent(name, t_s, ref, v, 1e3 * (time.perf_counter() - t0)))
                if v.accepted:
                    self.T[name] = self.T[ref] @ v.T_a_b
                    self.merged_at_s[name] = t_s
                    placed.append(name)
                    break
        return placed

    def to_shared(self, name: str, T_own_body: np.ndarray) -> np.ndarray | None:
        T = self.T.get(name)
        return None if T is None else T @ T_own_body


@dataclass
class FleetResult:
    """The run: every published pose, the shared frame (each drone's ``T``, when it was placed, the attempts),
    each drone's estimator (finished), the final maps and the per-measurement step times."""

    poses: list[FleetPose]
    frame: SharedFrame
    estimators: dict[str, Any]
    final_maps: dict[str, Any]
    step_ms: dict[str, list[float]]
    wall_s: float
    stream_s: float
    counts: dict[str, dict[str, int]] = field(default_factory=dict)  # measurements stepped, by drone and sensor


def _stream(name: str, order: int, driver: Any) -> Iterator[tuple[int, int, str, Measurement]]:
    for m in driver.stream():
        if m.sensor is not Sensor.GROUND_TRUTH:
            yield m.t_ns, order, name, m


def _snapshot(est: Any, min_keyframes: int) -> Any:
    """The estimator's map now (its smoother's keyframes and landmarks), or None while too small."""
    if est.fusion is None:
        return None
    kf = est.keyframes()
    if len(kf) < min_keyframes:
        return None
    m = est.map_data(kf, est.landmarks())
    return m if m.descriptors is not None and len(m.landmark_ids) >= 3 else None


def run_fleet(drivers: dict[str, Any], make_estimator: Callable[[Any], Any], config: FleetConfig | None = None,
              on_pose: Callable[[FleetPose], None] | None = None,
              on_merge: Callable[[MergeEvent], None] | None = None,
              duration_s: float | None = None, background: bool = False) -> FleetResult:
    """Run one estimator per driver (``make_estimator(driver)``), the streams merged in time order; publish each
    pose (``on_pose``) in the drone's frame and, once placed, in the shared frame. See the module docstring.
    ``duration_s``: stop after this much stream time (live drivers do not end by themselves). ``background``: verify
    on a worker thread while the loop goes on (live drivers: a verification takes ~0.5-4 s, during which a live
    stream's frames would be dropped); otherwise in the loop, so that a log's run is reproducible."""
    cfg = config or FleetConfig()
    names = list(drivers)
    frame = SharedFrame(names, cfg)
    ests = {n: make_estimator(d) for n, d in drivers.items()}
    poses: list[FleetPose] = []
    step_ms: dict[str, list[float]] = {n: [] for n in names}
    next_try_ns: int | None = None
    t_first: int | None = None
    t_last = 0
    t0 = time.perf_counter()
    n_events = 0
    counts: dict[str, dict[str, int]] = {}
    worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fleet-merge") if background else None
    pending: Future[list[str]] | None = None
    try:
        for t_ns, _, name, m in heapq.merge(*(_stream(n, i, d) for i, (n, d) in enumerate(drivers.items()))):
            t_first = t_ns if t_first is None else t_first
            if duration_s is not None and t_ns - t_first > duration_s * 1e9:
                break
            t_last = t_ns
            per = counts.setdefault(name, {})
            per[m.sensor.value] = per.get(m.sensor.value, 0) + 1
            s0 = time.perf_counter()
            step = ests[name].step(m)
            step_ms[name].append(1e3 * (time.perf_counter() - s0))
            if step.pose is not None:
                fp = FleetPose(name, step.pose.t_ns, step.pose.T_world_body,
                               frame.to_shared(name, step.pose.T_world_body))
                poses.append(fp)
                if on_pose is not None:
                    on_pose(fp)
            if next_try_ns is None:
                next_try_ns = t_ns + int(cfg.merge_every_s * 1e9)
            if pending is not None and pending.done():
                pending.result()  # re-raise a failure of the worker
                pending = None
            if t_ns >= next_try_ns and frame.unmerged() and pending is None:
                next_try_ns = t_ns + int(cfg.merge_every_s * 1e9)
                snaps = {n: _snapshot(e, cfg.min_keyframes) for n, e in ests.items()}
                t_s = (t_ns - (t_first or 0)) / 1e9
                if worker is not None:
                    pending = worker.submit(frame.try_merge, snaps, t_s)
                else:
                    frame.try_merge(snaps, t_s)
            if on_merge is not None and len(frame.events) > n_events:
                for ev in frame.events[n_events:]:
                    on_merge(ev)
            n_events = len(frame.events)
        if pending is not None:
            pending.result()
        for e in ests.values():
            e.finish()
        finals = {}
        for n, e in ests.items():
            if e.fusion is None:
                continue
            try:
                ba_traj, ba_points, _ = e.batch_optimize()
            except RuntimeError:
                ba_traj, ba_points = e.keyframes(), e.landmarks()
            finals[n] = e.map_data(ba_traj, ba_points, source=str(getattr(drivers[n], "path", n)))
    finally:
        if worker is not None:
            worker.shutdown(wait=True)
        for e in ests.values():
            e.close()
    return FleetResult(poses, frame, ests, finals, step_ms, time.perf_counter() - t0,
                       (t_last - (t_first or 0)) / 1e9, counts)
