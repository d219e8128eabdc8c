"""Settings of the fusion back-end (the ``backend`` section of :class:`fgslam.config.Config`).

Kept free of heavy imports (no gtsam) so that loading a configuration stays cheap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class NavdataNoiseConfig:
    """Noise of navdata odometry, SI units (how each enters: :mod:`fgslam.factors.navdata`)."""

    # white velocity noise density (m^2/s): 2.5 cm/s correlated over 0.15 s, as navdata vs OptiTrack (TU Delft)
    vel_noise_density_m2ps: float = 0.025**2 * 0.15
    # velocity bias size in the odometry sigma, body x: the thesis's 1 cm/s navdata drift (Appendix B)
    vel_bias_x_mps: float = 0.01
    # the same, body y: the thesis's 6 cm/s navdata drift (Appendix B)
    vel_bias_y_mps: float = 0.06
    # the same, body z: the simulated navdata vz noise (sim.sensors.navdata_vz_noise_std_mps)
    vel_bias_z_mps: float = 0.02
    # yaw sigma per second of interval: 4x the TU Delft flight's mean AHRS yaw drift (0.57 deg/s): the drift is a
    # rate held over the flight, not noise drawn anew per interval; 0.04 won on the tuning set (decision log)
    yaw_rate_sigma_radps: float = 0.04
    # roll/pitch sigma of the relative rotation: loose, the attitude factors hold the tilt absolutely
    tilt_sigma_rad: float = 0.01
    # floor of the translation sigmas: an interval of a few ms must not become a near-rigid constraint
    min_sigma_m: float = 1e-3
    # floor of the rotation sigmas, for the same reason
    min_sigma_rad: float = 1e-4
    # robust kernel of the odometry factor (none, huber, cauchy): none, navdata errors are drift, not outliers
    robust_kernel: str = "none"
    # width of that kernel in sigmas (used only with a kernel)
    robust_k: float = 3.0
    # across a gap in navdata the last velocity is held at most this long: 20 samples at 200 Hz
    max_gap_s: float = 0.1
    # yaw change between samples taken as the AR.Drone's take-off re-reference and removed (0 = keep the yaw)
    yaw_step_rad: float = 0.2
    # ... or above this rate times the sample interval: 4x ucl_drone's yaw speed limit (control_yaw 1.75 rad/s)
    max_yaw_rate_radps: float = 7.0
    # vertical sigma growth per second of vz reported as exactly 0 (no vz: sonar, vision set the height; 0 = trust)
    vz_unreported_sigma_mps: float = 0.5


# the bias random walks that backend.bias_step_kernel may make robust
BIAS_STEP_WALKS: tuple[str, ...] = ("ahrs", "navdata", "sonar")


@dataclass(frozen=True)
class Isam2Config:
    """Settings of the iSAM2 smoother (the ``backend`` section); sigmas in SI units, pixels undistorted."""

    # noise of the navdata odometry factors (NavdataNoiseConfig above)
    navdata: NavdataNoiseConfig = field(default_factory=NavdataNoiseConfig)
    # sonar height factor sigma: twice the altd noise against OptiTrack on the TU Delft flight (1.1 cm std)
    sonar_sigma_m: float = 0.02
    # robust kernel of the sonar factor: Huber, so an echo that passes the gate pulls only linearly
    sonar_kernel: str = "huber"
    # Huber width of the sonar factor in sigmas (3 cm at 2 cm sigma)
    sonar_k: float = 1.5
    # a state takes the sonar reading within this time of it: 1.5 periods of the 25 Hz sonar
    sonar_max_dt_s: float = 0.06
    # a reading must continue the last plausible one within this (plus the climb allowance): steps are rejected
    sonar_gate_m: float = 0.12
    # after this long of rejected readings the new sonar level is taken: a lasting change, not an echo
    sonar_reaccept_s: float = 2.0
    # climb allowance of the sonar gate: the AR.Drone's vertical speed limit (ucl_drone's control_vz_max 0.7 m/s)
    sonar_max_climb_mps: float = 0.7
    # sonar readings below this are "on the ground" (dropped); the AR.Drone sonar reads 0 in its dead zone
    sonar_min_range_m: float = 0.1
    # added to every sonar range: 0, the simulator has none; per vehicle (TU Delft: datasets/tud_ardrone2.yaml)
    sonar_offset_m: float = 0.0
    # prior sigma of the sonar's bias variable O(i) (range + offset = z + bias): 0 = no variable, the offset fixed
    sonar_bias_prior_sigma_m: float = 0.0
    # random walk of the sonar bias between states (speed of sound: 0.18 %/K; a few K over a flight at 1 m)
    sonar_bias_walk_m_per_sqrt_s: float = 5e-4
    # ... only once navdata has measured a climb itself (vz not exactly 0): without an independent climb the bias
    # trades with the vision's scale (decision log, "Bias walks that may step")
    sonar_bias_needs_vz: bool = True
    # the ground need not be flat: its height under the drone (minus the sonar bias O(i)) walks this much per
    # sqrt(m) flown where navdata measures vz (the climb is then known without the sonar), and floor landmarks lie on
    # the ground under the state that first saw them; 0 = the floor is the plane floor_z_m. Opt-in: one evaluation
    # flight worse, a longer update tail where the ground changes (decision log, "The ground model's cost was the
    # end-of-run adjustment"); inert while navdata reports no vz (a real AR.Drone)
    terrain_walk_m_per_sqrt_m: float = 0.0
    # robust kernel width of the ground's walk in sigmas: a step (a riser, a box edge) is an outlier of a walk
    terrain_walk_k: float = 1.5
    # the ground changes where the sonar's height change and the navdata climb differ by terrain_detect_m summed
    # over terrain_window_s (3 sigma of two sonar readings of 1 cm noise, over a second of flight)
    terrain_window_s: float = 2.0
    terrain_detect_m: float = 0.07
    # floor landmarks are confirmed within this long of such a difference only where a state flies over them
    terrain_hold_s: float = 0.5
    # ... within this (horizontally): about the sonar's footprint at 1 m (the AR.Drone sonar's cone is ~25 deg wide)
    terrain_confirm_radius_m: float = 0.2
    # until tracking has landmarks, a vz of exactly 0 is the sonar heights' slope over this (0 = keep): take-off
    sonar_vz_window_s: float = 0.2
    # IMU take-off climb starts when vertical specific force tops its rest median by this (0 = off): 13x its noise
    takeoff_imu_threshold_mps2: float = 0.4
    # longest integration of that climb before the sonar reads: the TU Delft sonar read 0.7 s after lift-off
    takeoff_imu_max_s: float = 3.0
    # initial alignment (0 = off): tilt from IMU gravity on the floor, height from mean altd in the air; 20 samples
    static_alignment_s: float = 0.1
    # AHRS roll/pitch sigma of the averaged sample: tight, a camera over a plane cannot tell a tilt from a shift
    attitude_sigma_rad: float = 0.002
    # without averaging, the AHRS sample nearest a state within this: 1.5 periods of the 50 Hz attitude stream
    attitude_max_dt_s: float = 0.03
    # span of a state's mean AHRS roll/pitch (0 = nearest sample); tuning set: back-and-forth-y-2m, 8 seeds
    attitude_average_s: float = 0.2
    # projection factor sigma (undistorted px): loose against KLT's 0.02-0.35 px track error
    pixel_sigma_px: float = 1.0
    # robust kernel of the projection factors: Huber, for mistracked features
    pixel_kernel: str = "huber"
    # Huber width of the projection factors in sigmas (2 px)
    pixel_k: float = 2.0
    # views a landmark needs before it enters the graph: two, the fewest that triangulate
    min_landmark_observations: int = 2
    # projection factors per keyframe at most (graph landmarks first, spread over the image): bounds update cost
    max_observations_per_keyframe: int = 100
    # floor prior sigma of landmarks near the floor: tighter bends the map less but exceeds the update-time budget
    landmark_floor_sigma_m: float = 0.01
    # robust kernel of the floor prior: Huber (under Cauchy the structure floated during height changes)
    landmark_floor_kernel: str = "huber"
    # Huber width of the floor prior in sigmas: 1.345, the usual 95 %-efficiency constant
    landmark_floor_k: float = 1.345
    # floor height in the world frame: the world origin is on the floor
    floor_z_m: float = 0.0
    # weak prior at a landmark's initial position against degenerate rays (0 = none: worse on the own 40 s flight)
    landmark_prior_sigma_m: float = 0.0
    # landmarks initialised within this of floor_z_m get the floor prior; higher ones (box tops) need parallax
    floor_gate_m: float = 0.05
    # ray angle an off-floor landmark needs before it enters the graph (deg): its depth comes from parallax alone
    min_triangulation_deg: float = 3.0
    # a floor-looking landmark whose views span this (deg) is triangulated to check it is on the floor (0 = off):
    # the ground need not be the plane floor_z_m (ramps, steps); at 1 m, 5 deg resolves height to about 2 cm
    floor_check_deg: float = 5.0
    # floor checks the ground's trust is judged on (initial value)
    floor_check_window: int = 30
    # more misses than this among them distrust the floor: only landmarks that parallax confirms get its prior
    floor_distrust_fraction: float = 0.3
    # a keyframe within this of the last state is that state: less than one 5 ms navdata period
    same_state_tolerance_s: float = 0.003
    # a keyframe stamped up to this far after the newest navdata sample waits for it (live, frames can come first)
    keyframe_wait_s: float = 0.2
    # a new landmark's initial position must reproject within this in every view (px): twice the PnP threshold
    max_landmark_reproj_px: float = 4.0
    # that check (and the floor point) only in views of optimized states, not the new state's initial pose (a PnP
    # pose from an offset front-end map fails every check); at least two such views, so entry waits a keyframe
    landmark_check_optimized_views: bool = False
    # prior on the first state's x, y: it is the world origin
    prior_position_sigma_m: float = 0.001
    # prior on the first state's height (<= 0: prior_position_sigma_m): vision ties the map's scale to it
    prior_height_sigma_m: float = 0.001
    # prior on the first state's yaw: it is the world's heading
    prior_rotation_sigma_rad: float = 0.001
    # prior on the first state's roll/pitch: loose, the AHRS tilt is biased; vision and the floor refine it
    prior_tilt_sigma_rad: float = 0.02
    # without a camera (use_vision off, camera_timeout_s), a sensor-only state this often (initial value)
    sensor_state_interval_s: float = 0.25
    # tracking frames become states this often (0 = keyframes only): off, track_frames does it cheaper
    frame_state_interval_s: float = 0.0
    # graph landmarks a tracking frame needs to be refined or to become a state (initial value)
    frame_state_min_observations: int = 20
    # projection factors of a frame state at most (initial value)
    frame_state_max_observations: int = 30
    # tracking frames re-anchor the high-rate output by a motion-only refinement on the graph's landmarks
    track_frames: bool = True
    # observations of that refinement at most: about all a frame has (tuning set: own 40 s flight, 5 seeds)
    track_max_observations: int = 150
    # a refinement that moves the predicted pose further than this is rejected: a wrong solution, not drift
    track_max_correction_m: float = 0.1
    # landmarks the refinement uses need this many graph observations, so their estimates are settled
    track_min_landmark_observations: int = 6
    # a re-anchoring of the output is blended in over this (0 = a step): about one camera frame, longer lags
    output_blend_s: float = 0.03
    # until the first landmarks are in the graph, a tracking frame becomes a state this often (before track_frames)
    bootstrap_state_interval_s: float = 0.1
    # the front-end's landmarks take the graph's estimates after each update: its own map drifts from the graph's
    sync_frontend_map: bool = True
    # ... and the front-end's own tracked landmarks move in height to the graph's where its PnP heights of the
    # newest states' frames are off by more than this (m; 0 = never): the take-off can leave its map 20 cm low.
    # 5 cm: above the sonar's 4 % scale error at a 1 m hover (physics; docs/decisions.md, "Front-end height sync")
    frontend_height_sync_m: float = 0.05
    # ... for the newest this many states, all to one side (by their median): the take-off climb (about 1 s)
    # puts the two apart for a few states (tuning set)
    frontend_height_sync_updates: int = 10
    # no camera frame for this long means no camera, then sensor-only states: 30 missed frames at 30 Hz
    camera_timeout_s: float = 1.0
    # iSAM2 relinearisation threshold (m, rad): 10x below GTSAM's 0.1, a 10 cm step is too coarse here
    relinearize_threshold: float = 0.01
    # iSAM2 checks relinearisation at every update (GTSAM's default: every 10th); an update is a keyframe
    relinearize_skip: int = 1
    # Gauss-Newton steps per update while a touched step tops relinearize_threshold; tuning set: own 40 s, 5 seeds
    update_iterations_max: int = 2
    # ... iterating again only while that step tops this (m, rad; 0 = relinearize_threshold): 3x it, tuning set
    update_iteration_step: float = 0.03
    # iSAM2 factorization (CHOLESKY or QR): Cholesky, faster; the recovery switches to QR where it fails
    factorization: str = "CHOLESKY"
    # the end-of-run bundle adjustment (Levenberg-Marquardt) stops when an iteration lowers the error by less than
    # this fraction (GTSAM's 1e-5): 1e-3, the tail below it changed no ATE by > 0.1 mm (tuning sets flat and ramp)
    ba_relative_error_tol: float = 1e-3
    # navdata kept behind the newest state, for keyframes and alignments that look back (initial value)
    navdata_buffer_s: float = 5.0
    # camera factors on (false: navdata, sonar and attitude only)
    use_vision: bool = True
    # no camera factors below this height: a camera on the ground made the system indeterminate (TU Delft flight)
    min_vision_height_m: float = 0.25
    # a new state started from the front-end's PnP pose takes its height from the sonar where they differ by more
    # than this (0 = never): the front-end's own map can sit 20 cm low after the take-off, and a state started
    # there fails every pending landmark's check; within it the PnP height stays (the sonar's scale is 4 % short).
    # Off: 0.05 lost on the TU Delft tuning seeds, 0.1 changed none of them and did not cure the failure
    pnp_init_sonar_gate_m: float = 0.0
    # fixed-lag window (0 = full smoother): 0, the full smoother; --method fixed-lag sets 10 s
    window_s: float = 0.0
    # the smoother in a child process (fgslam/backend/smoother/process.py: tracking and publishing never wait for
    # an update): "online" (fgslam run only), true (replay too; not deterministic), false
    process: bool | str = "online"
    # replay only (fgslam replay / compare; fgslam run is live): when the new front-end's output is usable,
    # none | measured | <seconds> after each image's capture (fgslam/backend/latency.py): an image reaches the
    # smoother then (its factors stay at the capture time), and so do replace-fe's / ekf-fe's PnP poses. none
    # keeps the replay results from before the latency model; compare's like-for-like rows use
    # compare.like_for_like_latency instead
    replay_latency: str | float = "none"
    # fixed-lag: states between rebases onto a new iSAM2; tuning set: benchmarks/backend_scaling.py, 2000 keyframes
    window_rebase_every: int = 40
    # keyframes over which a new window's iSAM2 is filled (0 = one batch at the rebase): 1, the window in one batch
    # and the replay at the next keyframe (tuning set; docs/decisions.md, "Fixed-lag window 6 s")
    window_catchup_steps: int = 1
    # rebase prior sigma of the boundary state's position and landmarks: fixed, exact marginals take seconds
    window_boundary_sigma_m: float = 0.01
    # the same for the boundary state's rotation and AHRS bias (rad)
    window_boundary_sigma_rad: float = 0.002
    # boundary priors from their own iSAM2 marginals instead (slow: ~0.4 s each)
    window_boundary_marginals: bool = False
    # the oldest kept state's boundary: "priors" (the sigmas above) or "marginal" (the Schur complement of the
    # factors that leave the window, as LinearContainerFactors; the landmarks keep their priors)
    window_boundary: str = "priors"
    # the navdata velocity bias is estimated from the smoothed states of this last stretch (initial value)
    bias_window_s: float = 3.0
    # estimate that bias outside the graph and subtract it from later odometry (counts vision twice: superseded)
    estimate_velocity_bias: bool = False
    # navdata velocity calibration N(i) (scale x, y; bias x, y) a graph variable of every state (a CustomFactor)
    navdata_calibration: bool = True
    # prior sigma of the scale: wide, the AR.Drone scales its optical flow by its own altitude (unknown error)
    navdata_scale_prior_sigma: float = 0.3
    # random walk of the scale: nearly constant, it is the flow camera's focal length and the altitude's scale
    navdata_scale_walk_per_sqrt_s: float = 1e-3
    # random walk of the bias (prior: navdata.vel_bias_x/y_mps): the thesis's 6 cm/s drift over about a minute
    navdata_bias_walk_mps_per_sqrt_s: float = 0.008
    # the AHRS roll/pitch bias as a variable of every state: the tilt prior is tight, the AHRS bias is not zero
    estimate_ahrs_bias: bool = True
    # prior on the first AHRS bias: about twice the simulated AHRS bias std (0.3 deg)
    ahrs_bias_prior_sigma_rad: float = 0.01
    # random walk of the AHRS bias between states: nearly constant, AR.Drone roll/pitch hold in flight (thesis)
    ahrs_bias_walk_rad_per_sqrt_s: float = 1e-4
    # robust kernel of the bias random walks (AHRS A(i), navdata N(i), sonar O(i)): none, or huber/cauchy so a bias
    # may step (a jump is an outlier of a walk) where the vision or the other sensors say so
    bias_step_kernel: str = "none"
    # width of that kernel in sigmas of the walk's step
    bias_step_k: float = 3.0
    # the walks it applies to (any of ahrs, navdata, sonar)
    bias_step_walks: tuple[str, ...] = BIAS_STEP_WALKS

    def bias_step(self, walk: str) -> tuple[str, float]:
        """The robust kernel and its width of one bias walk (``ahrs``, ``navdata``, ``sonar``)."""
        return (self.bias_step_kernel, self.bias_step_k) if walk in self.bias_step_walks else ("none", 1.0)

    def __post_init__(self) -> None:
        from fgslam.errors import ConfigError

        if not (math.isfinite(self.ba_relative_error_tol) and 0 < self.ba_relative_error_tol < 1):
            raise ConfigError("backend.ba_relative_error_tol: must be in (0, 1), "
                              f"got {self.ba_relative_error_tol!r}")
        if self.factorization not in ("CHOLESKY", "QR"):
            raise ConfigError(f"backend.factorization: must be CHOLESKY or QR, got {self.factorization!r}")
        if not (math.isfinite(self.update_iteration_step) and self.update_iteration_step >= 0):
            raise ConfigError("backend.update_iteration_step: must be >= 0 (0 = relinearize_threshold), "
                              f"got {self.update_iteration_step!r}")
        from fgslam.backend.latency import parse_latency

        parse_latency(self.replay_latency, "backend.replay_latency")
        if self.process not in (True, False, "online"):
            raise ConfigError(f"backend.process: must be true, false or online, got {self.process!r}")
        from fgslam.factors.noise import ROBUST_KERNELS

        if self.bias_step_kernel not in ROBUST_KERNELS or not self.bias_step_k > 0:
            raise ConfigError(f"backend.bias_step_kernel: must be one of {', '.join(ROBUST_KERNELS)} with bias_step_k "
                              f"> 0, got {self.bias_step_kernel!r}, {self.bias_step_k!r}")
        if not set(self.bias_step_walks) <= set(BIAS_STEP_WALKS):
            raise ConfigError(f"backend.bias_step_walks: each must be one of {', '.join(BIAS_STEP_WALKS)}, "
                              f"got {self.bias_step_walks!r}")
        if self.window_boundary not in ("priors", "marginal"):
            raise ConfigError(f"backend.window_boundary: must be priors or marginal, got {self.window_boundary!r}")
        if not self.static_alignment_s >= 0:
            raise ConfigError(f"backend.static_alignment_s: must be >= 0 (0 = off), got {self.static_alignment_s!r}")
        if not (self.takeoff_imu_threshold_mps2 >= 0 and self.takeoff_imu_max_s > 0):
            raise ConfigError("backend.takeoff_imu_threshold_mps2 must be >= 0 (0 = off) and takeoff_imu_max_s > 0, "
                              f"got {self.takeoff_imu_threshold_mps2!r} and {self.takeoff_imu_max_s!r}")
        for name in ("sonar_sigma_m", "attitude_sigma_rad", "pixel_sigma_px", "sensor_state_interval_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"backend.{name}: must be positive, got {getattr(self, name)}")
        if not (isinstance(self.update_iterations_max, int) and self.update_iterations_max >= 1):
            raise ConfigError("backend.update_iterations_max: must be an integer >= 1, "
                              f"got {self.update_iterations_max!r}")
