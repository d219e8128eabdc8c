"""Vision: the front-end's keyframes become states with landmark observations; tracking frames refine the output.

``Vision`` takes the front-end's ``FrameResult`` (``Measurement(t_ns, Sensor.CAMERA, frame_result)``) and decides
what a frame is: a keyframe (a new state, via ``core.make_state``), a tracking frame (its pose refined on the
graph's landmarks, the output re-anchored on it: the graph does not change), or, until tracking is ready, a
bootstrap state every ``bootstrap_state_interval_s``. A keyframe stamped after the newest navdata waits for it.
How observations become factors is the *strategy*: :class:`ExplicitLandmarks` (a variable ``L(j)`` per landmark
with projection factors and a robust floor prior; the default), smart projection factors
(:mod:`fgslam.backend.plugins.smart`) or loop re-observations kept / verified / cut
(:mod:`fgslam.backend.plugins.loop`).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from typing import Any

import cv2
import gtsam
import numpy as np

from fgslam.backend.plugins.base import PluginBase
from fgslam.backend.smoother.state import State
from fgslam.factors.altitude import ground_floor_factor
from fgslam.factors.keys import L, O, X
from fgslam.factors.noise import robust
from fgslam.factors.projection import ProjectionFactors, calibration, refine_pose_on_points
from fgslam.geometry import inv_T
from fgslam.types import Measurement, Sensor

log = logging.getLogger(__name__)


class ExplicitLandmarks:
    """Observations as projection factors on landmark variables ``L(j)`` (see :class:`Vision`)."""

    name = "explicit"
    iterate = True  # the core may iterate an update (update_iterations_max)

    def bind(self, vision: Vision) -> None:
        self.vision = vision

    def add_observations(self, st: State, fr: Any, values: gtsam.Values) -> None:
        v, cfg = self.vision, self.vision.config
        ids_all = np.asarray(fr.obs_ids)
        uv_all = np.asarray(fr.obs_uv_px, dtype=float).reshape(-1, 2)
        if not fr.is_keyframe and len(ids_all):
            known = np.array([j in v.in_graph or j in v.pending for j in ids_all.tolist()])
            ids_all, uv_all = ids_all[known], uv_all[known]
        cap = cfg.max_observations_per_keyframe if fr.is_keyframe else cfg.frame_state_max_observations
        keep = v.select_observations(ids_all, uv_all, cap) if len(ids_all) else np.zeros(0, int)
        add = v.core.add
        cams: dict[int, np.ndarray] = {}  # camera poses of the states this keyframe's floor rechecks look at

        def cam(index: int) -> np.ndarray:
            if index not in cams:
                cams[index] = v.pose_of(index, values) @ v.T_body_cam
            return cams[index]

        for j, uv in zip(ids_all[keep].tolist(), uv_all[keep], strict=True):
            if j in v.in_graph:
                add(v.projection(X(st.index), L(j), uv), (st.index,), (j,))
                v.n_obs[j] = v.n_obs.get(j, 0) + 1
                first = v.floor_unchecked.get(j)
                if first is not None and not v.core.estimate.exists(X(first[0])):
                    del v.floor_unchecked[j]  # its first view left the fixed-lag window
                elif first is not None and v.floor_check.recheck([cam(first[0]), cam(st.index)],
                                                                 np.array([first[1], uv]), first[2], first[3]):
                    del v.floor_unchecked[j]
                continue
            obs = v.pending.setdefault(j, [])
            obs.append((st.index, uv))
            if len(obs) < cfg.min_landmark_observations:
                continue
            p = v.initial_landmark(j, obs, values)
            if p is None:
                continue
            ground_z = v.ground_z(obs[0][0], values)
            on_floor = cfg.landmark_floor_sigma_m > 0 and abs(p[2] - ground_z) <= cfg.floor_gate_m
            checked = None
            if on_floor and cfg.floor_check_deg > 0:
                # the floor prior only where the views' own parallax agrees that the point is on the floor
                checked = v.floor_check.check([v.pose_of(i, values) @ v.T_body_cam for i, _ in obs],
                                              np.array([u for _, u in obs]), p, ground_z)
                if checked is not None:
                    on_floor, p = checked
                else:
                    # a floor prior taken on trust: checked when a later view gives the parallax
                    v.floor_unchecked[j] = (obs[0][0], obs[0][1], p, ground_z)
            ground = v.core.sonar.ground
            i0 = obs[0][0]
            # a floor landmark that will wait for a state to fly over it (the ground changed) has no floor factor
            # meanwhile: like an off-floor one, its depth then needs parallax (else the system is indeterminate)
            deferred = on_floor and ground is not None and bool(ground.changes) and i0 in ground.loose_states
            if not on_floor or deferred:
                # off the floor, depth comes from parallax alone: wait until the rays spread enough
                T_a = v.pose_of(obs[0][0], values) @ v.T_body_cam
                T_b = v.pose_of(obs[-1][0], values) @ v.T_body_cam
                if ray_angle_deg(T_a, T_b, p) < cfg.min_triangulation_deg:
                    del obs[1:-1]  # keep the first and the latest view
                    continue
            values.insert(L(j), gtsam.Point3(p))
            if cfg.landmark_prior_sigma_m > 0:
                add(gtsam.PriorFactorPoint3(L(j), gtsam.Point3(p), gtsam.noiseModel.Isotropic.Sigma(
                    3, cfg.landmark_prior_sigma_m)), (), (j,))
            if on_floor:
                if ground is not None and i0 in ground.loose_states and (values.exists(O(i0)) or
                                                                         v.core.estimate.exists(O(i0))):
                    # on the ground under the state that first saw it, not on the plane floor_z_m; the ground
                    # between them walks as it does along the flight (sigma grows with the square root of the
                    # distance), until the flight confirms it flat there (sonar.Ground)
                    c = v.pose_of(i0, values)[:3, 3]
                    loose = math.sqrt(cfg.landmark_floor_sigma_m ** 2 + cfg.terrain_walk_m_per_sqrt_m ** 2
                                      * float(np.hypot(p[0] - c[0], p[1] - c[1])))
                    if ground.changes:
                        # the ground changed somewhere: many weak ties to a ground that is not theirs would add up,
                        # so none until a state flies over it and its sonar tells the ground there
                        ground.unconfirmed[j] = (cfg.landmark_floor_sigma_m, loose)
                    else:
                        add(ground_floor_factor(L(j), O(i0), cfg.floor_z_m, loose, cfg.landmark_floor_kernel,
                                                cfg.landmark_floor_k), (i0,), (j,))
                        ground.floor(v.core.states[-1].t_ns, j, i0, cfg.landmark_floor_sigma_m, loose)
                else:
                    add(v.floor_prior(j), (), (j,))
            for idx, uv_k in obs:
                add(v.projection(X(idx), L(j), uv_k), (idx,), (j,))
            v.in_graph.add(j)
            v.n_obs[j] = len(obs)
            del v.pending[j]
            v.init_positions.pop(j, None)  # its value is in the graph now

    def landmarks(self) -> dict[int, np.ndarray]:
        return self.vision.landmark_estimates()

    def update_params(self) -> gtsam.ISAM2UpdateParams | None:
        return None

    def after_update(self, result: Any, graph: gtsam.NonlinearFactorGraph) -> None:
        return None

    def after_rebuild(self) -> None:
        return None

    def stats(self) -> dict[str, Any]:
        return {}


class Vision(PluginBase):
    name = "vision"
    sensors = frozenset({Sensor.CAMERA})
    config_keys = ("pixel_sigma_px", "pixel_kernel", "pixel_k", "min_landmark_observations",
                   "max_observations_per_keyframe", "landmark_floor_sigma_m", "landmark_floor_kernel",
                   "landmark_floor_k", "floor_z_m", "landmark_prior_sigma_m", "floor_gate_m", "min_triangulation_deg",
                   "same_state_tolerance_s", "keyframe_wait_s",
                   "pnp_init_sonar_gate_m", "max_landmark_reproj_px",
                   "landmark_check_optimized_views", "frame_state_interval_s",
                   "frame_state_min_observations", "frame_state_max_observations", "track_frames",
                   "track_max_observations", "track_max_correction_m", "track_min_landmark_observations",
                   "bootstrap_state_interval_s", "sync_frontend_map", "frontend_height_sync_m",
                   "frontend_height_sync_updates", "use_vision", "min_vision_height_m",
                   "floor_check_deg", "floor_check_window", "floor_distrust_fraction")

    def __init__(self, K_px: np.ndarray | None, T_body_cam: np.ndarray | None, strategy: Any = None) -> None:
        self.T_body_cam = np.eye(4) if T_body_cam is None else np.asarray(T_body_cam, dtype=float)
        self.K = None if K_px is None else calibration(K_px[0, 0], K_px[1, 1], K_px[0, 2], K_px[1, 2])
        self._K_inv = None if self.K is None else np.linalg.inv(self.K.K())
        self.strategy = strategy or ExplicitLandmarks()

    def bind(self, core: Any) -> None:
        super().bind(core)
        cfg = self.config
        self.projection = None if self.K is None else ProjectionFactors(
            self.K, self.T_body_cam, cfg.pixel_sigma_px, cfg.pixel_kernel, cfg.pixel_k)
        self.init_positions: dict[int, np.ndarray] = {}  # the front-end's position of landmarks not in the graph
        self.pending: dict[int, list[tuple[int, np.ndarray]]] = {}  # views of landmarks not in the graph yet
        self.in_graph: set[int] = set()
        self.n_obs: dict[int, int] = {}
        self.frozen: dict[int, np.ndarray] = {}  # landmarks that left the graph, at their last estimate
        self.last_frame_t: int | None = None
        self.tracking_ready = False
        self.frames = 0
        self.frames_tracked = 0
        # keyframes stamped after the newest navdata sample (a live camera clock ahead of the navdata link)
        # wait here until navdata covers their capture time, so their state's odometry is integrated, not held
        self.waiting: deque[Any] = deque()
        self.floor_check = FloorCheck(cfg, None if self.K is None else self.K.K())
        self.floor_unchecked: dict[int, tuple[int, np.ndarray, np.ndarray, float]] = {}  # first view, p, ground
        self.strategy.bind(self)

    @property
    def active(self) -> bool:
        """A camera model is known and vision is on (``use_vision``)."""
        return self.K is not None and self.config.use_vision

    # -- measurements ------------------------------------------------------------------------------------
    def accept(self, m: Measurement) -> None:
        core, cfg = self.core, self.config
        fr = m.data
        self.frames += 1
        self.last_frame_t = int(m.t_ns) if self.last_frame_t is None else max(self.last_frame_t, int(m.t_ns))
        for lm in (*fr.new_landmarks, *fr.updated_landmarks):
            if lm.landmark_id not in self.in_graph:
                self.init_positions[lm.landmark_id] = np.asarray(lm.p_world_m, dtype=float)
        states = core.states
        if not states or not (fr.is_keyframe or cfg.frame_state_interval_s > 0
                              or cfg.track_frames or cfg.bootstrap_state_interval_s > 0):
            return
        if not fr.is_keyframe and not core.motion.tracks_frames:
            return  # (a motion model that predicts no tracking frame: keyframes only)
        if fr.is_keyframe and abs(fr.t_ns - states[-1].t_ns) <= cfg.same_state_tolerance_s * 1e9:
            # a keyframe at the time of an existing state (the first image) observes from that state
            if cfg.use_vision and self.K is not None:
                values = gtsam.Values()
                before = set(self.in_graph)
                self.strategy.add_observations(states[-1], fr, values)
                try:
                    core.update(values)
                except core.Unsolvable as exc:
                    self.keep_solved(before)
                    core.skip("visual-update", f"first image's observations dropped: {exc}")
            return
        last_t = core.motion.last_t_ns
        if last_t is None or fr.t_ns > last_t + int(cfg.keyframe_wait_s * 1e9):
            core.skip("keyframe", f"keyframe at {fr.t_ns} has no {core.motion.name} up to its time")
            return
        if fr.t_ns > last_t or self.waiting:
            self.waiting.append(fr)
            return
        self.frame(fr)

    def on_time(self, t_ns: int) -> None:
        """The motion model now covers ``t_ns``: the keyframes waiting for it are processed."""
        while self.waiting and self.waiting[0].t_ns <= t_ns:
            self.frame(self.waiting.popleft())

    def flush(self) -> None:
        """End of the stream: the keyframes still waiting are processed (velocity held)."""
        while self.waiting:
            self.frame(self.waiting.popleft())

    def frame(self, fr: Any) -> None:
        """A frame whose capture time the navdata covers: a state, a tracking frame, or nothing."""
        cfg, states = self.config, self.core.states
        if not self.tracking_ready:
            self.tracking_ready = sum(1 for n in self.n_obs.values()
                                      if n >= cfg.track_min_landmark_observations) >= cfg.frame_state_min_observations
        bootstrap = not self.tracking_ready and cfg.bootstrap_state_interval_s > 0
        if not fr.is_keyframe and cfg.track_frames and not bootstrap:
            self.track_frame(fr)
            return
        if not fr.is_keyframe:
            # a tracking frame becomes a state (observing landmarks the graph knows only) when the last state is
            # frame_state_interval_s old (bootstrap_state_interval_s until the first landmarks are in the graph):
            # vision then bounds the navdata-only stretch of the output
            interval_s = cfg.bootstrap_state_interval_s if bootstrap else cfg.frame_state_interval_s
            if interval_s <= 0 or (fr.t_ns - states[-1].t_ns) < interval_s * 1e9 or not cfg.use_vision:
                return
            if sum(1 for j in np.asarray(fr.obs_ids).tolist() if j in self.in_graph or
                   j in self.pending) < cfg.frame_state_min_observations:
                return
        if fr.t_ns <= states[-1].t_ns:
            self.core.skip("keyframe", f"keyframe at {fr.t_ns} is not after the last state ({states[-1].t_ns})")
            return
        self.core.make_state(int(fr.t_ns), frame=fr)

    def on_state(self, st: State, prev: State | None, values: gtsam.Values, frame: Any | None) -> None:
        """The keyframe's observations (not on or just above the ground: the floor is centimetres from the
        camera there, and the projections so stiff against the other factors that the system turns indeterminate)."""
        if frame is None or not self.active:
            return
        z_init = float(values.atPose3(X(st.index)).translation()[2])
        if z_init >= self.config.min_vision_height_m or not self.core.motion.height_known():
            self.strategy.add_observations(st, frame, values)
            st.has_vision = len(frame.obs_ids) >= 10
        else:
            self.core.skip("vision-low", f"no landmark factors at {z_init:.2f} m above the floor (t_ns={st.t_ns})")

    def initial_pose(self, frame: Any | None, T_init: gtsam.Pose3, sigmas: np.ndarray) -> gtsam.Pose3:
        """A new state's initial pose: the frame refined on the graph's landmarks, else its PnP pose when it
        agrees with the navdata's (new landmarks then start consistent with the map they came from)."""
        if frame is None:
            return T_init
        refined = self.refine_pose(frame, T_init, sigmas, "state-init") if self.active else None
        pose = getattr(frame, "pose", None)
        if refined is not None:
            return refined
        # the PnP pose (the front-end's own map) only within 3 sigma of the odometry's prediction: a map that drifted
        # in height would start the state, and every landmark initialised from it, off the graph
        gate_m = 3.0 * float(np.linalg.norm(np.asarray(sigmas, dtype=float)[3:]))
        if pose is not None and np.linalg.norm(pose.T_world_body[:3, 3] - T_init.translation()) <= gate_m:
            T = np.array(pose.T_world_body, dtype=float)
            gate_z = self.config.pnp_init_sonar_gate_m
            h = self.core.sonar.height_at(int(frame.t_ns)) if gate_z > 0 else None
            if h is not None and abs(T[2, 3] - h) > gate_z:
                T[2, 3] = h  # the front-end's map is offset in height: the sonar measures it
            return gtsam.Pose3(T)
        return T_init

    # -- tracking frames ---------------------------------------------------------------------------------
    def track_frame(self, fr: Any) -> None:
        """Motion-only refinement of a tracking frame's pose against the graph's landmarks (held at their
        estimate) with the navdata prediction since the last state as a prior; the output re-anchors on it."""
        core = self.core
        if not self.active or fr.t_ns <= core.states[-1].t_ns:
            return
        st = core.states[-1]
        odo = core.nav.integrate(st.t_ns, int(fr.t_ns))
        T_pred = gtsam.Pose3(core.estimate.atPose3(X(st.index)).matrix() @ odo.delta().matrix())
        T_f = self.refine_pose(fr, T_pred, odo.sigmas(), "track-frame")
        if T_f is None:
            return
        self.frames_tracked += 1
        nav = core.nav.samples
        last = nav[-1].t_ns if nav else int(fr.t_ns)
        core.output.set_anchor(T_f.matrix(), core.nav.integrate(int(fr.t_ns), max(last, int(fr.t_ns))))

    def refine_pose(self, fr: Any, T_pred: gtsam.Pose3, prior_sigmas: np.ndarray, what: str) -> gtsam.Pose3 | None:
        """A frame's body pose refined against the graph's landmarks (seen ``track_min_landmark_observations``
        times, held at their estimate) with ``T_pred`` as a prior of ``prior_sigmas`` (floored at 2 mm / mrad);
        None without enough such landmarks, below ``min_vision_height_m``, or when the correction exceeds
        ``track_max_correction_m`` (counted in ``skipped[what]``)."""
        cfg, est = self.config, self.core.estimate
        ids_all = np.asarray(fr.obs_ids)
        if len(ids_all) < cfg.frame_state_min_observations:
            return None
        uv_all = np.asarray(fr.obs_uv_px, dtype=float).reshape(-1, 2)
        known = np.array([self.n_obs.get(j, 0) >= cfg.track_min_landmark_observations
                          and est.exists(L(j)) for j in ids_all.tolist()])
        if int(known.sum()) < cfg.frame_state_min_observations:
            return None
        ids, uv = ids_all[known], uv_all[known]
        keep = self.select_observations(ids, uv, cfg.track_max_observations)
        if float(T_pred.translation()[2]) < cfg.min_vision_height_m:
            return None
        sig = np.maximum(prior_sigmas, np.array([2e-3] * 3 + [2e-3] * 3))
        points = np.array([est.atPoint3(L(j)) for j in ids[keep].tolist()])
        try:
            T_f = refine_pose_on_points(T_pred, sig, points, uv[keep], self.K, self.T_body_cam,
                                        self.projection.model, weights=self.projection.weights)
        except (np.linalg.LinAlgError, RuntimeError) as exc:
            self.core.skip(what, f"frame at {fr.t_ns}: {' '.join(str(exc).split())[:80]}")
            return None
        step = T_pred.between(T_f)
        if np.linalg.norm(step.translation()) > cfg.track_max_correction_m:
            self.core.skip(what, f"frame at {fr.t_ns}: correction {np.linalg.norm(step.translation()):.3f} m too large")
            return None
        return T_f

    # -- landmarks -----------------------------------------------------------------------------------------
    def landmarks(self) -> dict[int, np.ndarray]:
        """Landmark positions as currently estimated (plus those that left a fixed-lag window or a restart)."""
        out = dict(self.frozen)
        out.update(self.strategy.landmarks())
        return out

    def landmark_estimates(self) -> dict[int, np.ndarray]:
        """Current estimate of every landmark variable of the graph."""
        est = self.core.estimate
        return {j: est.atPoint3(L(j)) for j in self.in_graph if est.exists(L(j))}

    def add_landmark_prior(self, landmark_id: int, p_world_m: np.ndarray, sigma_m: float, kernel: str = "huber",
                           k: float = 1.345) -> None:
        if landmark_id not in self.in_graph:
            raise KeyError(f"landmark {landmark_id} is not in the graph")
        model = robust(gtsam.noiseModel.Isotropic.Sigma(3, sigma_m), kernel, k)
        self.core.add(gtsam.PriorFactorPoint3(L(landmark_id), gtsam.Point3(np.asarray(p_world_m, float)), model),
                      (), (landmark_id,))

    def pending_floor_points(self) -> dict[int, np.ndarray]:
        """Landmarks seen by the graph's states but not in it yet, whose front-end position lies on the floor
        (within ``floor_gate_m``): where the ray of their first view, from that state's estimate, meets the
        floor (the front-end placed them from its own PnP pose, which drifts from the graph during climbs)."""
        cfg, est = self.config, self.core.estimate
        out: dict[int, np.ndarray] = {}
        if self.K is None:
            return out
        ids, states, uvs = [], [], []
        for j, obs in self.pending.items():
            p0 = self.init_positions.get(j)
            if p0 is not None and abs(p0[2] - cfg.floor_z_m) <= cfg.floor_gate_m:
                ids.append(j)
                states.append(obs[0][0])
                uvs.append(obs[0][1])
        # one camera pose per state, one vectorised intersection for all
        T_cam = {i: est.atPose3(X(i)).matrix() @ self.T_body_cam for i in set(states) if est.exists(X(i))}
        keep = [k for k, i in enumerate(states) if i in T_cam]
        if not keep:
            return out
        pts = self.floor_points(np.stack([T_cam[states[k]] for k in keep]),
                                np.array([uvs[k] for k in keep], dtype=float).reshape(-1, 2))
        for k, p in zip(keep, pts, strict=True):
            if not np.isnan(p[0]):
                out[ids[k]] = p
        return out

    def freeze(self, keep: set[int] | None = None) -> None:
        """Landmarks leave the graph (all, or those not in ``keep``) and keep their last estimate."""
        est = self.core.estimate
        dropped = [j for j in self.in_graph if keep is None or j not in keep]
        for j in dropped:
            if est.exists(L(j)):
                self.frozen[j] = est.atPoint3(L(j))
            self.floor_unchecked.pop(j, None)
        self.in_graph.difference_update(dropped)

    def drop_views_before(self, first: int) -> None:
        """Pending views from states before ``first`` (states that left the graph) are forgotten."""
        pending = self.pending
        for j in [j for j, obs in pending.items() if obs[0][0] < first]:  # (views in state order)
            obs = [o for o in pending[j] if o[0] >= first]
            if obs:
                pending[j] = obs
            else:
                del pending[j]

    def keep_solved(self, before: set[int]) -> None:
        """After a failed update the smoother is back on a graph without it: the landmarks in the graph are those
        of ``before`` that it holds (not ``before`` itself: a restart at the newest state left every landmark out,
        and naming them again made each later observation a factor on a key the smoother does not have)."""
        est = self.core.estimate
        self.in_graph = {j for j in before if est.exists(L(j))}

    def select_observations(self, ids: np.ndarray, uv: np.ndarray, cap: int) -> np.ndarray:
        """Indices of at most ``cap`` observations: landmarks already in the graph first, then ones seen before,
        then new ones; within each class spread over an 8x5 image grid."""
        if cap <= 0 or len(ids) <= cap:
            return np.arange(len(ids))
        cls = np.array([0 if j in self.in_graph else 1 if j in self.pending else 2 for j in ids.tolist()])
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

    def floor_prior(self, j: int) -> gtsam.NonlinearFactor:
        """Landmarks lie on the floor (z = ``floor_z_m``), robustly (Huber: features on boxes are its outliers;
        a Cauchy kernel let the whole structure float during height changes). With the sonar fixing the camera's
        height, this makes metric scale observable for a downward camera at constant height."""
        cfg = self.config
        model = gtsam.noiseModel.Diagonal.Precisions(np.array([0.0, 0.0, 1.0 / cfg.landmark_floor_sigma_m**2]))
        return gtsam.PriorFactorPoint3(L(j), gtsam.Point3(0.0, 0.0, cfg.floor_z_m),
                                       robust(model, cfg.landmark_floor_kernel, cfg.landmark_floor_k))

    @property
    def terrain(self) -> bool:
        """The ground's height is estimated (``terrain_walk_m_per_sqrt_m``): floor landmarks lie on it."""
        return self.config.terrain_walk_m_per_sqrt_m > 0

    def ground_z(self, index: int, values: gtsam.Values) -> float:
        """Height of the ground under state ``index``: ``floor_z_m``, less its sonar bias when the ground is
        estimated."""
        z0 = self.config.floor_z_m
        if not self.terrain:
            return z0
        key = O(index)
        if values.exists(key):
            return z0 - float(values.atDouble(key))
        est = self.core.estimate
        return z0 - float(est.atDouble(key)) if est.exists(key) else z0

    def pose_of(self, index: int, values: gtsam.Values) -> np.ndarray:
        key = X(index)
        return (values.atPose3(key) if values.exists(key) else self.core.estimate.atPose3(key)).matrix()

    def initial_landmark(self, j: int, obs: list[tuple[int, np.ndarray]], values: gtsam.Values) -> np.ndarray | None:
        """The floor point of the oldest view's ray if it reprojects well in every view (the graph's own poses:
        a floor landmark then starts consistent with them, also without parallax, e.g. during a pure yaw turn),
        else the front-end's position if it reprojects well, else a two-view triangulation; None if none does."""
        cfg = self.config
        if cfg.landmark_check_optimized_views:
            obs = [(i, u) for i, u in obs if self.core.estimate.exists(X(i))]
            if len(obs) < 2:
                return None
        T_cams = [self.pose_of(i, values) @ self.T_body_cam for i, _ in obs]
        uv = np.array([u for _, u in obs])
        Kmat = self.K.K()
        floor = self.floor_point(T_cams[0], uv[0], self.ground_z(obs[0][0], values))
        if floor is not None and max(reprojection_px(Kmat, T, floor, u) for T, u in zip(T_cams, uv, strict=True)) \
                <= cfg.max_landmark_reproj_px:
            return floor
        candidates = []
        P = [Kmat @ inv_T(T)[:3] for T in (T_cams[0], T_cams[-1])]
        X4 = cv2.triangulatePoints(P[0], P[1], uv[0].reshape(2, 1), uv[-1].reshape(2, 1)).ravel()
        tri = X4[:3] / X4[3] if abs(X4[3]) > 1e-12 else None
        if tri is not None and ray_angle_deg(T_cams[0], T_cams[-1], tri) >= cfg.min_triangulation_deg:
            candidates.append(tri)  # enough parallax: our own triangulation from the smoothed poses
        if j in self.init_positions:
            candidates.append(self.init_positions[j])
        if tri is not None:
            candidates.append(tri)
        for p in candidates:
            # in front of every camera, and where the oldest (best estimated) view saw it
            pcs = [inv_T(T)[:3, :3] @ p + inv_T(T)[:3, 3] for T in T_cams]
            if min(pc[2] for pc in pcs) <= 0.05:
                continue
            proj = Kmat @ pcs[0]
            if np.linalg.norm(proj[:2] / proj[2] - uv[0]) <= cfg.max_landmark_reproj_px:
                return np.asarray(p, dtype=float)
        return None

    def floor_point(self, T_world_cam: np.ndarray, uv: np.ndarray, plane_z_m: float | None = None
                    ) -> np.ndarray | None:
        """Where the ray of pixel ``uv`` (undistorted) from the camera at ``T_world_cam`` meets the floor plane
        (``plane_z_m``, default ``floor_z_m``; None if it does not, or meets it behind the camera or within 5 cm)."""
        p = self.floor_points(T_world_cam[None], np.asarray(uv, dtype=float).reshape(1, 2), plane_z_m)[0]
        return None if np.isnan(p[0]) else p

    def floor_points(self, T_world_cam: np.ndarray, uv: np.ndarray, plane_z_m: float | None = None) -> np.ndarray:
        """:meth:`floor_point` of N pixels from N cameras ((N, 4, 4), (N, 2)) as (N, 3); NaN rows where none."""
        out = np.full((len(uv), 3), np.nan)
        if self.config.landmark_floor_sigma_m <= 0 or self._K_inv is None or not len(uv):
            return out
        rays_cam = np.column_stack([uv, np.ones(len(uv))]) @ self._K_inv.T
        rays = np.einsum("nij,nj->ni", T_world_cam[:, :3, :3], rays_cam)
        ok = np.abs(rays[:, 2]) >= 1e-9
        z = self.config.floor_z_m if plane_z_m is None else plane_z_m
        s = np.where(ok, (z - T_world_cam[:, 2, 3]) / np.where(ok, rays[:, 2], 1.0), 0.0)
        ok &= s * np.linalg.norm(rays, axis=1) > 0.05
        out[ok] = T_world_cam[ok, :3, 3] + s[ok, None] * rays[ok]
        return out

    def stats(self) -> dict[str, Any]:
        return {"frames": self.frames, "landmarks": len(self.in_graph), "frames_tracked": self.frames_tracked,
                **self.floor_check.stats(), **self.strategy.stats()}


class FloorCheck:
    """Whether the floor prior may be trusted: the ground need not be the plane ``z = floor_z_m``.

    A landmark that looks like a floor point (its floor-plane position reprojects in its views) is checked when its
    views span ``floor_check_deg``: triangulated from them alone, is it within ``max(3 sigma, floor_gate_m)`` of the
    floor? If not it is no floor point (it enters as a triangulated landmark). Over the last ``floor_check_window``
    checks, more than ``floor_distrust_fraction`` misses mean the ground is not that plane here (a ramp, steps,
    uneven ground): until the fraction falls below half of that, a landmark gets the floor prior only when its own
    parallax confirms it, and one without parallax waits for it as an off-floor landmark does.
    """

    MIN_CHECKS = 10  # checks before the ground can be distrusted

    def __init__(self, config: Any, K: np.ndarray | None) -> None:
        self.config = config
        self.K = K
        self.recent: deque[bool] = deque(maxlen=max(int(config.floor_check_window), 1))
        self.trusted = True
        self.checks = self.misses = self.distrusts = 0

    def check(self, T_cams: list[np.ndarray], uv: np.ndarray, p: np.ndarray,
              ground_z_m: float) -> tuple[bool, np.ndarray] | None:
        """``(on_floor, position)`` for a landmark that looks like a floor point at ``p``, or None when its views
        lack the parallax to tell and the floor is trusted (it stays a floor point)."""
        cfg = self.config
        angle = max(ray_angle_deg(T_cams[0], T, p) for T in T_cams[1:]) if len(T_cams) > 1 else 0.0
        if angle < cfg.floor_check_deg or self.K is None:
            return None if self.trusted else (False, p)
        tri = triangulate_views(self.K, T_cams, uv)
        if tri is None:
            return None if self.trusted else (False, p)
        miss = self._miss(tri, T_cams[0], angle, ground_z_m)
        self._record(miss)
        return (False, tri) if miss else (True, p)

    def recheck(self, T_cams: list[np.ndarray], uv: np.ndarray, p: np.ndarray, ground_z_m: float) -> bool:
        """A floor landmark taken on trust, seen again: True once its views span ``floor_check_deg`` and the
        check is recorded (its prior stays, robust; the verdict counts towards the ground's trust)."""
        if self.K is None or ray_angle_deg(T_cams[0], T_cams[-1], p) < self.config.floor_check_deg:
            return False
        tri = triangulate_views(self.K, T_cams, uv)
        if tri is not None:
            self._record(self._miss(tri, T_cams[0], ray_angle_deg(T_cams[0], T_cams[-1], tri), ground_z_m))
        return True

    def _miss(self, tri: np.ndarray, T_cam0: np.ndarray, angle_deg: float, ground_z_m: float) -> bool:
        cfg = self.config
        depth = float(np.linalg.norm(tri - T_cam0[:3, 3]))
        # depth noise of two views angle apart at pixel_sigma_px (sqrt 2: both rays are noisy)
        sigma = math.sqrt(2.0) * depth * cfg.pixel_sigma_px / float(self.K[0, 0]) / math.sin(
            math.radians(max(angle_deg, 1e-3)))
        return abs(float(tri[2]) - ground_z_m) > max(3.0 * sigma, cfg.floor_gate_m)

    def _record(self, miss: bool) -> None:
        cfg = self.config
        self.checks += 1
        self.misses += int(miss)
        self.recent.append(miss)
        if len(self.recent) >= min(self.MIN_CHECKS, self.recent.maxlen or 1):
            frac = sum(self.recent) / len(self.recent)
            if self.trusted and frac > cfg.floor_distrust_fraction:
                self.trusted = False
                self.distrusts += 1
                log.warning("the ground is not the floor plane here (%d of the last %d floor points are off it): "
                            "floor prior only where parallax confirms it", sum(self.recent), len(self.recent))
            elif not self.trusted and frac < 0.5 * cfg.floor_distrust_fraction:
                self.trusted = True

    def stats(self) -> dict[str, Any]:
        return {"floor_checks": self.checks, "floor_check_misses": self.misses, "floor_distrusted": self.distrusts,
                "floor_trusted_at_end": self.trusted}


def triangulate_views(K: np.ndarray, T_world_cams: list[np.ndarray], uv: np.ndarray) -> np.ndarray | None:
    """Linear (DLT) triangulation of one point from N views (undistorted pixels); None if degenerate or behind."""
    rows = []
    for T, (u, v_) in zip(T_world_cams, np.asarray(uv, dtype=float).reshape(-1, 2), strict=True):
        P = K @ inv_T(T)[:3]
        rows += [u * P[2] - P[0], v_ * P[2] - P[1]]
    _, _, Vt = np.linalg.svd(np.asarray(rows))
    X4 = Vt[-1]
    if abs(X4[3]) < 1e-12:
        return None
    p = X4[:3] / X4[3]
    for T in T_world_cams:
        if (inv_T(T)[:3, :3] @ p + inv_T(T)[:3, 3])[2] <= 0.05:
            return None
    return p


def reprojection_px(K: np.ndarray, T_world_cam: np.ndarray, p_world_m: np.ndarray, uv: np.ndarray) -> float:
    """Pixel distance between ``uv`` and the projection of a world point (inf behind the camera)."""
    T_cam_world = inv_T(T_world_cam)
    pc = T_cam_world[:3, :3] @ p_world_m + T_cam_world[:3, 3]
    if pc[2] <= 0:
        return math.inf
    proj = K @ pc
    return float(np.linalg.norm(proj[:2] / proj[2] - uv))


def ray_angle_deg(T_world_cam1: np.ndarray, T_world_cam2: np.ndarray, p_world_m: np.ndarray) -> float:
    """Angle between the rays from two camera centres to a point."""
    a = p_world_m - T_world_cam1[:3, 3]
    b = p_world_m - T_world_cam2[:3, 3]
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))
