"""Monocular structure from motion on an image sequence with a calibrated camera, and a GTSAM bundle adjustment.

``incremental_sfm(images, camera) -> SfmResult``: the front-end's parts on a general scene (no floor, no height,
no odometry): KLT tracks with a forward-backward check (:class:`~fgslam.frontend.tracking.KltTracker`), a two-view
start from the essential matrix (``cv2.findEssentialMat`` / ``recoverPose``) between the first frame and the first
one with enough parallax, every other frame registered by PnP (:func:`~fgslam.frontend.multiview.solve_pnp`),
tracks triangulated once their rays span ``min_ray_deg``, and Levenberg-Marquardt bundle adjustments over all
poses and points (``GenericProjectionFactorCal3_S2`` on undistorted pixels, Huber). The scale is the first
baseline's (1); compare with Sim(3) alignment. It is the peer of COLMAP's incremental mapper for
``benchmarks/colmap_peer.py`` (issue 22), not the online front-end.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from fgslam.errors import FrontendError
from fgslam.frontend.camera import CameraModel
from fgslam.frontend.multiview import ray_angle_deg, reprojection_errors, solve_pnp, triangulate
from fgslam.frontend.tracking import KltTracker
from fgslam.geometry import inv_T


@dataclass
class SfmResult:
    """Camera poses ``T_world_cam`` (None where a frame was not registered), points, and the adjustment's figures."""

    T_world_cam: list[np.ndarray | None]
    points_m: dict[int, np.ndarray]
    observations: int
    rms_px_before: float
    rms_px_after: float
    init_pair: tuple[int, int]
    stats: dict[str, float] = field(default_factory=dict)
    # every KLT track: id -> {frame index: normalized coordinates} (the points' ids are track ids)
    tracks: dict[int, dict[int, np.ndarray]] = field(default_factory=dict)

    @property
    def registered(self) -> int:
        return sum(T is not None for T in self.T_world_cam)


def _tracks(images: Sequence[np.ndarray], camera: CameraModel, max_corners: int, min_tracks: int
            ) -> dict[int, dict[int, np.ndarray]]:
    """KLT tracks over the sequence: track id -> {frame index: normalized coordinates}."""
    klt = KltTracker(window_px=21, levels=3, fb_max_px=0.5)
    tracks: dict[int, dict[int, np.ndarray]] = {}
    ids = np.zeros(0, np.int64)
    uv = np.zeros((0, 2), np.float32)
    next_id = 0
    prev = None
    for k, img in enumerate(images):
        gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if prev is not None and len(uv):
            new_uv, ok = klt.track(prev, gray, uv)
            ids, uv = ids[ok], new_uv[ok]
        if len(uv) < min_tracks:
            mask = np.full(gray.shape, 255, np.uint8)
            for x, y in uv:
                cv2.circle(mask, (int(x), int(y)), 10, 0, -1)
            pts = cv2.goodFeaturesToTrack(gray, max_corners - len(uv), 0.01, 10, mask=mask)
            if pts is not None:
                pts = pts.reshape(-1, 2).astype(np.float32)
                ids = np.concatenate([ids, np.arange(next_id, next_id + len(pts))])
                uv = np.vstack([uv, pts])
                next_id += len(pts)
        xy = camera.undistort_points(uv) if len(uv) else np.zeros((0, 2))
        for i, p in zip(ids, xy, strict=True):
            tracks.setdefault(int(i), {})[k] = p
        prev = gray
    return tracks


def incremental_sfm(images: Sequence[np.ndarray], camera: CameraModel, *, max_corners: int = 1000,
                    min_tracks: int = 600, init_parallax_px: float = 40.0, min_ray_deg: float = 2.0,
                    reproj_px: float = 2.0, ba_every: int = 10) -> SfmResult:
    """Register every image of ``images`` (gray or BGR, in order) and adjust; see the module doc."""
    n = len(images)
    if n < 3:
        raise FrontendError(f"structure from motion needs at least 3 images, got {n}")
    f = camera.focal_px
    tracks = _tracks(images, camera, max_corners, min_tracks)

    def common(a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        tid = np.array([t for t, obs in tracks.items() if a in obs and b in obs], dtype=np.int64)
        if not len(tid):
            return tid, np.zeros((0, 2)), np.zeros((0, 2))
        return tid, np.array([tracks[t][a] for t in tid]), np.array([tracks[t][b] for t in tid])

    # two-view start: the first frame and the first one with enough (median) parallax
    init = None
    for b in range(1, n):
        tid, x0, x1 = common(0, b)
        if len(tid) < 50:
            break
        if np.median(np.linalg.norm(x1 - x0, axis=1)) * f >= init_parallax_px:
            init = (0, b, tid, x0, x1)
            break
    if init is None:
        raise FrontendError("no frame pair with enough parallax and common tracks to start from")
    a, b, tid, x0, x1 = init
    E, inl = cv2.findEssentialMat(x0, x1, np.eye(3), cv2.RANSAC, 0.999, 1.0 / f)
    if E is None:
        raise FrontendError("no essential matrix between the first two views")
    _, R, t, inl2 = cv2.recoverPose(E[:3], x0, x1, np.eye(3), mask=inl)
    T_b = np.eye(4)
    T_b[:3, :3], T_b[:3, 3] = R, t.reshape(3)  # T_cam_b_from_world (world = first camera)
    poses: list[np.ndarray | None] = [None] * n
    poses[a], poses[b] = np.eye(4), inv_T(T_b)
    points: dict[int, np.ndarray] = {}

    def add_points(k: int) -> None:
        """Triangulate the tracks seen in registered frames whose rays span min_ray_deg (oldest and frame k)."""
        for t_id, obs in tracks.items():
            if t_id in points or k not in obs:
                continue
            views = [j for j in obs if poses[j] is not None]
            if len(views) < 2:
                continue
            j0 = min(views)
            Ts = np.array([poses[j0], poses[k]])
            xy = np.array([obs[j0], obs[k]])
            if ray_angle_deg(Ts, xy) < min_ray_deg:
                continue
            p = triangulate(Ts, xy)
            if not np.all(np.isfinite(p)):
                continue
            Tv = np.array([poses[j] for j in views])
            err = reprojection_errors(Tv, np.array([obs[j] for j in views]), p) * f
            if np.all(err < reproj_px):
                points[t_id] = p

    add_points(b)
    order = [k for k in range(n) if poses[k] is None]
    rms_before = float("nan")
    last_ba = 0
    for k in order:
        ids = np.array([t for t in points if k in tracks[t]], dtype=np.int64)
        if len(ids) < 12:
            continue
        res = solve_pnp(np.array([points[t] for t in ids]), np.array([tracks[t][k] for t in ids]), f,
                        reproj_px=reproj_px, min_inliers=12)
        if res is None:
            continue
        poses[k] = res.T_world_cam
        add_points(k)
        if sum(p is not None for p in poses) - last_ba >= ba_every:
            last_ba = sum(p is not None for p in poses)
            _bundle_adjust(poses, points, tracks, camera, (a, b))
    rms_before, rms_after = _bundle_adjust(poses, points, tracks, camera, (a, b))
    n_obs = sum(1 for t in points for j in tracks[t] if poses[j] is not None)
    return SfmResult(poses, points, n_obs, rms_before, rms_after, (a, b),
                     {"tracks": float(len(tracks)), "points": float(len(points))}, tracks)


def _bundle_adjust(poses: list[np.ndarray | None], points: dict[int, np.ndarray],
                   tracks: dict[int, dict[int, np.ndarray]], camera: CameraModel, gauge: tuple[int, int]
                   ) -> tuple[float, float]:
    """LM over every registered pose and point, in place; the gauge: the first pose fixed, the second's position
    (the unit baseline) held. Returns the reprojection RMS (px) before and after."""
    import gtsam as g
    i = camera.intrinsics
    K = g.Cal3_S2(i.fx, i.fy, 0.0, i.cx, i.cy)
    noise = g.noiseModel.Robust.Create(g.noiseModel.mEstimator.Huber.Create(1.345),
                                       g.noiseModel.Isotropic.Sigma(2, 1.0))
    graph = g.NonlinearFactorGraph()
    values = g.Values()
    X, L = g.symbol_shorthand.X, g.symbol_shorthand.L
    for k, T in enumerate(poses):
        if T is not None:
            values.insert(X(k), g.Pose3(T))
    a, b = gauge
    graph.add(g.PriorFactorPose3(X(a), g.Pose3(poses[a]), g.noiseModel.Isotropic.Sigma(6, 1e-6)))
    graph.add(g.PriorFactorPose3(X(b), g.Pose3(poses[b]),
                                 g.noiseModel.Diagonal.Sigmas(np.array([10.0] * 3 + [1e-6] * 3))))
    for t_id, p in points.items():
        obs = [(j, xy) for j, xy in tracks[t_id].items() if poses[j] is not None]
        if len(obs) < 2:
            continue
        values.insert(L(t_id), g.Point3(*p))
        for j, xy in obs:
            uv = camera.normalized_to_pixels(xy.reshape(1, 2)).reshape(2)
            graph.add(g.GenericProjectionFactorCal3_S2(uv, noise, X(j), L(t_id), K))
    n = graph.size()

    def rms(vals: object) -> float:
        e = [graph.at(m).unwhitenedError(vals) for m in range(2, n)]
        return float(np.sqrt(np.mean([float(v @ v) for v in e]))) if e else float("nan")

    before = rms(values)
    params = g.LevenbergMarquardtParams()
    params.setMaxIterations(30)
    out = g.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    for k in range(len(poses)):
        if poses[k] is not None:
            poses[k] = out.atPose3(X(k)).matrix()
    for t_id in list(points):
        if out.exists(L(t_id)):
            points[t_id] = np.asarray(out.atPoint3(L(t_id)))
    return before, rms(out)


__all__ = ["SfmResult", "incremental_sfm"]
