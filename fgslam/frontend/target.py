"""Moving-target detection (the thesis's 4.3): descriptor matching against a known target image + homography.

The target image is described once. In each frame its descriptors are matched (ratio test) against the
frame's features; a RANSAC homography from target-image pixels to raw image pixels gives the target's outline,
inside which (dilated by ``target_margin_px``) every feature is dropped from tracking and mapping. The
target's pose on the floor is its centre and +x axis (image columns) cast on the floor plane (4.3.2).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fgslam.frontend.camera import CameraModel
from fgslam.frontend.features import FeatureExtractor, Features
from fgslam.frontend.multiview import intersect_plane


@dataclass(frozen=True)
class TargetDetection:
    """A detected target: outline ``corners_px`` (4, 2) raw pixels (TL, TR, BR, BL of the target image),
    homography ``H_img_target`` (target-image px -> raw px), matches/inliers, features removed, and its pose on
    the floor ``(x_m, y_m, yaw_rad)`` when a camera pose was known (else ``None``). ``held`` marks an outline
    carried over from an earlier frame when this frame's detection failed."""

    corners_px: np.ndarray
    H_img_target: np.ndarray
    n_matches: int
    n_inliers: int
    n_removed: int
    pose_floor: tuple[float, float, float] | None
    held: bool = False


class TargetDetector:
    """Detects a known flat target image in frames (see the module docstring)."""

    def __init__(self, target_image: np.ndarray, extractor: FeatureExtractor, min_matches: int = 12,
                 ratio: float = 0.8) -> None:
        gray = target_image if target_image.ndim == 2 else cv2.cvtColor(target_image, cv2.COLOR_BGR2GRAY)
        self.size_px = (gray.shape[1], gray.shape[0])
        self.extractor = extractor
        self.min_matches = int(min_matches)
        self.ratio = float(ratio)
        # Describe the model at a few scales so a small apparent size still matches.
        feats: list[Features] = []
        for scale in (1.0, 0.5, 0.3):
            img = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale != 1.0 else gray
            padded = cv2.copyMakeBorder(img, 32, 32, 32, 32, cv2.BORDER_CONSTANT, value=128)
            f = extractor.detect(padded, 500)
            if len(f):
                f.uv_px = (f.uv_px - 32.0) / scale
                feats.append(f)
        self.uv_px = np.concatenate([f.uv_px for f in feats]) if feats else np.zeros((0, 2), np.float32)
        descs = [f.descriptors for f in feats if f.descriptors is not None]
        self.descriptors = np.concatenate(descs) if descs else None

    def detect(self, frame_features: Features) -> tuple[np.ndarray, np.ndarray, int] | None:
        """Homography (target px -> raw px), inlier count and matches, or None if not found."""
        if self.descriptors is None or frame_features.descriptors is None or len(frame_features) < 4:
            return None
        m = self.extractor.match(frame_features.descriptors, self.descriptors, ratio=self.ratio)
        if len(m) < self.min_matches:
            return None
        src = self.uv_px[m[:, 1]].astype(np.float64)
        dst = frame_features.uv_px[m[:, 0]].astype(np.float64)
        H, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 4.0, maxIters=500, confidence=0.999)
        if H is None or mask is None:
            return None
        n_in = int(mask.sum())
        if n_in < self.min_matches or not np.all(np.isfinite(H)):
            return None
        # Reject degenerate outlines (folded, tiny or mirrored).
        c = self.corners(H)
        area = 0.5 * float(np.cross(c[2] - c[0], c[3] - c[1]))
        if area < 100.0 or not cv2.isContourConvex(c.astype(np.float32).reshape(-1, 1, 2)):
            return None
        return H, np.array([n_in, len(m)]), n_in

    def corners(self, H_img_target: np.ndarray) -> np.ndarray:
        """Raw-pixel outline (4, 2) of the target image under a homography."""
        w, h = self.size_px
        c = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float64).reshape(-1, 1, 2)
        return cv2.perspectiveTransform(c, H_img_target).reshape(4, 2)

    def floor_pose(self, H_img_target: np.ndarray, camera: CameraModel, T_world_cam: np.ndarray,
                   plane_z_m: float) -> tuple[float, float, float] | None:
        """Target centre and heading on the floor plane: ``(x_m, y_m, yaw_rad)`` or None if the rays miss it."""
        w, h = self.size_px
        pts = np.array([[w / 2, h / 2], [w, h / 2]], dtype=np.float64).reshape(-1, 1, 2)
        uv = cv2.perspectiveTransform(pts, H_img_target).reshape(-1, 2)
        p, ok = intersect_plane(T_world_cam, camera.undistort_points(uv), plane_z_m)
        if not ok.all():
            return None
        d = p[1] - p[0]
        return float(p[0, 0]), float(p[0, 1]), float(np.arctan2(d[1], d[0]))


def points_in_polygon(uv_px: np.ndarray, polygon_px: np.ndarray, margin_px: float) -> np.ndarray:
    """Mask of points inside a convex polygon dilated by ``margin_px``."""
    if len(uv_px) == 0:
        return np.zeros(0, bool)
    poly = np.asarray(polygon_px, dtype=np.float64).reshape(-1, 2)
    centre = poly.mean(axis=0)
    inside = np.ones(len(uv_px), bool)
    n = len(poly)
    sign = np.sign(np.cross(poly[1] - poly[0], centre - poly[0])) or 1.0
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        edge = b - a
        normal = np.array([-edge[1], edge[0]]) * sign
        normal /= max(np.linalg.norm(normal), 1e-12)
        inside &= (np.asarray(uv_px, dtype=np.float64) - a) @ normal >= -margin_px
    return inside
