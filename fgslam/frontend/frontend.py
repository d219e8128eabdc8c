"""The visual front-end: one call per image, no I/O.

``Frontend(camera, T_body_cam, config).track(t_ns, image, T_world_body_pred, altitude_m) -> FrameResult``.

Per frame (the thesis's 4.2.3 scheme, plus what a factor graph needs):

1. track the previous frame's features with pyramidal Lucas-Kanade and a forward-backward check;
2. detect the moving target (when a target image was given) and drop every feature inside its outline;
3. PnP-RANSAC (AP3P + LM refinement) of the tracked landmarks gives the visual pose; PnP outliers are dropped;
4. when tracking is lost, relocalise: match fresh descriptors against the whole map, then PnP;
5. re-detect (grid-bucketed ORB/SIFT) when fewer than ``min_tracks`` survive; re-acquire map landmarks that
   project near a new detection with a matching descriptor, so they keep their ids;
6. keyframe policy (:mod:`fgslam.frontend.keyframes`); at a keyframe, tracks become landmarks (triangulated
   from their first view when the rays span ``min_parallax_deg``, else the ray meets the floor plane
   ``altitude_m`` below the body), floor-initialised landmarks with enough parallax are re-triangulated, old
   landmarks in view are re-acquired (the loop merge, :meth:`Frontend._merge_loops`), and, with
   ``loop_candidates``, older keyframes that should be visible are checked as loop candidates (descriptor matches
   + PnP inliers).

Observations are reported in **undistorted pixel coordinates** (the pinhole image of the point with the same
K, distortion removed), ``FrameResult.obs_uv_px``; ``CameraModel`` converts to normalized coordinates.
Landmark ids are stable integers, never reused. The camera pose is ``T_world_cam``; ``T_world_body`` is
``T_world_cam @ inv(T_body_cam)``.
"""

from __future__ import annotations

import dataclasses
import enum
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from fgslam.errors import FrontendError
from fgslam.frontend.camera import CameraModel
from fgslam.frontend.config import FrontendConfig
from fgslam.frontend.features import FeatureExtractor, Features
from fgslam.frontend.keyframes import Keyframe, KeyframePolicy
from fgslam.frontend.multiview import (
    intersect_plane,
    ray_angle_deg,
    reprojection_errors,
    solve_pnp,
    triangulate,
    triangulate_two_view,
)
from fgslam.frontend.target import TargetDetection, TargetDetector, points_in_polygon
from fgslam.frontend.tracking import KltTracker
from fgslam.geometry import inv_T
from fgslam.types import NS_PER_S

# Below this standard deviation (8-bit levels) a frame has no usable texture (a black or blank frame).
_BLANK_STD_DN = 2.0


class TrackingState(enum.StrEnum):
    """``initialising``: no visual pose yet; ``ok``: PnP pose from tracked landmarks; ``lost``: no visual pose
    after having had one; ``relocalised``: first pose after a loss, by PnP against landmarks mapped before the
    loss; ``reinitialised``: first pose after a loss from landmarks created after it (from the predicted pose)."""

    INITIALISING = "initialising"
    OK = "ok"
    LOST = "lost"
    RELOCALISED = "relocalised"
    REINITIALISED = "reinitialised"


@dataclass(frozen=True)
class NewLandmark:
    """A landmark's initial world position; ``method`` is ``triangulated`` or ``floor``."""

    landmark_id: int
    p_world_m: np.ndarray
    method: str


@dataclass(frozen=True)
class PnpPose:
    """A visual pose: ``T_world_cam``, ``T_world_body``, the number of PnP inliers and their RMS error (px)."""

    T_world_cam: np.ndarray
    T_world_body: np.ndarray
    n_inliers: int
    rms_px: float


@dataclass(frozen=True)
class LoopCandidate:
    """An older keyframe seen again, verified by PnP: ``matches`` (M, 2) = (old landmark id, current id)."""

    keyframe_index: int
    keyframe_t_ns: int
    T_world_cam: np.ndarray
    n_inliers: int
    matches: np.ndarray


@dataclass
class FrameResult:
    """What the front-end says about one frame (see the module docstring for the coordinate convention).

    ``obs_ids`` (N,) / ``obs_uv_px`` (N, 2): landmarks observed in this frame, undistorted pixels.
    ``track_ids`` / ``tracks_uv_px``: every active feature track (landmarks and not yet mapped), raw pixels.
    ``n_tracked``: features carried over from the previous frame; ``n_new``: features detected in this frame.
    """

    t_ns: int
    state: TrackingState
    obs_ids: np.ndarray
    obs_uv_px: np.ndarray
    track_ids: np.ndarray
    tracks_uv_px: np.ndarray
    n_tracked: int
    n_new: int
    new_landmarks: list[NewLandmark] = field(default_factory=list)
    updated_landmarks: list[NewLandmark] = field(default_factory=list)
    is_keyframe: bool = False
    keyframe_reason: str | None = None
    keyframe_index: int | None = None
    pose: PnpPose | None = None
    target: TargetDetection | None = None
    loop_candidates: list[LoopCandidate] = field(default_factory=list)
    prediction_used: bool = False
    ms: float = 0.0

    @property
    def observations(self) -> list[tuple[int, float, float]]:
        """``(landmark_id, u, v)`` in undistorted pixels."""
        return [(int(i), float(u), float(v)) for i, (u, v) in zip(self.obs_ids, self.obs_uv_px, strict=True)]


# the loop merge's camera path is measured in steps of at least this much (m)
PATH_STEP_M = 0.1


@dataclass
class _Landmark:
    p_world_m: np.ndarray
    descriptor: np.ndarray
    method: str
    kf_poses: list[np.ndarray]
    kf_xy: list[np.ndarray]
    last_seen_ns: int = 0


class Frontend:
    """Feature tracking, mapping and visual pose for one camera (see the module docstring)."""

    def __init__(self, camera: CameraModel, T_body_cam: np.ndarray, config: FrontendConfig | None = None,
                 target_image: np.ndarray | None = None) -> None:
        self.camera = camera
        self.T_body_cam = np.asarray(T_body_cam, dtype=float)
        self.T_cam_body = inv_T(self.T_body_cam)
        self.config = config or FrontendConfig()
        cfg = self.config
        self.extractor = FeatureExtractor(cfg.features, cfg)
        self.klt = KltTracker(cfg.klt_window_px, cfg.klt_levels, cfg.fb_max_px,
                              backward_levels=None if cfg.klt_backward_levels < 0 else cfg.klt_backward_levels)
        self.policy = KeyframePolicy(cfg)
        self.target = (TargetDetector(target_image, cfg.features, cfg.target_min_matches,
                                      n_features=cfg.target_detect_features) if target_image is not None else None)
        desc_dim = 32 if self.extractor.binary else 128
        self._desc_dtype = np.uint8 if self.extractor.binary else np.float32
        # Active tracks (parallel arrays).
        self._ids = np.zeros(0, np.int64)
        self._uv = np.zeros((0, 2), np.float32)
        self._desc = np.zeros((0, desc_dim), self._desc_dtype)
        self._birth_xy = np.zeros((0, 2))
        self._birth_pose = np.zeros((0, 4, 4))
        self._birth_has_pose = np.zeros(0, bool)
        self._prev_gray: np.ndarray | None = None
        self._prev_pred_cam: np.ndarray | None = None
        self._landmarks: dict[int, _Landmark] = {}
        self._keyframes: list[Keyframe] = []
        self._kf_count = 0
        self.forgotten_landmarks = 0
        self.loop_merged_tracks = 0
        # landmark id -> (time in ns, path length in m) of the last keyframe that saw it, the path length being the
        # camera's along its keyframes (the loop merge's age of a landmark)
        self._last_kf_seen: dict[int, tuple[int, float]] = {}
        self._path_m = 0.0
        self._path_anchor: np.ndarray | None = None
        self._next_id = 0
        self._state = TrackingState.INITIALISING
        self._had_pose = False
        self._lost_since_id = 0
        self._target_last: TargetDetection | None = None
        self._target_age = 0
        self._frames = 0
        # a keyframe's loop merge, deferred (loop_merge_deferred): (t_ns, gray, T_cam, target_poly)
        self._pending_merge: tuple[int, np.ndarray, np.ndarray, np.ndarray | None] | None = None

    # -- public ------------------------------------------------------------------------------------------
    @property
    def landmarks(self) -> dict[int, np.ndarray]:
        """Current world position of every landmark, by id."""
        return {i: lm.p_world_m for i, lm in self._landmarks.items()}

    @property
    def keyframes(self) -> list[Keyframe]:
        """Every keyframe so far (oldest first)."""
        return list(self._keyframes)

    @property
    def feature_type(self) -> str:
        """``orb`` or ``sift``: the type of the landmarks' descriptors."""
        return self.config.features

    def landmark_descriptors(self, ids: np.ndarray) -> np.ndarray:
        """The descriptor of each landmark of ``ids`` (rows in that order; an unknown id raises KeyError)."""
        rows = [self._landmarks[int(i)].descriptor for i in np.asarray(ids).tolist()]
        return np.stack(rows) if rows else self._desc[:0].copy()

    def seed_map(self, ids: np.ndarray, positions_m: np.ndarray, descriptors: np.ndarray) -> None:
        """Start from a prior map (a saved run's landmarks): each landmark keeps its id, world position (never
        refined here) and descriptor; new landmarks get ids above the map's. Before any frame only."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        pos = np.asarray(positions_m, dtype=float).reshape(-1, 3)
        desc = np.asarray(descriptors)
        if self._frames or self._landmarks:
            raise FrontendError("seed_map: the front-end has already started")
        if len(pos) != len(ids) or len(desc) != len(ids) or desc.ndim != 2 or desc.shape[1] != self._desc.shape[1]:
            raise FrontendError(f"seed_map: {len(ids)} ids need {len(ids)} positions and {self._desc.shape[1]}-long "
                                f"{self.config.features} descriptors, got {pos.shape} and {desc.shape}")
        for j, p, d in zip(ids.tolist(), pos, desc, strict=True):
            self._landmarks[j] = _Landmark(p.copy(), d.astype(self._desc_dtype), "map", [], [])
        self._next_id = int(ids.max()) + 1 if len(ids) else 0

    def set_landmark_positions(self, positions_m: dict[int, np.ndarray], keep_method: bool = False) -> int:
        """Move known landmarks to the given world positions (the back-end's optimized map), so that PnP, new
        landmarks and re-acquisition work in the back-end's map instead of the front-end's own drifting one;
        such a landmark is no longer re-triangulated here (unless ``keep_method``: a position that is only a
        better initial one). Unknown ids are ignored; returns how many moved."""
        n = 0
        for j, p in positions_m.items():
            lm = self._landmarks.get(int(j))
            if lm is None:
                continue
            lm.p_world_m = np.asarray(p, dtype=float).copy()
            if lm.method != "map" and not keep_method:
                lm.method = "optimized"
            n += 1
        return n

    def shift_landmarks_z(self, dz_m: float) -> int:
        """Move the front-end's own landmarks among the active tracks (those neither in the back-end's graph nor of
        a prior map) by ``dz_m`` in height, with the views that place them and the birth poses of the tracks not
        mapped yet: the map follows the back-end's height where its own PnP height went off (a downward camera
        over a floor cannot see a height offset of the whole map). Returns how many landmarks moved."""
        dz = float(dz_m)
        if not np.isfinite(dz) or dz == 0.0:
            return 0
        n = 0
        for j in self._ids.tolist():
            lm = self._landmarks.get(int(j))
            if lm is None or lm.method not in ("floor", "triangulated"):
                continue
            lm.p_world_m = lm.p_world_m + np.array([0.0, 0.0, dz])
            for T in lm.kf_poses:
                T[2, 3] += dz
            n += 1
        if len(self._birth_pose):
            self._birth_pose = self._birth_pose.copy()
            self._birth_pose[self._birth_has_pose, 2, 3] += dz
        return n

    @property
    def has_pending(self) -> bool:
        """True when a keyframe's deferred loop merge waits (see :meth:`finish_pending`)."""
        return self._pending_merge is not None

    def finish_pending(self) -> int:
        """Run the last keyframe's deferred loop merge (``loop_merge_deferred``) now; returns the tracks it merged.

        :meth:`track` runs it before the next frame anyway; an online caller runs it once the keyframe's pose is
        published and nothing waits, so that the keyframe's latency does not include it. The result is the same
        either way: the merge works on the keyframe's own image and pose, and its tracks go on from that image.
        """
        if self._pending_merge is None:
            return 0
        pending, self._pending_merge = self._pending_merge, None
        n = self._merge_loops(*pending)
        self.loop_merged_tracks += n
        return n

    def close(self) -> None:
        """Nothing to release here (:class:`~fgslam.frontend.process.FrontendProcess` stops its child)."""

    def drop_tracks(self) -> None:
        """Forget every active track (e.g. after a relocalisation the caller rejects)."""
        self._pending_merge = None  # its tracks would carry on from a frame the caller rejected
        self._keep(np.zeros(len(self._ids), bool))

    def relocalise_in_map(self, t_ns: int, image: np.ndarray, min_inliers: int) -> PnpPose | None:
        """Match a frame's fresh features against every landmark (descriptors), then PnP-RANSAC: the camera pose
        in the map's frame, or None (fewer than ``min_inliers`` inliers). On success the inliers become tracks
        (with their landmark ids) for the next :meth:`track` call, which should be given the same image."""
        gray = self._check_image(image)
        self._pending_merge = None  # the tracks go on from this image now, not from the last keyframe's
        self._frames += 1
        if float(gray.std()) < _BLANK_STD_DN or not self._landmarks:
            return None
        feats = self.extractor.detect(gray, 2 * self.config.max_features)
        pose = self._relocalise(feats, None)
        if pose is not None and pose.n_inliers < min_inliers:
            self.drop_tracks()
            return None
        return pose

    def track(self, t_ns: int, image: np.ndarray, T_world_body_pred: np.ndarray | None = None,
              altitude_m: float | None = None) -> FrameResult:
        """Process one image (8-bit gray or BGR of the camera's size) captured at ``t_ns``.

        ``T_world_body_pred`` is the predicted body pose (odometry), used to initialise landmarks and to
        bridge tracking losses; ``altitude_m`` the height of the body above the floor. A prediction with NaNs
        is ignored. A wrong image size or dtype raises :class:`~fgslam.errors.FrontendError`.
        """
        gray = self._check_image(image)
        T_pred_cam = self._check_prediction(T_world_body_pred)
        self.finish_pending()  # the last keyframe's deferred loop merge, on its own image, before this frame
        t0 = time.perf_counter()
        alt = float(altitude_m) if altitude_m is not None and np.isfinite(altitude_m) else None
        cfg = self.config
        self._frames += 1

        # 1. KLT from the previous frame (a blank frame loses every track).
        blank = float(gray.std()) < _BLANK_STD_DN
        n_carried = 0
        prev_gray = self._prev_gray
        if self._prev_gray is not None and len(self._ids):
            if blank:
                self._keep(np.zeros(len(self._ids), bool))
            else:
                uv, good = self.klt.track(self._prev_gray, gray, self._uv,
                                          H_prev_next=self._rotation_homography(T_pred_cam))
                self._uv = uv.astype(np.float32)
                self._keep(good)
            n_carried = len(self._ids)
        self._prev_gray = gray
        self._prev_pred_cam = T_pred_cam

        # 2. Moving target: detect it, drop its features.
        frame_feats: Features | None = None
        target_det = None
        target_poly = None
        if self.target is not None and not blank:
            target_det, target_poly = self._detect_target(prev_gray, gray)

        # 3. Visual pose from the tracked landmarks.
        pose = self._pnp_tracked()
        was_lost = self._state is TrackingState.LOST
        state = TrackingState.OK if pose is not None else TrackingState.INITIALISING
        # 4. Lost: relocalise against the whole map with fresh descriptors.
        if pose is None and self._had_pose and not blank:
            if frame_feats is None:
                frame_feats = self.extractor.detect(gray, 2 * cfg.max_features)
            frame_feats = self._mask_features(frame_feats, target_poly)
            pose = self._relocalise(frame_feats, T_pred_cam)
        if pose is not None:
            if was_lost:
                state = (TrackingState.RELOCALISED if self._pose_uses_old_map(pose)
                         else TrackingState.REINITIALISED)
            else:
                state = TrackingState.OK
            self._had_pose = True
        elif self._had_pose:
            state = TrackingState.LOST
        if state is TrackingState.LOST and self._state is not TrackingState.LOST:
            self._lost_since_id = self._next_id
        T_cam = pose.T_world_cam if pose is not None else T_pred_cam

        if target_det is not None and T_cam is not None and self.target is not None:
            plane_z = (T_cam @ self.T_cam_body)[2, 3] - alt if alt is not None else cfg.floor_z_m
            target_det = dataclasses.replace(
                target_det, pose_floor=self.target.floor_pose(target_det.H_img_target, self.camera, T_cam, plane_z))

        # 5. Re-detect below the threshold; re-acquire map landmarks by descriptor.
        n_new = 0
        if len(self._ids) < cfg.min_tracks and not blank:
            n_new = self._redetect(gray, frame_feats, target_poly, T_cam)

        # 6. Keyframe decision, landmark creation, loop candidates.
        kf_reason = self._keyframe_reason(t_ns, was_lost and pose is not None, T_cam)
        new_lms: list[NewLandmark] = []
        updated: list[NewLandmark] = []
        loops: list[LoopCandidate] = []
        kf_index = None
        if kf_reason is not None:
            if T_cam is not None:
                new_lms = self._create_landmarks(T_cam, T_pred_cam, alt)
                updated = self._refine_landmarks(T_cam)
            kf_index = self._kf_count
            self._kf_count += 1
            self._keyframes.append(Keyframe(kf_index, int(t_ns), None if T_cam is None else T_cam.copy(),
                                            self._ids.copy(), self._uv.copy(),
                                            self.camera.undistort_points(self._uv), self._desc.copy()))
            if self.config.map_window_s > 0:
                self._forget_old(int(t_ns))
            if T_cam is not None and pose is not None and cfg.loop_candidates:
                loops = self._loop_candidates(t_ns, T_cam)
            if T_cam is not None and pose is not None and cfg.loop_merge:
                if cfg.loop_merge_deferred:
                    self._pending_merge = (int(t_ns), gray, T_cam.copy(), target_poly)
                else:
                    self.loop_merged_tracks += self._merge_loops(int(t_ns), gray, T_cam, target_poly)
        self._state = state

        in_map = np.array([i in self._landmarks for i in self._ids.tolist()], bool)
        obs_ids = self._ids[in_map]
        obs_uv = self.camera.undistort_pixels(self._uv[in_map])
        return FrameResult(
            t_ns=int(t_ns), state=state, obs_ids=obs_ids, obs_uv_px=obs_uv, track_ids=self._ids.copy(),
            tracks_uv_px=self._uv.astype(float), n_tracked=n_carried, n_new=n_new, new_landmarks=new_lms,
            updated_landmarks=updated, is_keyframe=kf_reason is not None, keyframe_reason=kf_reason,
            keyframe_index=kf_index, pose=pose, target=target_det, loop_candidates=loops,
            prediction_used=pose is None and T_pred_cam is not None, ms=1e3 * (time.perf_counter() - t0))

    # -- input checks ------------------------------------------------------------------------------------
    def _forget_old(self, t_ns: int) -> None:
        """Drop keyframes older than ``map_window_s`` and landmarks no keyframe saw within it (not tracked)."""
        horizon = t_ns - int(self.config.map_window_s * NS_PER_S)
        for j in self._ids.tolist():
            lm = self._landmarks.get(j)
            if lm is not None:
                lm.last_seen_ns = t_ns
        while len(self._keyframes) > 2 and self._keyframes[0].t_ns < horizon:
            self._keyframes.pop(0)
        old = [j for j, lm in self._landmarks.items() if lm.last_seen_ns < horizon and lm.method != "map"]
        for j in old:
            del self._landmarks[j]
            self._last_kf_seen.pop(j, None)
        self.forgotten_landmarks += len(old)

    def _check_image(self, image: np.ndarray) -> np.ndarray:
        if not isinstance(image, np.ndarray):
            raise FrontendError(f"image must be a numpy array, got {type(image).__name__}")
        if image.dtype != np.uint8:
            raise FrontendError(f"image must be 8-bit (uint8), got {image.dtype}")
        if image.ndim == 3 and image.shape[2] == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        elif image.ndim != 2:
            raise FrontendError(f"image must be gray (H, W) or BGR (H, W, 3), got shape {image.shape}")
        if image.shape != (self.camera.height, self.camera.width):
            raise FrontendError(f"image is {image.shape[1]}x{image.shape[0]}, the camera is "
                                f"{self.camera.width}x{self.camera.height}")
        return np.ascontiguousarray(image)

    def _check_prediction(self, T_world_body: np.ndarray | None) -> np.ndarray | None:
        if T_world_body is None:
            return None
        T = np.asarray(T_world_body, dtype=float)
        if T.shape != (4, 4):
            raise FrontendError(f"T_world_body_pred must be 4x4, got shape {T.shape}")
        if not np.all(np.isfinite(T)):
            return None
        return T @ self.T_body_cam

    # -- track bookkeeping -------------------------------------------------------------------------------
    def _keep(self, mask: np.ndarray) -> None:
        self._ids = self._ids[mask]
        self._uv = self._uv[mask]
        self._desc = self._desc[mask]
        self._birth_xy = self._birth_xy[mask]
        self._birth_pose = self._birth_pose[mask]
        self._birth_has_pose = self._birth_has_pose[mask]

    def _add_tracks(self, ids: np.ndarray, uv: np.ndarray, desc: np.ndarray, T_cam: np.ndarray | None) -> None:
        n = len(ids)
        if n == 0:
            return
        self._ids = np.concatenate([self._ids, ids.astype(np.int64)])
        self._uv = np.concatenate([self._uv, uv.astype(np.float32)])
        self._desc = np.concatenate([self._desc, desc.astype(self._desc_dtype)])
        self._birth_xy = np.concatenate([self._birth_xy, self.camera.undistort_points(uv)])
        pose = np.broadcast_to(T_cam if T_cam is not None else np.eye(4), (n, 4, 4))
        self._birth_pose = np.concatenate([self._birth_pose, pose])
        self._birth_has_pose = np.concatenate([self._birth_has_pose, np.full(n, T_cam is not None)])

    def _map_arrays(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mask of ``ids`` that are landmarks, and their positions."""
        mask = np.array([i in self._landmarks for i in ids.tolist()], bool)
        pos = np.array([self._landmarks[i].p_world_m for i in ids[mask].tolist()]).reshape(-1, 3)
        return mask, pos

    # -- steps -------------------------------------------------------------------------------------------
    def _pnp_tracked(self) -> PnpPose | None:
        cfg = self.config
        mask, pos = self._map_arrays(self._ids)
        if mask.sum() < cfg.pnp_min_inliers:
            return None
        xy = self.camera.undistort_points(self._uv[mask])
        res = solve_pnp(pos, xy, self.camera.focal_px, cfg.pnp_reproj_px, cfg.pnp_min_inliers,
                        cfg.pnp_ransac_iterations, rng_seed=self._frames)
        if res is None:
            return None
        # Drop tracks of landmarks far off the PnP pose (bad KLT, moving objects).
        T_cam_world = inv_T(res.T_world_cam)
        p_cam = pos @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            err_px = np.linalg.norm(p_cam[:, :2] / p_cam[:, 2:3] - xy, axis=1) * self.camera.focal_px
        bad = ~(err_px < 3.0 * cfg.pnp_reproj_px) | (p_cam[:, 2] <= 0)
        keep = np.ones(len(self._ids), bool)
        keep[np.flatnonzero(mask)[bad]] = False
        self._keep(keep)
        return self._pose(res.T_world_cam, len(res.inliers), res.rms_px)

    def _pose(self, T_world_cam: np.ndarray, n_inliers: int, rms_px: float) -> PnpPose:
        return PnpPose(T_world_cam, T_world_cam @ self.T_cam_body, int(n_inliers), float(rms_px))

    def _pose_uses_old_map(self, pose: PnpPose) -> bool:
        mask, _ = self._map_arrays(self._ids)
        ids = self._ids[mask]
        return bool(len(ids)) and float(np.mean(ids < self._lost_since_id)) > 0.5

    def _mask_features(self, feats: Features, target_poly: np.ndarray | None) -> Features:
        if target_poly is None or len(feats) == 0:
            return feats
        keep = ~points_in_polygon(feats.uv_px, target_poly, self.config.target_margin_px)
        return Features(feats.uv_px[keep], feats.response[keep],
                        None if feats.descriptors is None else feats.descriptors[keep])

    def _detect_target(self, prev_gray: np.ndarray | None,
                       gray: np.ndarray) -> tuple[TargetDetection | None, np.ndarray | None]:
        assert self.target is not None
        cfg = self.config
        found = self.target.update(prev_gray, gray)
        if found is not None:
            H, n_matches, n_in, by_klt = found
            det = TargetDetection(self.target.corners(H), H, n_matches, n_in, 0, None, held=by_klt)
            self._target_age = 0
        elif self._target_last is not None and self._target_age < cfg.target_hold_frames:
            self._target_age += 1
            last = self._target_last
            det = TargetDetection(last.corners_px, last.H_img_target, 0, 0, 0, None, held=True)
        else:
            self._target_last = None
            return None, None
        inside = points_in_polygon(self._uv, det.corners_px, cfg.target_margin_px)
        removed = self._uv[inside].astype(float)
        self._keep(~inside)
        det = TargetDetection(det.corners_px, det.H_img_target, det.n_matches, det.n_inliers, int(inside.sum()),
                              None, det.held, removed)
        self._target_last = det
        return det, det.corners_px

    def _relocalise(self, feats: Features, T_pred_cam: np.ndarray | None) -> PnpPose | None:
        cfg = self.config
        if len(feats) < cfg.pnp_min_inliers or feats.descriptors is None or not self._landmarks:
            return None
        lm_ids = np.fromiter(self._landmarks.keys(), np.int64, len(self._landmarks))
        lm_desc = np.stack([self._landmarks[i].descriptor for i in lm_ids.tolist()])
        m = self.extractor.match(feats.descriptors, lm_desc, cfg.match_ratio,
                                 cfg.match_max_hamming if self.extractor.binary else None)
        if len(m) < cfg.pnp_min_inliers:
            return None
        pos = np.stack([self._landmarks[i].p_world_m for i in lm_ids[m[:, 1]].tolist()])
        xy = self.camera.undistort_points(feats.uv_px[m[:, 0]])
        res = solve_pnp(pos, xy, self.camera.focal_px, cfg.pnp_reproj_px, cfg.pnp_min_inliers,
                        4 * cfg.pnp_ransac_iterations, rng_seed=self._frames)
        if res is None:
            return None
        # The matched detections become tracks that keep their landmark ids.
        inl = m[res.inliers]
        new_ids = lm_ids[inl[:, 1]]
        keep = ~np.isin(self._ids, new_ids)
        self._keep(keep)
        self._add_tracks(new_ids, feats.uv_px[inl[:, 0]], feats.descriptors[inl[:, 0]], res.T_world_cam)
        return self._pose(res.T_world_cam, len(res.inliers), res.rms_px)

    def _rotation_homography(self, T_pred_cam: np.ndarray | None) -> np.ndarray | None:
        """``K R^T K^-1``, ``R`` the predicted camera rotation since the previous frame, when its turn about the
        optical axis exceeds ``klt_prewarp_min_deg`` (None otherwise, or without both predictions): KLT's
        pre-warp, mapping the previous image's pixels to the current one's."""
        cfg = self.config
        prev = self._prev_pred_cam
        if cfg.klt_prewarp_min_deg <= 0 or prev is None or T_pred_cam is None:
            return None
        R_prev_next = prev[:3, :3].T @ T_pred_cam[:3, :3]
        # the turn about the optical axis (a yaw turn of a downward camera): tilting changes, a few tenths of a
        # degree a frame as the drone accelerates, are left to LK. The homography is the pinhole one on raw
        # pixels: with lens distortion it is only a start, which LK refines
        angle = abs(float(np.degrees(np.arctan2(R_prev_next[1, 0], R_prev_next[0, 0]))))
        if angle < cfg.klt_prewarp_min_deg:
            return None
        K = self.camera.K
        return K @ R_prev_next.T @ np.linalg.inv(K)

    def _detection_mask(self, gray: np.ndarray, target_poly: np.ndarray | None) -> np.ndarray:
        """Where new features may be detected: away from the current tracks (``min_distance_px``) and off the
        moving target with its margin."""
        cfg = self.config
        mask = np.full(gray.shape, 255, np.uint8)
        r = int(round(cfg.min_distance_px))
        for u, v in self._uv.astype(int).tolist():
            cv2.circle(mask, (u, v), r, 0, -1)
        if target_poly is not None:
            cv2.fillConvexPoly(mask, np.round(target_poly).astype(np.int32), 0)
            poly = target_poly.mean(axis=0) + 1.0 * (target_poly - target_poly.mean(axis=0))
            cv2.polylines(mask, [np.round(poly).astype(np.int32)], True, 0, int(2 * cfg.target_margin_px))
        return mask

    def _redetect(self, gray: np.ndarray, frame_feats: Features | None, target_poly: np.ndarray | None,
                  T_cam: np.ndarray | None) -> int:
        cfg = self.config
        mask = self._detection_mask(gray, target_poly)
        budget = cfg.max_features - len(self._ids)
        if frame_feats is not None and len(frame_feats):
            ok = mask[np.clip(frame_feats.uv_px[:, 1].astype(int), 0, gray.shape[0] - 1),
                      np.clip(frame_feats.uv_px[:, 0].astype(int), 0, gray.shape[1] - 1)] > 0
            feats = self._bucket_existing(frame_feats, ok, gray.shape, budget)
        else:
            feats = self.extractor.detect(gray, budget, mask)
        if len(feats) == 0 or feats.descriptors is None:
            return 0
        ids = self._reacquire(feats, T_cam)
        fresh = ids < 0
        ids[fresh] = np.arange(self._next_id, self._next_id + int(fresh.sum()))
        self._next_id += int(fresh.sum())
        keep = ~np.isin(self._ids, ids)
        self._keep(keep)
        self._add_tracks(ids, feats.uv_px, feats.descriptors, T_cam)
        return len(ids)

    def _bucket_existing(self, feats: Features, ok: np.ndarray, shape: tuple[int, ...], budget: int) -> Features:
        """Grid-bucketed subset of already detected features (the target-detection pass's, reused)."""
        cfg = self.config
        idx = np.flatnonzero(ok)
        if budget <= 0 or len(idx) == 0:
            return Features(feats.uv_px[:0], feats.response[:0], None if feats.descriptors is None
                            else feats.descriptors[:0])
        h, w = shape[:2]
        uv = feats.uv_px[idx]
        cell = (np.minimum((uv[:, 1] * cfg.grid_rows / h).astype(int), cfg.grid_rows - 1) * cfg.grid_cols
                + np.minimum((uv[:, 0] * cfg.grid_cols / w).astype(int), cfg.grid_cols - 1))
        order = np.lexsort((-feats.response[idx], cell))
        rank = np.zeros(len(idx), int)
        sorted_cells = cell[order]
        starts = np.r_[0, np.flatnonzero(np.diff(sorted_cells)) + 1]
        for s, e in zip(starts, np.r_[starts[1:], len(order)], strict=True):
            rank[order[s:e]] = np.arange(e - s)
        chosen = idx[np.argsort(rank, kind="stable")[:budget]]
        return Features(feats.uv_px[chosen], feats.response[chosen],
                        None if feats.descriptors is None else feats.descriptors[chosen])

    def _reacquire(self, feats: Features, T_cam: np.ndarray | None, only: set[int] | None = None) -> np.ndarray:
        """Landmark id of each new detection that re-finds an untracked map landmark (of ``only``, if given),
        -1 for fresh ones."""
        cfg = self.config
        ids = np.full(len(feats), -1, np.int64)
        if T_cam is None or not self._landmarks or feats.descriptors is None:
            return ids
        tracked = set(self._ids.tolist())
        lm_ids = np.array([i for i in (self._landmarks if only is None else only) if i not in tracked
                           and i in self._landmarks], np.int64)
        if len(lm_ids) == 0:
            return ids
        pos = np.stack([self._landmarks[i].p_world_m for i in lm_ids.tolist()])
        T_cam_world = inv_T(T_cam)
        uv, front = self.camera.project(pos @ T_cam_world[:3, :3].T + T_cam_world[:3, 3])
        vis = front & self.camera.in_image(uv, -cfg.reacquire_radius_px)
        if not vis.any():
            return ids
        lm_ids, uv = lm_ids[vis], uv[vis]
        desc = np.stack([self._landmarks[i].descriptor for i in lm_ids.tolist()])
        d2 = ((feats.uv_px[:, None, :] - uv[None, :, :]) ** 2).sum(-1)
        near = d2 < cfg.reacquire_radius_px ** 2
        taken: set[int] = set()
        for qi in np.flatnonzero(near.any(axis=1)).tolist():
            cand = np.flatnonzero(near[qi])
            dist = np.array([cv2.norm(feats.descriptors[qi], desc[c], self.extractor.norm) for c in cand])
            limit = cfg.match_max_hamming if self.extractor.binary else 250.0
            best = int(np.argmin(dist))
            lid = int(lm_ids[cand[best]])
            if dist[best] <= limit and lid not in taken:
                ids[qi] = lid
                taken.add(lid)
        return ids

    def _keyframe_reason(self, t_ns: int, recovered: bool, T_cam: np.ndarray | None = None) -> str | None:
        last = self._keyframes[-1] if self._keyframes else None
        if last is None:
            return self.policy.decide(t_ns, None, 0, 0, 0.0, recovered, len(self._ids))
        kf_lm = np.array([i in self._landmarks for i in last.landmark_ids.tolist()], bool)
        common, ia, ib = np.intersect1d(last.landmark_ids, self._ids, return_indices=True)
        n_kf_tracked = int(np.isin(last.landmark_ids[kf_lm], self._ids).sum())
        if len(common):
            xy = last.xy_norm[ia]
            if self.config.kf_parallax_derotate and T_cam is not None and last.T_world_cam is not None:
                # the keyframe's rays turned into this frame's camera: a rotation moves every feature but gives
                # no baseline to triangulate from (the AR.Drone's hover wobble alone moves them ~30 px)
                R_cur_kf = T_cam[:3, :3].T @ last.T_world_cam[:3, :3]
                rays = np.column_stack([xy, np.ones(len(xy))]) @ R_cur_kf.T
                ahead = rays[:, 2] > 1e-6
                xy, ib = rays[ahead, :2] / rays[ahead, 2:3], ib[ahead]
            a = self.camera.normalized_to_pixels(xy)
            b = self.camera.undistort_pixels(self._uv[ib])
            parallax = float(np.median(np.linalg.norm(a - b, axis=1))) if len(ib) else 0.0
        else:
            parallax = 0.0
        return self.policy.decide(t_ns, last.t_ns, n_kf_tracked, int(kf_lm.sum()), parallax, recovered,
                                  len(self._ids))

    def _create_landmarks(self, T_cam: np.ndarray, T_pred_cam: np.ndarray | None,
                          altitude_m: float | None) -> list[NewLandmark]:
        """Turn the active tracks that are not landmarks yet into landmarks (triangulation or floor)."""
        cfg = self.config
        todo = np.flatnonzero(np.array([i not in self._landmarks for i in self._ids.tolist()], bool))
        if len(todo) == 0:
            return []
        xy = self.camera.undistort_points(self._uv[todo])
        out: list[NewLandmark] = []
        positions = np.full((len(todo), 3), np.nan)
        methods = np.array(["floor"] * len(todo), dtype=object)
        # Triangulate the tracks born at another pose with enough parallax.
        born = self._birth_has_pose[todo]
        if born.any():
            bp = self._birth_pose[todo]
            bxy = self._birth_xy[todo]
            rays_b = np.einsum("nij,nj->ni", bp[:, :3, :3], np.column_stack([bxy, np.ones(len(bxy))]))
            rays_c = np.column_stack([xy, np.ones(len(xy))]) @ T_cam[:3, :3].T
            cos = np.einsum("ni,ni->n", rays_b, rays_c) / (np.linalg.norm(rays_b, axis=1)
                                                          * np.linalg.norm(rays_c, axis=1))
            par = np.degrees(np.arccos(np.clip(cos, -1, 1)))
            cand = np.flatnonzero(born & (par >= cfg.min_parallax_deg))
            for k in cand.tolist():
                p = triangulate_two_view(bp[k], T_cam, bxy[k], xy[k])[0]
                if not np.all(np.isfinite(p)):
                    continue
                err = reprojection_errors(np.stack([bp[k], T_cam]), np.stack([bxy[k], xy[k]]), p)
                if np.all(err * self.camera.focal_px < cfg.max_reproj_triangulation_px):
                    positions[k] = p
                    methods[k] = "triangulated"
        # Floor plane altitude_m below the body (or config.floor_z_m) for the rest.
        rest = ~np.isfinite(positions[:, 0])
        if rest.any():
            body_z = (T_cam @ self.T_cam_body)[2, 3]
            plane_z = body_z - altitude_m if altitude_m is not None else cfg.floor_z_m
            p, ok = intersect_plane(T_cam, xy[rest], plane_z)
            idx = np.flatnonzero(rest)
            positions[idx[ok]] = p[ok]
        for k in range(len(todo)):
            if not np.all(np.isfinite(positions[k])):
                continue
            j = int(todo[k])
            lid = int(self._ids[j])
            self._landmarks[lid] = _Landmark(positions[k].copy(), self._desc[j].copy(), str(methods[k]),
                                             [], [])
            if self._birth_has_pose[j] and methods[k] == "floor":
                self._landmarks[lid].kf_poses.append(self._birth_pose[j].copy())
                self._landmarks[lid].kf_xy.append(self._birth_xy[j].copy())
            out.append(NewLandmark(lid, positions[k].copy(), str(methods[k])))
        return out

    def _refine_landmarks(self, T_cam: np.ndarray) -> list[NewLandmark]:
        """Record this keyframe's views; re-triangulate floor-initialised landmarks once the rays allow it."""
        cfg = self.config
        mask = np.array([i in self._landmarks for i in self._ids.tolist()], bool)
        ids = self._ids[mask]
        xy = self.camera.undistort_points(self._uv[mask])
        out: list[NewLandmark] = []
        for lid, x in zip(ids.tolist(), xy, strict=True):
            lm = self._landmarks[lid]
            lm.kf_poses.append(T_cam.copy())
            lm.kf_xy.append(x)
            if len(lm.kf_poses) > 8:
                del lm.kf_poses[1], lm.kf_xy[1]
            if lm.method != "floor" or len(lm.kf_poses) < 2:
                continue
            poses = np.stack(lm.kf_poses)
            obs = np.stack(lm.kf_xy)
            if ray_angle_deg(poses, obs) < cfg.min_parallax_deg:
                continue
            p = triangulate(poses, obs)
            if not np.all(np.isfinite(p)):
                continue
            err = reprojection_errors(poses, obs, p) * self.camera.focal_px
            if np.all(err < cfg.max_reproj_triangulation_px):
                lm.p_world_m = p
                lm.method = "triangulated"
                out.append(NewLandmark(lid, p.copy(), "triangulated"))
        return out

    def _merge_loops(self, t_ns: int, gray: np.ndarray, T_cam: np.ndarray, target_poly: np.ndarray | None) -> int:
        """Back over old ground: re-acquire the old landmarks in view although tracking is fine; returns how many.

        Old landmarks are those no keyframe has seen for ``loop_min_age_s`` nor over the last
        ``loop_merge_min_path_m`` of the camera's path (hovering in place, landmarks that fell out of tracking are
        not a loop: re-attaching them made every update a loop closure). When at least ``pnp_min_inliers`` of
        them project into the image from ``T_cam``, fresh features are detected away from the current tracks and
        matched to them as :meth:`_reacquire` does (projection within ``reacquire_radius_px``, descriptor);
        PnP-RANSAC on the pairs verifies them, and only a PnP pose within ``loop_merge_max_shift_m`` /
        ``loop_merge_max_turn_deg`` of ``T_cam`` is taken (a false match, or a drift beyond what a loop should
        fix, is left alone). The inliers become tracks of the old landmarks, so the back-end sees the old map
        again (a loop closure) while tracking never broke; re-acquisition otherwise runs only when tracks run short.
        """
        cfg = self.config
        # the path in steps of at least PATH_STEP_M, so that the jitter of a hover does not add up to a path
        step = float(np.linalg.norm(T_cam[:3, 3] - self._path_anchor)) if self._path_anchor is not None else 0.0
        if self._path_anchor is None or step >= PATH_STEP_M:
            self._path_m += step
            self._path_anchor = T_cam[:3, 3].copy()
        for j in self._ids.tolist():
            self._last_kf_seen[j] = (t_ns, self._path_m)
        horizon = t_ns - int(cfg.loop_min_age_s * NS_PER_S)
        path_horizon = self._path_m - cfg.loop_merge_min_path_m
        old = [j for j, (t, path) in self._last_kf_seen.items() if t < horizon and path < path_horizon]
        old = [j for j in old if j in self._landmarks]
        if len(old) < cfg.pnp_min_inliers:
            return 0
        pos = np.stack([self._landmarks[j].p_world_m for j in old])
        T_cam_world = inv_T(T_cam)
        uv, front = self.camera.project(pos @ T_cam_world[:3, :3].T + T_cam_world[:3, 3])
        if int((front & self.camera.in_image(uv)).sum()) < cfg.pnp_min_inliers:
            return 0
        feats = self.extractor.detect(gray, cfg.max_features, self._detection_mask(gray, target_poly))
        if len(feats) < cfg.pnp_min_inliers or feats.descriptors is None:
            return 0
        ids = self._reacquire(feats, T_cam, only=set(old))
        got = np.flatnonzero(ids >= 0)
        if len(got) < cfg.pnp_min_inliers:
            return 0
        p_old = np.stack([self._landmarks[int(j)].p_world_m for j in ids[got].tolist()])
        res = solve_pnp(p_old, self.camera.undistort_points(feats.uv_px[got]), self.camera.focal_px,
                        cfg.pnp_reproj_px, cfg.pnp_min_inliers, cfg.pnp_ransac_iterations, T_world_cam_guess=T_cam,
                        rng_seed=int(t_ns % 1_000_003))
        if res is None:
            return 0
        d = T_cam_world @ res.T_world_cam
        turn = float(np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))
        if np.linalg.norm(d[:3, 3]) > cfg.loop_merge_max_shift_m or turn > cfg.loop_merge_max_turn_deg:
            return 0
        keep = got[res.inliers]
        self._add_tracks(ids[keep], feats.uv_px[keep], feats.descriptors[keep], T_cam)
        for j in ids[keep].tolist():
            self._last_kf_seen[int(j)] = (t_ns, self._path_m)
        if self._keyframes:
            last = self._keyframes[-1]
            self._keyframes[-1] = dataclasses.replace(
                last, landmark_ids=self._ids.copy(), uv_px=self._uv.copy(),
                xy_norm=self.camera.undistort_points(self._uv), descriptors=self._desc.copy())
        return len(keep)

    def _loop_candidates(self, t_ns: int, T_cam: np.ndarray) -> list[LoopCandidate]:
        """Old keyframes that should be visible from ``T_cam``, verified by descriptor matches + PnP."""
        cfg = self.config
        T_cam_world = inv_T(T_cam)
        scored: list[tuple[int, Keyframe]] = []
        tracked = set(self._ids.tolist())
        for kf in self._keyframes[:-1]:
            if kf.T_world_cam is None or (t_ns - kf.t_ns) / NS_PER_S < cfg.loop_min_age_s:
                continue
            lm_ids = [i for i in kf.landmark_ids.tolist() if i in self._landmarks and i not in tracked]
            if len(lm_ids) < cfg.loop_min_visible:
                continue
            pos = np.stack([self._landmarks[i].p_world_m for i in lm_ids])
            uv, front = self.camera.project(pos @ T_cam_world[:3, :3].T + T_cam_world[:3, 3])
            n_vis = int((front & self.camera.in_image(uv)).sum())
            if n_vis >= cfg.loop_min_visible:
                scored.append((n_vis, kf))
        scored.sort(key=lambda s: -s[0])
        out: list[LoopCandidate] = []
        for _, kf in scored[: cfg.loop_max_candidates]:
            sel = np.array([i in self._landmarks and i not in tracked for i in kf.landmark_ids.tolist()], bool)
            if kf.descriptors is None or sel.sum() < cfg.pnp_min_inliers:
                continue
            old_ids = kf.landmark_ids[sel]
            m = self.extractor.match(self._desc, kf.descriptors[sel], cfg.match_ratio,
                                     cfg.match_max_hamming if self.extractor.binary else None)
            if len(m) < cfg.pnp_min_inliers:
                continue
            pos = np.stack([self._landmarks[i].p_world_m for i in old_ids[m[:, 1]].tolist()])
            xy = self.camera.undistort_points(self._uv[m[:, 0]])
            res = solve_pnp(pos, xy, self.camera.focal_px, cfg.pnp_reproj_px, cfg.pnp_min_inliers,
                            2 * cfg.pnp_ransac_iterations, rng_seed=kf.index)
            if res is None:
                continue
            inl = m[res.inliers]
            out.append(LoopCandidate(kf.index, kf.t_ns, res.T_world_cam, len(res.inliers),
                                     np.column_stack([old_ids[inl[:, 1]], self._ids[inl[:, 0]]])))
        return out
