"""The 2016 ucl_drone visual odometry, re-implemented faithfully (the thesis's 4.4-4.5; the ``vo`` method).

One iteration, per camera frame (as the ucl_drone ``mapping`` node did it):

1. detect features (ORB by default; SIFT, the thesis's choice, as an option) and describe them;
2. match them with the keypoints of the **reference keyframe**, whose 3-D points were obtained by the
   *workspace transformation* (4.5.3): each keypoint's ray intersected with the flat floor ``z = 0``, the
   camera placed by the keyframe's pose (x, y, yaw from vision, altitude and roll/pitch from navdata);
3. PnP-RANSAC with P3P minimal sets and a 2 px reprojection threshold, then a refinement on the inliers:
   EPnP as the thesis did (4.4.5; ``refine="epnp"``) or, by default, x, y, z and yaw by least squares with
   roll and pitch held at the navdata's (the 2016 ``pose_estimation`` took roll and pitch from navdata
   anyway): on a flat floor seen from 1 m, EPnP and 6-DoF PnP confuse a tilt with a shift;
   tracking is lost with fewer than ``min_matches`` matches, fewer than ``min_inliers`` inliers or an
   inlier share below ``min_inlier_ratio`` (ucl_drone: > 7 matches, >= 7 inliers and >= 1/7 of matches);
4. the camera pose gives the visual body pose ``T_world_body``, published at the image's timestamp;
5. when the reference keyframe no longer explains the frame well (inliers below ``kf_min_inliers`` or
   below ``kf_min_overlap`` of the keyframe's points, or tracking lost), optionally search older keyframes
   near the current pose (the thesis's "SLAM" variant, ``keyframe_search``) and switch to the best one;
   otherwise build a new keyframe from the current frame, which becomes the reference.

While tracking is lost the pose used to build a keyframe is the last visual pose moved by the navdata
increments since (what ucl_drone's ``pose_estimation`` would hold); nothing is published for those frames.

:class:`Vo2016` is the algorithm object (``process(m)``, no I/O); :func:`run_vo2016` replays a log through
it and :func:`visual_poses` returns the ``(t_ns, T_world_body, n_inliers)`` list the ``replace``
baseline consumes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np

from fgslam.errors import ConfigError, FgslamError
from fgslam.geometry import inv_T, make_T, rot_from_euler, wrap_angle
from fgslam.types import CameraFrame, CameraIntrinsics, Measurement, Navdata, Sensor

FEATURES = ("orb", "sift")
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 20, 0.01)
REFINEMENTS = ("epnp", "lm", "attitude", "none")
ALTITUDE_SOURCES = ("navdata", "visual")


@dataclass(frozen=True)
class Vo2016Config:
    """Settings of the 2016 visual odometry (the ``vo`` section of :class:`fgslam.config.Config`).

    Features: ``features`` (``orb`` or ``sift``), at most ``max_features`` per image; matches pass Lowe's
    ``match_ratio`` test. PnP: RANSAC with P3P samples, ``pnp_reproj_px`` threshold, ``pnp_iterations``,
    ``pnp_confidence``; ``refine`` on the inliers: ``epnp`` (the thesis; on a flat floor seen from 1 m it is
    the least accurate, see ``benchmarks/vo2016.py``), ``lm`` (6-DoF Levenberg-Marquardt),
    ``attitude`` (x, y, z, yaw by least squares with roll and pitch held at the navdata's, which the 2016
    ``pose_estimation`` used for its output anyway) or ``none``. ``subpixel_window_px`` > 0 refines ORB corners to
    sub-pixel (``cv2.cornerSubPix``; SIFT is sub-pixel already). A pose whose height differs from the navdata
    altitude by more than ``gate_altitude_m`` or whose tilt differs from the navdata's by more than
    ``gate_tilt_deg`` is rejected as a wrong PnP solution (0 disables either gate). Tracking is lost below
    ``min_matches`` / ``min_inliers`` / ``min_inlier_ratio``. A new keyframe is made when inliers drop below
    ``kf_min_inliers`` or below ``kf_min_overlap`` x the reference keyframe's points. ``keyframe_search`` looks for
    an older keyframe within ``search_radius_m`` (floor distance between footprint centres) first, trying at most
    ``search_max_candidates``. ``keyframe_altitude``: the height used to project a new keyframe on the floor,
    ``navdata`` (the navdata altitude) or ``visual`` (the PnP height, as ucl_drone's ``mixed_pose`` did).
    """

    # detector and descriptor (orb or sift): ORB, fast; SIFT was the thesis's (4.2.2)
    features: str = "orb"
    # features per image at most (initial value)
    max_features: int = 1000
    # FAST threshold of the ORB detector (8-bit grey levels; initial value, as the front-end's)
    fast_threshold: int = 12
    # Lowe's ratio test of the matches: Lowe's 0.8
    match_ratio: float = 0.8
    # PnP-RANSAC inlier threshold: ucl_drone's 2 px
    pnp_reproj_px: float = 2.0
    # RANSAC iterations at most (initial value)
    pnp_iterations: int = 3000
    # RANSAC confidence (initial value)
    pnp_confidence: float = 0.999
    # refinement on the inliers (epnp, lm, attitude, none): attitude, on a floor EPnP and 6-DoF mix tilt and shift
    refine: str = "attitude"
    # cv2.cornerSubPix half-window for ORB corners (px; 0 = off; initial value)
    subpixel_window_px: int = 3
    # reject a pose whose height is further than this from the navdata altitude (0 = off): a wrong PnP solution
    gate_altitude_m: float = 0.5
    # reject a pose whose tilt is further than this from the navdata's (deg; 0 = off), for the same reason
    gate_tilt_deg: float = 5.0
    # tracking is lost with fewer matches: ucl_drone's "more than 7"
    min_matches: int = 8
    # ... or fewer inliers: ucl_drone's 7
    min_inliers: int = 7
    # ... or a lower inlier share of the matches: ucl_drone's 1/7
    min_inlier_ratio: float = 1.0 / 7.0
    # a new keyframe below this many inliers (initial value)
    kf_min_inliers: int = 80
    # ... or below this share of the reference keyframe's points (initial value)
    kf_min_overlap: float = 0.35
    # look for an older keyframe near the pose first (the thesis's "SLAM" variant): off, the thesis's plain VO
    keyframe_search: bool = False
    # floor distance between footprint centres within which an older keyframe is tried (initial value)
    search_radius_m: float = 0.5
    # older keyframes tried at most (initial value)
    search_max_candidates: int = 3
    # height that projects a new keyframe on the floor (navdata or visual): navdata, as the thesis's 4.5.3
    keyframe_altitude: str = "navdata"
    # a PnP translation longer than this is rejected as a failed solve: far beyond any indoor flight
    max_translation_m: float = 100.0

    def __post_init__(self) -> None:
        if self.features not in FEATURES:
            raise ConfigError(f"vo.features: must be one of {', '.join(FEATURES)}, got {self.features!r}")
        if self.refine not in REFINEMENTS:
            raise ConfigError(f"vo.refine: must be one of {', '.join(REFINEMENTS)}, got {self.refine!r}")
        if self.keyframe_altitude not in ALTITUDE_SOURCES:
            raise ConfigError(f"vo.keyframe_altitude: must be one of {', '.join(ALTITUDE_SOURCES)}, "
                              f"got {self.keyframe_altitude!r}")
        if self.max_features < 10:
            raise ConfigError(f"vo.max_features: must be >= 10, got {self.max_features}")
        if not 0.0 < self.match_ratio <= 1.0:
            raise ConfigError(f"vo.match_ratio: must be in (0, 1], got {self.match_ratio}")
        if not self.pnp_reproj_px > 0:
            raise ConfigError(f"vo.pnp_reproj_px: must be positive, got {self.pnp_reproj_px}")
        if self.min_inliers < 4 or self.min_matches < 4:
            raise ConfigError("vo.min_inliers and vo.min_matches must be >= 4 (P3P needs 4 points)")
        if not 0.0 <= self.kf_min_overlap <= 1.0 or not 0.0 <= self.min_inlier_ratio <= 1.0:
            raise ConfigError("vo.kf_min_overlap and vo.min_inlier_ratio must be in [0, 1]")


class VisualPose(NamedTuple):
    """One published visual pose: image stamp, ``T_world_body`` (4x4), number of PnP inliers."""

    t_ns: int
    T_world_body: np.ndarray
    n_inliers: int


class FrameStats(NamedTuple):
    """What happened on one frame (``keyframe_id`` is the reference after the frame; -1 before any)."""

    t_ns: int
    n_features: int
    n_matches: int
    n_inliers: int
    tracked: bool
    new_keyframe: bool
    switched_keyframe: bool
    keyframe_id: int
    ms: float


@dataclass
class Keyframe:
    """A reference view: keypoints (px), descriptors, their floor points in the world, the pose it was made at."""

    id: int
    t_ns: int
    T_world_body: np.ndarray
    keypoints_px: np.ndarray
    descriptors: np.ndarray
    points_world_m: np.ndarray
    centre_m: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def __len__(self) -> int:
        return len(self.points_world_m)


class _Attitude(NamedTuple):
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    altitude_m: float


def project_to_floor(pixels: np.ndarray, camera: CameraIntrinsics, T_world_cam: np.ndarray,
                     floor_z_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The workspace transformation (thesis 4.5.3): pixels -> the points where their rays meet ``z = floor_z_m``.

    ``pixels`` (N, 2) are raw (distorted) pixel coordinates; returns ``(points_world (N, 3), valid (N,))``,
    valid where the ray goes down towards the floor in front of the camera.
    """
    px = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
    if len(px) == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=bool)
    norm = cv2.undistortPoints(px, camera.K, camera.dist).reshape(-1, 2)
    rays_cam = np.column_stack([norm, np.ones(len(norm))])
    rays_world = rays_cam @ T_world_cam[:3, :3].T
    c = T_world_cam[:3, 3]
    dz = rays_world[:, 2]
    valid = dz < -1e-6
    s = np.where(valid, (floor_z_m - c[2]) / np.where(valid, dz, -1.0), 0.0)
    valid &= s > 0
    return c + s[:, None] * rays_world, valid


class Vo2016:
    """The 2016 visual odometry against a reference keyframe projected on the flat floor.

    Feed every measurement in time order to :meth:`process`; navdata samples update the attitude,
    altitude and the dead-reckoned pose, camera frames return a :class:`VisualPose` or ``None`` (tracking
    lost, or no navdata yet). :attr:`frames` and :attr:`keyframes` keep what happened.
    """

    def __init__(self, camera: CameraIntrinsics, T_body_cam: np.ndarray, config: Vo2016Config | None = None) -> None:
        self.camera = camera
        self.T_body_cam = np.asarray(T_body_cam, dtype=float)
        self.T_cam_body = inv_T(self.T_body_cam)
        self.config = config or Vo2016Config()
        c = self.config
        if c.features == "orb":
            self._detector = cv2.ORB_create(nfeatures=c.max_features, fastThreshold=c.fast_threshold)
            self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        else:
            self._detector = cv2.SIFT_create(nfeatures=c.max_features)
            self._matcher = cv2.BFMatcher(cv2.NORM_L2)
        self.keyframes: list[Keyframe] = []
        self.frames: list[FrameStats] = []
        self._ref: Keyframe | None = None
        self._nav: Navdata | None = None
        self._nav_t_ns: int | None = None
        # dead-reckoned x, y, yaw: last visual pose + navdata increments since
        self._dr_xy_m = np.zeros(2)
        self._dr_yaw_rad = 0.0
        self._have_dr = False

    # -- the main step --------------------------------------------------------------------------------
    def process(self, m: Measurement) -> VisualPose | None:
        """Consume one measurement; a camera frame may give a visual pose."""
        if m.sensor is Sensor.NAVDATA:
            self._on_navdata(m.t_ns, m.data)  # type: ignore[arg-type]
            return None
        if m.sensor is Sensor.CAMERA:
            frame: CameraFrame = m.data  # type: ignore[assignment]
            if frame.image is None:
                raise FgslamError(f"camera frame at {m.t_ns} ns has no image (load images when replaying)")
            return self.process_image(m.t_ns, frame.image)
        return None

    def process_image(self, t_ns: int, image: np.ndarray) -> VisualPose | None:
        """One iteration of the mapping node on an image taken at ``t_ns``."""
        t0 = time.perf_counter()
        if self._nav is None:
            return None
        att = self._attitude()
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        # 1. features
        kps, desc = self._detector.detectAndCompute(gray, None)
        kp_px = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
        w = self.config.subpixel_window_px
        if w > 0 and self.config.features == "orb" and len(kp_px):
            kp_px = cv2.cornerSubPix(gray, kp_px.astype(np.float32).reshape(-1, 1, 2), (w, w), (-1, -1),
                                     _SUBPIX_CRITERIA).reshape(-1, 2).astype(np.float64)
        n_feat = len(kp_px)
        if desc is None:
            desc = np.zeros((0, 32), np.uint8)
        # first frame: the first keyframe, made at the navdata pose (x = y = 0)
        if self._ref is None:
            T0 = self._body_pose(0.0, 0.0, att.yaw_rad, att, z_m=None)
            kf = self._make_keyframe(t_ns, T0, kp_px, desc)
            self._set_visual(T0)
            ms = (time.perf_counter() - t0) * 1e3
            self.frames.append(FrameStats(t_ns, n_feat, len(kf), len(kf), True, True, False, kf.id, ms))
            return VisualPose(t_ns, T0, len(kf))
        # 2-3. match with the reference keyframe, PnP-RANSAC (P3P, 2 px) then refinement on the inliers
        result = self._localise(self._ref, kp_px, desc, att)
        n_matches, n_inliers = result[1], result[2]
        T_world_body = result[0]
        tracked = T_world_body is not None
        # 5. keyframe switching / creation
        new_kf = switched = False
        need_kf = (not tracked or n_inliers < self.config.kf_min_inliers
                   or n_inliers < self.config.kf_min_overlap * len(self._ref))
        if need_kf:
            found = None
            if self.config.keyframe_search:
                found = self._search_keyframes(kp_px, desc, T_world_body, n_inliers)
            if found is not None:
                self._ref, T_world_body, n_inliers = found
                tracked = switched = True
            else:
                if tracked:
                    _, _, yaw = _euler(T_world_body)
                    T_kf = self._body_pose(T_world_body[0, 3], T_world_body[1, 3], yaw, att,
                                           z_m=T_world_body[2, 3])
                else:
                    T_kf = self._body_pose(self._dr_xy_m[0], self._dr_xy_m[1], self._dr_yaw_rad, att, z_m=None)
                if len(kp_px) >= self.config.min_matches:
                    self._make_keyframe(t_ns, T_kf, kp_px, desc)
                    new_kf = True
        out = None
        if tracked:
            # 4. publish the visual pose
            self._set_visual(T_world_body)
            out = VisualPose(t_ns, T_world_body, int(n_inliers))
        ms = (time.perf_counter() - t0) * 1e3
        self.frames.append(FrameStats(t_ns, n_feat, int(n_matches), int(n_inliers), tracked, new_kf, switched,
                                      self._ref.id, ms))
        return out

    # -- pieces ----------------------------------------------------------------------------------------
    def _on_navdata(self, t_ns: int, nav: Navdata) -> None:
        if self._nav is not None and self._nav_t_ns is not None and self._have_dr:
            dt = (t_ns - self._nav_t_ns) / 1e9
            c, s = math.cos(self._dr_yaw_rad), math.sin(self._dr_yaw_rad)
            self._dr_xy_m += dt * np.array([c * nav.vx_mps - s * nav.vy_mps, s * nav.vx_mps + c * nav.vy_mps])
            self._dr_yaw_rad = float(wrap_angle(self._dr_yaw_rad + (nav.yaw_rad - self._nav.yaw_rad)))
        self._nav = nav
        self._nav_t_ns = t_ns

    def _attitude(self) -> _Attitude:
        n = self._nav
        assert n is not None
        return _Attitude(n.roll_rad, n.pitch_rad, n.yaw_rad, n.altitude_m)

    def _set_visual(self, T_world_body: np.ndarray) -> None:
        self._dr_xy_m = T_world_body[:2, 3].copy()
        self._dr_yaw_rad = float(_euler(T_world_body)[2])
        self._have_dr = True

    def _body_pose(self, x_m: float, y_m: float, yaw_rad: float, att: _Attitude, z_m: float | None) -> np.ndarray:
        """Pose for building a keyframe: x, y, yaw given; roll, pitch from navdata; z as configured."""
        R = rot_from_euler(att.roll_rad, att.pitch_rad, yaw_rad)
        if z_m is None or self.config.keyframe_altitude == "navdata":
            z_m = att.altitude_m
        return make_T(R, [x_m, y_m, z_m])

    def _make_keyframe(self, t_ns: int, T_world_body: np.ndarray, kp_px: np.ndarray, desc: np.ndarray) -> Keyframe:
        pts, valid = project_to_floor(kp_px, self.camera, T_world_body @ self.T_body_cam)
        kf = Keyframe(len(self.keyframes), t_ns, T_world_body, kp_px[valid], desc[valid], pts[valid])
        kf.centre_m = kf.points_world_m[:, :2].mean(axis=0) if len(kf) else T_world_body[:2, 3].copy()
        self.keyframes.append(kf)
        self._ref = kf
        return kf

    def _match(self, kf: Keyframe, desc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Indices (frame, keyframe) of the matches that pass the ratio test."""
        if len(desc) < 2 or len(kf) < 2:
            return np.zeros(0, int), np.zeros(0, int)
        pairs = self._matcher.knnMatch(desc, kf.descriptors, k=2)
        q, t = [], []
        ratio = self.config.match_ratio
        for p in pairs:
            if len(p) == 2 and p[0].distance < ratio * p[1].distance:
                q.append(p[0].queryIdx)
                t.append(p[0].trainIdx)
        return np.asarray(q, int), np.asarray(t, int)

    def _localise(self, kf: Keyframe, kp_px: np.ndarray, desc: np.ndarray,
                  att: _Attitude) -> tuple[np.ndarray | None, int, int]:
        """(``T_world_body`` or None, matches, inliers) of the frame against keyframe ``kf``."""
        c = self.config
        qi, ti = self._match(kf, desc)
        n_matches = len(qi)
        if n_matches < c.min_matches:
            return None, n_matches, 0
        obj = kf.points_world_m[ti].astype(np.float64)
        img = kp_px[qi].astype(np.float64)
        K, dist = self.camera.K, self.camera.dist
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj, img, K, dist, iterationsCount=c.pnp_iterations, reprojectionError=c.pnp_reproj_px,
            confidence=c.pnp_confidence, flags=cv2.SOLVEPNP_P3P)
        if not ok or inliers is None:
            return None, n_matches, 0
        inl = inliers.reshape(-1)
        n_inl = len(inl)
        if n_inl < c.min_inliers or n_inl < c.min_inlier_ratio * n_matches:
            return None, n_matches, n_inl
        if c.refine == "epnp" and n_inl >= 6:
            ok2, r2, t2 = cv2.solvePnP(obj[inl], img[inl], K, dist, flags=cv2.SOLVEPNP_EPNP)
            if ok2 and np.all(np.isfinite(t2)):
                rvec, tvec = r2, t2
        elif c.refine in ("lm", "attitude"):
            rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, dist, rvec, tvec)
        if not np.all(np.isfinite(tvec)) or float(np.linalg.norm(tvec)) > c.max_translation_m:
            return None, n_matches, n_inl
        R_cam_world, _ = cv2.Rodrigues(rvec)
        T_world_body = inv_T(make_T(R_cam_world, tvec.reshape(3))) @ self.T_cam_body
        if c.refine == "attitude":
            T_world_body = self._refine_with_attitude(T_world_body, obj[inl], img[inl], att)
        if not self._passes_gates(T_world_body, att):
            return None, n_matches, n_inl
        return T_world_body, n_matches, n_inl

    def _refine_with_attitude(self, T_world_body: np.ndarray, obj: np.ndarray, img: np.ndarray,
                              att: _Attitude) -> np.ndarray:
        """Least-squares x, y, z, yaw with roll and pitch held at the navdata's (4-DoF PnP on the inliers)."""
        from scipy.optimize import least_squares

        norm = cv2.undistortPoints(img.reshape(-1, 1, 2), self.camera.K, self.camera.dist).reshape(-1, 2)
        f = self.camera.fx
        R_bc, t_bc = self.T_body_cam[:3, :3], self.T_body_cam[:3, 3]

        def residuals(x: np.ndarray) -> np.ndarray:
            R_wb = rot_from_euler(att.roll_rad, att.pitch_rad, x[3])
            R_wc = R_wb @ R_bc
            c_w = x[:3] + R_wb @ t_bc
            p_c = (obj - c_w) @ R_wc
            return (f * (p_c[:, :2] / p_c[:, 2:3] - norm)).reshape(-1)

        x0 = np.array([*T_world_body[:3, 3], _euler(T_world_body)[2]])
        sol = least_squares(residuals, x0, method="lm", x_scale=np.array([0.01, 0.01, 0.01, 0.01]))
        x = sol.x if sol.success and np.all(np.isfinite(sol.x)) else x0
        return make_T(rot_from_euler(att.roll_rad, att.pitch_rad, x[3]), x[:3])

    def _passes_gates(self, T_world_body: np.ndarray, att: _Attitude) -> bool:
        """Reject PnP solutions far from the navdata's altitude or tilt (wrong minima of planar PnP)."""
        c = self.config
        if c.gate_altitude_m > 0 and abs(T_world_body[2, 3] - att.altitude_m) > c.gate_altitude_m:
            return False
        if c.gate_tilt_deg > 0:
            # world up seen in the body frame: the third row of R_world_body (yaw does not change it)
            up_vis = T_world_body[2, :3]
            up_nav = rot_from_euler(att.roll_rad, att.pitch_rad, 0.0)[2, :]
            angle_deg = math.degrees(math.acos(float(np.clip(up_vis @ up_nav, -1.0, 1.0))))
            if angle_deg > c.gate_tilt_deg:
                return False
        return True

    def _search_keyframes(self, kp_px: np.ndarray, desc: np.ndarray, T_world_body: np.ndarray | None,
                          n_inliers: int) -> tuple[Keyframe, np.ndarray, int] | None:
        """The thesis's search among older keyframes near the current footprint; the best one that suffices."""
        c = self.config
        ref = self._ref
        assert ref is not None
        T_est = T_world_body if T_world_body is not None else make_T(
            rot_from_euler(0.0, 0.0, self._dr_yaw_rad), [*self._dr_xy_m, self._attitude().altitude_m])
        pts, valid = project_to_floor(np.array([[self.camera.cx, self.camera.cy]]), self.camera,
                                      T_est @ self.T_body_cam)
        centre = pts[0, :2] if valid[0] else T_est[:2, 3]
        cands = sorted((kf for kf in self.keyframes if kf is not ref
                        and np.linalg.norm(kf.centre_m - centre) < c.search_radius_m),
                       key=lambda kf: float(np.linalg.norm(kf.centre_m - centre)))[: c.search_max_candidates]
        best: tuple[Keyframe, np.ndarray, int] | None = None
        for kf in cands:
            T, _, n = self._localise(kf, kp_px, desc, self._attitude())
            if T is None or n < c.kf_min_inliers or n < c.kf_min_overlap * len(kf):
                continue
            if n > n_inliers and (best is None or n > best[2]):
                best = (kf, T, n)
        return best

    def stats(self) -> dict[str, Any]:
        """Counts and timing of the frames processed so far."""
        ms = np.array([f.ms for f in self.frames]) if self.frames else np.zeros(0)
        tracked = [f for f in self.frames if f.tracked]
        return {
            "frames": len(self.frames),
            "visual_poses": len(tracked),
            "tracking_lost_frames": len(self.frames) - len(tracked),
            "keyframes": len(self.keyframes),
            "keyframe_switches": sum(f.switched_keyframe for f in self.frames),
            "inliers_mean": float(np.mean([f.n_inliers for f in tracked])) if tracked else 0.0,
            "ms_per_frame_p50": float(np.percentile(ms, 50)) if len(ms) else None,
            "ms_per_frame_p95": float(np.percentile(ms, 95)) if len(ms) else None,
            "ms_per_frame_mean": float(ms.mean()) if len(ms) else None,
        }


def _euler(T: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of ``T``'s rotation, ZYX."""
    R = T[:3, :3]
    yaw = math.atan2(R[1, 0], R[0, 0])
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    roll = math.atan2(R[2, 1], R[2, 2])
    return roll, pitch, yaw


@dataclass
class VoRun:
    """Result of replaying a log through :class:`Vo2016`."""

    poses: list[VisualPose]
    frames: list[FrameStats]
    keyframes: list[Keyframe]
    stats: dict[str, Any]
    wall_s: float


def run_vo2016(log: str | Path | Any, config: Vo2016Config | None = None,
               measurements: Iterable[Measurement] | None = None) -> VoRun:
    """Replay a log (path or :class:`~fgslam.io.logformat.LogReader`) through the 2016 visual odometry."""
    from fgslam.io.logformat import LogReader

    reader = log if isinstance(log, LogReader) else LogReader(log)
    if reader.meta.camera is None or Sensor.CAMERA not in reader.streams:
        raise FgslamError(f"{reader.path}: the vo method needs a camera stream")
    if Sensor.NAVDATA not in reader.streams:
        raise FgslamError(f"{reader.path}: the vo method needs navdata (altitude and attitude)")
    vo = Vo2016(reader.meta.camera, reader.meta.T_body_cam, config)
    poses: list[VisualPose] = []
    t0 = time.perf_counter()
    stream = measurements if measurements is not None else reader.stream((Sensor.NAVDATA, Sensor.CAMERA))
    for m in stream:
        out = vo.process(m)
        if out is not None:
            poses.append(out)
    wall = time.perf_counter() - t0
    return VoRun(poses, vo.frames, vo.keyframes, vo.stats(), wall)


def visual_poses(log: str | Path | Any, config: Vo2016Config | None = None) -> list[VisualPose]:
    """The visual poses ``(t_ns, T_world_body, n_inliers)`` of a log, for the ``replace`` baseline to consume."""
    return run_vo2016(log, config).poses


__all__ = ["FrameStats", "Keyframe", "VisualPose", "Vo2016", "Vo2016Config", "VoRun", "project_to_floor",
           "run_vo2016", "visual_poses"]
