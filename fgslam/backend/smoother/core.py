"""The smoother core: states, the iSAM2 update, recovery and the published output; the sensors are plug-ins.

``Smoother.process(m)`` takes measurements in any arrival order. The *motion model* (navdata odometry by
default, :class:`~fgslam.backend.plugins.odometry.NavdataOdometry`; or IMU preintegration,
:class:`~fgslam.backend.plugins.imu.ImuPreintegration`) takes its heartbeat measurement: it makes the first
state (after the alignment, :mod:`.alignment`), the factor between consecutive states, and the published
pose of each sample (the last optimized state plus the motion since, :mod:`.output`). Other measurements go to
the plug-ins that accept them (:mod:`fgslam.backend.plugins`), which buffer them and add their factors when the
core makes a state (``make_state``: at keyframes, or every ``sensor_state_interval_s`` without a camera). A
camera measurement carries the front-end's ``FrameResult``.

* ``update()`` runs one iSAM2 update, iterated while the touched variables' step exceeds the relinearization
  threshold (``update_iterations_max``); a failure is recovered from (:mod:`.recovery`), never retried.
* With ``window_s`` > 0 the graph is a fixed-lag window (:mod:`.fixed_lag`).
* ``stats()`` merges the plug-ins' figures.
"""

from __future__ import annotations

import bisect
import logging
import math
import time
from typing import Any

import gtsam
import numpy as np

from fgslam.backend.config import Isam2Config
from fgslam.backend.plugins import AhrsBias, Attitude, NavdataOdometry, Sonar, Vision
from fgslam.backend.smoother import recovery
from fgslam.backend.smoother.alignment import Alignment
from fgslam.backend.smoother.fixed_lag import FixedLagWindow
from fgslam.backend.smoother.output import Output, to_trajectory
from fgslam.backend.smoother.state import State
from fgslam.backend.window import pose_boundary_model
from fgslam.errors import FgslamError
from fgslam.factors.keys import L, X
from fgslam.types import Measurement, PoseEstimate, Trajectory

log = logging.getLogger(__name__)


class Smoother:
    """Online factor-graph fusion (see the module docstring). No I/O.

    ``motion``: the motion model (default: navdata odometry); ``vision_strategy``: how landmark observations
    become factors (default: explicit landmarks); ``extra_plugins``: more sensor plug-ins, called after the
    built-in ones at each new state.
    """

    name = "isam2"
    Unsolvable = FgslamError  # what update() raises when even the recovery cannot solve the graph
    # the settings the core itself owns (each plug-in names its own in ``config_keys``)
    config_keys = ("relinearize_threshold", "relinearize_skip", "update_iterations_max", "update_iteration_step",
                   "factorization", "ba_relative_error_tol", "output_blend_s", "replay_latency",
                   "process")  # replay_latency: when replay delivers images

    def __init__(self, K_px: np.ndarray | None, T_body_cam: np.ndarray | None, config: Isam2Config | None = None,
                 T_world_body0: np.ndarray | None = None, vision_strategy: Any = None,
                 extra_plugins: tuple[Any, ...] = (), motion: Any = None) -> None:
        self.config = cfg = config or Isam2Config()
        self.T_world_body0 = T_world_body0
        # the navdata buffer (sonar gating, attitude fallback), and the motion model unless another is given
        self.nav = NavdataOdometry(buffer_only=motion is not None)
        self.motion = motion if motion is not None else self.nav
        self.alignment = Alignment()
        self.ahrs = AhrsBias()
        self.sonar = Sonar()
        self.attitude = Attitude()
        self.vision = Vision(K_px, T_body_cam, vision_strategy)
        # the order in which a new state's factors enter the graph
        self.plugins = [self.nav, self.alignment, self.ahrs, self.sonar, self.attitude, self.vision,
                        *extra_plugins]
        if self.motion is not self.nav:
            self.plugins.insert(0, self.motion)
        self.params = self.make_params()
        self.isam = gtsam.ISAM2(self.params)
        self.states: list[State] = []
        self.state_times: list[int] = []
        self.pending = gtsam.NonlinearFactorGraph()
        # (state indices, landmark ids) of each factor of ``pending``, for the fixed-lag index (window_s > 0)
        self._pending_parts: list[tuple[tuple[int, ...], tuple[int, ...]]] = []
        self.all_factors = gtsam.NonlinearFactorGraph()
        self.estimate = gtsam.Values()
        self.frozen_poses: dict[int, np.ndarray] = {}  # states that left the graph, at their last estimate
        self.output = Output(cfg.navdata, cfg.output_blend_s)
        self.window = FixedLagWindow(self) if cfg.window_s > 0 else None
        if self.window is not None:
            self.name = "fixed-lag"
        self.update_ms: list[float] = []
        self.skipped: dict[str, int] = {}
        self.recoveries = 0
        self.restarts = 0
        self.extra_iterations = 0  # updates that iterated again (update_iterations_max)
        self.last_reeliminated = 0  # variables the last update re-eliminated (the window schedules by it)
        for p in self.plugins:
            p.bind(self)

    # -- measurements ------------------------------------------------------------------------------------
    def process(self, m: Measurement) -> PoseEstimate | None:
        """Consume one measurement; returns the fused pose for the motion model's samples once initialised."""
        if m.sensor is self.motion.heartbeat:
            return self.motion.on_heartbeat(m)
        for p in self.plugins:
            if m.sensor in p.sensors:
                p.accept(m)
        return None

    # -- states --------------------------------------------------------------------------------------------
    def start_state(self, t_ns: int) -> State:
        """The first state (the motion model adds its priors and calls :meth:`attach`)."""
        st = State(0, t_ns)
        self.states.append(st)
        self.state_times.append(t_ns)
        return st

    def attach(self, st: State, prev: State | None, values: gtsam.Values, frame: Any | None) -> None:
        """Every plug-in's factors (and variables) for the new state ``st``, in the plug-ins' order."""
        for p in self.plugins:
            p.on_state(st, prev, values, frame)

    def make_state(self, t_ns: int, frame: Any | None) -> None:
        """A new state at ``t_ns`` (a keyframe's capture time, or a navdata sample's without a camera): the
        navdata odometry from the previous state, each plug-in's factors, one update."""
        prev = self.states[-1]
        st = State(prev.index + 1, t_ns)
        values = gtsam.Values()
        self.motion.between(prev, st, frame, values)
        landmarks_before = set(self.vision.in_graph)
        self.states.append(st)
        self.state_times.append(t_ns)
        self.attach(st, prev, values, frame)
        try:
            self.update(values, new_state=True)
        except self.Unsolvable as exc:
            # the smoother is back on the graph before this state (see update): the state is not added, the
            # prediction goes on from the previous one and the next keyframe tries again
            self.states.pop()
            self.state_times.pop()
            self.vision.keep_solved(landmarks_before)
            self.skip("state", f"state at t_ns={t_ns} dropped: {exc}")
            self.reanchor()
            return
        self.motion.after_state(st)
        if self.window is not None:
            self.window.step(st)
        self.reanchor()

    def reanchor(self) -> None:
        """Restart the high-rate output from the latest optimized state (the motion model's)."""
        self.motion.reanchor()

    # -- the graph -----------------------------------------------------------------------------------------
    def add(self, factor: gtsam.NonlinearFactor, states: tuple[int, ...] = (),
            landmarks: tuple[int, ...] = ()) -> None:
        """``factor`` into the next update; ``states`` / ``landmarks``: the state indices and landmark ids of its
        keys (the fixed-lag window's index, kept without reading the keys back from the graph)."""
        self.pending.add(factor)
        if self.window is not None:
            self._pending_parts.append((states, landmarks))

    def update(self, values: gtsam.Values, new_state: bool = False) -> None:
        """One iSAM2 update with the pending factors and ``values``; raises ``Unsolvable`` (the smoother is then
        back on the graph before it) if even the recovery cannot solve it."""
        graph, parts = self.pending, self._pending_parts
        self.pending, self._pending_parts = gtsam.NonlinearFactorGraph(), []
        strategy = self.vision.strategy
        t0 = time.perf_counter()
        try:
            up = strategy.update_params()
            result = self.isam.update(graph, values) if up is None else self.isam.update(graph, values, up)
            iterate = strategy.iterate and self.motion.iterate and self.config.update_iterations_max > 1
            touched = list(graph.keys()) if iterate else []
            step_limit = self.config.update_iteration_step or self.config.relinearize_threshold
            for _ in range(self.config.update_iterations_max - 1 if touched else 0):
                # the linear step left after the update on the variables it touched: beyond the threshold they
                # are relinearized by another (empty) update, which is what an extra Gauss-Newton iteration in
                # iSAM2 is (the whole delta's max would cost ~2.5 ms at 15 000 landmarks; its norm does not bound it)
                if self._max_step(touched) <= step_limit:
                    break
                self.isam.update()
                self.extra_iterations += 1
            self.estimate = self.isam.calculateEstimate()
            self.last_reeliminated = int(result.getVariablesReeliminated())
            self.all_factors.push_back(graph)
            strategy.after_update(result, graph)
        except RuntimeError as exc:
            log.warning("iSAM2 update failed (%s); rebuilding", " ".join(str(exc).split())[:160])
            if self.window is not None:
                self.window.catch_up = None  # planned on the graph that is being rebuilt
            try:
                self.recover(graph, values, str(exc))
            except FgslamError:
                recovery.restore(self, new_state)
                raise
            finally:
                strategy.after_rebuild()
                self.update_ms.append(1e3 * (time.perf_counter() - t0))
            return
        if self.window is not None:
            self.window.record(graph, values, parts)
        self.update_ms.append(1e3 * (time.perf_counter() - t0))

    def recover(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, message: str) -> None:
        """Rebuild after a failed update (:func:`fgslam.backend.smoother.recovery.recover`)."""
        recovery.recover(self, graph, values, message)

    def _max_step(self, keys: list[int]) -> float:
        """Largest component of iSAM2's pending linear step over ``keys`` (one concatenation: a numpy reduction
        per key would cost ~15 us each)."""
        if not keys:
            return 0.0
        delta = self.isam.getDelta()
        return float(np.abs(np.concatenate([delta.at(k) for k in keys])).max())

    def make_params(self) -> gtsam.ISAM2Params:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = self.config.relinearize_skip
        params.setFactorization(self.config.factorization)
        return params

    def boundary_models(self) -> tuple[Any, Any, Any]:
        """Noise models of a window boundary's (or a restart's) priors: pose, landmark, AHRS bias."""
        cfg = self.config
        return (pose_boundary_model(cfg.window_boundary_sigma_rad, cfg.window_boundary_sigma_m),
                gtsam.noiseModel.Isotropic.Sigma(3, cfg.window_boundary_sigma_m),
                gtsam.noiseModel.Isotropic.Sigma(2, cfg.window_boundary_sigma_rad))

    def calibration_sigmas(self) -> dict[str, Any]:
        """Boundary (and restart) prior sigmas of the slowly varying calibrations: what each may walk over one
        window (10 s for the full smoother), not the position's sigma (a re-centred 1 cm prior let them wander)."""
        cfg = self.config
        span = math.sqrt(cfg.window_s if cfg.window_s > 0 else 10.0)
        walk = np.array([cfg.navdata_scale_walk_per_sqrt_s] * 2 + [cfg.navdata_bias_walk_mps_per_sqrt_s] * 2)
        sig: dict[str, Any] = {"sonar": cfg.sonar_bias_walk_m_per_sqrt_s * span, "navdata": walk * span}
        # the motion model's own state variables (the IMU's velocity and bias)
        sig.update(getattr(self.motion, "boundary_sigmas", dict)())
        return sig

    def on_restart(self, index: int) -> None:
        """The smoother restarted at state ``index`` alone (recovery): the window starts there."""
        if self.window is not None:
            self.window.start = index
            self.window.last_rebase_index = index

    def skip(self, what: str, msg: str) -> None:
        """Count (and log the first five of) a rejected measurement or step of kind ``what``."""
        self.skipped[what] = self.skipped.get(what, 0) + 1
        if self.skipped[what] <= 5:
            log.warning("skipped %s: %s", what, msg)

    # -- queries -------------------------------------------------------------------------------------------
    def predict(self, t_ns: int) -> np.ndarray | None:
        """The fused pose output at (or just before) ``t_ns`` — a late image gets the pose of its capture time;
        an image newer than the newest navdata gets the last output moved on by the last navdata velocity (for at
        most ``keyframe_wait_s``); ``None`` before initialisation."""
        found = self.output.at(t_ns)
        if found is None:
            return None
        T, newest = found
        ahead_s = min((int(t_ns) - self.output.t_ns[-1]) / 1e9, self.config.keyframe_wait_s)
        nav = self.nav.samples
        if newest and ahead_s > 0 and nav:
            T = T.copy()
            T[:3, 3] += T[:3, :3] @ (nav[-1].v - self.nav.vel_bias_mps) * ahead_s
        return T

    def trajectory(self) -> Trajectory:
        """The high-rate fused output, one pose per navdata sample."""
        return self.output.trajectory(self.name)

    def keyframes(self) -> Trajectory:
        """The latest estimate of every state (states that left the graph keep their last estimate)."""
        ts, Ts = [], []
        for s in self.states:
            if self.estimate.exists(X(s.index)):
                ts.append(s.t_ns)
                Ts.append(self.estimate.atPose3(X(s.index)).matrix())
            elif s.index in self.frozen_poses:
                ts.append(s.t_ns)
                Ts.append(self.frozen_poses[s.index])
        return to_trajectory(ts, Ts, f"{self.name}-keyframes")

    def state_pose(self, t_ns: int) -> np.ndarray | None:
        """``T_world_body`` of the state at exactly ``t_ns`` as the graph estimates it (None: no such state, or it
        left the graph)."""
        k = bisect.bisect_left(self.state_times, int(t_ns))
        if k == len(self.state_times) or self.state_times[k] != int(t_ns):
            return None
        key = X(self.states[k].index)
        return self.estimate.atPose3(key).matrix() if self.estimate.exists(key) else None

    def landmarks(self) -> dict[int, np.ndarray]:
        return self.vision.landmarks()

    def landmark_estimates(self) -> dict[int, np.ndarray]:
        return self.vision.landmark_estimates()

    def pending_floor_points(self) -> dict[int, np.ndarray]:
        return self.vision.pending_floor_points()

    def add_landmark_prior(self, landmark_id: int, p_world_m: np.ndarray, sigma_m: float, kernel: str = "huber",
                           k: float = 1.345) -> None:
        """A (robust) position prior on a landmark of the graph, added with the next update."""
        self.vision.add_landmark_prior(landmark_id, p_world_m, sigma_m, kernel, k)

    @property
    def landmarks_in_graph(self) -> frozenset[int]:
        """Ids of the landmarks that are variables of the graph."""
        return frozenset(self.vision.in_graph)

    @property
    def n_landmarks(self) -> int:
        """How many landmarks are variables of the graph (no copy: the status of every step reads it)."""
        return len(self.vision.in_graph)

    @property
    def n_states(self) -> int:
        return len(self.states)

    @property
    def n_updates(self) -> int:
        return len(self.update_ms)

    @property
    def n_skipped(self) -> int:
        return sum(self.skipped.values())

    @property
    def T_body_cam(self) -> np.ndarray:
        return self.vision.T_body_cam

    @property
    def K(self) -> gtsam.Cal3_S2 | None:
        return self.vision.K

    @property
    def ahrs_bias_rad(self) -> np.ndarray | None:
        return self.ahrs.bias_rad()

    @property
    def vel_bias_mps(self) -> np.ndarray:
        return self.nav.vel_bias_mps

    @property
    def rebases(self) -> int:
        """Fixed-lag windows entered so far."""
        return self.window.rebases if self.window is not None else 0

    def marginal_covariance(self) -> np.ndarray | None:
        """6x6 marginal covariance ``[rot, trans]`` of the latest state."""
        if not self.states:
            return None
        try:
            return self.isam.marginalCovariance(X(self.states[-1].index))
        except RuntimeError as exc:
            log.warning("marginal covariance unavailable: %s", exc)
            return None

    def factor_graph(self) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """Every factor added so far and the current estimate (for batch optimisation and export)."""
        return self.all_factors, gtsam.Values(self.estimate)

    def stats(self) -> dict[str, Any]:
        ms = np.asarray(self.update_ms) if self.update_ms else np.zeros(1)
        w = self.window
        vision = self.vision.stats()
        s = {"frames": vision.pop("frames"), "keyframes": len(self.states), "landmarks": vision.pop("landmarks"),
             "update_ms_p50": float(np.percentile(ms, 50)), "update_ms_p99": float(np.percentile(ms, 99)),
             "recoveries": self.recoveries, "rebases": w.rebases if w else 0, "restarts": self.restarts,
             "rebase_ms_p50": float(np.percentile(w.rebase_ms, 50)) if w and w.rebase_ms else None,
             "skipped": dict(self.skipped), "frames_tracked": vision.pop("frames_tracked"),
             "extra_iterations": self.extra_iterations,
             "marginal_boundaries": w.marginal_boundaries if w else 0,
             "marginal_fallbacks": w.marginal_fallbacks if w else 0,
             # outputs = navdata samples - alignment_navdata_samples
             "alignment_navdata_samples": self.alignment.samples}
        s.update(self.nav.stats())
        for p in self.plugins:
            if p is not self.nav and p is not self.vision:
                s.update(p.stats())
        s.update(vision)
        return s

    def batch_optimize(self, max_iterations: int = 50) -> tuple[Trajectory, dict[int, np.ndarray], dict[str, Any]]:
        """Bundle adjustment at the end of a run: Levenberg-Marquardt over every keyframe, landmark and factor,
        started from the iSAM2 estimate. Returns the keyframe trajectory, the landmarks and the solver's figures
        (the online estimate is left as it is).

        With a fixed-lag window the graph holds the window only: the adjustment refines it, and the states and
        landmarks that left it are returned at their last estimate (``ba_states`` counts the adjusted ones)."""
        graph, init = self.factor_graph()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(self.config.ba_relative_error_tol)
        t0 = time.perf_counter()
        opt = gtsam.LevenbergMarquardtOptimizer(graph, init, params)
        result = opt.optimize()
        stats = {"ba_wall_s": time.perf_counter() - t0, "ba_iterations": int(opt.iterations()),
                 "ba_error_before": float(graph.error(init)), "ba_error_after": float(graph.error(result))}
        ts, Ts = [], []
        n_adjusted = 0
        for st in self.states:
            if result.exists(X(st.index)):
                ts.append(st.t_ns)
                Ts.append(result.atPose3(X(st.index)).matrix())
                n_adjusted += 1
            elif self.window is not None and st.index in self.frozen_poses:
                ts.append(st.t_ns)
                Ts.append(self.frozen_poses[st.index])
        points = dict(self.vision.frozen) if self.window is not None else {}
        points.update({j: result.atPoint3(L(j)) for j in self.vision.in_graph if result.exists(L(j))})
        stats["ba_states"] = n_adjusted
        return to_trajectory(ts, Ts, "isam2-ba"), points, stats

    def map_data(self, keyframes: Trajectory, landmarks: dict[int, np.ndarray], source: str = "") -> Any:
        """The map of this run (keyframes, landmarks with observation counts, observations) as
        :class:`~fgslam.io.mapformat.MapData`, with the given (e.g. bundle-adjusted) keyframes and landmarks."""
        from fgslam.io.mapformat import MapData

        t_to_index = {s.t_ns: s.index for s in self.states}
        idx = np.array([t_to_index.get(int(t), -1) for t in keyframes.t_ns], dtype=np.int64)
        obs = []
        for i in range(self.all_factors.size()):
            f = self.all_factors.at(i)
            if isinstance(f, gtsam.GenericProjectionFactorCal3_S2):
                kx, kl = f.keys()
                j = gtsam.Symbol(kl).index()
                if j in landmarks:
                    u, v = f.measured()
                    obs.append((j, gtsam.Symbol(kx).index(), u, v))
        obs_arr = np.asarray(obs, dtype=float).reshape(-1, 4)
        # only the given keyframes' observations: a live snapshot's keyframes were read before its factors, and a
        # keyframe added meanwhile has no pose in this map
        obs_arr = obs_arr[np.isin(obs_arr[:, 1].astype(np.int64), idx)]
        ids = np.array(sorted(landmarks), dtype=np.int64)
        counts = {int(j): 0 for j in ids.tolist()}
        for j in obs_arr[:, 0].astype(int).tolist():
            counts[j] = counts.get(j, 0) + 1
        K = self.K.K() if self.K is not None else np.eye(3)
        camera = {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2])}
        poses = np.column_stack([keyframes.positions_m, keyframes.quats_wxyz]) if len(keyframes) else np.zeros((0, 7))
        return MapData(idx, keyframes.t_ns.copy(), poses, ids,
                       np.asarray([landmarks[j] for j in ids.tolist()], dtype=float).reshape(-1, 3),
                       np.asarray([counts[j] for j in ids.tolist()], dtype=np.int64), obs_arr, camera,
                       self.T_body_cam.copy(), source)

    def finish(self) -> None:
        """Flush keyframes still waiting for navdata (velocity held) and factors still pending."""
        self.vision.flush()
        self.attitude.flush()
        if self.pending.size():
            try:
                self.update(gtsam.Values())
            except self.Unsolvable as exc:
                self.skip("final-update", f"the last pending factors were dropped: {exc}")
        if self.alignment.air_until is not None:
            log.warning("the stream ended inside the alignment: the output is the provisional poses")
            self.alignment.air_until = None
