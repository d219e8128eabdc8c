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

    # detector and descriptor (orb or sift): ORB, binary and fast; SIFT was the thesis's, slower
    features: str = "orb"
    # corners kept per detection at most (initial value)
    max_features: int = 300
    # re-detect only below this many tracks (the thesis's 4.2.3: KLT first, the detector when needed)
    min_tracks: int = 150
    # detection grid columns: 8 x 5 cells of 80 x 72 px on the 640 x 360 bottom camera, about square
    grid_cols: int = 8
    # detection grid rows (see grid_cols)
    grid_rows: int = 5
    # non-maximum suppression distance between detected corners (initial value)
    min_distance_px: float = 12.0
    # FAST threshold of the ORB detector (8-bit grey levels; initial value)
    fast_threshold: int = 12
    # Lucas-Kanade window side (px, odd): OpenCV's default
    klt_window_px: int = 21
    # Lucas-Kanade pyramid levels above the image: OpenCV's default
    klt_levels: int = 3
    # a track whose backward LK track ends further than this from its start is dropped (initial value)
    fb_max_px: float = 1.0
    # pyramid levels of that backward track, which starts at the forward track's start (-1: klt_levels); the
    # default: fewer were cheaper and worse on the tuning set (decision log)
    klt_backward_levels: int = -1
    # pre-warp KLT above this predicted turn about the optical axis a frame (0 = off): above the yaw noise
    klt_prewarp_min_deg: float = 0.5
    # keyframe when fewer than this share of the last keyframe's landmarks is still tracked (initial value)
    kf_min_tracked_ratio: float = 0.6
    # keyframe when the median feature displacement since the last one exceeds this: fewer cost accuracy
    kf_parallax_px: float = 40.0
    # the parallax rule measures feature motion with the camera's rotation since the keyframe taken out (the
    # translation baseline that triangulation needs; rotation-compensated parallax as in VINS-Mono): off, the
    # sparser keyframes expose a landmark-initialisation failure on the TU Delft flight (decision log)
    kf_parallax_derotate: bool = False
    # a keyframe at least this often: bounds how long the fused output runs on navdata alone
    kf_max_interval_s: float = 0.5
    # the ratio and parallax rules wait this long after a keyframe (initial value)
    kf_min_interval_s: float = 0.1
    # a new landmark is triangulated when its rays span this, else put on the floor (initial value)
    min_parallax_deg: float = 5.0
    # a triangulated landmark must reproject within this in its views: the PnP threshold
    max_reproj_triangulation_px: float = 2.0
    # PnP-RANSAC inlier threshold: the 2016 ucl_drone's 2 px
    pnp_reproj_px: float = 2.0
    # inliers a PnP pose needs (initial value)
    pnp_min_inliers: int = 12
    # RANSAC iterations of the tracking PnP (relocalisation: 4x; initial value)
    pnp_ransac_iterations: int = 100
    # not read by the code (lost = no PnP pose); kept so that configs naming it still load
    lost_min_tracks: int = 15
    # largest ORB descriptor distance of a match (bits of 256): a quarter of the bits
    match_max_hamming: int = 64
    # Lowe's ratio test of descriptor matches: Lowe's 0.8
    match_ratio: float = 0.8
    # a detection within this of an untracked landmark's projection may take its id (initial value)
    reacquire_radius_px: float = 20.0
    # keyframes and landmarks unseen this long are old, for the loop merge and loop candidates (initial value)
    loop_min_age_s: float = 5.0
    # forget keyframes and landmarks unseen this long (0 = keep the map): bounds memory; fixed-lag sets 3 windows
    map_window_s: float = 0.0
    # report loop candidates (old keyframes by global matching + PnP): off, nothing uses them and they are slow
    loop_candidates: bool = False
    # a loop candidate keyframe needs this many of its landmarks projecting into view (initial value)
    loop_min_visible: int = 30
    # candidate keyframes verified per keyframe at most (initial value)
    loop_max_candidates: int = 3
    # loop merge: old landmarks re-acquired at keyframes over old ground, although tracking is fine: closes loops
    loop_merge: bool = True
    # the loop merge runs after the keyframe's result is out (when the caller is idle, else before the next frame):
    # a keyframe's pose is not held up by map maintenance; the merged tracks count from the next frame on
    loop_merge_deferred: bool = True
    # old also means unseen over this much of the camera's path: keeps hovering out of the loop merge
    loop_merge_min_path_m: float = 1.0
    # the loop merge's PnP pose must lie within this of the keyframe's: tighter gates hurt 2 of 3 test flights
    loop_merge_max_shift_m: float = 0.2
    # ... and within this turn (deg), for the same reason
    loop_merge_max_turn_deg: float = 5.0
    # matches a target detection needs (initial value)
    target_min_matches: int = 12
    # features within this of the target's outline are dropped: the moving target stays out of the map
    target_margin_px: float = 12.0
    # a target lost by the detector and KLT is held this many frames (initial value)
    target_hold_frames: int = 5
    # features detected on the target image for its model (initial value)
    target_detect_features: int = 1500
    # floor height for landmarks placed without an altitude: the world origin is on the floor
    floor_z_m: float = 0.0
    # track in a child process, ahead of the smoother (its map that many frames stale): uses a second core
    process: bool = False
    # frames the child may track before the smoother fuses the first of them (process: true): more absorb the
    # smoother's keyframe updates, but each frame then tracks in a staler map (tuning set: 4 loses 20-55 %)
    process_frames_ahead: int = 1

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
        if self.klt_backward_levels < -1:
            raise ConfigError(f"frontend.klt_backward_levels: must be -1 (klt_levels) or >= 0, got "
                              f"{self.klt_backward_levels}")
        if not 1 <= self.process_frames_ahead <= 16:
            raise ConfigError(f"frontend.process_frames_ahead: must be in 1..16, got {self.process_frames_ahead}")
        if self.klt_window_px % 2 == 0:
            raise ConfigError(f"frontend.klt_window_px: must be odd, got {self.klt_window_px}")
        if not 0.0 < self.match_ratio <= 1.0:
            raise ConfigError(f"frontend.match_ratio: must be in (0, 1], got {self.match_ratio}")
        for name in ("loop_merge_min_path_m", "loop_merge_max_shift_m", "loop_merge_max_turn_deg",
                     "klt_prewarp_min_deg"):
            if not getattr(self, name) >= 0.0:
                raise ConfigError(f"frontend.{name}: must be >= 0, got {getattr(self, name)}")
