"""Feature detection (ORB default, SIFT option) with grid bucketing, description, and descriptor matching.

Bucketing: the image is cut into ``grid_cols`` x ``grid_rows`` cells; each cell keeps its strongest corners
(by detector response) up to an equal share of the budget, so that features cover the whole image instead of
clustering on the most textured poster. A mask excludes areas already tracked and the moving target.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fgslam.frontend.config import FrontendConfig


@dataclass
class Features:
    """Keypoints as arrays: ``uv_px`` (N, 2) raw pixels, ``response`` (N,), ``descriptors`` (N, D) or None."""

    uv_px: np.ndarray
    response: np.ndarray
    descriptors: np.ndarray | None

    def __len__(self) -> int:
        return len(self.uv_px)

    @classmethod
    def empty(cls, descriptor_size: int = 32, dtype: type = np.uint8) -> Features:
        return cls(np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, descriptor_size), dtype))


class FeatureExtractor:
    """ORB or SIFT detector/descriptor (``kind``), with grid-bucketed detection."""

    def __init__(self, kind: str = "orb", config: FrontendConfig | None = None) -> None:
        self.config = config or FrontendConfig(features=kind)
        self.kind = kind
        if kind == "orb":
            self._det = cv2.ORB_create(nfeatures=4 * self.config.max_features, scaleFactor=1.2, nlevels=4,
                                       edgeThreshold=19, patchSize=19, fastThreshold=self.config.fast_threshold)
            self.norm = cv2.NORM_HAMMING
        elif kind == "sift":
            self._det = cv2.SIFT_create(nfeatures=4 * self.config.max_features, contrastThreshold=0.02)
            self.norm = cv2.NORM_L2
        else:
            raise ValueError(f"unknown feature kind {kind!r} (orb or sift)")
        self._matcher = cv2.BFMatcher(self.norm, crossCheck=False)

    @property
    def binary(self) -> bool:
        return self.norm == cv2.NORM_HAMMING

    def detect(self, gray: np.ndarray, max_features: int, mask: np.ndarray | None = None,
               describe: bool = True) -> Features:
        """Up to ``max_features`` keypoints spread over the grid, with descriptors unless ``describe`` is False."""
        if max_features <= 0:
            return self._empty()
        kps = self._det.detect(gray, mask)
        if not kps:
            return self._empty()
        kps = self._bucket(kps, gray.shape, max_features)
        if describe:
            kps, desc = self._det.compute(gray, kps)
            if desc is None or not kps:
                return self._empty()
        else:
            desc = None
        uv = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2)
        resp = np.array([k.response for k in kps], dtype=np.float32)
        return Features(uv, resp, desc)

    def match(self, query: np.ndarray, train: np.ndarray, ratio: float = 0.8,
              max_distance: float | None = None) -> np.ndarray:
        """Ratio-test matches ``(M, 2)`` of (query index, train index), one per query, unique train indices."""
        if query is None or train is None or len(query) == 0 or len(train) < 2:
            return np.zeros((0, 2), np.int64)
        knn = self._matcher.knnMatch(query, train, k=2)
        best: dict[int, tuple[float, int]] = {}
        for pair in knn:
            if len(pair) < 2:
                continue
            m, n = pair
            if m.distance > ratio * n.distance:
                continue
            if max_distance is not None and m.distance > max_distance:
                continue
            prev = best.get(m.trainIdx)
            if prev is None or m.distance < prev[0]:
                best[m.trainIdx] = (m.distance, m.queryIdx)
        if not best:
            return np.zeros((0, 2), np.int64)
        return np.array([(q, t) for t, (_, q) in best.items()], dtype=np.int64)

    def _empty(self) -> Features:
        if self.binary:
            return Features.empty(32, np.uint8)
        return Features.empty(128, np.float32)

    def _bucket(self, kps: list[cv2.KeyPoint] | tuple[cv2.KeyPoint, ...], shape: tuple[int, ...],
                max_features: int) -> list[cv2.KeyPoint]:
        """Keep the strongest keypoints per grid cell, then fill the rest of the budget by response."""
        cfg = self.config
        h, w = shape[:2]
        pts = np.array([k.pt for k in kps], dtype=np.float32)
        resp = np.array([k.response for k in kps], dtype=np.float32)
        order = np.argsort(-resp, kind="stable")
        # Non-maximum suppression on a coarse occupancy grid of cell min_distance_px.
        step = max(1.0, cfg.min_distance_px)
        occ_w, occ_h = int(w / step) + 1, int(h / step) + 1
        occupied = np.zeros((occ_h, occ_w), bool)
        col = np.minimum((pts[:, 0] * cfg.grid_cols / w).astype(int), cfg.grid_cols - 1)
        row = np.minimum((pts[:, 1] * cfg.grid_rows / h).astype(int), cfg.grid_rows - 1)
        cell = row * cfg.grid_cols + col
        quota = max(1, int(np.ceil(max_features / (cfg.grid_cols * cfg.grid_rows))))
        counts = np.zeros(cfg.grid_cols * cfg.grid_rows, int)
        chosen: list[int] = []
        spare: list[int] = []
        ox = (pts[:, 0] / step).astype(int)
        oy = (pts[:, 1] / step).astype(int)
        for i in order.tolist():
            if occupied[oy[i], ox[i]]:
                continue
            occupied[oy[i], ox[i]] = True
            if counts[cell[i]] < quota:
                counts[cell[i]] += 1
                chosen.append(i)
            else:
                spare.append(i)
        chosen.extend(spare[: max(0, max_features - len(chosen))])
        chosen = sorted(chosen, key=lambda i: -resp[i])[:max_features]
        return [kps[i] for i in chosen]
