"""Helpers for the tests' synthetic keyframe streams (no images)."""

from __future__ import annotations

import numpy as np

from fgslam.geometry import T_BODY_CAM_BOTTOM, inv_T


def visible_landmarks(lms: np.ndarray, T_world_body: np.ndarray, K: np.ndarray, width: int, height: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the landmarks ``lms`` (N, 3) in the bottom camera's view from ``T_world_body``, and their pixels."""
    T_cw = inv_T(T_world_body @ T_BODY_CAM_BOTTOM)
    pc = lms @ T_cw[:3, :3].T + T_cw[:3, 3]
    uv = pc @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    vis = (pc[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    return np.flatnonzero(vis), uv[vis]
