"""The iSAM2 smoother: navdata odometry, sonar altitude, AHRS attitude and landmark observations in one graph.

``Isam2Fusion.process(m)`` takes measurements in any arrival order; a camera measurement carries the
front-end's :class:`~fgslam.frontend.frontend.FrameResult` (``Measurement(t_ns, Sensor.CAMERA, frame_result)``).

* **States** ``X(i)`` are created at keyframe capture times (and, without camera, every
  ``sensor_state_interval_s``). A keyframe whose image arrives late — after newer navdata — still lands on a
  state at its capture time: the navdata buffer is split at that time, the odometry factor covers the part
  before it, and the prediction is re-integrated over the part after it. No queue of increments.
* **Factors** per state: navdata odometry from the previous state (``BetweenFactorPose3`` with a covariance that
  grows with the interval), sonar height (robust, native ``PoseTranslationPrior3D``), AHRS roll/pitch (native
  ``AttitudeFactorPose3``; yaw free), and reprojection factors of landmarks ``L(j)`` once a landmark has been
  seen from ``min_landmark_observations`` keyframes (initialised by the front-end, or triangulated here).
* **Output**: for every navdata sample, the last optimized state plus the navdata integrated since — the
  high-rate fused pose, re-anchored after each update (and on each tracking frame's refinement), the step of a
  re-anchoring spread over ``output_blend_s``. ``marginal_covariance()`` gives the latest pose's.
* **Robustness**: non-finite, duplicate and out-of-order samples are logged and skipped; a failed iSAM2
  update (GTSAM's indeterminant system) is recovered from by re-solving the whole graph with Levenberg-Marquardt
  and restarting iSAM2 from it (a failed update leaves iSAM2 half-modified, so it is never retried).
"""

from __future__ import annotations

import bisect
import logging
import math
import time
from array import array
from collections import deque
from dataclasses import dataclass
from typing import Any

import cv2
import gtsam
import numpy as np

from fgslam.backend.climb import G_MPS2, TakeOffClimb
from fgslam.backend.config import Isam2Config
from fgslam.backend.window import (
    FactorIndex,
    WindowCatchUp,
    WindowPlan,
    boundary_priors,
    insert_state,
    key_parts,
    plan_window,
    pose_boundary_model,
    split_window,
)
from fgslam.errors import FgslamError
from fgslam.factors.altitude import altitude_factor, sonar_height_m
from fgslam.factors.attitude import ahrs_bias_prior, ahrs_bias_walk, attitude_factor, biased_attitude_factor
from fgslam.factors.keys import A, L, X
from fgslam.factors.navdata import NavdataIntegrator, YawStepFilter
from fgslam.factors.noise import diagonal, pose_sigmas, robust
from fgslam.factors.projection import ProjectionFactors, calibration, refine_pose_on_points
from fgslam.geometry import inv_T, rot_from_euler
from fgslam.types import Measurement, PoseEstimate, Sensor, Trajectory

log = logging.getLogger(__name__)

# the first state's height prior while the alignment in the air runs: a start only (its sonar sample and then the
# interval's mean navdata altitude give the height)
AIR_ALIGN_START_HEIGHT_SIGMA_M = 0.5


@dataclass
class _State:
    index: int
    t_ns: int
    has_altitude: bool = False
    has_attitude: bool = False
    # navdata of the interval that ends at this state: raw translation (frame of the previous state), duration,
    # and the bias that the odometry factor had subtracted
    raw_translation_m: np.ndarray | None = None
    interval_s: float = 0.0
    has_vision: bool = False
    # the AHRS roll/pitch at this state as measured
    ahrs_rp_rad: np.ndarray | None = None
    # the state has an AHRS bias variable A(index) (estimate_ahrs_bias)
    has_ahrs_bias: bool = False


@dataclass
class _NavSample:
    t_ns: int
    v: np.ndarray
    rpy: np.ndarray
    altitude_m: float
    # False: the navdata reported no vertical velocity (vz exactly 0, none from the sonar either)
    vz_known: bool = True


class Isam2Fusion:
    """Online factor-graph fusion (see the module docstring). No I/O."""

    name = "isam2"

    def __init__(self, K_px: np.ndarray | None, T_body_cam: np.ndarray | None, config: Isam2Config | None = None,
                 T_world_body0: np.ndarray | None = None) -> None:
        self.config = cfg = config or Isam2Config()
        self.T_body_cam = np.eye(4) if T_body_cam is None else np.asarray(T_body_cam, dtype=float)
        self.K = None if K_px is None else calibration(K_px[0, 0], K_px[1, 1], K_px[0, 2], K_px[1, 2])
        self._K_inv = None if self.K is None else np.linalg.inv(self.K.K())
        self._projection = None if self.K is None else ProjectionFactors(
            self.K, self.T_body_cam, cfg.pixel_sigma_px, cfg.pixel_kernel, cfg.pixel_k)
        self._params = params = self._make_params()
        self.isam = gtsam.ISAM2(params)
        self.restarts = 0
        self._T_world_body0 = T_world_body0
        self.states: list[_State] = []
        self._state_times: list[int] = []
        self._nav: deque[_NavSample] = deque()
        self._alt: deque[tuple[int, float]] = deque(maxlen=400)
        self._att: deque[tuple[int, np.ndarray]] = deque(maxlen=800)
        # states whose attitude factor waits for the AHRS samples after them (attitude_average_s)
        self._attitude_due: deque[_State] = deque()
        self._pending = gtsam.NonlinearFactorGraph()
        # (state indices, landmark ids) of each factor of _pending, for the fixed-lag index (window_s > 0)
        self._pending_parts: list[tuple[tuple[int, ...], tuple[int, ...]]] = []
        self._all_factors = gtsam.NonlinearFactorGraph()
        self._estimate = gtsam.Values()
        self._landmark_init: dict[int, np.ndarray] = {}
        self._landmark_obs: dict[int, list[tuple[int, np.ndarray]]] = {}
        self._landmarks_in_graph: set[int] = set()
        self._last_frame_t: int | None = None
        self._last_nav_t: int | None = None
        self._pred = NavdataIntegrator(cfg.navdata)
        self._yaw_filter = YawStepFilter(cfg.navdata)
        self._pred_anchor = np.eye(4)
        # output offset being blended out (see output_blend_s): world position (m), rotation vector (rad), start
        self._blend: tuple[np.ndarray, np.ndarray, int] | None = None
        self.vel_bias_mps = np.zeros(3)
        # one output per navdata sample for the whole flight: stored compactly (8 + 96 bytes per sample)
        self._outputs_t: array[int] = array("q")
        self._outputs_T = _PoseLog()
        self.update_ms: list[float] = []
        self._frozen_poses: dict[int, np.ndarray] = {}
        self._sonar_ref: tuple[int, float] | None = None
        self._sonar_rejected_since: int | None = None
        self._frozen_landmarks: dict[int, np.ndarray] = {}
        self._window_start = 0
        self._last_rebase_index = 0
        self.rebase_ms: list[float] = []
        self.rebases = 0
        self._factor_index = FactorIndex()
        self._index_factors = cfg.window_s > 0
        self._retired_isam: gtsam.ISAM2 | None = None
        self._catch_up: WindowCatchUp | None = None
        if cfg.window_s > 0:
            self.name = "fixed-lag"
        self.skipped: dict[str, int] = {}
        self.recoveries = 0
        self.frames = 0
        self.frames_tracked = 0
        self.extra_iterations = 0  # updates that iterated again (update_iterations_max)
        self._lm_nobs: dict[int, int] = {}
        self._tracking_ready = False
        # keyframes stamped after the newest navdata sample (a live camera clock ahead of the navdata link)
        # wait here until navdata covers their capture time, so their state's odometry is integrated, not held
        self._waiting_keyframes: deque[Any] = deque()
        # the static alignment: the first navdata sample's time, the IMU samples until the first state
        self._first_nav_t: int | None = None
        # the alignment in the air: the first state is made at once (the front-end needs its pose) with a loose
        # height; static_alignment_s later the mean navdata altitude of the interval gives it its height and the
        # output starts with its pose (the poses before are provisional: the front-end's prediction only)
        self._air_align_until: int | None = None
        # navdata samples the alignment (on the floor or in the air) consumed without an output
        self.aligning_samples = 0
        # from the end of the alignment in the air to the next output: the prediction from the first state was
        # never published, so a re-anchoring then has no step to blend out
        self._aligned_unpublished = False
        self._imu_rest: deque[tuple[int, np.ndarray]] = deque(maxlen=400)
        # the take-off's climb from the IMU while navdata reports no vz and the sonar reads nothing yet
        self._climb = (TakeOffClimb(cfg.takeoff_imu_threshold_mps2, max_climb_s=cfg.takeoff_imu_max_s)
                       if cfg.takeoff_imu_threshold_mps2 > 0 else None)

    # -- public API --------------------------------------------------------------------------------------
    def process(self, m: Measurement) -> PoseEstimate | None:
        """Consume one measurement; returns the fused pose for navdata samples once initialised (the sample that
        ends the alignment in the air returns the first state's pose, at its time: the first output)."""
        if m.sensor is Sensor.NAVDATA:
            return self._on_navdata(m)
        if m.sensor is Sensor.ALTITUDE:
            self._on_altitude(m)
        elif m.sensor is Sensor.ATTITUDE:
            self._on_attitude(m)
        elif m.sensor is Sensor.CAMERA:
            self._on_frame(m)
        elif m.sensor is Sensor.IMU:
            self._on_imu_aiding(m)
        return None

    def predict(self, t_ns: int) -> np.ndarray | None:
        """The fused pose output at (or just before) ``t_ns`` — a late image gets the pose of its capture time;
        an image newer than the newest navdata gets the last output moved on by the last navdata velocity (for at
        most ``keyframe_wait_s``); ``None`` before initialisation."""
        if not self._outputs_T:
            return None
        i = bisect.bisect_right(self._outputs_t, int(t_ns)) - 1
        T = self._outputs_T[max(i, 0)]
        ahead_s = min((int(t_ns) - self._outputs_t[-1]) / 1e9, self.config.keyframe_wait_s)
        if i == len(self._outputs_t) - 1 and ahead_s > 0 and self._nav:
            T = T.copy()
            T[:3, 3] += T[:3, :3] @ (self._nav[-1].v - self.vel_bias_mps) * ahead_s
        return T

    def trajectory(self) -> Trajectory:
        """The high-rate fused output, one pose per navdata sample."""
        return _to_trajectory(self._outputs_t, self._outputs_T, self.name)

    def keyframes(self) -> Trajectory:
        """The smoothed states: the latest estimate of every state (for the fixed-lag variant, states that left
        the window keep their last estimate)."""
        ts, Ts = [], []
        for s in self.states:
            if self._estimate.exists(X(s.index)):
                ts.append(s.t_ns)
                Ts.append(self._estimate.atPose3(X(s.index)).matrix())
            elif s.index in self._frozen_poses:
                ts.append(s.t_ns)
                Ts.append(self._frozen_poses[s.index])
        return _to_trajectory(ts, Ts, f"{self.name}-keyframes")

    def landmarks(self) -> dict[int, np.ndarray]:
        """Landmark positions as currently estimated (plus, for fixed-lag, those that left the window)."""
        out = dict(self._frozen_landmarks)
        out.update({j: self._estimate.atPoint3(L(j)) for j in self._landmarks_in_graph
                    if self._estimate.exists(L(j))})
        return out

    def landmark_estimates(self) -> dict[int, np.ndarray]:
        """Current estimate of every landmark variable of the graph (not those that left a fixed-lag window)."""
        return {j: self._estimate.atPoint3(L(j)) for j in self._landmarks_in_graph if self._estimate.exists(L(j))}

    def pending_floor_points(self) -> dict[int, np.ndarray]:
        """Landmarks seen by the graph's states but not in it yet, whose front-end position lies on the floor
        (within ``floor_gate_m``): where the ray of their first view, from that state's estimate, meets the
        floor (the front-end placed them from its own PnP pose, which drifts from the graph during climbs)."""
        cfg = self.config
        out: dict[int, np.ndarray] = {}
        if self.K is None:
            return out
        ids, states, uvs = [], [], []
        for j, obs in self._landmark_obs.items():
            p0 = self._landmark_init.get(j)
            if p0 is not None and abs(p0[2] - cfg.floor_z_m) <= cfg.floor_gate_m:
                ids.append(j)
                states.append(obs[0][0])
                uvs.append(obs[0][1])
        # one camera pose per state, one vectorised intersection for all
        T_cam = {i: self._estimate.atPose3(X(i)).matrix() @ self.T_body_cam for i in set(states)
                 if self._estimate.exists(X(i))}
        keep = [k for k, i in enumerate(states) if i in T_cam]
        if not keep:
            return out
        pts = self._floor_points(np.stack([T_cam[states[k]] for k in keep]),
                                 np.array([uvs[k] for k in keep], dtype=float).reshape(-1, 2))
        for k, p in zip(keep, pts, strict=True):
            if not np.isnan(p[0]):
                out[ids[k]] = p
        return out

    @property
    def n_states(self) -> int:
        """How many states the graph has made so far."""
        return len(self.states)

    @property
    def n_updates(self) -> int:
        """How many iSAM2 updates have run (the estimate changed at each)."""
        return len(self.update_ms)

    @property
    def n_skipped(self) -> int:
        """How many measurements or steps were rejected so far (``stats()["skipped"]`` by kind)."""
        return sum(self.skipped.values())

    @property
    def landmarks_in_graph(self) -> frozenset[int]:
        """Ids of the landmarks that are variables of the graph."""
        return frozenset(self._landmarks_in_graph)

    def add_landmark_prior(self, landmark_id: int, p_world_m: np.ndarray, sigma_m: float, kernel: str = "huber",
                           k: float = 1.345) -> None:
        """A (robust) position prior on a landmark of the graph, added with the next update (e.g. its position
        in a loaded map)."""
        if landmark_id not in self._landmarks_in_graph:
            raise KeyError(f"landmark {landmark_id} is not in the graph")
        model = robust(gtsam.noiseModel.Isotropic.Sigma(3, sigma_m), kernel, k)
        self._add(gtsam.PriorFactorPoint3(L(landmark_id), gtsam.Point3(np.asarray(p_world_m, float)), model),
                  (), (landmark_id,))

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
        return self._all_factors, gtsam.Values(self._estimate)

    def stats(self) -> dict[str, Any]:
        ms = np.asarray(self.update_ms) if self.update_ms else np.zeros(1)
        bias = self.ahrs_bias_rad
        return {"frames": self.frames, "keyframes": len(self.states), "landmarks": len(self._landmarks_in_graph),
                "update_ms_p50": float(np.percentile(ms, 50)), "update_ms_p99": float(np.percentile(ms, 99)),
                "recoveries": self.recoveries, "rebases": self.rebases, "restarts": self.restarts,
                "rebase_ms_p50": float(np.percentile(self.rebase_ms, 50)) if self.rebase_ms else None,
                "skipped": dict(self.skipped),
                "frames_tracked": self.frames_tracked, "extra_iterations": self.extra_iterations,
                "yaw_steps": self._yaw_filter.steps,
                # outputs = navdata samples - alignment_navdata_samples
                "alignment_navdata_samples": self.aligning_samples,
                "ahrs_bias_deg": None if bias is None else [round(math.degrees(float(b)), 4) for b in bias]}

    def batch_optimize(self, max_iterations: int = 50) -> tuple[Trajectory, dict[int, np.ndarray], dict[str, Any]]:
        """Bundle adjustment at the end of a run: Levenberg-Marquardt over every keyframe, landmark and factor,
        started from the iSAM2 estimate. Returns the keyframe trajectory, the landmarks and the solver's figures
        (the online estimate is left as it is)."""
        graph, init = self.factor_graph()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        t0 = time.perf_counter()
        opt = gtsam.LevenbergMarquardtOptimizer(graph, init, params)
        result = opt.optimize()
        stats = {"ba_wall_s": time.perf_counter() - t0, "ba_iterations": int(opt.iterations()),
                 "ba_error_before": float(graph.error(init)), "ba_error_after": float(graph.error(result))}
        ts, Ts = [], []
        for st in self.states:
            if result.exists(X(st.index)):
                ts.append(st.t_ns)
                Ts.append(result.atPose3(X(st.index)).matrix())
        points = {j: result.atPoint3(L(j)) for j in self._landmarks_in_graph if result.exists(L(j))}
        return _to_trajectory(ts, Ts, "isam2-ba"), points, stats

    def map_data(self, keyframes: Trajectory, landmarks: dict[int, np.ndarray], source: str = "") -> Any:
        """The map of this run (keyframes, landmarks with observation counts, observations) as
        :class:`~fgslam.io.mapformat.MapData`, with the given (e.g. bundle-adjusted) keyframes and landmarks."""
        from fgslam.io.mapformat import MapData

        t_to_index = {s.t_ns: s.index for s in self.states}
        idx = np.array([t_to_index.get(int(t), -1) for t in keyframes.t_ns], dtype=np.int64)
        obs = []
        for i in range(self._all_factors.size()):
            f = self._all_factors.at(i)
            if isinstance(f, gtsam.GenericProjectionFactorCal3_S2):
                kx, kl = f.keys()
                j = gtsam.Symbol(kl).index()
                if j in landmarks:
                    u, v = f.measured()
                    obs.append((j, gtsam.Symbol(kx).index(), u, v))
        obs_arr = np.asarray(obs, dtype=float).reshape(-1, 4)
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
        while self._waiting_keyframes:
            self._keyframe(self._waiting_keyframes.popleft())
        if self._attitude_due:  # the stream ended inside their averaging window: the samples there are
            self._attach_due_attitudes(np.iinfo(np.int64).max // 2)
        if self._pending.size():
            try:
                self._update(gtsam.Values())
            except FgslamError as exc:
                self._skip("final-update", f"the last pending factors were dropped: {exc}")
        if self._air_align_until is not None:
            log.warning("the stream ended inside the alignment: the output is the provisional poses")
            self._air_align_until = None

    # -- sensors -----------------------------------------------------------------------------------------
    def _skip(self, what: str, msg: str) -> None:
        self.skipped[what] = self.skipped.get(what, 0) + 1
        if self.skipped[what] <= 5:
            log.warning("skipped %s: %s", what, msg)

    def _on_navdata(self, m: Measurement) -> PoseEstimate | None:
        d = m.data
        vals = (d.vx_mps, d.vy_mps, d.vz_mps, d.roll_rad, d.pitch_rad, d.yaw_rad, d.altitude_m)
        if not all(math.isfinite(v) for v in vals):
            self._skip("navdata", f"non-finite value at t_ns={m.t_ns}")
            return None
        if self._last_nav_t is not None and m.t_ns <= self._last_nav_t:
            kind = "duplicate" if m.t_ns == self._last_nav_t else "out-of-order"
            self._skip("navdata", f"{kind} timestamp {m.t_ns}")
            return None
        if self._last_nav_t is not None and m.t_ns - self._last_nav_t > self.config.navdata.max_gap_s * 1e9:
            log.warning("navdata gap of %.3f s before t_ns=%d: velocity held for %.2f s only",
                        (m.t_ns - self._last_nav_t) / 1e9, m.t_ns, self.config.navdata.max_gap_s)
        self._last_nav_t = m.t_ns
        steps = self._yaw_filter.steps
        rpy = np.array([vals[3], vals[4], self._yaw_filter(int(m.t_ns), vals[5])])
        if self._yaw_filter.steps > steps:
            log.warning("navdata yaw re-referenced at t_ns=%d (a step no rotation explains): yaw offset now %.1f deg",
                        m.t_ns, math.degrees(self._yaw_filter.offset_rad))
        v = np.array(vals[:3])
        if v[2] == 0.0:
            vz_world = None
            if self._climb is not None and self._climb.climbing:
                vz_world = self._climb.vz_mps
            elif self.config.sonar_vz_window_s > 0 and not self._tracking_ready:
                vz_world = self._sonar_climb_rate_mps(int(m.t_ns))
            if vz_world is not None:
                R = rot_from_euler(*rpy)
                v[2] = (vz_world - R[2, 0] * v[0] - R[2, 1] * v[1]) / max(R[2, 2], 0.5)
        s = _NavSample(int(m.t_ns), v, rpy, float(d.altitude_m),
                       vz_known=v[2] != 0.0 or self.config.navdata.vz_unreported_sigma_mps <= 0)
        self._nav.append(s)
        if not self.states:
            if self._aligning(s):
                self.aligning_samples += 1
                return None
            self._initialise(s)
        else:
            if self._pred.started and s.t_ns > self._pred.t_last_ns:
                self._pred.add(s.t_ns, *s.v, *s.rpy, vz_known=s.vz_known)
            while self._waiting_keyframes and self._waiting_keyframes[0].t_ns <= s.t_ns:
                self._keyframe(self._waiting_keyframes.popleft())
            if self._attitude_due and not self._att:  # no attitude stream: the navdata angles are the AHRS
                self._attach_due_attitudes(s.t_ns)
            while len(self._nav) > 2 and self._nav[0].t_ns < self.states[-1].t_ns and \
                    (s.t_ns - self._nav[0].t_ns) > self.config.navdata_buffer_s * 1e9:
                self._nav.popleft()
            no_camera = self.K is None or not self.config.use_vision or (
                s.t_ns - (self._last_frame_t if self._last_frame_t is not None else self.states[0].t_ns)
                > self.config.camera_timeout_s * 1e9)
            if no_camera and (s.t_ns - self.states[-1].t_ns) >= self.config.sensor_state_interval_s * 1e9:
                self._add_state(s.t_ns, frame=None)
        if self._air_align_until is not None and s.t_ns >= self._air_align_until:
            return self._finish_air_alignment(s.t_ns)
        T = self._navdata_output(s.t_ns)
        self._outputs_t.append(s.t_ns)
        self._outputs_T.append(T)
        self._aligned_unpublished = False
        if self._air_align_until is not None:
            self.aligning_samples += 1
            return None  # aligning: a provisional pose, for the front-end's prediction only
        return PoseEstimate(s.t_ns, T)

    def _on_altitude(self, m: Measurement) -> None:
        z = m.data.altitude_m
        if not math.isfinite(z):
            self._skip("altitude", f"non-finite value at t_ns={m.t_ns}")
            return
        if z < self.config.sonar_min_range_m:
            self._skip("altitude-range", f"sonar {z:.3f} m below its minimum range (on the ground?) at t_ns={m.t_ns}")
            return
        z += self.config.sonar_offset_m
        rpy = self._attitude_at(int(m.t_ns))
        if rpy is None:
            rpy = self._nav_rpy_at(int(m.t_ns))
        h = sonar_height_m(float(z), rpy[0], rpy[1]) if rpy is not None else float(z)
        if not self._sonar_plausible(int(m.t_ns), h):
            return
        self._alt.append((int(m.t_ns), h))
        if self._climb is not None and self._climb.phase != "done":
            self._climb.end()  # the sonar measures the height from here on
            log.info("take-off climb from the IMU ends at the first sonar height %.3f m (integrated: %.3f m)",
                     h, self._climb.height_m)
        # a sonar sample that arrives after its state was made is attached late
        if self.states:
            st = self.states[-1]
            if not st.has_altitude and abs(m.t_ns - st.t_ns) <= self.config.sonar_max_dt_s * 1e9:
                self._attach_altitude(st)

    def _on_imu_aiding(self, m: Measurement) -> None:
        """IMU samples (this back-end does not preintegrate them) give the first state's tilt at rest
        (static_alignment_s) and feed the take-off climb (:mod:`fgslam.backend.climb`) until the sonar reads; the
        specific force is rotated to world z with the newest navdata roll/pitch."""
        aligning = not self.states and self.config.static_alignment_s > 0
        if not aligning and (self._climb is None or self._climb.phase == "done"):
            return
        f = np.array(m.data[3:6], dtype=float)
        if not np.all(np.isfinite(f)):
            self._skip("imu", f"non-finite value at t_ns={m.t_ns}")
            return
        if aligning:
            self._imu_rest.append((int(m.t_ns), f))
        if self._climb is not None and self._climb.phase != "done":
            roll, pitch = (self._nav[-1].rpy[:2] if self._nav else (0.0, 0.0))
            self._climb.add(int(m.t_ns), float(rot_from_euler(roll, pitch, 0.0)[2] @ f))

    def _aligning(self, s: _NavSample) -> bool:
        """The first state waits ``static_alignment_s`` for IMU samples when the first navdata sample finds the
        drone on the floor (the sonar below its range)."""
        cfg = self.config
        if self._first_nav_t is None:
            self._first_nav_t = s.t_ns
        return (cfg.static_alignment_s > 0 and self._T_world_body0 is None
                and self._nav[0].altitude_m < cfg.sonar_min_range_m
                and (s.t_ns - self._first_nav_t) < cfg.static_alignment_s * 1e9)

    def _aligned_height_m(self, t0_ns: int, t1_ns: int) -> tuple[float, int]:
        """Height at ``t0_ns`` from the navdata altitudes of [t0, t1], each moved back by the navdata's own vertical
        motion since t0 (none where vz is unreported), and how many samples gave it."""
        samples = [s for s in self._nav if t0_ns <= s.t_ns <= t1_ns]
        z_rel, t_prev, heights = 0.0, samples[0].t_ns, []
        for s in samples:
            if s.vz_known:
                z_rel += float(rot_from_euler(*s.rpy)[2] @ s.v) * (s.t_ns - t_prev) / 1e9
            t_prev = s.t_ns
            heights.append(s.altitude_m - z_rel)
        return float(np.mean(heights)), len(heights)

    def _finish_air_alignment(self, t_ns: int) -> PoseEstimate:
        """The end of the alignment in the air (at navdata sample ``t_ns``): the first state's height factor from
        the mean navdata altitude of the interval (and its attitude factor from the AHRS samples so far, if still
        due), one update, and the output starts. Its first pose is the first state's estimate, at that state's
        time: the origin of the estimate's own frame, so a pilot's zero (and the anchored ATE's) carries no error
        of the interval. The provisional poses before were the front-end's prediction only."""
        self._air_align_until = None
        st0 = self.states[0]
        z_m, n = self._aligned_height_m(st0.t_ns, t_ns)
        in_graph = self._estimate.exists(X(st0.index))  # (not a smoother restarted since on a later state)
        if in_graph:
            self._add(altitude_factor(X(st0.index), z_m, self.config.prior_height_sigma_m, kernel=None),
                      (st0.index,))
            if not st0.has_attitude and any(d is st0 for d in self._attitude_due):
                self._attitude_due = deque(d for d in self._attitude_due if d is not st0)
                self._attach_attitude(st0, due=True)
            try:
                self._update(gtsam.Values())
            except FgslamError as exc:
                self._skip("alignment", f"the first state's aligned height was not fused: {exc}")
        log.info("aligned in the air over %.2f s: first height %.3f m from %d navdata altitudes",
                 (t_ns - st0.t_ns) / 1e9, z_m, n)
        first = st0 if in_graph else self.states[-1]
        T0 = self._estimate.atPose3(X(first.index)).matrix()
        self._outputs_t = array("q", [first.t_ns])
        self._outputs_T = _PoseLog()
        self._outputs_T.append(T0)
        self._blend = None
        self._reanchor()
        self._aligned_unpublished = True
        return PoseEstimate(first.t_ns, T0)

    def _accel_tilt(self, t_ns: int) -> np.ndarray | None:
        """Roll/pitch (rad) of gravity in the mean specific force of the IMU samples of the alignment, if there are
        at least 10 and they show rest (each axis' spread < 0.3 m/s^2, |f| within 15 % of g: this AR.Drone's
        accelerometer reads 9.03-9.12 m/s^2 at rest)."""
        lo = t_ns - int((self.config.static_alignment_s + 0.05) * 1e9)
        f = np.array([v for t, v in self._imu_rest if lo <= t <= t_ns])
        if len(f) < 10 or f.std(axis=0).max() > 0.3:
            return None
        m = f.mean(axis=0)
        if not 0.85 * G_MPS2 < np.linalg.norm(m) < 1.15 * G_MPS2:
            return None
        return np.array([math.atan2(m[1], m[2]), math.atan2(-m[0], math.hypot(m[1], m[2]))])

    def _on_attitude(self, m: Measurement) -> None:
        rpy = np.array(m.data[:3], dtype=float)
        if not np.all(np.isfinite(rpy)):
            self._skip("attitude", f"non-finite value at t_ns={m.t_ns}")
            return
        self._att.append((int(m.t_ns), rpy))
        if self._attitude_due:
            self._attach_due_attitudes(int(m.t_ns))
        elif self.states and self.config.attitude_average_s <= 0:
            st = self.states[-1]
            if not st.has_attitude and abs(m.t_ns - st.t_ns) <= self.config.attitude_max_dt_s * 1e9:
                self._attach_attitude(st)

    def _on_frame(self, m: Measurement) -> None:
        fr = m.data
        self.frames += 1
        self._last_frame_t = int(m.t_ns) if self._last_frame_t is None else max(self._last_frame_t, int(m.t_ns))
        for lm in (*fr.new_landmarks, *fr.updated_landmarks):
            if lm.landmark_id not in self._landmarks_in_graph:
                self._landmark_init[lm.landmark_id] = np.asarray(lm.p_world_m, dtype=float)
        if not self.states or not (fr.is_keyframe or self.config.frame_state_interval_s > 0
                                   or self.config.track_frames or self.config.bootstrap_state_interval_s > 0):
            return
        if fr.is_keyframe and abs(fr.t_ns - self.states[-1].t_ns) <= self.config.same_state_tolerance_s * 1e9:
            # a keyframe at the time of an existing state (the first image) observes from that state
            if self.config.use_vision and self.K is not None:
                values = gtsam.Values()
                lm_before = set(self._landmarks_in_graph)
                self._add_observations(self.states[-1], fr, values)
                try:
                    self._update(values)
                except FgslamError as exc:
                    self._landmarks_back(lm_before)
                    self._skip("visual-update", f"first image's observations dropped: {exc}")
            return
        if self._last_nav_t is None or fr.t_ns > self._last_nav_t + int(self.config.keyframe_wait_s * 1e9):
            self._skip("keyframe", f"keyframe at {fr.t_ns} has no navdata up to its time")
            return
        if fr.t_ns > self._last_nav_t or self._waiting_keyframes:
            self._waiting_keyframes.append(fr)
            return
        self._keyframe(fr)

    def _keyframe(self, fr: Any) -> None:
        cfg = self.config
        if not self._tracking_ready:
            self._tracking_ready = sum(1 for n in self._lm_nobs.values()
                                       if n >= cfg.track_min_landmark_observations) >= cfg.frame_state_min_observations
        bootstrap = not self._tracking_ready and cfg.bootstrap_state_interval_s > 0
        if not fr.is_keyframe and cfg.track_frames and not bootstrap:
            self._track_frame(fr)
            return
        if not fr.is_keyframe:
            # a tracking frame becomes a state (observing landmarks the graph knows only) when the last state is
            # frame_state_interval_s old (bootstrap_state_interval_s until the first landmarks are in the graph):
            # vision then bounds the navdata-only stretch of the output
            interval_s = cfg.bootstrap_state_interval_s if bootstrap else cfg.frame_state_interval_s
            if interval_s <= 0 or (fr.t_ns - self.states[-1].t_ns) < interval_s * 1e9 or not cfg.use_vision:
                return
            if sum(1 for j in np.asarray(fr.obs_ids).tolist() if j in self._landmarks_in_graph or
                   j in self._landmark_obs) < cfg.frame_state_min_observations:
                return
        if fr.t_ns <= self.states[-1].t_ns:
            self._skip("keyframe", f"keyframe at {fr.t_ns} is not after the last state ({self.states[-1].t_ns})")
            return
        self._add_state(int(fr.t_ns), frame=fr)

    # -- graph building ----------------------------------------------------------------------------------
    def _initialise(self, s: _NavSample) -> None:
        ahrs_bias0 = None
        if self._T_world_body0 is not None:
            T0 = np.asarray(self._T_world_body0, dtype=float)
        else:
            T0 = np.eye(4)
            rpy = s.rpy
            tilt = self._accel_tilt(s.t_ns) if self.config.static_alignment_s > 0 else None
            if tilt is not None:
                # at rest on the floor the accelerometer sees gravity: the AHRS's angles (relative to the
                # AR.Drone's flat trim) start as its bias from that
                att = self._attitude_at(s.t_ns)
                ahrs_bias0 = (att[:2] if att is not None else s.rpy[:2]) - tilt
                rpy = np.array([tilt[0], tilt[1], s.rpy[2]])
                log.info("static alignment: tilt from the accelerometer (%.2f, %.2f) deg, AHRS bias (%.2f, %.2f) deg",
                         *np.degrees(tilt), *np.degrees(ahrs_bias0))
            T0[:3, :3] = rot_from_euler(*rpy)
            T0[2, 3] = s.altitude_m
        st = _State(0, s.t_ns)
        self.states.append(st)
        self._state_times.append(s.t_ns)
        cfg = self.config
        height_sigma_m = cfg.prior_height_sigma_m if cfg.prior_height_sigma_m > 0 else cfg.prior_position_sigma_m
        if (self._T_world_body0 is None and cfg.static_alignment_s > 0 and cfg.prior_height_sigma_m > 0
                and s.altitude_m >= cfg.sonar_min_range_m):
            self._air_align_until = s.t_ns + int(cfg.static_alignment_s * 1e9)
            height_sigma_m = AIR_ALIGN_START_HEIGHT_SIGMA_M
        prior = gtsam.PriorFactorPose3(X(0), gtsam.Pose3(T0), diagonal(pose_sigmas(
            np.array([cfg.prior_tilt_sigma_rad, cfg.prior_tilt_sigma_rad, cfg.prior_rotation_sigma_rad]),
            np.array([cfg.prior_position_sigma_m, cfg.prior_position_sigma_m, height_sigma_m]))))
        values = gtsam.Values()
        values.insert(X(0), gtsam.Pose3(T0))
        self._add(prior, (0,))
        self._attach_ahrs_bias(st, values, bias0=ahrs_bias0)
        self._attach_altitude(st)
        self._attach_attitude(st)
        self._update(values)
        self._reanchor()

    def _nearest(self, buf: deque, t_ns: int, max_dt_s: float) -> Any | None:
        best, best_dt = None, max_dt_s * 1e9
        for t, v in reversed(buf):
            dt = abs(t - t_ns)
            if dt <= best_dt:
                best, best_dt = v, dt
            elif t < t_ns:
                break
        return best

    def _attitude_at(self, t_ns: int) -> np.ndarray | None:
        return self._nearest(self._att, t_ns, self.config.attitude_max_dt_s)

    def _attach_altitude(self, st: _State) -> None:
        """Sonar factor from the plausible sonar height nearest the state's time (if close enough)."""
        h = self._nearest(self._alt, st.t_ns, self.config.sonar_max_dt_s)
        if h is None:
            return
        cfg = self.config
        st.has_altitude = True
        self._add(altitude_factor(X(st.index), h, cfg.sonar_sigma_m, cfg.sonar_kernel, cfg.sonar_k), (st.index,))

    def _sonar_plausible(self, t_ns: int, h_m: float) -> bool:
        """Is this sonar height the floor's? It must continue the last accepted one, moved by the navdata's own
        vertical motion since, within ``sonar_gate_m`` plus what ``sonar_max_climb_mps`` allows in the time
        between (a box top or a spurious echo is a step from one reading to the next). After
        ``sonar_reaccept_s`` of rejections the reference is reset, so a real change of floor level is taken."""
        cfg = self.config
        ref = self._sonar_ref
        if ref is None:
            self._sonar_ref = (t_ns, h_m)
            return True
        t_ref, h_ref = ref
        dz = self._navdata_climb_m(t_ref, t_ns)
        # navdata vz is often reported as 0 (real AR.Drone logs): allow the drone's own climb rate too
        tolerance = cfg.sonar_gate_m + cfg.sonar_max_climb_mps * max(t_ns - t_ref, 0) / 1e9
        if abs(h_m - (h_ref + dz)) <= tolerance:
            self._sonar_ref = (t_ns, h_m)
            self._sonar_rejected_since = None
            return True
        if self._sonar_rejected_since is None:
            self._sonar_rejected_since = t_ns
        if t_ns - self._sonar_rejected_since > cfg.sonar_reaccept_s * 1e9:
            log.warning("sonar reads %.3f m for %.1f s against %.3f m expected: taking it as the new floor level",
                        h_m, (t_ns - self._sonar_rejected_since) / 1e9, h_ref + dz)
            self._sonar_ref = (t_ns, h_m)
            self._sonar_rejected_since = None
            return True
        self._skip("altitude-gate", f"sonar height {h_m:.3f} m vs {h_ref + dz:.3f} m expected at t_ns={t_ns}")
        return False

    def _sonar_climb_rate_mps(self, t_ns: int) -> float | None:
        """Vertical velocity (world z) as the least-squares slope of the plausible sonar heights of the last
        ``sonar_vz_window_s`` before ``t_ns``; None without at least 5 of them spread over half the window."""
        window_ns = self.config.sonar_vz_window_s * 1e9
        ts, hs = [], []
        for t, h in reversed(self._alt):
            if t > t_ns:
                continue
            if t_ns - t > window_ns:
                break
            ts.append(t)
            hs.append(h)
        if len(ts) < 5 or (ts[0] - ts[-1]) < window_ns / 2:
            return None
        t_s = (np.asarray(ts, dtype=float) - ts[0]) / 1e9
        h_m = np.asarray(hs)
        tc = t_s - t_s.mean()
        return float(tc @ (h_m - h_m.mean()) / (tc @ tc))

    def _navdata_climb_m(self, t_from: int, t_to: int) -> float:
        """Vertical displacement (world z) integrated from navdata velocities over (t_from, t_to]."""
        dz = 0.0
        prev_t = None
        for s in self._nav:
            if s.t_ns <= t_from:
                prev_t = s.t_ns
                continue
            if s.t_ns > t_to:
                break
            if prev_t is not None:
                R = rot_from_euler(*s.rpy)
                dz += float(R[2] @ s.v) * min((s.t_ns - prev_t) / 1e9, self.config.navdata.max_gap_s)
            prev_t = s.t_ns
        return dz

    def _attach_ahrs_bias(self, st: _State, values: gtsam.Values, prev: _State | None = None,
                          bias0: np.ndarray | None = None) -> None:
        """The state's AHRS bias variable (estimate_ahrs_bias): a random walk from ``prev``'s, or a prior (at
        ``bias0``, else 0)."""
        cfg = self.config
        if not cfg.estimate_ahrs_bias:
            return
        if prev is not None and prev.has_ahrs_bias and self._estimate.exists(A(prev.index)):
            values.insert(A(st.index), self._estimate.atPoint2(A(prev.index)))
            self._add(ahrs_bias_walk(A(prev.index), A(st.index), cfg.ahrs_bias_walk_rad_per_sqrt_s,
                                     (st.t_ns - prev.t_ns) / 1e9), (prev.index, st.index))
        else:
            b0 = np.zeros(2) if bias0 is None else np.asarray(bias0, dtype=float)
            values.insert(A(st.index), b0)
            self._add(ahrs_bias_prior(A(st.index), cfg.ahrs_bias_prior_sigma_rad, b0), (st.index,))
        st.has_ahrs_bias = True

    @property
    def ahrs_bias_rad(self) -> np.ndarray | None:
        """The newest state's AHRS roll/pitch bias estimate (None without estimate_ahrs_bias)."""
        st = self.states[-1] if self.states else None
        if st is None or not st.has_ahrs_bias or not self._estimate.exists(A(st.index)):
            return None
        return np.asarray(self._estimate.atPoint2(A(st.index)), dtype=float)

    def _attach_due_attitudes(self, newest_t_ns: int) -> None:
        """Attitude factors of the states whose averaging window the AHRS samples now cover."""
        half_ns = self.config.attitude_average_s * 0.5e9
        recent = self.states[-8:]
        while self._attitude_due and self._attitude_due[0].t_ns + half_ns <= newest_t_ns:
            st = self._attitude_due.popleft()
            if any(s is st for s in recent) and not st.has_attitude:  # (not a state dropped since)
                self._attach_attitude(st, due=True)

    def _mean_ahrs_rp(self, t_ns: int) -> np.ndarray | None:
        """Mean roll/pitch of the AHRS samples within attitude_average_s / 2 of ``t_ns`` (the attitude stream, or
        the navdata angles without one); None if there are none."""
        half_ns = self.config.attitude_average_s * 0.5e9
        if self._att:
            rp = [v[:2] for t, v in self._att if abs(t - t_ns) <= half_ns]
        else:
            rp = [s.rpy[:2] for s in self._nav if abs(s.t_ns - t_ns) <= half_ns]
        return np.mean(rp, axis=0) if rp else None

    def _attach_attitude(self, st: _State, due: bool = False) -> None:
        """The state's attitude factor: the AHRS sample nearest in time, or (attitude_average_s) the mean of the
        samples around it once they have arrived (the state waits in ``_attitude_due`` until then)."""
        if self.config.attitude_average_s > 0:
            if not due:
                self._attitude_due.append(st)
                return
            rpy = self._mean_ahrs_rp(st.t_ns)
        else:
            rpy = self._attitude_at(st.t_ns)
            if rpy is None:
                rpy = self._nav_rpy_at(st.t_ns)
        if rpy is None:
            return
        st.ahrs_rp_rad = np.asarray(rpy[:2], dtype=float)
        roll, pitch = float(st.ahrs_rp_rad[0]), float(st.ahrs_rp_rad[1])
        if st.has_ahrs_bias:
            self._add(biased_attitude_factor(X(st.index), A(st.index), roll, pitch,
                                             self.config.attitude_sigma_rad), (st.index, st.index))
        else:
            self._add(attitude_factor(X(st.index), roll, pitch, self.config.attitude_sigma_rad), (st.index,))
        st.has_attitude = True

    def _nav_rpy_at(self, t_ns: int) -> np.ndarray | None:
        for s in reversed(self._nav):
            if abs(s.t_ns - t_ns) <= 0.01e9:
                return s.rpy
            if s.t_ns < t_ns:
                break
        return None

    def _integrate(self, t_from: int, t_to: int) -> NavdataIntegrator:
        """Navdata integrated over (t_from, t_to], anchored at the attitude of the sample at/before t_from."""
        integ = NavdataIntegrator(self.config.navdata)
        samples = list(self._nav)
        times = [s.t_ns for s in samples]
        i0 = max(bisect.bisect_right(times, t_from) - 1, 0)
        integ.reset(t_from, *samples[i0].rpy, vel_bias_mps=self.vel_bias_mps)
        for s in samples[i0 + 1:]:
            if s.t_ns > t_to:
                break
            if s.t_ns > t_from:
                integ.add(s.t_ns, *s.v, *s.rpy, vz_known=s.vz_known)
        integ.extend_to(t_to)
        return integ

    def _add_state(self, t_ns: int, frame: Any | None) -> None:
        prev = self.states[-1]
        st = _State(prev.index + 1, t_ns)
        odo = self._integrate(prev.t_ns, t_ns)
        st.raw_translation_m = odo.raw_translation_m()
        st.interval_s = odo.duration_s
        T_init = self._estimate.atPose3(X(prev.index)).compose(odo.delta())
        refined = (self._refine_pose(frame, T_init, odo.sigmas(), "state-init")
                   if frame is not None and self.K is not None and self.config.use_vision else None)
        pose = getattr(frame, "pose", None) if frame is not None else None
        if refined is not None:
            T_init = refined  # the pose that fits the graph's own landmarks: new landmarks start consistent with it
        elif pose is not None and np.linalg.norm(pose.T_world_body[:3, 3] - T_init.translation()) < 0.5:
            T_init = gtsam.Pose3(pose.T_world_body)  # the visual pose agrees with the map its landmarks came from
        values = gtsam.Values()
        values.insert(X(st.index), T_init)
        self._add(odo.factor(X(prev.index), X(st.index)), (prev.index, st.index))
        lm_before = set(self._landmarks_in_graph)
        self.states.append(st)
        self._state_times.append(t_ns)
        self._attach_ahrs_bias(st, values, prev)
        self._attach_altitude(st)
        self._attach_attitude(st)
        z_init = float(values.atPose3(X(st.index)).translation()[2])
        if frame is not None and self.config.use_vision and self.K is not None:
            if z_init >= self.config.min_vision_height_m:
                self._add_observations(st, frame, values)
                st.has_vision = len(frame.obs_ids) >= 10
            else:
                # on (or just above) the ground the floor is centimetres from the camera: projections become
                # so stiff against the other factors that the linear system turns indeterminate
                self._skip("vision-low", f"no landmark factors at {z_init:.2f} m above the floor (t_ns={t_ns})")
        try:
            self._update(values, new_state=True)
        except FgslamError as exc:
            # the smoother is back on the graph before this state (see _update): the state is not added, the
            # prediction goes on from the previous one and the next keyframe tries again
            self.states.pop()
            self._state_times.pop()
            self._landmarks_back(lm_before)
            self._skip("state", f"state at t_ns={t_ns} dropped: {exc}")
            self._reanchor()
            return
        if self.config.estimate_velocity_bias:
            self._estimate_velocity_bias()
        if self.config.window_s > 0:
            self._window_step(st)
        self._reanchor()

    def _track_frame(self, fr: Any) -> None:
        """Motion-only refinement of a tracking frame's pose; the high-rate output re-anchors on it.

        The frame's pose is optimized against the landmarks already in the graph (held at their current
        estimate) with the navdata prediction since the last state as a prior (its sigmas grow with the time
        since that state). The graph itself does not change: a tracking frame costs a 6-DoF problem, and the
        output between keyframes follows vision at the camera rate instead of navdata alone.
        """
        cfg = self.config
        if self.K is None or not cfg.use_vision or fr.t_ns <= self.states[-1].t_ns:
            return
        st = self.states[-1]
        odo = self._integrate(st.t_ns, int(fr.t_ns))
        T_pred = gtsam.Pose3(self._estimate.atPose3(X(st.index)).matrix() @ odo.delta().matrix())
        T_f = self._refine_pose(fr, T_pred, odo.sigmas(), "track-frame")
        if T_f is None:
            return
        self.frames_tracked += 1
        last = self._nav[-1].t_ns if self._nav else int(fr.t_ns)
        self._set_anchor(T_f.matrix(), self._integrate(int(fr.t_ns), max(last, int(fr.t_ns))))

    def _navdata_output(self, t_ns: int) -> np.ndarray:
        """The high-rate output at ``t_ns`` (the prediction's time): anchor + navdata since, plus what is left of
        the blended re-anchoring offset."""
        T = self._pred_anchor @ self._pred.delta().matrix()
        if self._blend is None:
            return T
        dp_m, drot_rad, t0_ns = self._blend
        w = 1.0 - (t_ns - t0_ns) / (self.config.output_blend_s * 1e9)
        if w <= 0.0:
            self._blend = None
            return T
        T[:3, 3] += w * dp_m
        T[:3, :3] = gtsam.Rot3.Expmap(w * drot_rad).matrix() @ T[:3, :3]
        return T

    def _set_anchor(self, T_anchor: np.ndarray, pred: NavdataIntegrator) -> None:
        """Re-anchor the high-rate output on ``T_anchor`` with ``pred`` integrated since; with
        ``output_blend_s`` the step from the current output to the new one is blended out."""
        old = (self._navdata_output(pred.t_last_ns)
               if self.config.output_blend_s > 0 and self._outputs_T and not self._aligned_unpublished else None)
        self._pred_anchor = T_anchor
        self._pred = pred
        if old is None:
            return
        new = T_anchor @ pred.delta().matrix()
        drot_rad = gtsam.Rot3.Logmap(gtsam.Rot3(old[:3, :3] @ new[:3, :3].T))
        self._blend = (old[:3, 3] - new[:3, 3], drot_rad, pred.t_last_ns)

    def _refine_pose(self, fr: Any, T_pred: gtsam.Pose3, prior_sigmas: np.ndarray, what: str) -> gtsam.Pose3 | None:
        """A frame's body pose refined against the graph's landmarks (seen ``track_min_landmark_observations``
        times, held at their estimate) with ``T_pred`` as a prior of ``prior_sigmas`` (floored at 2 mm / mrad);
        None without enough such landmarks, below ``min_vision_height_m``, or when the correction exceeds
        ``track_max_correction_m`` (counted in ``skipped[what]``)."""
        cfg = self.config
        ids_all = np.asarray(fr.obs_ids)
        if len(ids_all) < cfg.frame_state_min_observations:
            return None
        uv_all = np.asarray(fr.obs_uv_px, dtype=float).reshape(-1, 2)
        known = np.array([self._lm_nobs.get(j, 0) >= cfg.track_min_landmark_observations
                          and self._estimate.exists(L(j)) for j in ids_all.tolist()])
        if int(known.sum()) < cfg.frame_state_min_observations:
            return None
        ids, uv = ids_all[known], uv_all[known]
        keep = self._select_observations(ids, uv, cfg.track_max_observations)
        if float(T_pred.translation()[2]) < cfg.min_vision_height_m:
            return None
        sig = np.maximum(prior_sigmas, np.array([2e-3] * 3 + [2e-3] * 3))
        points = np.array([self._estimate.atPoint3(L(j)) for j in ids[keep].tolist()])
        try:
            T_f = refine_pose_on_points(T_pred, sig, points, uv[keep], self.K, self.T_body_cam,
                                        self._projection.model)
        except (np.linalg.LinAlgError, RuntimeError) as exc:
            self._skip(what, f"frame at {fr.t_ns}: {' '.join(str(exc).split())[:80]}")
            return None
        step = T_pred.between(T_f)
        if np.linalg.norm(step.translation()) > cfg.track_max_correction_m:
            self._skip(what, f"frame at {fr.t_ns}: correction {np.linalg.norm(step.translation()):.3f} m too large")
            return None
        return T_f

    def _add(self, factor: gtsam.NonlinearFactor, states: tuple[int, ...] = (),
             landmarks: tuple[int, ...] = ()) -> None:
        """``factor`` into the next update; ``states`` / ``landmarks``: the state indices and landmark ids of its
        keys (the fixed-lag window's index, kept without reading the keys back from the graph)."""
        self._pending.add(factor)
        if self._index_factors:
            self._pending_parts.append((states, landmarks))

    def _window_step(self, st: _State) -> None:
        """Fixed-lag: every ``window_rebase_every`` states move on to a new iSAM2 on the last ``window_s`` of
        states (fgslam.backend.window): caught up over ``window_catchup_steps`` keyframes, or (0) rebuilt at once.
        The update of the keyframe that does the work pays for it in ``update_ms``."""
        cfg = self.config
        t0 = time.perf_counter()
        if self._retired_isam is not None:
            self._retired_isam = None  # the window's previous iSAM2, freed one keyframe after the hand-over
            self.update_ms[-1] += 1e3 * (time.perf_counter() - t0)
            t0 = time.perf_counter()
        if self._catch_up is not None:
            self._catch_up_step()
        elif st.index - self._last_rebase_index >= cfg.window_rebase_every:
            # (counted from the last rebase: the window itself holds more than window_rebase_every states)
            self._last_rebase_index = st.index
            plan = self._window_plan()
            if plan is None:
                return
            if cfg.window_catchup_steps > 0:
                self._start_catch_up(plan)
            else:
                self._rebase(plan)
        else:
            return
        ms = 1e3 * (time.perf_counter() - t0)
        self.rebase_ms.append(ms)
        self.update_ms[-1] += ms

    def _window_plan(self) -> WindowPlan | None:
        t_new = self.states[-1].t_ns - int(self.config.window_s * 1e9)
        recent = self.states[bisect.bisect_left(self._state_times, t_new):]
        keep_states = [s for s in recent if self._estimate.exists(X(s.index))]
        if len(keep_states) < 2 or keep_states[0].index <= self._window_start:
            return None
        self._factor_index.sync(self._all_factors)
        return plan_window(self._factor_index, keep_states[0].index)

    def _boundary_models(self) -> tuple[Any, Any]:
        cfg = self.config
        return (pose_boundary_model(cfg.window_boundary_sigma_rad, cfg.window_boundary_sigma_m),
                gtsam.noiseModel.Isotropic.Sigma(3, cfg.window_boundary_sigma_m))

    def _bias_boundary_model(self) -> Any:
        return gtsam.noiseModel.Isotropic.Sigma(2, self.config.window_boundary_sigma_rad)

    def _rebase(self, plan: WindowPlan) -> None:
        """Fixed-lag at once: restart iSAM2 on the window's factors (memory and time stay bounded).

        States older than the window and landmarks seen only from them leave the graph and keep their last
        estimate. The oldest kept state, and every kept landmark that was also seen from a dropped state, get a
        prior at their estimate (sigmas ``window_boundary_sigma_m`` / ``_rad``; or, with
        ``window_boundary_marginals``, their own marginal covariances, which cost ~0.4 s per variable on a large
        tree): the information of the dropped part is summarised on the boundary (no cross-correlations).
        """
        old = self._all_factors
        graph = gtsam.NonlinearFactorGraph()
        for i in plan.factors:
            graph.add(old.at(i))
        pose_model, point_model = self._boundary_models()
        try:
            if self.config.window_boundary_marginals:
                pose_model = gtsam.noiseModel.Gaussian.Covariance(self.isam.marginalCovariance(X(plan.first)))
            state_priors, point_priors = boundary_priors(plan, self._estimate, pose_model, point_model,
                                                         self._bias_boundary_model())
            for prior in state_priors:
                graph.add(prior)
            for j, prior in point_priors.items():
                if self.config.window_boundary_marginals:
                    # one marginal per boundary landmark costs seconds per rebase with hundreds of them (measured)
                    model = gtsam.noiseModel.Gaussian.Covariance(self.isam.marginalCovariance(L(j)))
                    prior = gtsam.PriorFactorPoint3(L(j), self._estimate.atPoint3(L(j)), model)
                graph.add(prior)
        except RuntimeError as exc:
            log.warning("fixed-lag rebase skipped (marginals unavailable: %s)", " ".join(str(exc).split())[:100])
            return
        values = gtsam.Values()
        for s in self.states[bisect.bisect_left(self.states, plan.first, key=lambda st: st.index):]:
            insert_state(values, self._estimate, s.index)
        for j in plan.landmarks:
            values.insert(L(j), self._estimate.atPoint3(L(j)))
        try:
            isam = gtsam.ISAM2(self._params)
            isam.update(graph, values)
            self._enter_window(isam, graph, plan.first, plan.landmarks)
        except RuntimeError as exc:
            # the current smoother goes on unchanged; the window moves at the next rebase
            log.warning("fixed-lag rebase failed (%s); the window stays until the next rebase",
                        " ".join(str(exc).split())[:120])
            self._skip("rebase", f"window at state {plan.first} not entered")

    def _start_catch_up(self, plan: WindowPlan) -> None:
        cfg = self.config
        chunks = split_window(self._factor_index, plan, self.states[-1].index, cfg.window_catchup_steps,
                              cfg.min_landmark_observations)
        pose_model, point_model = self._boundary_models()
        state_priors, point_priors = boundary_priors(plan, self._estimate, pose_model, point_model,
                                                     self._bias_boundary_model())
        self._catch_up = WindowCatchUp(plan, chunks, self._all_factors, self._estimate, state_priors,
                                       point_priors, point_model, gtsam.ISAM2(self._params))

    def _catch_up_step(self) -> None:
        cu = self._catch_up
        assert cu is not None
        if cu.source is not self._all_factors:
            # the current graph was rebuilt (a recovery) since the window was planned: plan again later
            self._catch_up = None
            return
        try:
            cu.advance(self._factor_index, self._estimate)
            if cu.done:
                self._catch_up = None
                self._enter_window(cu.isam, cu.graph, cu.plan.first, cu.landmarks_in)
                self._factor_index = cu.index
        except RuntimeError as exc:
            # (the hand-over computes the new window's estimate before it changes anything: the current smoother
            # is intact here)
            log.warning("fixed-lag catch-up failed (%s); rebuilding the window at once",
                        " ".join(str(exc).split())[:120])
            self._catch_up = None
            plan = self._window_plan()
            if plan is not None:
                self._rebase(plan)

    def _enter_window(self, isam: gtsam.ISAM2, graph: gtsam.NonlinearFactorGraph, first: int,
                      landmarks: set[int]) -> None:
        """Hand over to the window's iSAM2: states before ``first`` and landmarks not in ``landmarks`` keep their
        last estimate outside the graph. Its estimate comes first: if the new window cannot be solved (RuntimeError),
        nothing has changed."""
        new_estimate = isam.calculateEstimate()
        lo = bisect.bisect_left(self.states, self._window_start, key=lambda st: st.index)
        for s in self.states[lo:bisect.bisect_left(self.states, first, key=lambda st: st.index)]:
            if self._estimate.exists(X(s.index)):
                self._frozen_poses[s.index] = self._estimate.atPose3(X(s.index)).matrix()
        estimate = self._estimate
        dropped = [j for j in self._landmarks_in_graph if j not in landmarks]
        for j in dropped:
            if estimate.exists(L(j)):
                self._frozen_landmarks[j] = estimate.atPoint3(L(j))
        self._landmarks_in_graph.difference_update(dropped)
        pending = self._landmark_obs
        for j in [j for j, obs in pending.items() if obs[0][0] < first]:  # (views in state order)
            obs = [o for o in pending[j] if o[0] >= first]
            if obs:
                pending[j] = obs
            else:
                del pending[j]
        # the old iSAM2 is freed at the next keyframe, not here: its destructor (~8 ms for a 10 s window of
        # 200 observations a keyframe) would add to this keyframe's update, already the window's heaviest
        self._retired_isam = self.isam
        self.isam = isam
        self._estimate = new_estimate
        self._all_factors = graph
        self._window_start = first
        self.rebases += 1

    def _estimate_velocity_bias(self) -> None:
        """Navdata velocity bias (body x, y) from the smoothed states of the last ``bias_window_s``.

        Over each recent interval whose both ends saw landmarks, the raw integrated navdata translation minus the
        smoothed one (both in the frame of the interval's first state) is bias times duration; the estimate is
        their ratio of sums. It corrects the high-rate prediction and the next odometry factors; z is left to
        the sonar. Without vision in the window the previous estimate is kept.
        """
        t_end = self.states[-1].t_ns
        num = np.zeros(3)
        den = 0.0
        for a, b in zip(reversed(self.states[:-1]), reversed(self.states[1:]), strict=True):
            if (t_end - b.t_ns) > self.config.bias_window_s * 1e9 or not self._estimate.exists(X(a.index)):
                # older states have no estimate: a fixed-lag window shorter than bias_window_s dropped them, or
                # the smoother restarted after them (_restart_at_newest_state)
                break
            if b.raw_translation_m is None or not (a.has_vision or a.index == 0) or not b.has_vision:
                continue
            Ta = self._estimate.atPose3(X(a.index))
            Tb = self._estimate.atPose3(X(b.index))
            d_opt = Ta.rotation().matrix().T @ (Tb.translation() - Ta.translation())
            num += b.raw_translation_m - d_opt
            den += b.interval_s
        if den >= 0.5:
            bias = num / den
            self.vel_bias_mps = np.array([bias[0], bias[1], 0.0])

    def _select_observations(self, ids: np.ndarray, uv: np.ndarray, cap: int) -> np.ndarray:
        """Indices of at most ``max_observations_per_keyframe`` observations: landmarks already in the graph
        first, then ones seen before, then new ones; within each class spread over an 8x5 image grid."""
        if cap <= 0 or len(ids) <= cap:
            return np.arange(len(ids))
        cls = np.array([0 if j in self._landmarks_in_graph else 1 if j in self._landmark_obs else 2
                        for j in ids.tolist()])
        w = max(float(uv[:, 0].max()), 1.0) + 1.0
        h = max(float(uv[:, 1].max()), 1.0) + 1.0
        cell = (np.clip(uv[:, 0] / w * 8, 0, 7).astype(int) * 5 + np.clip(uv[:, 1] / h * 5, 0, 4).astype(int))
        rank = np.zeros(len(ids))
        for c in range(3):
            idx = np.flatnonzero(cls == c)
            seen: dict[int, int] = {}
            for i in idx:
                n = seen.get(int(cell[i]), 0)
                seen[int(cell[i])] = n + 1
                rank[i] = c * 1e6 + n * 100 + cell[i] * 1e-3
        return np.argsort(rank, kind="stable")[:cap]

    def _add_observations(self, st: _State, fr: Any, values: gtsam.Values) -> None:
        cfg = self.config
        ids_all = np.asarray(fr.obs_ids)
        uv_all = np.asarray(fr.obs_uv_px, dtype=float).reshape(-1, 2)
        if not fr.is_keyframe and len(ids_all):
            known = np.array([j in self._landmarks_in_graph or j in self._landmark_obs for j in ids_all.tolist()])
            ids_all, uv_all = ids_all[known], uv_all[known]
        cap = cfg.max_observations_per_keyframe if fr.is_keyframe else cfg.frame_state_max_observations
        keep = self._select_observations(ids_all, uv_all, cap) if len(ids_all) else np.zeros(0, int)
        for j, uv in zip(ids_all[keep].tolist(), uv_all[keep], strict=True):
            if j in self._landmarks_in_graph:
                self._add(self._proj(st.index, j, uv), (st.index,), (j,))
                self._lm_nobs[j] = self._lm_nobs.get(j, 0) + 1
                continue
            obs = self._landmark_obs.setdefault(j, [])
            obs.append((st.index, uv))
            if len(obs) < cfg.min_landmark_observations:
                continue
            p = self._initial_landmark(j, obs, values)
            if p is None:
                continue
            on_floor = cfg.landmark_floor_sigma_m > 0 and abs(p[2] - cfg.floor_z_m) <= cfg.floor_gate_m
            if not on_floor:
                # off the floor, depth comes from parallax alone: wait until the rays spread enough
                T_a = self._pose_of(obs[0][0], values) @ self.T_body_cam
                T_b = self._pose_of(obs[-1][0], values) @ self.T_body_cam
                if _ray_angle_deg(T_a, T_b, p) < cfg.min_triangulation_deg:
                    del obs[1:-1]  # keep the first and the latest view
                    continue
            values.insert(L(j), gtsam.Point3(p))
            if cfg.landmark_prior_sigma_m > 0:
                self._add(gtsam.PriorFactorPoint3(L(j), gtsam.Point3(p), gtsam.noiseModel.Isotropic.Sigma(
                    3, cfg.landmark_prior_sigma_m)), (), (j,))
            if on_floor:
                self._add(self._floor_prior(j), (), (j,))
            for idx, uv_k in obs:
                self._add(self._proj(idx, j, uv_k), (idx,), (j,))
            self._landmarks_in_graph.add(j)
            self._lm_nobs[j] = len(obs)
            del self._landmark_obs[j]
            self._landmark_init.pop(j, None)  # its value is in the graph now

    def _proj(self, state_index: int, j: int, uv: np.ndarray) -> gtsam.NonlinearFactor:
        return self._projection(X(state_index), L(j), uv)

    def _floor_prior(self, j: int) -> gtsam.NonlinearFactor:
        """Landmarks lie on the floor (z = ``floor_z_m``), robustly (Huber): features on boxes are outliers of it.
        (A Cauchy kernel let the whole structure float by centimetres during height changes.)

        This is what makes metric scale observable from the sonar for a downward camera at constant height:
        the sonar fixes the camera's height above the floor, the floor fixes the landmarks' depth.
        """
        cfg = self.config
        model = gtsam.noiseModel.Diagonal.Precisions(np.array([0.0, 0.0, 1.0 / cfg.landmark_floor_sigma_m**2]))
        return gtsam.PriorFactorPoint3(L(j), gtsam.Point3(0.0, 0.0, cfg.floor_z_m),
                                       robust(model, cfg.landmark_floor_kernel, cfg.landmark_floor_k))

    def _pose_of(self, index: int, values: gtsam.Values) -> np.ndarray:
        key = X(index)
        return (values.atPose3(key) if values.exists(key) else self._estimate.atPose3(key)).matrix()

    def _initial_landmark(self, j: int, obs: list[tuple[int, np.ndarray]], values: gtsam.Values) -> np.ndarray | None:
        """The floor point of the oldest view's ray if it reprojects well in every view (the graph's own poses:
        a floor landmark then starts consistent with them, also without parallax, e.g. during a pure yaw turn),
        else the front-end's position if it reprojects well, else a two-view triangulation; None if none does."""
        T_cams = [self._pose_of(i, values) @ self.T_body_cam for i, _ in obs]
        uv = np.array([u for _, u in obs])
        Kmat = self.K.K()
        floor = self._floor_point(T_cams[0], uv[0])
        if floor is not None and max(_reprojection_px(Kmat, T, floor, u) for T, u in zip(T_cams, uv, strict=True)) \
                <= self.config.max_landmark_reproj_px:
            return floor
        candidates = []
        P = [Kmat @ inv_T(T)[:3] for T in (T_cams[0], T_cams[-1])]
        X4 = cv2.triangulatePoints(P[0], P[1], uv[0].reshape(2, 1), uv[-1].reshape(2, 1)).ravel()
        tri = X4[:3] / X4[3] if abs(X4[3]) > 1e-12 else None
        if tri is not None and _ray_angle_deg(T_cams[0], T_cams[-1], tri) >= self.config.min_triangulation_deg:
            candidates.append(tri)  # enough parallax: our own triangulation from the smoothed poses
        if j in self._landmark_init:
            candidates.append(self._landmark_init[j])
        if tri is not None:
            candidates.append(tri)
        for p in candidates:
            # in front of every camera, and where the oldest (best estimated) view saw it
            pcs = [inv_T(T)[:3, :3] @ p + inv_T(T)[:3, 3] for T in T_cams]
            if min(pc[2] for pc in pcs) <= 0.05:
                continue
            proj = Kmat @ pcs[0]
            if np.linalg.norm(proj[:2] / proj[2] - uv[0]) <= self.config.max_landmark_reproj_px:
                return np.asarray(p, dtype=float)
        return None

    def _floor_point(self, T_world_cam: np.ndarray, uv: np.ndarray) -> np.ndarray | None:
        """Where the ray of pixel ``uv`` (undistorted) from the camera at ``T_world_cam`` meets the floor plane
        (None if it does not, or meets it behind the camera or within 5 cm of it)."""
        p = self._floor_points(T_world_cam[None], np.asarray(uv, dtype=float).reshape(1, 2))[0]
        return None if np.isnan(p[0]) else p

    def _floor_points(self, T_world_cam: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """:meth:`_floor_point` of N pixels from N cameras ((N, 4, 4), (N, 2)) as (N, 3); NaN rows where none."""
        out = np.full((len(uv), 3), np.nan)
        if self.config.landmark_floor_sigma_m <= 0 or self._K_inv is None or not len(uv):
            return out
        rays_cam = np.column_stack([uv, np.ones(len(uv))]) @ self._K_inv.T
        rays = np.einsum("nij,nj->ni", T_world_cam[:, :3, :3], rays_cam)
        ok = np.abs(rays[:, 2]) >= 1e-9
        s = np.where(ok, (self.config.floor_z_m - T_world_cam[:, 2, 3]) / np.where(ok, rays[:, 2], 1.0), 0.0)
        ok &= s * np.linalg.norm(rays, axis=1) > 0.05
        out[ok] = T_world_cam[ok, :3, 3] + s[ok, None] * rays[ok]
        return out

    # -- solving -----------------------------------------------------------------------------------------
    def _update(self, values: gtsam.Values, new_state: bool = False) -> None:
        graph, parts = self._pending, self._pending_parts
        self._pending, self._pending_parts = gtsam.NonlinearFactorGraph(), []
        t0 = time.perf_counter()
        try:
            self.isam.update(graph, values)
            touched = list(graph.keys()) if self.config.update_iterations_max > 1 else []
            for _ in range(self.config.update_iterations_max - 1):
                # the linear step left after the update on the variables it touched: beyond the threshold they
                # are relinearized by another (empty) update, which is what an extra Gauss-Newton iteration in
                # iSAM2 is (the whole delta's max would cost ~2.5 ms at 15 000 landmarks; its norm does not bound it)
                if self._max_step(touched) <= self.config.relinearize_threshold:
                    break
                self.isam.update()
                self.extra_iterations += 1
            self._estimate = self.isam.calculateEstimate()
            self._all_factors.push_back(graph)
        except RuntimeError as exc:
            log.warning("iSAM2 update failed (%s); rebuilding", " ".join(str(exc).split())[:160])
            self._catch_up = None  # planned on the graph that is being rebuilt
            try:
                self._recover(graph, values, str(exc))
            except FgslamError:
                self._restore(new_state)
                raise
            finally:
                self.update_ms.append(1e3 * (time.perf_counter() - t0))
            return
        if self.config.window_s > 0:
            self._factor_index.extend(self._all_factors, parts)  # the parts recorded with the factors
            if self._catch_up is not None:
                self._catch_up.queue.append((graph, frozenset(int(k) for k in values.keys()), parts))
        self.update_ms.append(1e3 * (time.perf_counter() - t0))

    def _max_step(self, keys: list[int]) -> float:
        """Largest component of iSAM2's pending linear step over ``keys`` (all in the smoother after an update;
        one concatenation: a numpy reduction per key would cost ~15 us each)."""
        if not keys:
            return 0.0
        delta = self.isam.getDelta()
        return float(np.abs(np.concatenate([delta.at(k) for k in keys])).max())

    def _make_params(self) -> gtsam.ISAM2Params:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = self.config.relinearize_skip
        params.setFactorization(self.config.factorization)
        return params

    def _restore(self, new_state: bool) -> None:
        """Rebuild the smoother on the graph and estimate before the failed update.

        A graph that iSAM2 solved incrementally can still fail as one batch; then the smoother restarts from
        the newest state alone (a prior at its estimate), the rest of the map keeps its last estimate, and the
        flight goes on instead of every later update failing.
        """
        self.isam = gtsam.ISAM2(self._params)
        try:
            self.isam.update(self._all_factors, self._estimate)
            self._estimate = self.isam.calculateEstimate()
            return
        except RuntimeError as exc:
            log.warning("the graph before the failed update cannot be rebuilt either (%s); restarting the smoother "
                        "at the newest state", " ".join(str(exc).split())[:120])
        self._restart_at_newest_state(new_state)

    def _restart_at_newest_state(self, new_state: bool) -> None:
        # with new_state the caller drops the state of the failed update: the newest kept is the one before it
        keep = self.states[-2] if new_state and len(self.states) >= 2 else self.states[-1]
        old = self._estimate
        for st in self.states:
            if st.index != keep.index and old.exists(X(st.index)):
                self._frozen_poses[st.index] = old.atPose3(X(st.index)).matrix()
        for j in list(self._landmarks_in_graph):
            if old.exists(L(j)):
                self._frozen_landmarks[j] = old.atPoint3(L(j))
        self._landmarks_in_graph.clear()
        self._landmark_obs.clear()
        graph = gtsam.NonlinearFactorGraph()
        # the kept state alone, held where it was (its pose and AHRS bias), as at a window boundary
        pose_model, point_model = self._boundary_models()
        state_priors, _ = boundary_priors(WindowPlan(keep.index, [], set(), set()), old, pose_model, point_model,
                                          self._bias_boundary_model())
        for prior in state_priors:
            graph.add(prior)
        values = gtsam.Values()
        insert_state(values, old, keep.index)
        self._params = self._make_params()
        self.isam = gtsam.ISAM2(self._params)
        self.isam.update(graph, values)
        self._estimate = self.isam.calculateEstimate()
        self._all_factors = graph
        self._window_start = keep.index
        self._last_rebase_index = keep.index
        self.restarts += 1
        self._skip("restart", f"smoother restarted at state {keep.index} (t_ns={keep.t_ns})")

    def _recover(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, message: str) -> None:
        """Rebuild after a failed update (the failed iSAM2 is half-modified and is dropped).

        Every factor so far plus the new ones go into a new iSAM2. A landmark that GTSAM names in its
        indeterminant-system message leaves the graph (its factors and value) and the rebuild is tried again;
        a pose named there switches the smoother to QR factorization, started from a Levenberg-Marquardt
        solution of the whole graph (damped, so it copes with what Cholesky cannot).
        """
        self.recoveries += 1
        full = gtsam.NonlinearFactorGraph(self._all_factors)
        for i in range(graph.size()):
            full.add(graph.at(i))
        init = gtsam.Values(self._estimate)
        for key in values.keys():
            if not init.exists(key):
                _insert_copy(init, values, key)
        for _ in range(40):
            culprit = _culprit_landmark(message)
            if culprit is not None:
                full, init = _without_key(full, init, L(culprit))
                self._landmarks_in_graph.discard(culprit)
                self._skip("landmark", f"landmark {culprit} left the graph: indeterminant system")
            elif self._params.getFactorization() == "CHOLESKY":
                log.warning("switching iSAM2 to QR factorization after: %s", " ".join(message.split())[:120])
                qr = gtsam.ISAM2Params()
                qr.setRelinearizeThreshold(self.config.relinearize_threshold)
                qr.relinearizeSkip = self.config.relinearize_skip
                qr.setFactorization("QR")
                self._params = qr
                try:
                    init = gtsam.LevenbergMarquardtOptimizer(full, init, gtsam.LevenbergMarquardtParams()).optimize()
                except RuntimeError as exc:
                    log.warning("batch Levenberg-Marquardt failed too: %s", " ".join(str(exc).split())[:120])
            else:
                break
            try:
                self.isam = gtsam.ISAM2(self._params)
                self.isam.update(full, init)
                self._estimate = self.isam.calculateEstimate()
                self._all_factors = full
                return
            except RuntimeError as exc:
                message = str(exc)
        # last resort: keep the graph as it was before this update plus the new update's non-visual factors
        # (odometry, sonar, attitude) and its new poses; the new landmark observations are dropped
        log.warning("dropping this update's visual factors: %s", " ".join(message.split())[:120])
        self._skip("visual-update", "the update's landmark observations could not be solved and were dropped")
        base = gtsam.NonlinearFactorGraph(self._all_factors)
        init = gtsam.Values(self._estimate)
        for i in range(graph.size()):
            f = graph.at(i)
            if f is not None and not any(gtsam.Symbol(k).chr() == ord("l") for k in f.keys()):
                base.add(f)
        for key in values.keys():
            if gtsam.Symbol(key).chr() != ord("l") and not init.exists(key):
                _insert_copy(init, values, key)
            elif gtsam.Symbol(key).chr() == ord("l"):
                self._landmarks_in_graph.discard(gtsam.Symbol(key).index())
        try:
            self.isam = gtsam.ISAM2(self._params)
            self.isam.update(base, init)
            self._estimate = self.isam.calculateEstimate()
            self._all_factors = base
        except RuntimeError as exc:
            raise FgslamError("the factor graph cannot be solved even after recovery: "
                              f"{' '.join(str(exc).split())[:200]}") from exc

    def _landmarks_back(self, before: set[int]) -> None:
        """After a failed update the smoother is back on a graph without it: the landmarks in the graph are those of
        ``before`` that it holds. (Not ``before`` itself: a restart at the newest state (_restart_at_newest_state)
        left every landmark out, and naming them in the graph again made each later observation of one a factor
        on a key the smoother does not have, so every later update failed.)"""
        self._landmarks_in_graph = {j for j in before if self._estimate.exists(L(j))}

    def _reanchor(self) -> None:
        """Restart the high-rate prediction from the latest optimized state and re-integrate navdata since."""
        st = self.states[-1]
        last = self._nav[-1].t_ns if self._nav else st.t_ns
        self._set_anchor(self._estimate.atPose3(X(st.index)).matrix(), self._integrate(st.t_ns, max(last, st.t_ns)))


def _culprit_landmark(message: str) -> int | None:
    """The landmark index named in a GTSAM indeterminant-system message ("... (Symbol: l17)"), if any."""
    import re

    m = re.search(r"Symbol: l(\d+)", message)
    return int(m.group(1)) if m else None


def _reprojection_px(K: np.ndarray, T_world_cam: np.ndarray, p_world_m: np.ndarray, uv: np.ndarray) -> float:
    """Pixel distance between ``uv`` and the projection of a world point (inf behind the camera)."""
    T_cam_world = inv_T(T_world_cam)
    pc = T_cam_world[:3, :3] @ p_world_m + T_cam_world[:3, 3]
    if pc[2] <= 0:
        return math.inf
    proj = K @ pc
    return float(np.linalg.norm(proj[:2] / proj[2] - uv))


def _ray_angle_deg(T_world_cam1: np.ndarray, T_world_cam2: np.ndarray, p_world_m: np.ndarray) -> float:
    """Angle between the rays from two camera centres to a point."""
    a = p_world_m - T_world_cam1[:3, 3]
    b = p_world_m - T_world_cam2[:3, 3]
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _without_key(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                 key: int) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """Copies of ``graph`` and ``values`` without ``key`` and without every factor on it."""
    g = gtsam.NonlinearFactorGraph()
    for i in range(graph.size()):
        f = graph.at(i)
        if f is not None and key not in f.keys():
            g.add(f)
    v = gtsam.Values()
    for k in values.keys():
        if k != key:
            _insert_copy(v, values, k)
    return g, v


def _insert_copy(dst: gtsam.Values, src: gtsam.Values, key: int) -> None:
    """Copy one value (pose, 3-D point or velocity, AHRS bias) between Values containers."""
    chr_ = key_parts(int(key))[0]
    if chr_ == ord("a"):
        dst.insert(key, src.atPoint2(key))
        return
    try:
        dst.insert(key, src.atPose3(key))
    except RuntimeError:
        dst.insert(key, src.atPoint3(key))


def _to_trajectory(ts: list[int], Ts: list[np.ndarray], name: str) -> Trajectory:
    from fgslam.geometry import quat_wxyz_from_rot

    if not ts:
        return Trajectory(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4)), name=name)
    T = Ts.matrices() if isinstance(Ts, _PoseLog) else np.asarray(Ts)
    return Trajectory(np.asarray(ts, np.int64), T[:, :3, 3], quat_wxyz_from_rot(T[:, :3, :3]), name=name)


class _PoseLog:
    """Append-only list of 4x4 rigid transforms kept as chunks of (N, 3, 4) float64 (96 bytes a pose)."""

    CHUNK = 4096

    def __init__(self) -> None:
        self._chunks: list[np.ndarray] = []
        self._n = 0

    def append(self, T: np.ndarray) -> None:
        k = self._n % self.CHUNK
        if k == 0:
            self._chunks.append(np.empty((self.CHUNK, 3, 4)))
        self._chunks[-1][k] = np.asarray(T)[:3, :4]
        self._n += 1

    def extend(self, Ts: Any) -> None:
        for T in Ts:
            self.append(T)

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> np.ndarray:
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError(i)
        T = np.eye(4)
        T[:3] = self._chunks[i // self.CHUNK][i % self.CHUNK]
        return T

    def matrices(self) -> np.ndarray:
        """All poses as an (N, 4, 4) array."""
        out = np.zeros((self._n, 4, 4))
        out[:, 3, 3] = 1.0
        if self._n:
            out[:, :3] = np.concatenate(self._chunks)[: self._n]
        return out
