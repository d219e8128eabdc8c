"""Moving-target detection (the thesis's 4.3): descriptor matching against a known target image + homography.

The target image is described once (at several scales). In each frame its descriptors are matched (ratio
test) against the frame's features; a MAGSAC homography from target-image pixels to raw pixels gives the
target's outline; when matching fails, corners inside the last outline are tracked by KLT and the homography
is re-fitted from them (so a partly visible or blurred target stays masked). Inside the outline (dilated by
``target_margin_px``) every feature is dropped from tracking and mapping. The
target's pose on the floor is its centre and +x axis (image columns) cast on the floor plane (4.3.2).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from fgslam.frontend.camera import CameraModel
from fgslam.frontend.features import Features
from fgslam.frontend.multiview import intersect_plane


@dataclass(frozen=True)
class TargetDetection:
    """A detected target: outline ``corners_px`` (4, 2) raw pixels (TL, TR, BR, BL of the target image),
    homography ``H_img_target`` (target-image px -> raw px), matches/inliers, the tracked features removed
    (count and raw pixels ``removed_uv_px``), and its pose on
    the floor ``(x_m, y_m, yaw_rad)`` when a camera pose was known (else ``None``). ``held`` marks an outline
    carried over from an earlier frame when this frame's detection failed."""

    corners_px: np.ndarray
    H_img_target: np.ndarray
    n_matches: int
    n_inliers: int
    n_removed: int
    pose_floor: tuple[float, float, float] | None
    held: bool = False
    removed_uv_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))


class TargetDetector:
    """Detects a known flat target image in frames (see the module docstring)."""

    def __init__(self, target_image: np.ndarray, kind: str = "orb", min_matches: int = 12, ratio: float = 0.9,
                 n_features: int = 1500) -> None:
        gray = target_image if target_image.ndim == 2 else cv2.cvtColor(target_image, cv2.COLOR_BGR2GRAY)
        self.size_px = (gray.shape[1], gray.shape[0])
        self.kind = kind
        if kind == "orb":
            self._det = cv2.ORB_create(nfeatures=n_features, fastThreshold=10)
            self._norm = cv2.NORM_HAMMING
        else:
            self._det = cv2.SIFT_create(nfeatures=n_features)
            self._norm = cv2.NORM_L2
        self._matcher = cv2.BFMatcher(self._norm)
        self.min_matches = int(min_matches)
        self.ratio = float(ratio)
        # Describe the model at a few scales so a small apparent size still matches.
        uvs: list[np.ndarray] = []
        descs: list[np.ndarray] = []
        for scale in (1.0, 0.7, 0.5, 0.35):
            img = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale != 1.0 else gray
            padded = cv2.copyMakeBorder(img, 40, 40, 40, 40, cv2.BORDER_CONSTANT, value=160)
            f = self.features(padded)
            if len(f) and f.descriptors is not None:
                uvs.append((f.uv_px - 40.0) / scale)
                descs.append(f.descriptors)
        self.uv_px = np.concatenate(uvs) if uvs else np.zeros((0, 2), np.float32)
        self.descriptors = np.concatenate(descs) if descs else None
        # KLT state between detections: points in the image and their target-image coordinates.
        self._track_img: np.ndarray | None = None
        self._track_tgt: np.ndarray | None = None
        self._H: np.ndarray | None = None

    def features(self, gray: np.ndarray) -> Features:
        """Plain (not bucketed) keypoints and descriptors of a frame, for target matching."""
        kps, desc = self._det.detectAndCompute(gray, None)
        if desc is None or not kps:
            return Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32), None)
        return Features(np.array([k.pt for k in kps], np.float32), np.array([k.response for k in kps], np.float32),
                        desc)

    def update(self, prev_gray: np.ndarray | None, gray: np.ndarray) -> tuple[np.ndarray, int, int, bool] | None:
        """Find the target in ``gray``: descriptor matching + homography, else KLT from ``prev_gray``.

        Returns (H_img_target, matches, inliers, tracked_by_klt) or None.
        """
        found = self.detect(self.features(gray))
        if found is not None:
            H, counts, n_in = found
            self._seed(gray, H)
            return H, int(counts[1]), n_in, False
        if prev_gray is None or self._track_img is None or self._H is None:
            self._reset()
            return None
        p0 = self._track_img.astype(np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev_gray, gray, p0, None, winSize=(21, 21), maxLevel=3)
        p0r, st2, _ = cv2.calcOpticalFlowPyrLK(gray, prev_gray, p1, None, winSize=(21, 21), maxLevel=3)
        good = (st.reshape(-1) == 1) & (st2.reshape(-1) == 1) & (np.linalg.norm((p0r - p0).reshape(-1, 2), axis=1)
                                                                 < 1.0)
        if good.sum() < 8:
            self._reset()
            return None
        H, mask = cv2.findHomography(self._track_tgt[good], p1.reshape(-1, 2)[good], cv2.RANSAC, 3.0)
        if H is None or mask is None or int(mask.sum()) < 8 or not self._plausible(H):
            self._reset()
            return None
        self._seed(gray, H)
        return H, 0, int(mask.sum()), True

    def _seed(self, gray: np.ndarray, H: np.ndarray) -> None:
        """Corners inside the target outline to track to the next frame."""
        mask = np.zeros(gray.shape, np.uint8)
        cv2.fillConvexPoly(mask, np.round(self.corners(H)).astype(np.int32), 255)
        pts = cv2.goodFeaturesToTrack(gray, 60, 0.01, 5, mask=mask)
        if pts is None or len(pts) < 8:
            self._reset()
            return
        img = pts.reshape(-1, 2).astype(np.float64)
        tgt = cv2.perspectiveTransform(img.reshape(-1, 1, 2), np.linalg.inv(H)).reshape(-1, 2)
        self._track_img, self._track_tgt, self._H = img, tgt, H

    def _reset(self) -> None:
        self._track_img = self._track_tgt = self._H = None

    def _plausible(self, H: np.ndarray) -> bool:
        if not np.all(np.isfinite(H)):
            return False
        c = self.corners(H)
        area = 0.5 * _cross2(c[2] - c[0], c[3] - c[1])
        return area >= 100.0 and bool(cv2.isContourConvex(c.astype(np.float32).reshape(-1, 1, 2)))

    def detect(self, frame_features: Features) -> tuple[np.ndarray, np.ndarray, int] | None:
        """Homography (target px -> raw px), inlier count and matches, or None if not found."""
        if self.descriptors is None or frame_features.descriptors is None or len(frame_features) < 4:
            return None
        m = self._match(frame_features.descriptors)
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
        if not self._plausible(H):
            return None
        return H, np.array([n_in, len(m)]), n_in

    def _match(self, query: np.ndarray) -> np.ndarray:
        """Ratio-test matches (query index, model index)."""
        if self.descriptors is None or len(self.descriptors) < 2:
            return np.zeros((0, 2), np.int64)
        out = [(m.queryIdx, m.trainIdx) for pair in self._matcher.knnMatch(query, self.descriptors, k=2)
               if len(pair) == 2 and pair[0].distance < self.ratio * pair[1].distance for m in pair[:1]]
        return np.array(out, np.int64).reshape(-1, 2)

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


def _cross2(a: np.ndarray, b: np.ndarray) -> float:
    """z component of the cross product of two 2-vectors."""
    return float(a[0] * b[1] - a[1] * b[0])


def points_in_polygon(uv_px: np.ndarray, polygon_px: np.ndarray, margin_px: float) -> np.ndarray:
    """Mask of points inside a convex polygon dilated by ``margin_px``."""
    if len(uv_px) == 0:
        return np.zeros(0, bool)
    poly = np.asarray(polygon_px, dtype=np.float64).reshape(-1, 2)
    centre = poly.mean(axis=0)
    inside = np.ones(len(uv_px), bool)
    n = len(poly)
    sign = float(np.sign(_cross2(poly[1] - poly[0], centre - poly[0]))) or 1.0
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        edge = b - a
        normal = np.array([-edge[1], edge[0]]) * sign
        normal /= max(np.linalg.norm(normal), 1e-12)
        inside &= (np.asarray(uv_px, dtype=np.float64) - a) @ normal >= -margin_px
    return inside
