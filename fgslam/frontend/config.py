"""Settings of the visual front-end (the ``frontend`` section of :class:`fgslam.config.Config`)."""

from __future__ import annotations

from dataclasses import dataclass

from fgslam.errors import ConfigError


@dataclass(frozen=True)
class FrontendConfig:
    """Front-end settings; pixel thresholds are in undistorted pixels, angles in degrees, times in seconds.

    Detection: ``features`` (``orb`` or ``sift``) finds at most ``max_features`` corners, bucketed on a
    ``grid_cols`` x ``grid_rows`` grid, and is run only when fewer than ``min_tracks`` features survive
    tracking (the thesis's 4.2.3 scheme). Tracking: pyramidal Lucas-Kanade (``klt_window_px``,
    ``klt_levels``) with a forward-backward check (``fb_max_px``). Keyframes: see :mod:`fgslam.frontend.keyframes`.
    Landmarks: triangulated when the rays of a track span ``min_parallax_deg``, otherwise the ray meets the
    floor plane ``altitude_m`` below the body. PnP: AP3P sampling in RANSAC (``pnp_reproj_px``), then
    Levenberg-Marquardt refinement on the inliers; a pose needs ``pnp_min_inliers``.
    """

    features: str = "orb"
    max_features: int = 300
    min_tracks: int = 150
    grid_cols: int = 8
    grid_rows: int = 5
    min_distance_px: float = 12.0
    fast_threshold: int = 12
    klt_window_px: int = 21
    klt_levels: int = 3
    fb_max_px: float = 1.0
    # KLT pre-warp (Frontend._rotation_homography; 0 = off): when the predicted turn about the optical axis since
    # the previous frame exceeds this (deg), the previous image is warped by the predicted rotation's homography
    # before tracking. In yaw turns (up to ~1.9 deg a frame) plain LK left tracks 1.3-1.9 px (median) off the
    # true projection, 0.18-0.35 px with it. Below 0.5 the navdata yaw's noise (0.14 deg between frames) would
    # trigger it on straight flights. Figures: docs/architecture.md
    klt_prewarp_min_deg: float = 0.5
    kf_min_tracked_ratio: float = 0.6
    kf_parallax_px: float = 40.0
    kf_max_interval_s: float = 0.5
    kf_min_interval_s: float = 0.1
    min_parallax_deg: float = 5.0
    max_reproj_triangulation_px: float = 2.0
    pnp_reproj_px: float = 2.0
    pnp_min_inliers: int = 12
    pnp_ransac_iterations: int = 100
    lost_min_tracks: int = 15
    match_max_hamming: int = 64
    match_ratio: float = 0.8
    reacquire_radius_px: float = 20.0
    loop_min_age_s: float = 5.0
    # forget keyframes older than this and landmarks not seen by a keyframe for this long (0 = keep the whole
    # map); bounds memory on long flights (the fixed-lag estimator sets it from its window)
    map_window_s: float = 0.0
    # loop candidates (FrameResult.loop_candidates: old keyframes verified by global descriptor matching + PnP) are
    # only reported, nothing in fgslam uses them, and they cost 92 ms a keyframe on the TU Delft flight (348
    # keyframes, 32 s of its 74 s of front-end time; the loop merge below is what closes loops): off by default
    loop_candidates: bool = False
    loop_min_visible: int = 30
    loop_max_candidates: int = 3
    # loop merge (Frontend._merge_loops): at a keyframe that sees old landmarks (no keyframe saw them for
    # loop_min_age_s nor over the last loop_merge_min_path_m of the camera's path), fresh detections re-acquire
    # them, verified by PnP (a pose within loop_merge_max_shift_m / loop_merge_max_turn_deg of the keyframe's),
    # so the back-end sees the old map again although tracking never broke (re-acquisition otherwise runs only
    # when tracks run short). Without it the own 40 s flight's loop never closed: back over the start, 2-4 of
    # ~175 observations per state were of the start's landmarks. The path condition keeps hovering out of it
    # (hover-60s: every update a loop closure, update_ms p50 / p99 11 / 17 -> 36 / 311 ms)
    loop_merge: bool = True
    loop_merge_min_path_m: float = 1.0
    loop_merge_max_shift_m: float = 0.2
    loop_merge_max_turn_deg: float = 5.0
    target_min_matches: int = 12
    target_margin_px: float = 12.0
    target_hold_frames: int = 5
    target_detect_features: int = 1500
    floor_z_m: float = 0.0

    def __post_init__(self) -> None:
        if self.features not in ("orb", "sift"):
            raise ConfigError(f"frontend.features: must be 'orb' or 'sift', got {self.features!r}")
        positive = ("max_features", "grid_cols", "grid_rows", "klt_levels", "pnp_min_inliers",
                    "pnp_ransac_iterations", "klt_window_px", "target_min_matches")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ConfigError(f"frontend.{name}: must be positive, got {getattr(self, name)}")
        if not 0 <= self.min_tracks <= self.max_features:
            raise ConfigError(f"frontend.min_tracks: must be in 0..max_features, got {self.min_tracks}")
        if not 0.0 < self.kf_min_tracked_ratio <= 1.0:
            raise ConfigError(f"frontend.kf_min_tracked_ratio: must be in (0, 1], got {self.kf_min_tracked_ratio}")
        if self.klt_window_px % 2 == 0:
            raise ConfigError(f"frontend.klt_window_px: must be odd, got {self.klt_window_px}")
        if not 0.0 < self.match_ratio <= 1.0:
            raise ConfigError(f"frontend.match_ratio: must be in (0, 1], got {self.match_ratio}")
        for name in ("loop_merge_min_path_m", "loop_merge_max_shift_m", "loop_merge_max_turn_deg",
                     "klt_prewarp_min_deg"):
            if not getattr(self, name) >= 0.0:
                raise ConfigError(f"frontend.{name}: must be >= 0, got {getattr(self, name)}")
