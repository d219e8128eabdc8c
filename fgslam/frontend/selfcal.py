"""Camera self-calibration from tracked floor points at known camera poses (``fgslam calibrate --poses``).

When a checkerboard is only ever seen face-on, the focal trades against the radial coefficients and OpenCV's
solve is degenerate (docs/calibration.md). With the camera poses known (motion capture) and the scene a plane,
the focal is observable from the motion itself: a floor point's image moves with ``f / height``, so a changing
altitude (or a known rotation) fixes ``f``.

1. **Poses** (:func:`load_cityu`, :func:`load_tum_images`): image names with times, and the body poses
   ``T_world_body`` (interpolated: positions linearly, rotations by slerp) sampled at ``image time + time offset``;
   the camera pose is ``T_world_body @ T_body_cam``.
2. **Tracks** (:func:`track_points`): ``cv2.goodFeaturesToTrack`` + pyramidal KLT with a forward-backward check,
   re-detecting as tracks die; a track is one floor point.
3. **Solve** (:func:`solve_selfcal`): a GTSAM bundle adjustment. Unknowns: the calibration (``Cal3DS2`` for
   radtan ``k1 k2 p1 p2``, ``Cal3Fisheye`` for equidistant ``k1..k4``; skew held at 0), the floor points, and the
   plane height (a ``Point3`` whose z each point's z is tied to by a 1.5 mm ``BetweenFactorPoint3``); the poses are
   held by tight priors (with ``fit_mounting``, tied to their given pose times one correction ``E`` shared by all
   views, from the second stage on: the camera's rotation and lever arm in the body that the given ``T_body_cam``
   lacks). Huber pixel noise, Levenberg-Marquardt, then observations above ``OUTLIER_PX`` are dropped
   and the problem solved again. Standard deviations come from ``gtsam.Marginals`` of the calibration key.
4. A focal whose relative standard deviation exceeds ``DEGENERATE_REL_STD`` is flagged (``degenerate`` in the
   report and a warning): e.g. a constant altitude without tilt, where only ``f / (height - plane)`` is seen.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fgslam.errors import CalibrationError

log = logging.getLogger(__name__)

# camera <- body rotation of the CityU downward camera, determined on the data (docs/calibration.md): with the
# quaternion read as QUAT_CITYU, the image moves along u with body y (translation) and rotation about body x, along
# v with body x and rotation about body y: cam_x = body_y, cam_y = body_x, cam_z = -body_z. (SOURCE.md's
# [[0,-1,0],[-1,0,0],[0,0,-1]] is this turned 180 deg about the optical axis, a sign convention of rates.)
R_CAM_BODY_CITYU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# the mocap quaternion's vector part as R_world_body's (x, y, z) = (-qy, qx, -qz), also determined on the data:
# read as (qx, qy, qz) the yaw turns against the image's rotation and the translation/rotation couplings of the
# image motion are not perpendicular; this is the one of the 48 signed permutations that fits best
QUAT_CITYU = ((1, -1.0), (0, 1.0), (2, -1.0))
# initial guess for the CityU camera (SOURCE.md: the authors' scripts use a focal of ~235.5 px)
CITYU_FOCAL_PX = 235.5
# pixel noise (px) and the Huber threshold (in sigmas) of a reprojection factor
PIXEL_SIGMA_PX = 0.5
HUBER_K = 1.345
# a point's height above the plane (m, the floor's flatness)
PLANE_SIGMA_M = 0.0015
# the plane height's prior (m) when fitted: known to within centimetres (the camera-marker offset), and a bound
# that keeps a degenerate input (where only f / height is seen) from sliding the plane up to the camera
PLANE_PRIOR_SIGMA_M = 0.1
# observations whose reprojection error exceeds this after the first solve are dropped (px)
OUTLIER_PX = 2.0
# below this fraction of observations within OUTLIER_PX the model does not explain the data (flagged)
MIN_INLIER_FRACTION = 0.5
# fit_mounting: the prior on the mounting correction E (rad, m: a mount is known to a few degrees and centimetres,
# these bound it) and how tightly each view's pose is tied to its given pose times E
MOUNT_PRIOR_SIGMA_RAD = 0.1
MOUNT_PRIOR_SIGMA_M = 0.2
MOUNT_TIE_SIGMA = 1e-4
# a focal whose std / value exceeds this is not observable from the input
DEGENERATE_REL_STD = 0.01
MODELS = ("radtan", "fisheye")


# -- poses -----------------------------------------------------------------------------------------------------
@dataclass
class PoseSource:
    """Images with their times, and the body trajectory to sample camera poses from."""

    images: list[Path]
    image_t_s: np.ndarray  # (N,) s, NaN where an image has no time
    pose_t_s: np.ndarray  # (M,) s, increasing
    positions_m: np.ndarray  # (M, 3) body in world
    rotations: Any  # scipy Rotation, R_world_body, (M,)
    R_cam_body: np.ndarray
    kind: str

    def camera_poses(self, time_offset_s: float, t_body_cam_m: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
        """(N, 4, 4) T_world_cam at image time + ``time_offset_s`` (NaN outside the trajectory or without a time)."""
        from scipy.spatial.transform import Slerp

        t = self.image_t_s + time_offset_s
        ok = np.isfinite(t) & (t >= self.pose_t_s[0]) & (t <= self.pose_t_s[-1])
        T = np.full((len(t), 4, 4), np.nan)
        if not ok.any():
            return T
        p = np.column_stack([np.interp(t[ok], self.pose_t_s, self.positions_m[:, i]) for i in range(3)])
        R = Slerp(self.pose_t_s, self.rotations)(t[ok]).as_matrix()
        T_body_cam = np.eye(4)
        T_body_cam[:3, :3] = self.R_cam_body.T
        T_body_cam[:3, 3] = t_body_cam_m
        Tb = np.zeros((int(ok.sum()), 4, 4))
        Tb[:, :3, :3], Tb[:, :3, 3], Tb[:, 3, 3] = R, p, 1.0
        T[ok] = Tb @ T_body_cam
        return T


def _image_id(p: Path) -> int | None:
    m = re.search(r"(\d+)(?!.*\d)", p.stem)
    return int(m.group(1)) if m else None


def _dedupe(t_s: np.ndarray, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    keep = np.concatenate([[True], np.diff(t_s) > 0])
    return (t_s[keep], *(a[keep] for a in arrays))


def load_cityu(folder: str | Path) -> PoseSource:
    """The CityU downward recording: ``images/test<id>.png`` and ``mocap_data.mat`` (500 Hz; qw = +sqrt(1-|q|^2)).

    An image's time is the mocap time of the first sample whose ``frame`` equals its id; ids never logged get a
    time interpolated linearly in the id between the logged ones (none outside them).
    """
    import scipy.io as sio
    from scipy.spatial.transform import Rotation

    folder = Path(folder)
    mat = folder / "mocap_data.mat"
    if not mat.is_file():
        raise CalibrationError(f"{folder}: no mocap_data.mat (not a CityU folder)")
    m = sio.loadmat(str(mat), squeeze_me=True, struct_as_record=False)["mocap"]
    cols = {k: np.asarray(getattr(m, k), dtype=float).ravel() for k in
            ("time", "frame", "X", "Y", "Z", "qx", "qy", "qz")}
    valid = cols["frame"] > 0  # the first row is all zeros (no sample)
    c = {k: v[valid] for k, v in cols.items()}
    raw = np.column_stack([c["qx"], c["qy"], c["qz"]])
    qw = np.sqrt(np.clip(1.0 - (raw * raw).sum(axis=1), 0.0, None))
    q = np.column_stack([sign * raw[:, k] for k, sign in QUAT_CITYU])
    t_s, pos, quat = _dedupe(c["time"], np.column_stack([c["X"], c["Y"], c["Z"]]), np.column_stack([q, qw]))
    frame_ids, first = np.unique(c["frame"], return_index=True)
    frame_t = c["time"][first]
    img_dir = folder / "images" if (folder / "images").is_dir() else folder
    images = sorted((p for p in img_dir.glob("*.png")), key=lambda p: _image_id(p) or -1)
    ids = np.array([_image_id(p) if _image_id(p) is not None else -1 for p in images], dtype=float)
    inside = (ids >= frame_ids[0]) & (ids <= frame_ids[-1])
    img_t = np.where(inside, np.interp(ids, frame_ids, frame_t), np.nan)
    return PoseSource(images, img_t, t_s, pos, Rotation.from_quat(quat), R_CAM_BODY_CITYU.copy(), "cityu")


def _read_stamps(path: Path) -> dict[str, float]:
    """A TUM ``rgb.txt``-style list: ``timestamp image_path`` per line (``#`` comments) -> {file name: t_s}."""
    out: dict[str, float] = {}
    for line in path.read_text().splitlines():
        parts = line.replace(",", " ").split()
        if len(parts) >= 2 and not parts[0].startswith("#"):
            try:
                out[Path(parts[1]).name] = float(parts[0])
            except ValueError:
                continue
    return out


def load_tum_images(images: str | Path, tum: str | Path, stamps: str | Path | None = None,
                    R_cam_body: np.ndarray | None = None) -> PoseSource:
    """Images (a folder) with times from ``stamps`` (``t name`` lines) or from their names (seconds, or integer
    nanoseconds when above 1e12), and a TUM trajectory of the body (identity ``R_cam_body``: camera poses)."""
    from scipy.spatial.transform import Rotation

    from fgslam.frontend.calibrate import _image_files
    from fgslam.io.tum import read_tum

    files = _image_files(Path(images))
    if not files:
        raise CalibrationError(f"{images}: no images")
    table = _read_stamps(Path(stamps)) if stamps is not None else {}
    t = np.full(len(files), np.nan)
    for i, f in enumerate(files):
        if table:
            t[i] = table.get(f.name, np.nan)
        else:
            try:
                v = float(f.stem)
            except ValueError:
                raise CalibrationError(f"{f.name}: no time (pass --stamps FILE with 't name' lines)") from None
            t[i] = v / 1e9 if v > 1e12 else v
    traj = read_tum(tum)
    t_s, pos, q = _dedupe(traj.t_s, traj.positions_m, traj.quats_wxyz)
    rot = Rotation.from_quat(q[:, [1, 2, 3, 0]])
    R = np.eye(3) if R_cam_body is None else np.asarray(R_cam_body, dtype=float)
    return PoseSource(files, t, t_s, pos, rot, R, "tum")


# -- tracks ----------------------------------------------------------------------------------------------------
@dataclass
class TrackParams:
    max_corners: int = 150
    quality: float = 0.01
    min_distance_px: float = 8.0
    win_px: int = 21
    levels: int = 3
    fb_max_px: float = 0.5
    border_px: float = 4.0
    redetect_below: int = 100  # re-detect when fewer tracks are alive


def track_points(frames: Sequence[np.ndarray] | Callable[[int], np.ndarray], n: int,
                 params: TrackParams | None = None,
                 progress: Callable[[int], None] | None = None) -> list[dict[int, np.ndarray]]:
    """KLT tracks through frames 0..n-1: a list of {frame index: uv (2,) px}, every track at least 2 frames."""
    p = params or TrackParams()
    get = frames if callable(frames) else (lambda i: frames[i])
    lk = {"winSize": (p.win_px, p.win_px), "maxLevel": p.levels,
          "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)}
    done: list[dict[int, np.ndarray]] = []
    alive: list[dict[int, np.ndarray]] = []
    prev = None
    for i in range(n):
        img = get(i)
        if progress is not None:
            progress(i + 1)
        h, w = img.shape[:2]
        if prev is not None and alive:
            p0 = np.array([t[i - 1] for t in alive], dtype=np.float32).reshape(-1, 1, 2)
            p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, img, p0, None, **lk)
            pb, stb, _ = cv2.calcOpticalFlowPyrLK(img, prev, p1, None, **lk)
            fb = np.linalg.norm((pb - p0).reshape(-1, 2), axis=1)
            q = p1.reshape(-1, 2)
            inside = ((q[:, 0] >= p.border_px) & (q[:, 0] < w - 1 - p.border_px) & (q[:, 1] >= p.border_px)
                      & (q[:, 1] < h - 1 - p.border_px))
            good = (st.ravel() == 1) & (stb.ravel() == 1) & (fb < p.fb_max_px) & inside
            still = []
            for t, ok, uv in zip(alive, good, q, strict=True):
                if ok:
                    t[i] = uv.astype(float)
                    still.append(t)
                elif len(t) >= 2:
                    done.append(t)
            alive = still
        elif alive:  # no previous frame: every track ends
            done.extend(t for t in alive if len(t) >= 2)
            alive = []
        if len(alive) < p.redetect_below:
            mask = np.full((h, w), 255, np.uint8)
            for t in alive:
                cv2.circle(mask, (int(t[i][0]), int(t[i][1])), int(p.min_distance_px), 0, -1)
            c = cv2.goodFeaturesToTrack(img, p.max_corners - len(alive), p.quality, p.min_distance_px, mask=mask)
            if c is not None:
                alive.extend({i: uv.astype(float)} for uv in c.reshape(-1, 2))
        prev = img
    done.extend(t for t in alive if len(t) >= 2)
    return done


# -- solve -----------------------------------------------------------------------------------------------------
@dataclass
class SelfCalResult:
    model: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray  # radtan: k1 k2 p1 p2 k3(=0); fisheye: k1..k4
    std: dict[str, float]
    plane_z_m: float
    plane_z_std_m: float
    rms_px: float
    rms_all_px: float
    views: int
    points: int
    observations: int
    outliers: int
    iterations: int
    initial_error: float
    final_error: float
    points_m: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 3)))
    cal: Any = field(repr=False, default=None)  # the gtsam calibration
    # fit_mounting: the correction E of every view's T_world_cam (the fitted one is T_world_cam @ E) and the std of
    # its tangent vector (rotation rad, translation m, in the camera frame); identity and NaN without
    cam_correction: np.ndarray = field(default_factory=lambda: np.eye(4))
    cam_correction_std: np.ndarray = field(default_factory=lambda: np.full(6, np.nan))

    def distortion_names(self) -> list[str]:
        from fgslam.frontend.calibrate import camera_parameter_names

        return camera_parameter_names(self.model)

    def parameters(self) -> dict[str, Any]:
        from fgslam.frontend.calibrate import camera_parameters

        return camera_parameters(self.model, self.K, self.dist)

    @property
    def degenerate(self) -> bool:
        f = 0.5 * (self.K[0, 0] + self.K[1, 1])
        s = max(self.std.get("fx_px", np.inf), self.std.get("fy_px", np.inf))
        return not (np.isfinite(s) and s / max(abs(f), 1e-9) <= DEGENERATE_REL_STD)


def _cal_names(model: str) -> list[str]:
    tail = ["k1", "k2", "k3", "k4"] if model == "fisheye" else ["k1", "k2", "p1", "p2"]
    return ["fx_px", "fy_px", "skew_px", "cx_px", "cy_px", *tail]


def _make_cal(model: str, v: Sequence[float]) -> Any:
    import gtsam

    return (gtsam.Cal3Fisheye if model == "fisheye" else gtsam.Cal3DS2)(*[float(x) for x in v])


def _cal_vector(model: str, cal: Any) -> np.ndarray:
    if model == "fisheye":  # Cal3Fisheye.vector() of the python wheel returns the 5 pinhole values only
        return np.array([cal.fx(), cal.fy(), cal.skew(), cal.px(), cal.py(), cal.k1(), cal.k2(), cal.k3(), cal.k4()])
    return np.asarray(cal.vector(), dtype=float)


def _project(model: str, cal: Any, T_world_cam: np.ndarray, p_world_m: np.ndarray) -> np.ndarray | None:
    import gtsam

    pose = gtsam.Pose3(T_world_cam)
    cam = (gtsam.PinholeCameraCal3Fisheye if model == "fisheye" else gtsam.PinholeCameraCal3DS2)(pose, cal)
    try:
        return np.asarray(cam.project(p_world_m), dtype=float)
    except RuntimeError:  # behind the camera
        return None


def _ray_on_plane(model: str, cal: Any, T_world_cam: np.ndarray, uv_px: np.ndarray,
                  plane_z_m: float) -> np.ndarray | None:
    try:
        xy = np.asarray(cal.calibrate(np.asarray(uv_px, dtype=float)), dtype=float)
    except RuntimeError:  # the inverse distortion did not converge (far outside the model's range)
        return None
    d = T_world_cam[:3, :3] @ np.array([xy[0], xy[1], 1.0])
    o = T_world_cam[:3, 3]
    if abs(d[2]) < 1e-9:
        return None
    s = (plane_z_m - o[2]) / d[2]
    return o + s * d if s > 0 else None


def _log_stage(stage: int, model: str, cal: Any, plane_z_m: float, err_px: np.ndarray) -> None:
    e = err_px[np.isfinite(err_px)]
    log.info("stage %d: %d obs, rms %.3f px, median %.3f px, cal %s, plane %.4f m", stage, len(err_px),
             float(np.sqrt(np.mean(e ** 2))) if len(e) else np.nan, float(np.median(e)) if len(e) else np.nan,
             np.round(_cal_vector(model, cal), 4).tolist(), plane_z_m)


def _mount_tie(C: Any, this: Any, values: Any, H: list[np.ndarray] | None) -> np.ndarray:
    """Residual of a view's pose ``X`` against its given pose ``C`` times the shared correction ``E``:
    ``Logmap((C E)^-1 X)``, with its Jacobians in ``E`` and ``X``."""
    import gtsam

    E, X = values.atPose3(this.keys()[0]), values.atPose3(this.keys()[1])
    Hc1, Hc2 = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
    A = C.compose(E, Hc1, Hc2)
    Hb1, Hb2 = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
    d = A.between(X, Hb1, Hb2)
    Hl = np.zeros((6, 6), order="F")
    r = gtsam.Pose3.Logmap(d, Hl)
    if H is not None:
        H[0] = Hl @ Hb1 @ Hc2
        H[1] = Hl @ Hb2
    return np.asarray(r)


def solve_selfcal(tracks: Sequence[dict[int, np.ndarray]], T_world_cam: np.ndarray, size: tuple[int, int],
                  model: str = "radtan", focal_px: float | None = None, centre_px: tuple[float, float] | None = None,
                  dist0: Sequence[float] | None = None, plane_z_m: float = 0.0, fit_plane: bool = True,
                  max_iterations: int = 100, centre_radius_frac: float = 0.4,
                  fit_mounting: bool = False) -> SelfCalResult:
    """Bundle-adjust the calibration, the floor points and (``fit_plane``) the plane height at fixed poses.

    ``tracks``: {view index: uv px} per floor point; ``T_world_cam``: (N, 4, 4) per view (NaN: no pose, unused).
    Stage 1 solves from the observations within ``centre_radius_frac`` of the half-diagonal with the distortion
    held at ``dist0``; stage 2 frees it over all observations (and, with ``fit_mounting``, solves for one
    correction ``E`` of every view's pose, ``T_world_cam @ E``); stage 3 drops those above ``OUTLIER_PX``. A plane
    height fitted together with ``E`` trades with its translation along the optical axis on level views: hold the
    plane (``fit_plane=False``) where its height is known.
    """
    import functools

    import gtsam
    from gtsam.symbol_shorthand import K as Kk
    from gtsam.symbol_shorthand import L, M, P, X

    if model not in MODELS:
        raise CalibrationError(f"--model: unknown model {model!r} (known: {', '.join(MODELS)})")
    w, h = size
    f0 = float(focal_px) if focal_px is not None else 0.5 * w / np.tan(np.radians(45.0))
    c0 = centre_px if centre_px is not None else ((w - 1) / 2.0, (h - 1) / 2.0)
    d0 = list(dist0) if dist0 is not None else [0.0] * 4
    cal0 = _make_cal(model, [f0, f0, 0.0, c0[0], c0[1], *d0])
    has_pose = np.isfinite(T_world_cam).all(axis=(1, 2))

    # keep each track's observations at views with a pose, initialise its point on the plane (mean of the rays)
    obs: list[tuple[int, int, np.ndarray]] = []  # (point, view, uv)
    points0: list[np.ndarray] = []
    for tr in tracks:
        vis = [(v, uv) for v, uv in tr.items() if has_pose[v]]
        if len(vis) < 2:
            continue
        hits = [x for x in (_ray_on_plane(model, cal0, T_world_cam[v], uv, plane_z_m) for v, uv in vis)
                if x is not None]
        if not hits:
            continue
        j = len(points0)
        points0.append(np.median(np.array(hits), axis=0))
        obs.extend((j, v, uv) for v, uv in vis)
    if not obs:
        raise CalibrationError("no point track is seen at two views with a pose")

    def build(use: np.ndarray, cal_init: Any, points_init: dict[int, np.ndarray], plane_init: float,
              hold_distortion: bool, mount_init: np.ndarray | None = None) -> tuple[Any, Any, list[int]]:
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        pix = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K),
                                             gtsam.noiseModel.Isotropic.Sigma(2, PIXEL_SIGMA_PX))
        factor_cls = gtsam.GeneralSFMFactor2Cal3Fisheye if model == "fisheye" else gtsam.GeneralSFMFactor2Cal3DS2
        views_used = sorted({v for (j, v, _), u in zip(obs, use, strict=True) if u})
        pose_noise = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
        if mount_init is not None:
            E0 = gtsam.Pose3(mount_init)
            values.insert(M(0), E0)
            graph.add(gtsam.PriorFactorPose3(M(0), gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(np.array(
                [MOUNT_PRIOR_SIGMA_RAD] * 3 + [MOUNT_PRIOR_SIGMA_M] * 3))))
            tie = gtsam.noiseModel.Isotropic.Sigma(6, MOUNT_TIE_SIGMA)
        for v in views_used:
            pose = gtsam.Pose3(T_world_cam[v])
            if mount_init is None:
                values.insert(X(v), pose)
                graph.add(gtsam.PriorFactorPose3(X(v), pose, pose_noise))
            else:
                values.insert(X(v), pose.compose(E0))
                graph.add(gtsam.CustomFactor(tie, [M(0), X(v)], functools.partial(_mount_tie, pose)))
        pts_used = sorted({j for (j, _, _), u in zip(obs, use, strict=True) if u})
        for (j, v, uv), u in zip(obs, use, strict=True):
            if u:
                graph.add(factor_cls(np.asarray(uv, dtype=float), pix, X(v), L(j), Kk(0)))
        # the plane: a Point3 whose z each point shares (x, y free), its own z free (within a prior) or held
        plane_sigmas = np.array([1.0, 1.0, PLANE_PRIOR_SIGMA_M if fit_plane else 1e-6])
        values.insert(P(0), gtsam.Point3(0.0, 0.0, plane_init))
        graph.add(gtsam.PriorFactorPoint3(P(0), gtsam.Point3(0.0, 0.0, plane_z_m),
                                          gtsam.noiseModel.Diagonal.Sigmas(plane_sigmas)))
        on_plane = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e4, 1e4, PLANE_SIGMA_M]))
        for j in pts_used:
            values.insert(L(j), gtsam.Point3(*points_init[j]))
            graph.add(gtsam.BetweenFactorPoint3(P(0), L(j), gtsam.Point3(0.0, 0.0, 0.0), on_plane))
        # skew held at 0; the rest of the calibration is free (a weak prior keeps it well posed) or, in the
        # first stage, the distortion held
        weak = np.array([1e3, 1e3, 1e-6, 1e3, 1e3, *([1e-6] * 4 if hold_distortion else [10.0] * 4)])
        values.insert(Kk(0), cal_init)
        graph.add((gtsam.PriorFactorCal3Fisheye if model == "fisheye" else gtsam.PriorFactorCal3DS2)(
            Kk(0), cal_init, gtsam.noiseModel.Diagonal.Sigmas(weak)))
        return graph, values, pts_used

    def optimize(graph: Any, values: Any) -> tuple[Any, int, float, float]:
        prm = gtsam.LevenbergMarquardtParams()
        prm.setMaxIterations(max_iterations)
        prm.setRelativeErrorTol(1e-7)
        prm.setAbsoluteErrorTol(1e-9)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, prm)
        e0 = graph.error(values)
        res = opt.optimize()
        return res, opt.iterations(), e0, graph.error(res)

    def get_cal(res: Any) -> Any:
        return res.atCal3Fisheye(Kk(0)) if model == "fisheye" else res.atCal3DS2(Kk(0))

    def residuals(res: Any, cal: Any, points: dict[int, np.ndarray]) -> np.ndarray:
        e = np.full(len(obs), np.inf)
        for i, (j, v, uv) in enumerate(obs):
            q = _project(model, cal, T_world_cam[v] @ mount, points[j])
            if q is not None:
                e[i] = float(np.linalg.norm(q - uv))
        return e

    def reinit(cal: Any, plane: float, keep: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
        """Points solved so far, the others on the plane through their rays (median) with ``cal``."""
        out = dict(keep)
        for j in range(len(points0)):
            if j not in out:
                hits = [x for x in (_ray_on_plane(model, cal, T_world_cam[v] @ mount, uv, plane)
                                    for v, uv in obs_of[j]) if x is not None]
                out[j] = np.median(np.array(hits), axis=0) if hits else points0[j]
        return out

    def enough(use: np.ndarray) -> np.ndarray:
        """``use`` less the observations of points left with fewer than two."""
        counts = np.bincount([j for (j, _, _), u in zip(obs, use, strict=True) if u], minlength=len(points0))
        return use & np.array([counts[j] >= 2 for j, _, _ in obs])

    obs_of: list[list[tuple[int, np.ndarray]]] = [[] for _ in points0]
    for j, v, uv in obs:
        obs_of[j].append((v, uv))
    # stage 1: the observations near the centre (little distortion) with the distortion held: focal, centre,
    # plane and points from a well-posed start
    uv_all = np.array([uv for _, _, uv in obs])
    r_px = np.linalg.norm(uv_all - np.asarray(c0), axis=1)
    use = enough(r_px <= centre_radius_frac * 0.5 * np.hypot(w, h))
    iterations, e0 = 0, float("nan")
    cal, plane, pts = cal0, plane_z_m, {j: points0[j] for j in range(len(points0))}
    mount = np.eye(4)  # the views' pose correction E (fit_mounting), identity until stage 2 solves it
    if use.sum() >= 50:
        graph, values, used_pts = build(use, cal, pts, plane, hold_distortion=True)
        res, it, e0, _ = optimize(graph, values)
        iterations += it
        cal, plane = get_cal(res), float(res.atPoint3(P(0))[2])
        pts = reinit(cal, plane, {j: res.atPoint3(L(j)) for j in used_pts})
        _log_stage(1, model, cal, plane, residuals(res, cal, pts)[use])
    # stage 2: everything, the distortion free; stage 3: without the observations above OUTLIER_PX
    use = np.ones(len(obs), dtype=bool)
    for stage in (2, 3):
        if stage == 3:
            use = enough(residuals(res, cal, pts) <= OUTLIER_PX)
            if use.sum() < 10:
                raise CalibrationError(f"only {int(use.sum())} observations fit within {OUTLIER_PX} px after the "
                                       "first solve (a degenerate input, wrong poses or a wrong time offset)")
        graph, values, used_pts = build(use, cal, pts, plane, hold_distortion=False,
                                        mount_init=mount if fit_mounting else None)
        res, it, e_start, e1 = optimize(graph, values)
        e0 = e_start if not np.isfinite(e0) else e0
        iterations += it
        cal, plane = get_cal(res), float(res.atPoint3(P(0))[2])
        if fit_mounting:
            mount = res.atPose3(M(0)).matrix()
        pts = reinit(cal, plane, {j: res.atPoint3(L(j)) for j in used_pts})
        _log_stage(stage, model, cal, plane, residuals(res, cal, pts)[use])
    err = residuals(res, cal, pts)
    pts_used = used_pts

    cal = res.atCal3Fisheye(Kk(0)) if model == "fisheye" else res.atCal3DS2(Kk(0))
    vec = _cal_vector(model, cal)
    names = _cal_names(model)
    try:
        marg = gtsam.Marginals(graph, res)
        cov = marg.marginalCovariance(Kk(0))
        sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        plane_sd = float(np.sqrt(max(marg.marginalCovariance(P(0))[2, 2], 0.0)))
        mount_sd = (np.sqrt(np.clip(np.diag(marg.marginalCovariance(M(0))), 0.0, None)) if fit_mounting
                    else np.full(6, np.nan))
    except RuntimeError as exc:  # an indeterminate system: nothing is observable with confidence
        log.warning("marginals failed (%s): the calibration is not determined", exc)
        sd = np.full(9, np.inf)
        plane_sd = float("inf")
        mount_sd = np.full(6, np.inf)
    std = {n: float(s) for n, s in zip(names, sd, strict=True) if n != "skew_px"}
    K = np.array([[vec[0], vec[2], vec[3]], [0.0, vec[1], vec[4]], [0.0, 0.0, 1.0]])
    dist = vec[5:9] if model == "fisheye" else np.append(vec[5:9], 0.0)
    used_e = err[use & np.isfinite(err)]  # (a used observation whose point left the view's front projects to none)
    finite = err[np.isfinite(err)]
    pts_arr = np.array([res.atPoint3(L(j)) for j in pts_used])
    return SelfCalResult(model, w, h, K, dist, std, float(res.atPoint3(P(0))[2]), plane_sd,
                         float(np.sqrt(np.mean(used_e ** 2))), float(np.sqrt(np.mean(finite ** 2))),
                         len({v for (_, v, _), u in zip(obs, use, strict=True) if u}), len(pts_used),
                         int(use.sum()), int(len(obs) - use.sum()), iterations, float(e0), float(e1), pts_arr, cal,
                         mount, mount_sd)


@contextlib.contextmanager
def _stdout_to_stderr() -> Iterator[None]:
    """GTSAM's C++ prints a CheiralityException per point behind a camera to stdout: keep it off ``--json``."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


# -- the whole command -------------------------------------------------------------------------------------------
def select_tracks(tracks: list[dict[int, np.ndarray]], keep_view: np.ndarray, min_len: int, max_tracks: int,
                  seed: int = 0) -> list[dict[int, np.ndarray]]:
    """Tracks restricted to the kept views, at least ``min_len`` long; at most ``max_tracks`` (random, seeded)."""
    out = []
    for t in tracks:
        s = {v: uv for v, uv in t.items() if keep_view[v]}
        if len(s) >= min_len:
            out.append(s)
    if len(out) > max_tracks:
        rng = np.random.default_rng(seed)
        idx = np.sort(rng.choice(len(out), max_tracks, replace=False))
        out = [out[i] for i in idx]
    return out


def _mounting_report(R_cam_body: np.ndarray, r: SelfCalResult, fitted: bool) -> dict[str, Any]:
    """The camera's mounting the calibration used: ``T_body_cam`` (the given one, times the fitted correction with
    ``fit_mounting``), its lever arm in the body and the correction's rotation, with standard deviations."""
    from scipy.spatial.transform import Rotation

    T0 = np.eye(4)
    T0[:3, :3] = np.asarray(R_cam_body, dtype=float).T
    T = T0 @ r.cam_correction
    out: dict[str, Any] = {"fitted": bool(fitted), "T_body_cam": T.tolist(), "lever_arm_m": T[:3, 3].tolist()}
    if fitted:
        sd = r.cam_correction_std
        out["correction_rotation_deg"] = Rotation.from_matrix(r.cam_correction[:3, :3]).as_rotvec(degrees=True).tolist()
        out["correction_rotation_std_deg"] = np.degrees(sd[:3]).tolist()
        # (the tangent's translation is along the corrected camera's axes: rotated into the body, correlations left out)
        A = T0[:3, :3] @ r.cam_correction[:3, :3]
        out["lever_arm_std_m"] = np.sqrt(np.diag(A @ np.diag(sd[3:] ** 2) @ A.T)).tolist()
    return out


def to_calibration(r: SelfCalResult) -> Any:
    """The checkerboard path's :class:`~fgslam.frontend.calibrate.Calibration` (for its camera_info writer)."""
    from fgslam.frontend.calibrate import Calibration

    return Calibration(r.model, r.width, r.height, r.K, np.asarray(r.dist, dtype=float), r.rms_px, [], [], [],
                       r.std)


def undistorted_image(r: SelfCalResult, gray: np.ndarray, uv_px: np.ndarray) -> np.ndarray:
    """BGR: the raw image with the tracked points drawn, beside it undistorted (same K)."""
    raw = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    if r.model == "fisheye":
        und = cv2.fisheye.undistortImage(raw, r.K, r.dist, Knew=r.K)
    else:
        und = cv2.undistort(raw, r.K, r.dist)
    for u, v in uv_px:
        cv2.circle(raw, (int(round(u)), int(round(v))), 2, (0, 255, 0), -1)
    for img, text in ((raw, "raw"), (und, f"undistorted ({r.model})")):
        cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 255, 255), 1, cv2.LINE_AA)
    return np.hstack([raw, und])


def load_poses(source: str | Path, poses: str | Path, stamps: str | Path | None = None,
               R_cam_body: np.ndarray | None = None) -> PoseSource:
    """A CityU folder (``mocap_data.mat``; ``source`` may be the same folder or its images) or a TUM file."""
    p = Path(poses)
    if p.is_dir():
        ps = load_cityu(p)
        src = Path(source)
        if src.is_dir() and src.resolve() not in (p.resolve(), (p / "images").resolve()):
            raise CalibrationError(f"{source}: with a CityU --poses folder the images are its own ({p / 'images'})")
        if R_cam_body is not None:
            ps.R_cam_body = np.asarray(R_cam_body, dtype=float)
        return ps
    if not p.is_file():
        raise CalibrationError(f"{poses}: no such file or folder")
    return load_tum_images(source, p, stamps, R_cam_body)


def run_selfcal(source: str | Path, poses: str | Path, out: str | Path, model: str = "radtan", every: int = 3,
                min_track: int = 5, max_tracks: int = 3000, time_offset_s: float = 0.0, plane_z_m: float = 0.0,
                fit_plane: bool = True, focal_px: float | None = None, stamps: str | Path | None = None,
                R_cam_body: np.ndarray | None = None, camera_name: str = "camera",
                max_frames: int | None = None, progress: Callable[[int], None] | None = None,
                fit_mounting: bool = False) -> dict[str, Any]:
    """Track, pair with poses, solve; write ``camera_info.yaml``, ``report.json``, ``undistorted.png``; the report."""
    import time

    from fgslam.frontend.calibrate import _to_gray, write_camera_info

    if every < 1 or min_track < 2:
        raise CalibrationError("--every must be at least 1 and --min-track at least 2")
    ps = load_poses(source, poses, stamps, R_cam_body)
    n = len(ps.images) if max_frames is None else min(max_frames, len(ps.images))
    if n == 0:
        raise CalibrationError(f"{source}: no images")
    first = cv2.imread(str(ps.images[0]), cv2.IMREAD_UNCHANGED)
    if first is None:
        raise CalibrationError(f"{ps.images[0]}: unreadable image")
    h, w = first.shape[:2]
    t0 = time.perf_counter()

    def frame(i: int) -> np.ndarray:
        img = cv2.imread(str(ps.images[i]), cv2.IMREAD_UNCHANGED)
        if img is None or img.shape[:2] != (h, w):
            return np.zeros((h, w), np.uint8)  # an unreadable frame ends every track
        return _to_gray(img)

    tracks = track_points(frame, n, progress=progress)
    t_track = time.perf_counter() - t0
    T = ps.camera_poses(time_offset_s)[:n]
    keep = np.zeros(n, dtype=bool)
    keep[::every] = True
    keep &= np.isfinite(T).all(axis=(1, 2))
    sel = select_tracks(tracks, keep, min_track, max_tracks)
    if not sel:
        raise CalibrationError(f"no track of at least {min_track} kept frames (every {every}) with a pose")
    f0 = focal_px if focal_px is not None else (CITYU_FOCAL_PX if ps.kind == "cityu" else None)
    with _stdout_to_stderr():
        r = solve_selfcal(sel, T, (w, h), model, focal_px=f0, plane_z_m=plane_z_m, fit_plane=fit_plane,
                          fit_mounting=fit_mounting)
    t_solve = time.perf_counter() - t0 - t_track
    heights = (T[keep] @ r.cam_correction)[:, 2, 3] - r.plane_z_m
    tilt_deg = np.degrees(np.arccos(np.clip(-T[keep][:, 2, 2], -1.0, 1.0)))
    warnings = []
    if r.degenerate:
        warnings.append(f"the focal is not observable from this input (fx std {r.std.get('fx_px', np.inf):.3g} px "
                        f"> {100 * DEGENERATE_REL_STD:g} % of {r.K[0, 0]:.1f} px): vary the altitude or tilt")
    inlier_fraction = r.observations / max(r.observations + r.outliers, 1)
    if inlier_fraction < MIN_INLIER_FRACTION:
        warnings.append(f"only {100 * inlier_fraction:.0f} % of the observations fit within {OUTLIER_PX} px: the "
                        "poses, their time offset or the camera-body transform do not match the images; the "
                        "standard deviations describe the inliers only and the result is not to be trusted")
    out_dir = Path(out)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        write_camera_info(to_calibration(r), out_dir / "camera_info.yaml", camera_name)
        # the undistorted view: the kept frame with the most tracked points
        counts = np.zeros(n, int)
        for t in sel:
            for v in t:
                counts[v] += 1
        show = int(np.argmax(counts))
        uv = np.array([t[show] for t in sel if show in t])
        cv2.imwrite(str(out_dir / "undistorted.png"), undistorted_image(r, frame(show), uv))
    except OSError as exc:
        raise CalibrationError(f"{out_dir}: cannot write ({exc.strerror or exc})") from exc
    report: dict[str, Any] = {
        "source": str(source), "poses": str(poses), "input": ps.kind, "method": "bundle adjustment at known poses",
        "model": model, "distortion_model": "equidistant" if model == "fisheye" else "plumb_bob",
        "image_width": w, "image_height": h, "every": every, "min_track": min_track, "time_offset_s": time_offset_s,
        "R_cam_body": ps.R_cam_body.tolist(), "fit_plane": fit_plane,
        "frames": {"read": n, "with_pose": int(np.isfinite(T).all(axis=(1, 2)).sum()), "kept": int(keep.sum()),
                   "used": r.views},
        "tracks": {"found": len(tracks), "used": len(sel), "points_solved": r.points},
        "observations": {"used": r.observations, "rejected_outliers": r.outliers, "outlier_px": OUTLIER_PX},
        "rms_px": r.rms_px, "rms_all_px": r.rms_all_px,
        "parameters": r.parameters(), "std": r.std,
        "plane_z_m": r.plane_z_m, "plane_z_std_m": r.plane_z_std_m,
        "height_above_plane_m": {"min": float(heights.min()), "max": float(heights.max())},
        "tilt_deg": {"median": float(np.median(tilt_deg)), "max": float(tilt_deg.max())},
        "mounting": _mounting_report(ps.R_cam_body, r, fit_mounting),
        "degenerate": r.degenerate, "inlier_fraction": inlier_fraction,
        "reliable": bool(not r.degenerate and inlier_fraction >= MIN_INLIER_FRACTION), "warnings": warnings,
        "solver": {"iterations": r.iterations, "initial_error": r.initial_error, "final_error": r.final_error,
                   "pixel_sigma_px": PIXEL_SIGMA_PX, "huber_k": HUBER_K, "plane_sigma_m": PLANE_SIGMA_M,
                   "track_s": round(t_track, 2), "solve_s": round(t_solve, 2)},
        "rms_definition": "sqrt(mean squared reprojection error) over the inlier observations, px",
        "files": {"camera_info": "camera_info.yaml", "report": "report.json", "undistorted": "undistorted.png"},
    }
    (out_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    for msg in warnings:
        log.warning(msg)
    return report


__all__ = ["MODELS", "R_CAM_BODY_CITYU", "PoseSource", "SelfCalResult", "TrackParams", "load_cityu", "load_poses",
           "load_tum_images", "run_selfcal", "select_tracks", "solve_selfcal", "track_points"]
