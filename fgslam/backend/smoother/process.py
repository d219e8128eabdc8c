"""The smoother in a child process, so that tracking and publishing never wait for a graph update.

gtsam holds the GIL through an iSAM2 update (a Python loop in another thread runs at ~5 % of its speed meanwhile),
and a keyframe's update takes 50-300 ms on the TU Delft flight: in one process every frame that arrives meanwhile
waits, and online the frame queue drops them. ``SmootherProcess(K, T_body_cam, config, T_world_body0)`` has the
interface of the :class:`~fgslam.backend.smoother.core.Smoother` the :class:`~fgslam.backend.estimator.Estimator`
uses, and runs the real one (``factory``, default ``Isam2Fusion``) in a spawned child. Measurements are *posted*
(sent, never waited for) in the order they come; the child fuses them in that order, exactly as in one process
(its graph holds Python ``CustomFactor``s, which cannot cross a process boundary: the factors are built where
the graph lives).

What the parent publishes (one pose per navdata sample, at once): the child sends the pose it published for each
navdata sample. When the child kept up (it had answered the previous sample and fused the last frame posted),
the parent waits up to ``POSE_WAIT_S`` for it and publishes it as is, so an idle child gives the one-process
output; while the child is in an update, the parent publishes the child's newest pose moved on by the navdata
the child has not fused yet (its own yaw re-reference filter; a sample without vz integrates none, as the child's
does once tracking runs). Each frame is also refined here (``_track_frame``: the problem and gates of
``Vision.track_frame``, on the landmarks and newest state of the child's last snapshot), so a frame's pose is
published without waiting; the child's poses are followed again once it has fused that frame (the step between
the two blended out over ``output_blend_s``).
``predict`` (the front-end's prediction) reads the published output. Until the alignment ends (nothing is
published) and with ``lockstep`` every measurement waits for the child: the output then starts where it does in
one process, and a lock-step run gives the one-process trajectory.

What the parent knows of the graph (counts, the landmark estimates the front-end's map follows, the landmarks in
the graph, the newest state and the trackable landmarks, the covariance once asked for) comes with each update's
snapshot. Queries of the whole estimate (``keyframes``, ``landmarks``, ``batch_optimize``, ``map_data``,
``stats``) are calls answered by the child after everything posted before them. ``fused_frames`` lists, per
camera frame, when the parent first held an output anchored on it (refined here or fused by the child): the
online pipeline's ``fused_latency`` is measured from it.

Errors: an exception of the child's fusion on one measurement is logged there and skipped (an online estimator
keeps running; counted in ``stats()['process_errors']``); an exception in a call comes back as the same type; a
child that dies raises :class:`~fgslam.errors.SmootherProcessError` at the next call, and the parent's output
then holds its last anchor.
"""

from __future__ import annotations

import collections
import logging
import math
import multiprocessing
import multiprocessing.connection
import os
import signal
import socket
import threading
import time
import weakref
from typing import Any

import numpy as np

from fgslam.errors import SmootherProcessError
from fgslam.frontend.process import _pack_error, _stop_child, _unpack_error
from fgslam.types import Measurement, PoseEstimate, Sensor

log = logging.getLogger(__name__)

# how long a call may take before the child is declared hung (s): a bundle adjustment takes seconds
CALL_TIMEOUT_S = 600.0
# the pipe's send buffer asked for (bytes): posting a frame result never waits for the child
SEND_BUFFER_BYTES = 4 << 20
# the newest states whose estimates each snapshot carries (a viewer's keyframe path while the run goes on)
WINDOW_STATES_SENT = 40
# how long the parent waits for the child's pose of a navdata sample when the child kept up so far (s): an idle child
# answers in well under 1 ms, so this only bounds the wait when it has just started an update
POSE_WAIT_S = 0.003
# navdata the parent keeps to continue the child's integrator (s); the child is never this far behind
PARENT_NAV_BUFFER_S = 5.0


def _grid_spread(uv: np.ndarray, cap: int) -> np.ndarray:
    """Indices of at most ``cap`` observations spread over an 8x5 image grid (``Vision.select_observations`` for
    landmarks that are all in the graph)."""
    if cap <= 0 or len(uv) <= cap:
        return np.arange(len(uv))
    w = max(float(uv[:, 0].max()), 1.0) + 1.0
    h = max(float(uv[:, 1].max()), 1.0) + 1.0
    cell = np.clip(uv[:, 0] / w * 8, 0, 7).astype(int) * 5 + np.clip(uv[:, 1] / h * 5, 0, 4).astype(int)
    rank = np.zeros(len(uv))
    seen: dict[int, int] = {}
    for i in range(len(uv)):
        n = seen.get(int(cell[i]), 0)
        seen[int(cell[i])] = n + 1
        rank[i] = n * 100 + cell[i] * 1e-3
    return np.argsort(rank, kind="stable")[:cap]


# -- the child ---------------------------------------------------------------------------------------------------
class _Server:
    """The child's side: the real fusion, and what it tells the parent after each measurement."""

    def __init__(self, conn: multiprocessing.connection.Connection, fusion: Any) -> None:
        self.conn = conn
        self.fusion = fusion
        self.errors = 0
        self.frame_t_ns = -1  # the newest camera frame fused
        self._t_log: Any = None
        self._counts: tuple[int, ...] | None = None
        self.want_covariance = False

    def counts(self) -> tuple[int, ...]:
        f = self.fusion
        return (f.n_states, f.n_updates, f.n_skipped, int(getattr(f, "restarts", 0) or 0))

    def measurement(self, m: Measurement) -> None:
        try:
            self.fusion.process(m)
        except Exception as exc:  # noqa: BLE001 - one measurement lost, the estimator keeps running
            self.errors += 1
            if self.errors <= 5:
                log.warning("smoother process: %s measurement at t_ns=%d skipped: %s: %s", m.sensor.value, m.t_ns,
                            type(exc).__name__, exc)
        if m.sensor is Sensor.CAMERA:
            self.frame_t_ns = max(self.frame_t_ns, int(m.t_ns))
        self.report(int(m.t_ns) if m.sensor is Sensor.NAVDATA else None)

    def report(self, nav_t_ns: int | None) -> None:
        """A graph snapshot after an update; after each navdata sample the pose the child published for it."""
        f = self.fusion
        counts = self.counts()
        if counts != self._counts:
            self._counts = counts
            self.conn.send(("sync", self.sync()))
        out = f.output
        restarted = self._t_log is not None and out.t_ns is not self._t_log and len(out.t_ns) > 0
        self._t_log = out.t_ns
        if restarted:
            # the end of the alignment in the air: the output starts again at the first state's pose
            self.conn.send(("restart", (int(out.t_ns[0]), out.T[0])))
        if nav_t_ns is None or not len(out.t_ns) or out.t_ns[-1] != nav_t_ns or not out.pred.started:
            return
        align = getattr(f, "alignment", None)
        pred = out.pred
        self.conn.send(("pose", (nav_t_ns, out.T[-1], pred._bias.copy(), pred._scale[:2].copy(), self.frame_t_ns,
                                 align is not None and align.air_until is not None)))

    def sync(self) -> dict[str, Any]:
        f = self.fusion
        from fgslam.frontend.process import _positions_to_arrays

        snap = {"n_states": f.n_states, "n_updates": f.n_updates, "n_skipped": f.n_skipped,
                "n_landmarks": f.n_landmarks, "restarts": int(getattr(f, "restarts", 0) or 0),
                "in_graph": np.fromiter(f.landmarks_in_graph, dtype=np.int64),
                "landmarks": _positions_to_arrays(lms := f.landmark_estimates()),
                "pending": _positions_to_arrays(f.pending_floor_points()),
                "loop_events": list(getattr(f, "loop_events", None) or []),
                "frame_t_ns": self.frame_t_ns}
        snap.update(self.tracking_snapshot(lms))
        if self.want_covariance:
            snap["covariance"] = f.marginal_covariance()
        return snap

    def tracking_snapshot(self, estimates: dict[int, np.ndarray]) -> dict[str, Any]:
        """What the parent refines a frame with (as ``Vision.track_frame``): the newest state, the navdata
        calibration, the landmarks a tracking frame may use (seen ``track_min_landmark_observations`` times) out of
        ``estimates`` (the graph's: bounded by the window, where the observation counts grow with the flight)."""
        from fgslam.factors.keys import X
        from fgslam.frontend.process import _positions_to_arrays

        f = self.fusion
        vision, nav, est = getattr(f, "vision", None), getattr(f, "nav", None), getattr(f, "estimate", None)
        if vision is None or nav is None or est is None or not f.states or not est.exists(X(f.states[-1].index)):
            return {"state": None}
        st = f.states[-1]
        need = f.config.track_min_landmark_observations
        track = {j: p for j, p in estimates.items() if vision.n_obs.get(j, 0) >= need}
        window = [(int(x.t_ns), est.atPose3(X(x.index)).matrix()) for x in f.states[-WINDOW_STATES_SENT:]
                  if est.exists(X(x.index))]
        return {"state": (int(st.t_ns), est.atPose3(X(st.index)).matrix()), "window": window,
                "calibration": (nav.vel_bias_mps.copy(), nav.vel_scale.copy()),
                "trackable": _positions_to_arrays(track), "tracking_ready": bool(vision.tracking_ready),
                "motion_tracks_frames": bool(getattr(f.motion, "tracks_frames", False))}

    def call(self, name: str, args: tuple[Any, ...]) -> Any:
        if name == "want_covariance":
            self.want_covariance = bool(args[0])
            return None
        if name == "process_errors":
            return self.errors
        value = getattr(self.fusion, name)
        return value(*args) if callable(value) else value


def _serve(conn: multiprocessing.connection.Connection, args: tuple[Any, ...]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    factory, K, T_body_cam, config, T_world_body0 = args
    try:
        server = _Server(conn, factory(K, T_body_cam, config, T_world_body0))
    except BaseException as exc:  # noqa: BLE001 - the parent raises it at its next call
        conn.send(("error", _pack_error(exc)))
        return
    from fgslam.heap import freeze_startup_heap

    freeze_startup_heap()  # full collections of the start-up heap would stall its updates (fgslam/heap.py)
    conn.send(("ready", None))
    while True:
        try:
            op, payload = conn.recv()
        except (EOFError, OSError):
            return
        if op == "m":
            server.measurement(payload)
        elif op == "call":
            name, call_args = payload
            try:
                conn.send(("result", server.call(name, call_args)))
            except BaseException as exc:  # noqa: BLE001 - raised in the parent as the same type
                conn.send(("error", _pack_error(exc)))
            server.report(None)
        elif op == "close":
            return


# -- the parent --------------------------------------------------------------------------------------------------
class SmootherProcess:
    """A smoother (``factory(K_px, T_body_cam, config, T_world_body0)``) in a child process; see the module
    docstring. ``factory`` must be importable by name (the ``spawn`` start method pickles it)."""

    def __init__(self, K_px: np.ndarray | None, T_body_cam: np.ndarray | None, config: Any = None,
                 T_world_body0: np.ndarray | None = None, factory: Any = None, lockstep: bool = False) -> None:
        from fgslam.backend.config import Isam2Config
        from fgslam.backend.dead_reckoning import YawStepFilter
        from fgslam.backend.isam2 import Isam2Fusion
        from fgslam.backend.smoother.output import Output

        self.config = cfg = config or Isam2Config()
        # lockstep: every measurement waits for the child to have fused it (deterministic, no overlap)
        self.lockstep = bool(lockstep)
        self.name = "fixed-lag" if cfg.window_s > 0 else "isam2"
        ctx = multiprocessing.get_context("spawn")
        self._conn, child_conn = ctx.Pipe(duplex=True)
        args = (factory or Isam2Fusion, K_px, T_body_cam, cfg, T_world_body0)
        self._proc = ctx.Process(target=_serve, args=(child_conn, args), name="fgslam-smoother", daemon=True)
        try:
            self._proc.start()
        except Exception as exc:
            raise SmootherProcessError(f"the smoother process could not start: {type(exc).__name__}: {exc}") from exc
        child_conn.close()
        try:
            with socket.socket(fileno=os.dup(self._conn.fileno())) as sock:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
        except OSError:
            pass
        self._finalizer = weakref.finalize(self, _stop_child, self._proc, self._conn, [])  # (no shared memory)
        self._send_lock = threading.Lock()
        self._inbox: collections.deque[tuple[str, Any]] = collections.deque()
        self._replies: collections.deque[tuple[str, Any]] = collections.deque()
        self._reply_ready = threading.Condition()
        self._dead: str | None = None
        self._closed = False
        self._pose_cv = threading.Condition()
        self._child_nav_t_ns = -1  # the newest navdata sample the child has published a pose for
        self._child_frame_t_ns = -1  # the newest camera frame the child had fused when it published that pose
        self._posted_frame_t_ns = -1  # the newest camera frame posted to the child
        self._prev_nav_t_ns = -1
        self._reader = threading.Thread(target=self._read, name="fgslam-smoother-reader", daemon=True)
        self._reader.start()
        # the parent's output: the child's anchor continued on the navdata it has not fused yet
        self.output = Output(cfg.navdata, cfg.output_blend_s)
        self._yaw = YawStepFilter(cfg.navdata)
        self._nav: collections.deque[tuple[int, np.ndarray, np.ndarray, bool, bool]] = collections.deque()
        self._last_nav_t_ns: int | None = None
        self._started = False
        self._provisional = False
        self._restart_pose: PoseEstimate | None = None
        self._sync: dict[str, Any] = {"n_states": 0, "n_updates": 0, "n_skipped": 0, "n_landmarks": 0,
                                      "restarts": 0, "in_graph": np.zeros(0, np.int64), "loop_events": [],
                                      "landmarks": (np.zeros(0, np.int64), np.zeros((0, 3))),
                                      "pending": (np.zeros(0, np.int64), np.zeros((0, 3)))}
        self._in_graph: frozenset[int] = frozenset()
        # while the run goes on: the states' and landmarks' newest estimates from the snapshots (a viewer reads
        # them at every keyframe; a call would wait for the child's update); after finish() the child answers
        self._keyframes: dict[int, np.ndarray] = {}
        self._landmarks: dict[int, np.ndarray] = {}
        self._finished = False
        self.covariance: np.ndarray | None = None
        self._want_covariance = False
        # (frame t_ns, wall time) of each frame when an anchor that fused it reached the parent
        self.fused_frames: collections.deque[tuple[int, float]] = collections.deque(maxlen=10_000)
        self._fused_t_ns = -1
        self.parent_skipped: dict[str, int] = {}
        # the parent's own refinement of each frame (as the child's Vision.track_frame), so that a frame's pose is
        # published without waiting for the child; -1: the output follows the child's
        self._local_frame_t_ns = -1
        self.frames_refined = 0
        self._trackable_ids: Any = None
        self._trackable_rows: dict[int, int] = {}
        self._K: Any = None
        self._projection: Any = None
        self._T_body_cam = np.eye(4) if T_body_cam is None else np.asarray(T_body_cam, dtype=float)
        if K_px is not None:
            from fgslam.factors.projection import ProjectionFactors, calibration

            self._K = calibration(K_px[0, 0], K_px[1, 1], K_px[0, 2], K_px[1, 2])
            self._projection = ProjectionFactors(self._K, self._T_body_cam, cfg.pixel_sigma_px, cfg.pixel_kernel,
                                                 cfg.pixel_k)
        self.anchors_applied = 0
        self.pose_waits = 0  # navdata samples whose pose the parent waited for (the child had kept up)
        self.pose_waits_skipped_for_frame = 0  # ... not waited for: the child had a posted frame to fuse first
        self.posted = 0
        self._wait_ready()

    def _wait_ready(self) -> None:
        """Block until the child has built its fusion (~1-2 s of imports): the first measurements are then fused
        as they come, not in a burst that the parent's output would lag (raises the child's start-up error)."""
        deadline = time.monotonic() + CALL_TIMEOUT_S
        with self._reply_ready:
            while True:
                if self._replies:
                    op, payload = self._replies.popleft()
                    if op == "error":
                        raise _unpack_error(payload)
                    if op == "ready":
                        return
                if self._dead is not None:
                    raise self._error()
                if time.monotonic() > deadline:
                    raise SmootherProcessError("the smoother process did not start")
                self._reply_ready.wait(0.5)

    # -- the pipe ------------------------------------------------------------------------------------------
    def _read(self) -> None:
        """The reader thread: anchors and snapshots to the inbox, replies to the caller."""
        try:
            while True:
                op, payload = self._conn.recv()
                if op in ("result", "error", "ready"):
                    with self._reply_ready:
                        self._replies.append((op, payload))
                        self._reply_ready.notify_all()
                else:
                    self._inbox.append((op, payload))
                    if op == "pose":
                        with self._pose_cv:
                            self._child_nav_t_ns = payload[0]
                            self._child_frame_t_ns = max(self._child_frame_t_ns, int(payload[4]))
                            self._pose_cv.notify_all()
        except (EOFError, OSError):
            pass
        finally:
            with self._reply_ready:
                self._dead = self._dead or self._how_died()
                self._reply_ready.notify_all()

    def _how_died(self) -> str:
        if self._closed:
            return "closed"
        self._proc.join(0.5)
        code = self._proc.exitcode
        if code is None:
            return "stopped answering"
        if code < 0:
            try:
                return f"was killed by {signal.Signals(-code).name}"
            except ValueError:
                return f"was killed by signal {-code}"
        return f"exited with code {code}"

    def _error(self) -> SmootherProcessError:
        return SmootherProcessError(f"the smoother process (pid {self._proc.pid}) {self._dead}")

    def _send(self, op: str, payload: Any) -> None:
        if self._dead is not None:
            raise self._error()
        try:
            with self._send_lock:
                self._conn.send((op, payload))
        except (OSError, ValueError) as exc:
            self._dead = self._dead or self._how_died()
            raise self._error() from exc

    def _reply(self) -> Any:
        """The next reply (the child's first one is ``ready``: an error there is its start-up's)."""
        deadline = time.monotonic() + CALL_TIMEOUT_S
        with self._reply_ready:
            while True:
                while self._replies:
                    op, payload = self._replies.popleft()
                    if op == "ready":
                        continue
                    if op == "error":
                        raise _unpack_error(payload)
                    return payload
                if self._dead is not None:
                    raise self._error()
                left = deadline - time.monotonic()
                if left <= 0:
                    raise SmootherProcessError(f"the smoother process (pid {self._proc.pid}) did not answer "
                                               f"within {CALL_TIMEOUT_S:g} s")
                self._reply_ready.wait(min(left, 1.0))

    def call(self, name: str, *args: Any) -> Any:
        """``fusion.<name>(*args)`` in the child (its value if not callable), after everything posted before."""
        self._send("call", (name, args))
        value = self._reply()
        self._apply_inbox()
        return value

    def _apply_inbox(self) -> None:
        newest: tuple[Any, ...] | None = None  # of the child's poses only the newest matters
        while self._inbox:
            op, payload = self._inbox.popleft()
            if op == "pose":
                newest = payload
                continue
            if op == "sync":
                self._sync = payload
                self._in_graph = frozenset(payload["in_graph"].tolist())
                for t, T in payload.get("window", ()):
                    self._keyframes[int(t)] = T
                ids, pos = payload["landmarks"]
                self._landmarks.update(zip(ids.tolist(), pos, strict=True))
                if "covariance" in payload:
                    self.covariance = payload["covariance"]
            elif op == "restart":
                if newest is not None:
                    self._apply_pose(*newest)
                    newest = None
                t0, T0 = payload
                self.output.restart(t0, T0)
                self._restart_pose = PoseEstimate(int(t0), T0)
                self._provisional = False  # the alignment in the air ended with it
        if newest is not None:
            self._apply_pose(*newest)

    def _integrate(self, t_from: int, t_to: int, bias: np.ndarray, scale: np.ndarray) -> Any:
        """The parent's navdata over (t_from, t_to] (as ``NavdataOdometry.integrate``); None if it has none."""
        from fgslam.factors.navdata import NavdataIntegrator

        nav = self._nav
        i0 = next((k for k in range(len(nav) - 1, -1, -1) if nav[k][0] <= t_from), None)
        if i0 is None:
            return None
        integ = NavdataIntegrator(self.config.navdata)
        integ.reset(t_from, *nav[i0][2], vel_bias_mps=bias, vel_scale=scale)
        for k in range(i0 + 1, len(nav)):
            t, v, rpy, vz_known, airborne = nav[k]
            if t > t_to:
                break
            integ.add(t, *v, *rpy, vz_known=vz_known, airborne=airborne)
        integ.extend_to(t_to)
        return integ

    def _track_frame(self, fr: Any) -> None:
        """A frame refined here on the landmarks of the last snapshot, from the newest state and the navdata since
        (``Vision.refine_pose``'s problem and gates): its pose reaches the output without waiting for the child,
        whose poses are applied again once it has fused the frame too."""
        from fgslam.factors.projection import refine_pose_on_points

        snap, cfg = self._sync, self.config
        if self._projection is None or snap.get("state") is None or not snap.get("tracking_ready") or \
                not snap.get("motion_tracks_frames") or not cfg.track_frames or not cfg.use_vision:
            return
        t_f = int(fr.t_ns)
        t_s, T_s = snap["state"]
        if t_f <= t_s or not self._nav or t_f > self._nav[-1][0] + int(cfg.keyframe_wait_s * 1e9):
            return
        ids_all = np.asarray(fr.obs_ids)
        tids, tpos = snap["trackable"]
        if len(ids_all) < cfg.frame_state_min_observations or not len(tids):
            return
        index = self._trackable_index(tids)
        rows = np.array([index.get(int(j), -1) for j in ids_all.tolist()])
        known = rows >= 0
        if int(known.sum()) < cfg.frame_state_min_observations:
            return
        bias, scale = snap["calibration"]
        odo = self._integrate(t_s, t_f, bias, scale)
        if odo is None:
            return
        import gtsam

        T_pred = gtsam.Pose3(T_s @ odo.delta().matrix())
        if float(T_pred.translation()[2]) < cfg.min_vision_height_m:
            return
        uv = np.asarray(fr.obs_uv_px, dtype=float).reshape(-1, 2)[known]
        keep = _grid_spread(uv, cfg.track_max_observations)
        sig = np.maximum(odo.sigmas(), 2e-3)
        try:
            T_f = refine_pose_on_points(T_pred, sig, tpos[rows[known]][keep], uv[keep], self._K, self._T_body_cam,
                                        self._projection.model, weights=self._projection.weights)
        except (np.linalg.LinAlgError, RuntimeError):
            return
        if np.linalg.norm(T_pred.between(T_f).translation()) > cfg.track_max_correction_m:
            return
        now = self._integrate(t_f, max(self._nav[-1][0], t_f), bias, scale)
        if now is None:
            return
        self.output.set_anchor(T_f.matrix(), now)
        self._local_frame_t_ns = t_f
        self.frames_refined += 1
        if t_f > self._fused_t_ns:
            self._fused_t_ns = t_f
            self.fused_frames.append((t_f, time.perf_counter()))

    def _trackable_index(self, ids: np.ndarray) -> dict[int, int]:
        if self._trackable_ids is not ids:
            self._trackable_ids = ids
            self._trackable_rows = {int(j): k for k, j in enumerate(ids.tolist())}
        return self._trackable_rows

    def _apply_pose(self, t_c: int, T_c: np.ndarray, bias: np.ndarray, scale: np.ndarray, frame_t_ns: int,
                    provisional: bool) -> None:
        """The child's published pose at navdata sample ``t_c``: the parent's output goes on from it with the
        samples the child has not fused yet."""
        from fgslam.factors.navdata import NavdataIntegrator

        if frame_t_ns < self._local_frame_t_ns:
            return  # the parent refined a frame the child has not fused yet: its anchor is the newer one
        i = next((k for k in range(len(self._nav) - 1, -1, -1) if self._nav[k][0] <= t_c), None)
        if i is None:
            return
        integ = NavdataIntegrator(self.config.navdata)
        integ.reset(t_c, *self._nav[i][2], vel_bias_mps=bias, vel_scale=scale)
        for k in range(i + 1, len(self._nav)):
            t, v, rpy, vz_known, airborne = self._nav[k]
            integ.add(t, *v, *rpy, vz_known=vz_known, airborne=airborne)
        if self._local_frame_t_ns >= 0:
            # back on the child's output from a local anchor: the step between the two is blended out
            self.output.set_anchor(np.asarray(T_c), integ)
            self._local_frame_t_ns = -1
        else:
            self.output.anchor, self.output.pred, self.output._blend = np.asarray(T_c), integ, None
        self._provisional = provisional
        self._started = True
        self.anchors_applied += 1
        if frame_t_ns > self._fused_t_ns:
            self._fused_t_ns = frame_t_ns
            self.fused_frames.append((frame_t_ns, time.perf_counter()))

    # -- measurements ------------------------------------------------------------------------------------
    def process(self, m: Measurement) -> PoseEstimate | None:
        """Post ``m`` to the child; a navdata sample returns the parent's published pose for it."""
        sample = self._buffer(m) if m.sensor is Sensor.NAVDATA else None
        self._apply_inbox()
        self._send("m", m)
        self.posted += 1
        if m.sensor is Sensor.CAMERA:
            self._posted_frame_t_ns = max(self._posted_frame_t_ns, int(m.t_ns))
            if not self.lockstep:
                self._track_frame(m.data)
        if self.lockstep or (sample is not None and (not self._started or self._provisional)):
            # (until the alignment ends nothing is published: it waits for the child at no latency cost, and the
            # output starts at the sample it starts at in one process)
            self.call("n_updates")  # answered after m: its pose and snapshot are applied
        if sample is None:
            return None
        prev_t, self._prev_nav_t_ns = self._prev_nav_t_ns, sample[0]
        # caught up: the child had published the previous sample's pose (it is not in an update), and it has no
        # frame to fuse first (a frame starts an update: the parent refined that frame itself, nothing to wait for)
        kept_up = self._child_nav_t_ns >= prev_t
        if kept_up and self._child_frame_t_ns < self._posted_frame_t_ns:
            self.pose_waits_skipped_for_frame += 1
        elif kept_up:
            self.pose_waits += 1
            # a child that kept up answers within a millisecond: publish its own pose then (the same as in one
            # process); one that is in an update is not waited for, the parent goes on from its last pose
            with self._pose_cv:
                self._pose_cv.wait_for(lambda: self._child_nav_t_ns >= sample[0] or self._dead is not None,
                                       POSE_WAIT_S)
            self._apply_inbox()
        return self._publish(sample)

    def _buffer(self, m: Measurement) -> tuple[int, np.ndarray, np.ndarray, bool, bool] | None:
        """A navdata sample as the child's odometry takes it (None: skipped, as the child will), buffered."""
        d = m.data
        vals = (d.vx_mps, d.vy_mps, d.vz_mps, d.roll_rad, d.pitch_rad, d.yaw_rad, d.altitude_m)
        if not all(math.isfinite(v) for v in vals) or (self._last_nav_t_ns is not None
                                                        and m.t_ns <= self._last_nav_t_ns):
            self.parent_skipped["navdata"] = self.parent_skipped.get("navdata", 0) + 1
            return None  # (the child counts and logs it)
        t = int(m.t_ns)
        self._last_nav_t_ns = t
        cfg = self.config
        rpy = np.array([vals[3], vals[4], self._yaw(t, vals[5])])
        v = np.array(vals[:3])
        vz_known = v[2] != 0.0 or cfg.navdata.vz_unreported_sigma_mps <= 0
        airborne = not cfg.navdata_calibration or vals[6] >= cfg.sonar_min_range_m
        sample = (t, v, rpy, vz_known, airborne)
        self._nav.append(sample)
        while len(self._nav) > 2 and t - self._nav[0][0] > PARENT_NAV_BUFFER_S * 1e9:
            self._nav.popleft()
        return sample

    def _publish(self, sample: tuple[int, np.ndarray, np.ndarray, bool, bool]) -> PoseEstimate | None:
        """The parent's output at a navdata sample: the child's newest pose moved on by the samples since."""
        t, v, rpy, vz_known, airborne = sample
        out = self.output
        if self._restart_pose is not None:
            pose, self._restart_pose = self._restart_pose, None
            return pose
        if not self._started:
            return None
        if out.pred.started and t > out.pred.t_last_ns:
            out.pred.add(t, *v, *rpy, vz_known=vz_known, airborne=airborne)
        T = out.pose_now(t)
        out.publish(t, T)
        if self._provisional:
            return None
        return PoseEstimate(t, T)

    # -- queries the estimator makes while running ------------------------------------------------------
    def predict(self, t_ns: int) -> np.ndarray | None:
        """The published output at (or just before) ``t_ns``, moved on by the last navdata velocity for an image
        newer than it (as ``Smoother.predict``)."""
        self._apply_inbox()
        found = self.output.at(t_ns)
        if found is None:
            return None
        T, newest = found
        ahead_s = min((int(t_ns) - self.output.t_ns[-1]) / 1e9, self.config.keyframe_wait_s)
        if newest and ahead_s > 0 and self._nav:
            T = T.copy()
            pred = self.output.pred
            bias = pred._bias if pred.started else np.zeros(3)
            T[:3, 3] += T[:3, :3] @ (self._nav[-1][1] - bias) * ahead_s
        return T

    def state_pose(self, t_ns: int) -> np.ndarray | None:
        """A state's estimate of the child's snapshots (``Smoother.state_pose``): the newest states' only."""
        return self._keyframes.get(int(t_ns))

    def landmark_estimates(self) -> dict[int, np.ndarray]:
        ids, pos = self._sync["landmarks"]
        return dict(zip(ids.tolist(), pos, strict=True))

    def pending_floor_points(self) -> dict[int, np.ndarray]:
        ids, pos = self._sync["pending"]
        return dict(zip(ids.tolist(), pos, strict=True))

    @property
    def landmarks_in_graph(self) -> frozenset[int]:
        return self._in_graph

    def add_landmark_prior(self, landmark_id: int, p_world_m: np.ndarray, sigma_m: float, kernel: str = "huber",
                           k: float = 1.345) -> None:
        self._send("call", ("add_landmark_prior", (landmark_id, p_world_m, sigma_m, kernel, k)))
        self._reply()

    @property
    def n_states(self) -> int:
        return int(self._sync["n_states"])

    @property
    def n_updates(self) -> int:
        return int(self._sync["n_updates"])

    @property
    def n_skipped(self) -> int:
        return int(self._sync["n_skipped"])

    @property
    def n_landmarks(self) -> int:
        return int(self._sync["n_landmarks"])

    @property
    def restarts(self) -> int:
        return int(self._sync["restarts"])

    @property
    def loop_events(self) -> list[dict[str, Any]]:
        return list(self._sync["loop_events"])

    def marginal_covariance(self) -> np.ndarray | None:
        """The newest state's covariance as of the last update (the child computes it with each update once this
        was asked for)."""
        if not self._want_covariance:
            self._want_covariance = True
            self.call("want_covariance", True)
            self.covariance = self.call("marginal_covariance")
        return self.covariance

    # -- the end ---------------------------------------------------------------------------------------------
    def finish(self) -> None:
        """Everything posted fused, the child's own end of stream; the parent's state follows it."""
        self.call("finish")
        self._finished = True

    def trajectory(self) -> Any:
        """What the parent published: one pose per navdata sample."""
        return self.output.trajectory(self.name)

    def child_trajectory(self) -> Any:
        """The child's own output (every anchor at once, as in one process): what the published one lagged."""
        return self.call("trajectory")

    def keyframes(self) -> Any:
        """The states' estimates: the child's after :meth:`finish`; before, the newest each snapshot carried."""
        if self._finished or self._dead is not None:
            return self.call("keyframes")
        from fgslam.backend.smoother.output import to_trajectory

        ts = sorted(self._keyframes)
        return to_trajectory(ts, [self._keyframes[t] for t in ts], f"{self.name}-keyframes")

    def landmarks(self) -> dict[int, np.ndarray]:
        """The landmarks' estimates: the child's after :meth:`finish`; before, the newest of the snapshots."""
        if self._finished or self._dead is not None:
            return self.call("landmarks")
        return dict(self._landmarks)

    def batch_optimize(self, max_iterations: int = 50) -> Any:
        return self.call("batch_optimize", max_iterations)

    def map_data(self, keyframes: Any, landmarks: dict[int, np.ndarray], source: str = "") -> Any:
        return self.call("map_data", keyframes, landmarks, source)

    def stats(self) -> dict[str, Any]:
        s = dict(self.call("stats"))
        s["smoother_process"] = True
        s["process_errors"] = self.call("process_errors")
        s["process_anchors_applied"] = self.anchors_applied
        s["process_frames_refined"] = self.frames_refined
        s["process_pose_waits"] = self.pose_waits
        s["process_pose_waits_skipped_for_frame"] = self.pose_waits_skipped_for_frame
        return s

    def __getattr__(self, name: str) -> Any:
        # any other attribute of the fusion (update_ms, recoveries, ...), read from the child
        if name.startswith("_"):
            raise AttributeError(name)
        return self.call(name)

    def close(self) -> None:
        """Stop the child and reap it; idempotent."""
        self._closed = True
        self._finalizer()
