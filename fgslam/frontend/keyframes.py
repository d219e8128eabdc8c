"""Keyframe policy and keyframe records.

A frame becomes a keyframe when any of these holds (checked in this order, the reason is reported):

1. ``first``: there is no keyframe yet (and the frame has features);
2. ``recovered``: tracking was just re-established after a loss (relocalised or re-initialised);
3. ``tracked_ratio``: fewer than ``kf_min_tracked_ratio`` of the landmarks seen in the last keyframe are still
   tracked (the view is leaving the last keyframe behind);
4. ``parallax``: the median displacement (undistorted px) of the features common with the last keyframe
   exceeds ``kf_parallax_px`` (enough baseline to triangulate);
5. ``time``: ``kf_max_interval_s`` have passed since the last keyframe (bounded gaps for the back-end).

Rules 3-4 are ignored until ``kf_min_interval_s`` has passed since the last keyframe, so that a burst of
lost tracks cannot create a keyframe per frame. Each :class:`Keyframe` keeps its features (landmark ids,
raw pixels, normalized coordinates) and their descriptors, for re-acquisition, relocalisation and loops.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgslam.frontend.config import FrontendConfig
from fgslam.types import NS_PER_S


@dataclass
class Keyframe:
    """A keyframe: index, time, camera pose (``T_world_cam``, or None before any pose) and its features."""

    index: int
    t_ns: int
    T_world_cam: np.ndarray | None
    landmark_ids: np.ndarray
    uv_px: np.ndarray
    xy_norm: np.ndarray
    descriptors: np.ndarray | None


class KeyframePolicy:
    """Decides whether a frame is a keyframe (see the module docstring for the rules)."""

    def __init__(self, config: FrontendConfig) -> None:
        self.config = config

    def decide(self, t_ns: int, last_kf_t_ns: int | None, n_kf_tracked: int, n_kf_landmarks: int,
               median_parallax_px: float, recovered: bool, n_features: int) -> str | None:
        """The reason this frame is a keyframe (``first``, ``recovered``, ``tracked_ratio``, ``parallax``,
        ``time``), or ``None`` if it is not."""
        cfg = self.config
        if n_features == 0:
            return None
        if last_kf_t_ns is None:
            return "first"
        if recovered:
            return "recovered"
        dt_s = (t_ns - last_kf_t_ns) / NS_PER_S
        if dt_s >= cfg.kf_min_interval_s:
            if n_kf_landmarks > 0 and n_kf_tracked < cfg.kf_min_tracked_ratio * n_kf_landmarks:
                return "tracked_ratio"
            if median_parallax_px > cfg.kf_parallax_px:
                return "parallax"
        if dt_s >= cfg.kf_max_interval_s:
            return "time"
        return None
