"""The online estimator: the visual front-end feeding a fusion method, one measurement at a time (no I/O).

``Estimator.process(m)``: camera images go through :class:`~fgslam.frontend.frontend.Frontend` (with the
fusion's current pose as the prediction and its height as the floor distance), and the resulting
``FrameResult`` goes to the fusion as ``Measurement(t_ns, Sensor.CAMERA, frame_result)``; every other
measurement goes to the fusion directly. A frame the front-end rejects (wrong size, corrupt) is logged and
skipped; the estimator keeps running.

**Front-end in a child process** (``frontend.process``, :class:`~fgslam.frontend.process.FrontendProcess`): the
front-end tracks D = ``frontend.process_frames_ahead`` frames ahead of the fusion, on the other core. When frame k
arrives: (a) frame k-D's result is collected from the child (once D frames are in flight), (b) the map of the
graph's updates so far has already been posted to the child (after each update, as without the child), (c) frame k
is submitted with the prediction ``fusion.predict(t_k)``, (d) frame k-D's result goes to the fusion, whose update
runs while the child tracks frames k-D+1..k. So frame k is tracked in a map up to D updates staler and with a
prediction that has not seen frames k-D..k-1; each step's ``frame`` is an earlier image's
(``StepResult.frame_image``), and :meth:`Estimator.finish` fuses the last ones. The child serves its requests in the
order they were sent, so a log gives the same trajectory however loaded the machine is. :meth:`Estimator.close`
stops the child (the front-end's final map stays readable).

**Relocalising in a saved map** (``prior_map``, a :class:`~fgslam.io.mapformat.MapData` with descriptors, e.g.
``read_map("RUN/map")``): the front-end is seeded with the map's landmarks (ids, world positions, descriptors).
Until a frame is relocalised, each frame's fresh features are matched against the whole map (descriptors, then
PnP-RANSAC with at least ``relocalise_min_inliers`` inliers and a height that agrees with the sonar) and the
other measurements are held back; nothing new is mapped. At the first relocalised frame (time ``t_r``) the
fusion starts in the map's frame: its first state (at the first navdata sample ``t_0``) is the relocalised
body pose moved back by the navdata integrated from ``t_0`` to ``t_r`` (roll and pitch from the AHRS, as
without a map), the held-back measurements are replayed into it, then the frame is tracked normally. The map's
landmarks keep their ids: when the fusion adds one to its graph it is initialised at the map's position and gets
a (Huber) prior there of ``map_landmark_sigma_m``, so the map holds the run in its frame. ``stats()`` reports
``relocalised_at_s`` (time of the relocalised frame since the first frame). If no frame relocalises within
``relocalise_timeout_s`` of the first measurement, the run starts without the map (a fresh map in the frame of
its first pose), with a warning, and ``relocalised_at_s`` is None; a stream that ends first is fused without
vision (its frames were all spent on relocalisation attempts).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import time
from typing import Any

import numpy as np

from fgslam.backend.config import Isam2Config
from fgslam.backend.isam2 import Isam2Fusion
from fgslam.backend.step import EstimatorStatus, StepResult
from fgslam.errors import FgslamError, FrontendError
from fgslam.frontend.camera import CameraModel
from fgslam.frontend.config import FrontendConfig
from fgslam.frontend.frontend import FrameResult, Frontend, NewLandmark, PnpPose
from fgslam.geometry import euler_from_rot, inv_T, rot_from_euler
from fgslam.types import CameraFrame, Measurement, PoseEstimate, Sensor, Trajectory
from fgslam.viz.viewer import NULL_VIEWER, Viewer

log = logging.getLogger(__name__)


def estimate_discontinuities(fusion: Any, relocalised: bool = False) -> int:
    """The discontinuities of a fusion's estimate so far (see :meth:`Estimator.discontinuities`)."""
    n = int(relocalised) + int(getattr(fusion, "restarts", 0) or 0)
    return n + len(loop_closures(getattr(fusion, "loop_events", None) or []))


def loop_closures(events: list[dict[str, Any]], max_state_gap: int = 2) -> list[dict[str, Any]]:
    """The loop events that close a loop: the first keyframe with kept re-observations after at least
    ``max_state_gap`` states without (the keyframes that follow it re-observe the same old ground: refinements
    of that closure, not new jumps)."""
    out: list[dict[str, Any]] = []
    prev: int | None = None
    for e in events:
        if e.get("kept", 0) <= 0:
            continue
        if prev is None or int(e["state"]) - prev > max_state_gap:
            out.append(e)
        prev = int(e["state"])
    return out

# relocalisation in a prior map: PnP inliers needed, how long to try, how far the PnP height may be from the sonar
RELOCALISE_MIN_INLIERS = 25
RELOCALISE_TIMEOUT_S = 10.0
RELOCALISE_MAX_HEIGHT_ERROR_M = 0.3
# prior on the map's landmarks in the fusion (the map's bundle adjustment is good to a few mm)
MAP_LANDMARK_SIGMA_M = 0.02
# first state's prior when the run starts from a relocalised pose: loose, the map's landmarks place it
RELOCALISED_PRIOR_POSITION_SIGMA_M = 0.05
RELOCALISED_PRIOR_YAW_SIGMA_RAD = 0.05


class Estimator:
    """Front-end + iSAM2 fusion behind one ``process`` call (optionally relocalising in a saved map first)."""

    def __init__(self, camera: CameraModel | None, T_body_cam: np.ndarray | None,
                 backend: Isam2Config | None = None, frontend: FrontendConfig | None = None,
                 target_image: np.ndarray | None = None, T_world_body0: np.ndarray | None = None,
                 prior_map: Any = None, relocalise_min_inliers: int = RELOCALISE_MIN_INLIERS,
                 relocalise_timeout_s: float = RELOCALISE_TIMEOUT_S,
                 map_landmark_sigma_m: float = MAP_LANDMARK_SIGMA_M, keep_frame_results: bool = True,
                 fusion_factory: Any = Isam2Fusion) -> None:
        self.camera = camera
        self.T_body_cam = T_body_cam
        self.backend_config = backend or Isam2Config()
        self.frontend_config = frontend or FrontendConfig()
        if self.backend_config.window_s > 0 and self.frontend_config.map_window_s <= 0:
            # a fixed-lag back-end forgets what left its window; the front-end's map follows (3 windows: old
            # landmarks still re-acquire a while after the back-end froze them)
            self.frontend_config = dataclasses.replace(self.frontend_config,
                                                       map_window_s=3.0 * self.backend_config.window_s)
        self._target_image = target_image
        self._T_world_body0 = T_world_body0
        self.frontend: Any = self._new_frontend()
        # the back-end: ``fusion_factory(K_px, T_body_cam, config, T_world_body0)`` (a smoother configuration)
        self._fusion_factory = fusion_factory
        self.fusion = fusion_factory(camera.K if camera is not None else None, T_body_cam, self.backend_config,
                                     T_world_body0)
        # every frame's FrameResult (replays and tests read them; online, the step results carry them instead)
        self.keep_frame_results = keep_frame_results
        self.frame_results: list[FrameResult] = []
        self._newest_frame: FrameResult | None = None
        self._last_frame: FrameResult | None = None
        self._last_frame_pred: np.ndarray | None = None
        self._last_frame_image: np.ndarray | None = None
        # frontend.process: the frame the child is tracking (t_ns, prediction, image), and the waits for results
        self._in_flight: collections.deque[tuple[int, np.ndarray, np.ndarray]] = collections.deque()
        self.frontend_wait_ms: list[float] = []
        self.frontend_ms: list[float] = []
        self.frames_rejected = 0
        self.frames_before_navdata = 0
        # backend.frontend_height_sync_m: the height the front-end's map has been moved by in all, that total when
        # each frame was submitted, each tracked frame's PnP body height (t_ns -> (z, total then))
        self._fe_shift_m = 0.0
        self._fe_shift_at: dict[int, float] = {}
        self._fe_heights: collections.OrderedDict[int, tuple[float, float]] = collections.OrderedDict()
        self.frontend_height_syncs = 0
        # the latency model a replay delivered the images with (run_estimator), and its delays
        self.replay_latency: Any = None
        self.replay_latency_stats: dict[str, Any] = {}
        # relocalisation in a prior map
        self.prior_map = prior_map
        self.relocalise_min_inliers = int(relocalise_min_inliers)
        self.relocalise_timeout_s = float(relocalise_timeout_s)
        self.map_landmark_sigma_m = float(map_landmark_sigma_m)
        self.relocalised_at_s: float | None = None
        self.relocalise_pose: PnpPose | None = None
        self.relocalise_attempts = 0
        self.relocalise_ms: list[float] = []
        self._relocalising = prior_map is not None
        self._held: list[Measurement] = []
        self._t_first_ns: int | None = None
        self._t_first_frame_ns: int | None = None
        self._held_nav_t_ns: int | None = None  # the first held navdata sample's time
        self._map_pos: dict[int, np.ndarray] = {}
        self._map_announced: set[int] = set()
        self._map_anchored: set[int] = set()
        if prior_map is not None:
            self._seed(prior_map)

    def _new_frontend(self) -> Any:
        """The front-end the config asks for: in this process, or in a child (``frontend.process``); None without
        a camera."""
        if self.camera is None or self.T_body_cam is None:
            return None
        if self.frontend_config.process:
            from fgslam.frontend.process import FrontendProcess

            return FrontendProcess(self.camera, self.T_body_cam, self.frontend_config,
                                   target_image=self._target_image,
                                   frames_ahead=self.frontend_config.process_frames_ahead)
        return Frontend(self.camera, self.T_body_cam, self.frontend_config, target_image=self._target_image)

    def close(self) -> None:
        """Release the front-end (stops its child process with ``frontend.process``); idempotent. The estimate and
        the front-end's final map (``map_data``, ``stats``) stay readable; call :meth:`finish` first."""
        if self.frontend is not None:
            self.frontend.close()

    def __enter__(self) -> Estimator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- prior map ---------------------------------------------------------------------------------------
    def _seed(self, m: Any) -> None:
        src = m.source or "the prior map"
        if self.frontend is None:
            raise FgslamError("relocalising in a map needs a camera (the log has none)")
        if m.descriptors is None:
            raise FgslamError(f"map of {src} has no landmark descriptors (map format version {m.version}): "
                              "it cannot be relocalised in; re-create it with this fgslam "
                              "(fgslam replay LOG --method isam2)")
        if m.features != self.frontend.feature_type:
            raise FgslamError(f"map of {src} holds {m.features} descriptors but the front-end uses "
                              f"{self.frontend.feature_type} (set frontend.features: {m.features})")
        if len(m.landmark_ids) < self.relocalise_min_inliers:
            raise FgslamError(f"map of {src} has {len(m.landmark_ids)} landmarks, fewer than the "
                              f"{self.relocalise_min_inliers} a relocalisation needs")
        if not np.allclose(np.asarray(m.T_body_cam, dtype=float), np.asarray(self.T_body_cam, dtype=float),
                           atol=1e-6):
            log.warning("the map's T_body_cam differs from this log's; landmarks are in the world frame, going on")
        self.frontend.seed_map(m.landmark_ids, m.landmark_xyz_m, m.descriptors)
        self._map_pos = {int(j): np.asarray(p, dtype=float) for j, p in
                         zip(m.landmark_ids.tolist(), m.landmark_xyz_m, strict=True)}

    @property
    def relocalising(self) -> bool:
        """True while a prior map is given and no frame has been placed in it yet."""
        return self._relocalising

    def _hold_or_relocalise(self, m: Measurement) -> PoseEstimate | None:
        if self._t_first_ns is None:
            self._t_first_ns = int(m.t_ns)
        if not (m.sensor is Sensor.CAMERA and isinstance(m.data, CameraFrame)):
            self._held.append(m)
            if m.sensor is Sensor.NAVDATA and self._held_nav_t_ns is None:
                self._held_nav_t_ns = int(m.t_ns)
            if (m.t_ns - self._t_first_ns) / 1e9 > self.relocalise_timeout_s:
                self._give_up()
            return None
        if m.data.image is None:
            return None
        if self._t_first_frame_ns is None:
            self._t_first_frame_ns = int(m.t_ns)
        if self._held_nav_t_ns is None or self._held_nav_t_ns > m.t_ns:
            self.frames_before_navdata += 1
            return None
        self.relocalise_attempts += 1
        t0 = time.perf_counter()
        try:
            pose = self.frontend.relocalise_in_map(m.t_ns, m.data.image, self.relocalise_min_inliers)
        except FrontendError as exc:
            self.frames_rejected += 1
            log.warning("frame at t_ns=%d skipped: %s", m.t_ns, exc)
            return None
        finally:
            self.relocalise_ms.append(1e3 * (time.perf_counter() - t0))
        if pose is not None and not self._height_agrees(pose, m.t_ns):
            self.frontend.drop_tracks()
            pose = None
        if pose is None:
            if (m.t_ns - self._t_first_ns) / 1e9 > self.relocalise_timeout_s:
                self._give_up()
                return self.process(m)
            return None
        self.relocalised_at_s = (int(m.t_ns) - self._t_first_frame_ns) / 1e9
        self.relocalise_pose = pose
        log.info("relocalised in the map at %.3f s after the first frame (%d PnP inliers, %.2f px)",
                 self.relocalised_at_s, pose.n_inliers, pose.rms_px)
        self._start(self._first_pose(pose.T_world_body, int(m.t_ns)), relocalised=True)
        return self._track(m)

    def _height_agrees(self, pose: PnpPose, t_ns: int) -> bool:
        """The PnP body height above the map's floor against the newest navdata altitude (a wrong match is far)."""
        nav = [h for h in self._held if h.sensor is Sensor.NAVDATA and h.t_ns <= t_ns]
        alt = float(nav[-1].data.altitude_m) if nav else float("nan")
        if not np.isfinite(alt) or alt <= 0.0:
            return True
        z_floor = self.backend_config.floor_z_m
        return abs(float(pose.T_world_body[2, 3]) - z_floor - alt) <= RELOCALISE_MAX_HEIGHT_ERROR_M

    def _first_pose(self, T_world_body_r: np.ndarray, t_r_ns: int) -> np.ndarray:
        """Pose at the first navdata sample: the relocalised pose moved back by the navdata integrated since."""
        from fgslam.factors.navdata import NavdataIntegrator

        nav = [h for h in self._held if h.sensor is Sensor.NAVDATA]
        first = nav[0].data
        integ = NavdataIntegrator(self.backend_config.navdata)
        integ.reset(nav[0].t_ns, first.roll_rad, first.pitch_rad, first.yaw_rad)
        for h in nav[1:]:
            if h.t_ns > t_r_ns:
                break
            if h.t_ns > integ.t_last_ns:
                d = h.data
                integ.add(h.t_ns, d.vx_mps, d.vy_mps, d.vz_mps, d.roll_rad, d.pitch_rad, d.yaw_rad)
        integ.extend_to(t_r_ns)
        T0 = T_world_body_r @ inv_T(integ.delta().matrix())
        yaw0 = float(euler_from_rot(T0[:3, :3])[2])
        T0[:3, :3] = rot_from_euler(first.roll_rad, first.pitch_rad, yaw0)
        return T0

    def _start(self, T_world_body0: np.ndarray | None, relocalised: bool) -> None:
        """Create the fusion (in the map's frame when relocalised) and replay the held-back measurements."""
        cfg = self.backend_config
        if relocalised:
            import dataclasses

            cfg = dataclasses.replace(
                cfg, prior_position_sigma_m=max(cfg.prior_position_sigma_m, RELOCALISED_PRIOR_POSITION_SIGMA_M),
                prior_rotation_sigma_rad=max(cfg.prior_rotation_sigma_rad, RELOCALISED_PRIOR_YAW_SIGMA_RAD))
        assert self.camera is not None
        self.fusion = self._fusion_factory(self.camera.K, self.T_body_cam, cfg, T_world_body0)
        self._relocalising = False
        held, self._held = self._held, []
        for h in held:
            self.fusion.process(h)

    def _give_up(self, at_end: bool = False) -> None:
        if at_end:
            log.warning("no frame relocalised in the map by the end of the stream: the held-back sensors are fused "
                        "without it (no vision, in the frame of the first pose)")
        else:
            log.warning("no frame relocalised in the map within %.1f s: starting without it (a new map in the "
                        "frame of the first pose)", self.relocalise_timeout_s)
        assert self.camera is not None and self.T_body_cam is not None
        self.frontend.close()
        self.frontend = self._new_frontend()
        self._map_pos = {}
        self._start(self._T_world_body0, relocalised=False)

    def _announce_map_landmarks(self, fr: FrameResult) -> None:
        """Tell the fusion the map position of each map landmark seen for the first time (its initial value)."""
        if not self._map_pos:
            return
        new = [NewLandmark(j, self._map_pos[j], "map") for j in fr.obs_ids.tolist()
               if j in self._map_pos and j not in self._map_announced]
        if new:
            fr.new_landmarks = [*fr.new_landmarks, *new]
            self._map_announced.update(lm.landmark_id for lm in new)

    def _anchor_map_landmarks(self, fr: FrameResult) -> None:
        """A prior at the map's position on each map landmark the fusion has just added to its graph.

        The prior (Huber) goes in with the fusion's next update and is kept by the batch adjustment.
        """
        if not self._map_pos or self.map_landmark_sigma_m <= 0:
            return
        in_graph = self.fusion.landmarks_in_graph
        for j in fr.obs_ids.tolist():
            if j in self._map_pos and j not in self._map_anchored and j in in_graph:
                self.fusion.add_landmark_prior(j, self._map_pos[j], self.map_landmark_sigma_m)
                self._map_anchored.add(j)

    # -- measurements ------------------------------------------------------------------------------------
    def process(self, m: Measurement) -> PoseEstimate | None:
        """Consume one measurement; returns the fused pose for navdata samples (``step(m).pose``)."""
        return self.step(m).pose

    def step(self, m: Measurement) -> StepResult:
        """Consume one measurement; returns what happened (:class:`~fgslam.backend.step.StepResult`)."""
        return self._stepped(int(m.t_ns), m.sensor, lambda: self._consume(m))

    @property
    def frame_in_flight(self) -> bool:
        """A frame is being tracked in the front-end's child (``frontend.process``), not fused yet."""
        return bool(self._in_flight)

    def step_ready_frame(self) -> StepResult | None:
        """Online with ``frontend.process``: the frame in the child fused as soon as it is tracked, instead of
        when the next frame comes (which costs a frame period of latency); None when there is none or it is not
        ready. Replay never calls it, so its lock-step (and determinism) is unchanged."""
        ready = getattr(self.frontend, "result_ready", None)
        if not self._in_flight or ready is None or not ready():
            return None

        def fuse() -> PoseEstimate | None:
            prev = self._collect_frame()
            return self._fuse_frame(*prev) if prev is not None else None
        return self._stepped(self._in_flight[0][0], Sensor.CAMERA, fuse)

    def idle_work(self) -> bool:
        """Online, when nothing is queued: the front-end's work left from the last keyframe that no pose waits for
        (its deferred loop merge, ``frontend.loop_merge_deferred``); True when there was some. Replay never calls it:
        the next frame's ``track`` runs the same work first, so the result is the same."""
        fe = self.frontend
        if fe is None or self.frontend_config.process or not getattr(fe, "has_pending", False):
            return False
        try:
            fe.finish_pending()
        except Exception as exc:  # noqa: BLE001 - map maintenance only: the tracks go on without the merge
            log.warning("loop merge after a keyframe skipped: %s: %s", type(exc).__name__, exc)
        return True

    def _consume(self, m: Measurement) -> PoseEstimate | None:
        if self._relocalising:
            return self._hold_or_relocalise(m)
        if m.sensor is Sensor.CAMERA and isinstance(m.data, CameraFrame):
            return self._track(m)
        return self.fusion.process(m)

    def _stepped(self, t_ns: int, sensor: Sensor, run: Any) -> StepResult:
        """``run()`` (one measurement's work) with the bookkeeping of what it did."""
        fusion_before = self.fusion
        n_states, n_updates = self.fusion.n_states, self.fusion.n_updates
        n_rejected, n_skipped = self.frames_rejected, self.fusion.n_skipped
        self._last_frame = None
        self._last_frame_pred = None
        self._last_frame_image = None
        pose = run()
        fusion_new = self.fusion is not fusion_before  # the fusion started (relocalised, or gave up)
        updated = fusion_new or self.fusion.n_updates != n_updates
        if updated and not self._relocalising and not fusion_new:
            self._sync_frontend_map()
        skipped = None
        if self.frames_rejected != n_rejected:
            skipped = "frame rejected by the front-end"
        elif not fusion_new and self.fusion.n_skipped != n_skipped:
            skipped = "rejected by the back-end (see stats()['skipped'])"
        return StepResult(t_ns, sensor, pose, self._last_frame, self._last_frame_pred,
                          keyframe=fusion_new or self.fusion.n_states != n_states, updated=updated,
                          skipped=skipped, status=self.status(), frame_image=self._last_frame_image)

    def status(self) -> EstimatorStatus:
        """Keyframes, landmarks, tracking state and relocalisation progress, for a status line."""
        fr = self._newest_frame
        return EstimatorStatus(self.fusion.n_states, self.fusion.n_landmarks,
                               fr.state.value if fr is not None else "no frames", self._relocalising,
                               self.relocalise_attempts)

    # -- the estimate (the queries a pipeline, a viewer or an exporter uses) -----------------------------
    def trajectory(self) -> Trajectory:
        """The high-rate fused output, one pose per navdata sample."""
        return self.fusion.trajectory()

    def keyframes(self) -> Trajectory:
        """The smoothed keyframe states."""
        return self.fusion.keyframes()

    def landmarks(self) -> dict[int, np.ndarray]:
        """The landmarks' current estimates."""
        return self.fusion.landmarks()

    def marginal_covariance(self) -> np.ndarray | None:
        """6x6 marginal covariance ``[rot, trans]`` of the newest state."""
        return self.fusion.marginal_covariance()

    def discontinuities(self) -> int:
        """Jumps of the published estimate so far: the relocalisation in a prior map, each smoother restart,
        each loop closure (:func:`loop_closures`, of a loop-closing fusion such as ``LoopIsam2Fusion``)."""
        return estimate_discontinuities(self.fusion, relocalised=self.relocalised_at_s is not None)

    def pose_at(self, t_ns: int) -> np.ndarray | None:
        """The fused body pose at (or just before) ``t_ns``; None before the first."""
        return self.fusion.predict(t_ns)

    def batch_optimize(self) -> tuple[Trajectory, dict[int, np.ndarray], dict[str, Any]]:
        """Bundle adjustment of the whole graph (keyframes, landmarks, the solver's figures)."""
        return self.fusion.batch_optimize()

    def camera_mount(self) -> tuple[CameraModel, np.ndarray] | None:
        """The camera model and ``T_body_cam`` (None without a camera), e.g. for a viewer's frustums."""
        if self.camera is None or self.T_body_cam is None:
            return None
        return self.camera, np.asarray(self.T_body_cam, dtype=float)

    def _sync_frontend_map(self) -> None:
        """The front-end's landmarks follow the graph's estimates after a graph update (``sync_frontend_map``)."""
        if self.frontend is not None and self.backend_config.sync_frontend_map:
            self._sync_frontend_height()
            self.frontend.set_landmark_positions(self.fusion.landmark_estimates())
            self.frontend.set_landmark_positions(self.fusion.pending_floor_points(), keep_method=True)

    def _sync_frontend_height(self) -> None:
        """``frontend_height_sync_m``: where the front-end's PnP height of each of the newest
        ``frontend_height_sync_updates`` states' frames (with the moves made since that frame was submitted) is off
        the graph's current estimate by more than the gate, all to the same side, its own tracked landmarks move by
        the median difference (vision alone cannot see a height offset of a floor map; the sonar in the graph can).
        Decided on the states' current estimates, not on the order updates came in, so online (where one result of
        the smoother's child can bring several states) and a replay decide alike."""
        gate = self.backend_config.frontend_height_sync_m
        state_pose = getattr(self.fusion, "state_pose", None)
        if gate <= 0 or state_pose is None:
            return
        need = self.backend_config.frontend_height_sync_updates
        diffs: list[float] = []
        t_newest, z_newest = 0, 0.0
        # the newest tracked frames that are states (frames that are not, and sensor-only states, have no pair)
        for t_ns in reversed(self._fe_heights):
            if (T_graph := state_pose(t_ns)) is None:
                continue
            z_fe, shift_then = self._fe_heights[t_ns]
            diffs.append(float(T_graph[2, 3]) - (z_fe + self._fe_shift_m - shift_then))
            if len(diffs) == 1:
                t_newest, z_newest = t_ns, float(T_graph[2, 3])
            # only an offset that lasts: a climb makes the two disagree for a few states (timing, not the map)
            if abs(diffs[-1]) <= gate or np.sign(diffs[-1]) != np.sign(diffs[0]) or len(diffs) >= need:
                break
        # (every state before the last one looked at passed; the last one decides)
        if len(diffs) < need or abs(diffs[-1]) <= gate or np.sign(diffs[-1]) != np.sign(diffs[0]):
            return
        move = float(np.median(diffs))
        log.info("front-end map moved %+.3f m in height at t_ns=%d (graph %.3f m, PnP %.3f m)", move, t_newest,
                 z_newest, z_newest - diffs[0])
        self.frontend.shift_landmarks_z(move)
        self._fe_shift_m += move
        self.frontend_height_syncs += 1

    def _note_frontend_height(self, t_ns: int, fr: FrameResult) -> None:
        """A tracked frame's PnP body height, for :meth:`_sync_frontend_height` (the last 256 frames)."""
        shift_then = self._fe_shift_at.pop(int(t_ns), self._fe_shift_m)
        if fr.pose is None or self.backend_config.frontend_height_sync_m <= 0 or self.T_body_cam is None:
            return
        z = float((fr.pose.T_world_cam @ inv_T(np.asarray(self.T_body_cam, dtype=float)))[2, 3])
        self._fe_heights[int(t_ns)] = (z, shift_then)
        while len(self._fe_heights) > 256:
            self._fe_heights.popitem(last=False)

    def _track(self, m: Measurement) -> PoseEstimate | None:
        assert isinstance(m.data, CameraFrame)
        image = m.data.image
        if self.frontend is None or image is None:
            return None
        pred = self.fusion.predict(m.t_ns)
        if pred is None:
            # no navdata yet: the map would start without a pose or a height; start it on the next frame
            self.frames_before_navdata += 1
            if self.frames_before_navdata == 1:
                log.warning("frame at t_ns=%d skipped: no navdata yet to place it", m.t_ns)
            return None
        if not self.frontend_config.process:
            try:
                fr = self.frontend.track(m.t_ns, image, pred, float(pred[2, 3]))
            except FrontendError as exc:
                self.frames_rejected += 1
                log.warning("frame at t_ns=%d skipped: %s", m.t_ns, exc)
                return None
            return self._fuse_frame(int(m.t_ns), fr, pred, image)
        # D = process_frames_ahead frames ahead (see the module docstring): (a) collect frame k-D; (b) the map
        # went to the child after each update; (c) submit frame k; (d) fuse frame k-D while the child tracks
        prev = self._collect_frame() if len(self._in_flight) >= self.frontend_config.process_frames_ahead else None
        self.frontend.submit(m.t_ns, image, pred, float(pred[2, 3]))
        self._fe_shift_at[int(m.t_ns)] = self._fe_shift_m
        if len(self._fe_shift_at) > 64:  # frames the child rejected are never collected
            self._fe_shift_at.pop(next(iter(self._fe_shift_at)))
        self._in_flight.append((int(m.t_ns), pred, image))
        return self._fuse_frame(*prev) if prev is not None else None

    def _collect_frame(self) -> tuple[int, FrameResult, np.ndarray, np.ndarray] | None:
        """The result of the oldest frame in flight in the child (None without one, or when the front-end rejected
        it)."""
        if not self._in_flight:
            return None
        t_ns, pred, image = self._in_flight.popleft()
        t0 = time.perf_counter()
        try:
            fr = self.frontend.result()
        except FrontendError as exc:
            self.frames_rejected += 1
            log.warning("frame at t_ns=%d skipped: %s", t_ns, exc)
            return None
        finally:
            self.frontend_wait_ms.append(1e3 * (time.perf_counter() - t0))
        return t_ns, fr, pred, image

    def _fuse_frame(self, t_ns: int, fr: FrameResult, pred: np.ndarray, image: np.ndarray) -> PoseEstimate | None:
        """A tracked frame into the fusion (with the map's landmarks announced and anchored); the step reports it."""
        self.frontend_ms.append(fr.ms)
        self._note_frontend_height(t_ns, fr)
        self._newest_frame = self._last_frame = fr
        self._last_frame_pred = pred
        self._last_frame_image = image
        if self.keep_frame_results:
            self.frame_results.append(fr)
        self._announce_map_landmarks(fr)
        out = self.fusion.process(Measurement(t_ns, Sensor.CAMERA, fr))
        self._anchor_map_landmarks(fr)
        return out

    def finish(self) -> None:
        """End of the stream: a run still relocalising starts without the map; the frame still in the front-end's
        child is fused; the fusion flushes."""
        if self._relocalising:
            self._give_up(at_end=True)
        n_updates = self.fusion.n_updates
        while self._in_flight:
            prev = self._collect_frame()
            if prev is not None:
                self._fuse_frame(*prev)
        self.fusion.finish()
        if self.fusion.n_updates != n_updates:
            self._sync_frontend_map()

    def stats(self) -> dict[str, Any]:
        s = self.fusion.stats()
        if self.replay_latency is not None:  # set by run_estimator (replay)
            s["visual_latency"] = self.replay_latency.describe()
            s.update(self.replay_latency_stats)
        if self.frontend_ms:
            s["frontend_ms_p50"] = float(np.percentile(self.frontend_ms, 50))
            s["frontend_ms_p95"] = float(np.percentile(self.frontend_ms, 95))
        if self.frontend_wait_ms:
            # frontend.process: how long the fusion waited for the child's result (the part not overlapped)
            s["frontend_wait_ms_p50"] = float(np.percentile(self.frontend_wait_ms, 50))
            s["frontend_wait_ms_p95"] = float(np.percentile(self.frontend_wait_ms, 95))
            s["frontend_wait_s"] = float(np.sum(self.frontend_wait_ms) / 1e3)
        s["frames_rejected"] = self.frames_rejected
        s["frames_before_navdata"] = self.frames_before_navdata
        s["frontend_height_syncs"] = self.frontend_height_syncs
        s["frontend_height_shift_m"] = self._fe_shift_m
        if self.frontend is not None:
            s["loop_merged_tracks"] = self.frontend.loop_merged_tracks
        if self.prior_map is not None:
            s["prior_map"] = self.prior_map.source
            s["prior_map_landmarks"] = int(len(self.prior_map.landmark_ids))
            s["relocalised"] = self.relocalised_at_s is not None
            s["relocalised_at_s"] = self.relocalised_at_s
            s["relocalise_attempts"] = self.relocalise_attempts
            if self.relocalise_ms:
                s["relocalise_ms_p50"] = float(np.percentile(self.relocalise_ms, 50))
            if self.relocalise_pose is not None:
                s["relocalise_inliers"] = self.relocalise_pose.n_inliers
                s["relocalise_rms_px"] = self.relocalise_pose.rms_px
            s["map_landmarks_seen"] = len(self._map_announced)
            s["map_landmarks_anchored"] = len(self._map_anchored)
        return s

    def map_data(self, keyframes: Any, landmarks: dict[int, np.ndarray], source: str = "") -> Any:
        """The run's map (:class:`~fgslam.io.mapformat.MapData`, see ``Isam2Fusion.map_data``) with each landmark's
        front-end descriptor, so that a later run can relocalise in it; landmarks without one are left out."""
        m = self.fusion.map_data(keyframes, landmarks, source=source)
        if self.frontend is None or len(m.landmark_ids) == 0:
            return m
        known = self.frontend.landmarks
        keep = np.array([int(j) in known for j in m.landmark_ids.tolist()], bool)
        if not keep.all():
            kept_ids = set(m.landmark_ids[keep].tolist())
            m.landmark_ids, m.landmark_xyz_m, m.landmark_n_obs = (m.landmark_ids[keep], m.landmark_xyz_m[keep],
                                                                  m.landmark_n_obs[keep])
            m.observations = m.observations[np.isin(m.observations[:, 0].astype(np.int64), list(kept_ids))]
        m.descriptors = self.frontend.landmark_descriptors(m.landmark_ids)
        m.features = self.frontend.feature_type
        return m


def run_estimator(reader: Any, backend: Isam2Config | None = None, frontend: FrontendConfig | None = None,
                  use_camera: bool = True, prior_map: Any = None,
                  viewer: Viewer = NULL_VIEWER, fusion_factory: Any = Isam2Fusion,
                  latency: Any = None) -> tuple[Estimator, float]:
    """Replay a log (any Driver with ``meta``) through an :class:`Estimator`; returns it and the wall time (s).
    ``prior_map`` (MapData): relocalise in that map first (see the module docstring). ``viewer.step(m, step,
    estimator)`` is called after every measurement (:class:`~fgslam.viz.viewer.Viewer`; the caller closes it).
    ``fusion_factory``: the smoother configuration (e.g. ``SmartIsam2Fusion``), see :class:`Estimator`.

    ``latency`` (a :class:`~fgslam.backend.latency.Latency` or its setting; default ``backend.replay_latency``):
    each image is delivered to the estimator at its capture time plus that latency, after the navdata, sonar and
    attitude measured meanwhile (:class:`~fgslam.backend.latency.LatentStream`); its factors still land on its
    capture time. The output, one pose per navdata sample published as that sample is processed, is then what
    the smoother could have published online. ``stats()`` gains ``visual_latency`` (the model) and the delays."""
    from fgslam.backend.latency import LatentStream, parse_latency

    meta = getattr(reader, "meta", None)
    camera = CameraModel.from_intrinsics(meta.camera) if use_camera and meta is not None and meta.camera else None
    if prior_map is not None and camera is None:
        raise FgslamError(f"{getattr(reader, 'path', 'the log')}: relocalising in a map needs a camera stream")
    T_body_cam = meta.T_body_cam if meta is not None else None
    target = None
    if camera is not None and hasattr(reader, "target_image"):
        # the target template the log names (meta.yaml target_image), simulated or recorded; None without
        target = reader.target_image()
    est = Estimator(camera, T_body_cam, backend, frontend, target_image=target, prior_map=prior_map,
                    fusion_factory=fusion_factory)
    t0 = time.perf_counter()
    sensors = None if camera is not None else tuple(s for s in reader.streams
                                                    if s not in (Sensor.CAMERA, Sensor.GROUND_TRUTH))
    stream = reader.stream() if sensors is None else reader.stream(sensors=sensors)
    lat = parse_latency(latency if latency is not None else est.backend_config.replay_latency,
                        "backend.replay_latency")
    late = LatentStream(lat) if lat.active and camera is not None else None
    if late is not None:
        stream = late.stream(stream, lambda m: m.sensor is Sensor.CAMERA)
    try:
        for m in stream:
            if late is not None and m.sensor is Sensor.CAMERA:
                t_step = time.perf_counter()
                step = est.step(m)
                late.record_camera_step(time.perf_counter() - t_step)
            else:
                step = est.step(m)
            viewer.step(m, step, est)
        est.finish()
    finally:
        est.close()  # the front-end's child, if any; its final map stays readable
    est.replay_latency = lat
    est.replay_latency_stats = late.stats() if late is not None else {}
    return est, time.perf_counter() - t0
