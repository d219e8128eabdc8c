"""Multi-view geometry of the front-end: triangulation, ray-plane initialisation, PnP-RANSAC (pure maths).

Poses are ``T_world_cam`` 4x4 (camera OpenCV frame to world); observations are normalized image coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fgslam.geometry import inv_T


def triangulate(T_world_cams: list[np.ndarray] | np.ndarray, xy_norm: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of one point seen in K views: poses (K, 4, 4), normalized coords (K, 2).

    Returns the world point (3,); NaNs if the system is degenerate.
    """
    A = []
    for T, (x, y) in zip(T_world_cams, np.asarray(xy_norm, dtype=float).reshape(-1, 2), strict=True):
        P = inv_T(np.asarray(T))[:3, :]
        A.append(x * P[2] - P[0])
        A.append(y * P[2] - P[1])
    if len(A) < 4:
        return np.full(3, np.nan)
    _, s, vt = np.linalg.svd(np.asarray(A))
    X = vt[-1]
    if abs(X[3]) < 1e-12:
        return np.full(3, np.nan)
    return X[:3] / X[3]


def triangulate_two_view(T_world_cam1: np.ndarray, T_world_cam2: np.ndarray, xy1: np.ndarray,
                         xy2: np.ndarray) -> np.ndarray:
    """Batched two-view triangulation (``cv2.triangulatePoints``) of N points: returns (N, 3) world points."""
    P1 = inv_T(T_world_cam1)[:3, :]
    P2 = inv_T(T_world_cam2)[:3, :]
    X = cv2.triangulatePoints(P1, P2, np.asarray(xy1, float).reshape(-1, 2).T, np.asarray(xy2, float).reshape(-1, 2).T)
    with np.errstate(divide="ignore", invalid="ignore"):
        return (X[:3] / X[3]).T


def ray_angle_deg(T_world_cams: np.ndarray, xy_norm: np.ndarray) -> float:
    """Largest angle (deg) between the world rays of one point seen in several views (the parallax)."""
    xy = np.asarray(xy_norm, dtype=float).reshape(-1, 2)
    rays_cam = np.column_stack([xy, np.ones(len(xy))])
    rays = np.einsum("nij,nj->ni", np.asarray(T_world_cams)[:, :3, :3], rays_cam)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    cos = np.clip(rays @ rays.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos.min())))


def reprojection_errors(T_world_cams: np.ndarray, xy_norm: np.ndarray, p_world_m: np.ndarray) -> np.ndarray:
    """Normalized reprojection error of one world point in each of K views (inf behind a camera)."""
    out = []
    for T, xy in zip(T_world_cams, np.asarray(xy_norm, dtype=float).reshape(-1, 2), strict=True):
        p = inv_T(np.asarray(T)) @ np.append(p_world_m, 1.0)
        out.append(np.inf if p[2] <= 1e-3 else float(np.linalg.norm(p[:2] / p[2] - xy)))
    return np.asarray(out)


def intersect_plane(T_world_cam: np.ndarray, xy_norm: np.ndarray, plane_z_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Rays of normalized points (N, 2) from a camera, intersected with the horizontal plane ``z = plane_z_m``.

    Returns (N, 3) world points and a mask of rays that meet the plane in front of the camera.
    """
    xy = np.asarray(xy_norm, dtype=float).reshape(-1, 2)
    d = np.column_stack([xy, np.ones(len(xy))]) @ T_world_cam[:3, :3].T
    c = T_world_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (plane_z_m - c[2]) / d[:, 2]
    ok = np.isfinite(s) & (s > 1e-3)
    s = np.where(ok, s, 0.0)
    return c[None, :] + s[:, None] * d, ok


@dataclass(frozen=True)
class PnpResult:
    """A PnP pose ``T_world_cam``, the indices of the inlier correspondences and their RMS error (px)."""

    T_world_cam: np.ndarray
    inliers: np.ndarray
    rms_px: float


def solve_pnp(p_world_m: np.ndarray, xy_norm: np.ndarray, focal_px: float, reproj_px: float = 2.0,
              min_inliers: int = 12, iterations: int = 100, T_world_cam_guess: np.ndarray | None = None,
              rng_seed: int = 0) -> PnpResult | None:
    """PnP-RANSAC: AP3P minimal sets, then Levenberg-Marquardt refinement on the inliers and a final inlier pass.

    ``p_world_m`` (N, 3), ``xy_norm`` (N, 2) normalized coordinates, ``focal_px`` converts ``reproj_px`` to
    normalized units. EPnP minimal sets are avoided: on a flat floor they miss inliers (GTSAM_NOTES).
    Returns ``None`` when fewer than ``min_inliers`` inliers support the best pose.
    """
    obj = np.ascontiguousarray(np.asarray(p_world_m, dtype=np.float64).reshape(-1, 3))
    img = np.ascontiguousarray(np.asarray(xy_norm, dtype=np.float64).reshape(-1, 2))
    n = len(obj)
    if n < max(4, min_inliers) or not (np.all(np.isfinite(obj)) and np.all(np.isfinite(img))):
        return None
    K = np.eye(3)
    thr = reproj_px / focal_px
    cv2.setRNGSeed(rng_seed)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=iterations, reprojectionError=thr,
                                             confidence=0.999, flags=cv2.SOLVEPNP_AP3P)
    if not ok or inl is None or len(inl) < min_inliers:
        return None
    inl = inl.reshape(-1)
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    # Re-score every correspondence with the refined pose, refine once more on the final inlier set.
    for _ in range(2):
        proj, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
        err = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
        R, _ = cv2.Rodrigues(rvec)
        depth = (obj @ R.T + tvec.reshape(1, 3))[:, 2]
        inl = np.flatnonzero((err < thr) & (depth > 0))
        if len(inl) < min_inliers:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    proj, _ = cv2.projectPoints(obj[inl], rvec, tvec, K, None)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img[inl]) ** 2, axis=1)))) * focal_px
    R, _ = cv2.Rodrigues(rvec)
    T_cam_world = np.eye(4)
    T_cam_world[:3, :3] = R
    T_cam_world[:3, 3] = tvec.reshape(3)
    T = inv_T(T_cam_world)
    if not np.all(np.isfinite(T)):
        return None
    return PnpResult(T, inl.astype(np.int64), rms)
