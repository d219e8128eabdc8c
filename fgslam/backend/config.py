"""Settings of the fusion back-end (the ``backend`` section of :class:`fgslam.config.Config`).

Kept free of heavy imports (no gtsam) so that loading a configuration stays cheap.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class NavdataNoiseConfig:
    """Noise of navdata odometry, SI units (how each enters: :mod:`fgslam.factors.navdata`)."""

    vel_noise_density_m2ps: float = 0.025**2 * 0.15
    vel_bias_x_mps: float = 0.01
    vel_bias_y_mps: float = 0.06
    vel_bias_z_mps: float = 0.02
    yaw_rate_sigma_radps: float = 0.01
    tilt_sigma_rad: float = 0.01
    min_sigma_m: float = 1e-3
    min_sigma_rad: float = 1e-4
    robust_kernel: str = "none"
    robust_k: float = 3.0
    max_gap_s: float = 0.1
    # the AR.Drone re-references its yaw at take-off (a step of -143 deg in one 5 ms sample on the TU Delft
    # flight): a change of the navdata yaw between consecutive samples larger than max(yaw_step_rad,
    # max_yaw_rate_radps * dt) is taken as such a step and removed (0 = keep the yaw as reported)
    yaw_step_rad: float = 0.2
    max_yaw_rate_radps: float = 7.0
    # a navdata vz of exactly 0 is no measurement (ardrone_autonomy's AR.Drone logs report none): the odometry's
    # vertical sigma grows by this much per second of such samples, so the sonar (and vision) decide the height
    # instead of the odometry holding it (the TU Delft take-off: 0 -> 0.85 m in 1 s against vz = 0); 0 = trust it
    vz_unreported_sigma_mps: float = 0.5


@dataclass(frozen=True)
class Isam2Config:
    """Settings of the iSAM2 smoother (the ``backend`` section); sigmas in SI units, pixels undistorted."""

    navdata: NavdataNoiseConfig = field(default_factory=NavdataNoiseConfig)
    sonar_sigma_m: float = 0.02
    sonar_kernel: str = "huber"
    sonar_k: float = 1.5
    sonar_max_dt_s: float = 0.06
    sonar_gate_m: float = 0.12
    sonar_reaccept_s: float = 2.0
    sonar_max_climb_mps: float = 0.7
    sonar_min_range_m: float = 0.1
    # added to every sonar range (a sonar that reads short of the body frame's height: -3.1 cm on the TU Delft flight)
    sonar_offset_m: float = 0.0
    # until tracking has landmarks (take-off), navdata vz reported as exactly 0 (the firmware of real AR.Drone logs)
    # is replaced by the slope of the plausible sonar heights over the last sonar_vz_window_s (0 = keep vz as
    # reported): with vz = 0 the odometry held the height through the take-off and the sonar factors pulled it up
    # over seconds. (Kept in flight, its lag and noise made the odometry fight vision: tracking lost for 2 s.)
    sonar_vz_window_s: float = 0.2
    # with an IMU stream and navdata vz reported as exactly 0, the take-off's climb comes from the IMU until the
    # sonar reads (fgslam.backend.climb): a climb starts when the vertical specific force exceeds its median at
    # rest by this much (m/s^2; 0 = off) and is integrated for at most takeoff_imu_max_s. (TU Delft flight: the
    # sonar reads 0 up to 0.3 m, reached 0.7 s after lift-off, and vision started only with the sonar)
    takeoff_imu_threshold_mps2: float = 0.4
    takeoff_imu_max_s: float = 3.0
    # the initial alignment (s; 0 = off). On the floor (first navdata sample's sonar below sonar_min_range_m) the
    # first state waits this long for IMU samples; at rest their gravity direction is its roll/pitch and the AHRS
    # bias starts at the AHRS minus that (AR.Drone navdata angles are relative to its flat trim: 1.2 deg off
    # OptiTrack at rest on the TU Delft flight, the accelerometer 0.5 deg). In the air the first state is made at
    # once (the front-end's first image needs its pose) and this long after, the mean navdata altitude of the
    # interval gives it its height; the output then starts with the first state's pose at its time (the origin of
    # the estimate's frame), the poses before were the front-end's prediction only
    static_alignment_s: float = 0.1
    # the AHRS's white noise averaged over attitude_average_s, with its bias a variable (estimate_ahrs_bias); a
    # looser prior lets the drone tilt against the AHRS where a camera over a plane cannot tell tilt from a shift
    attitude_sigma_rad: float = 0.002
    attitude_max_dt_s: float = 0.03
    # the attitude factor of a state measures the mean AHRS roll/pitch within attitude_average_s / 2 of it (it
    # waits for the samples after the state); 0 = the sample nearest in time (within attitude_max_dt_s)
    attitude_average_s: float = 0.2
    pixel_sigma_px: float = 1.0
    pixel_kernel: str = "huber"
    pixel_k: float = 2.0
    min_landmark_observations: int = 2
    max_observations_per_keyframe: int = 100
    # landmarks within floor_gate_m of the floor lie on it (Huber). 3 mm bent the map less between loop closures
    # (own 40 s flight, seed 0, ATE on the first position and yaw 1.01 -> 0.84 cm; cluttered-y-2m drift 0.53 ->
    # 0.44 %) but made the landmarks relinearise more often: benchmarks/backend_scaling.py at 2000 keyframes
    # p50 / p99 7.8 / 33 -> 10.8 / 56 ms, over the scaling limit
    landmark_floor_sigma_m: float = 0.01
    landmark_floor_kernel: str = "huber"
    landmark_floor_k: float = 1.345
    floor_z_m: float = 0.0
    # a weak prior around each landmark's initial position (0 = none): keeps a landmark whose rays degenerate
    # from making the system indeterminate
    landmark_prior_sigma_m: float = 0.0
    floor_gate_m: float = 0.05
    min_triangulation_deg: float = 3.0
    same_state_tolerance_s: float = 0.003
    # a keyframe stamped up to this far after the newest navdata sample waits for navdata to reach its time
    keyframe_wait_s: float = 0.2
    max_landmark_reproj_px: float = 4.0
    prior_position_sigma_m: float = 0.001
    # height of the first state. In the air it is the mean navdata altitude of the alignment (static_alignment_s;
    # ~20 samples of 3 mm white noise in the simulator, so ~1 mm), on the floor the first sample's (<= 0:
    # prior_position_sigma_m, and no alignment in the air: the first sample's). Vision ties every later height to
    # it: at one sample, square-loop-4m's first was 6 mm off and its states sat 5 mm high all flight, a 0.4 % scale
    # error of the map (keyframe ATE 0.37 cm; 0.14 cm from the mean). Looser (5 mm, 2 cm), the sonar moved the
    # later states but not the first output, which the anchored ATE carries over the flight (hover-60s, with the
    # first output then at the first state after the interval: 0.28 / 0.30 cm against 0.13 cm)
    prior_height_sigma_m: float = 0.001
    prior_rotation_sigma_rad: float = 0.001
    # roll/pitch of the first state: the AHRS's (biased) tilt is only a loose start, vision + floor refine it
    prior_tilt_sigma_rad: float = 0.02
    sensor_state_interval_s: float = 0.25
    # tracking frames (not keyframes) become states this often, observing the landmarks already in the graph
    # (0 = states at keyframes only); they need frame_state_min_observations such landmarks
    frame_state_interval_s: float = 0.0
    frame_state_min_observations: int = 20
    frame_state_max_observations: int = 30
    # tracking frames: a motion-only refinement against the graph's landmarks re-anchors the high-rate output
    # (fgslam.factors.projection.refine_pose_on_points, in numpy). 150 observations instead of 60: own 40 s flight
    # ATE on the first position and yaw, seeds 0-4, 1.013 / 0.619 / 1.024 / 1.146 / 1.438 -> 0.824 / 0.605 /
    # 1.003 / 1.160 / 1.468 cm (mean 1.048 -> 1.012); square-loop-4m and translate-y-2m by at most 0.012 cm
    track_frames: bool = True
    track_max_observations: int = 150
    track_max_correction_m: float = 0.1
    track_min_landmark_observations: int = 6
    # the high-rate output takes each re-anchoring (a new state, a tracking frame's refinement) in linearly over
    # this long instead of as a step: the step between the old and the new prediction is carried as an offset
    # that falls to zero (0 = re-anchor at once). About one camera frame: longer, the output lags the corrections
    # of the navdata drift (own 40 s flight, seed 0: max_jump 1.72 -> 0.30 cm at 0.03 s, ATE unchanged; 0.1 s
    # cost +0.04 cm ATE on translate-y-2m, 0.2 s +0.13 cm)
    output_blend_s: float = 0.03
    # until the first landmarks are in the graph, a tracking frame becomes a state this often
    bootstrap_state_interval_s: float = 0.1
    # after each graph update the front-end's landmarks move to their estimates (its PnP poses, new landmarks
    # and re-acquisitions then live in the graph's map, not in the front-end's own drifting one)
    sync_frontend_map: bool = True
    camera_timeout_s: float = 1.0
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    # an update is one Gauss-Newton step; while a variable it touched has a step left beyond relinearize_threshold
    # (it would be relinearized at the next update) the smoother iterates again, up to this many steps in all
    update_iterations_max: int = 2
    factorization: str = "CHOLESKY"
    navdata_buffer_s: float = 5.0
    use_vision: bool = True
    min_vision_height_m: float = 0.25
    # fixed-lag variant: keep only the last window_s of states (0 = full smoother); restart iSAM2 on the window
    # every window_rebase_every states. Each rebase puts its work on about five keyframes (planning, two chunks,
    # the replay, the first update of the new tree and the old one's destructor: 11-38 ms each), so it sets
    # how many updates are heavy. benchmarks/backend_scaling.py at 2000 keyframes, p50 / p99 ms: 20 gave
    # 7.9-11.8 / 40-58, 40 gives 7.3-9.4 / 32-41 (6 of 7 runs; 12.9 / 62 in a slow phase of the VM), 60 gave
    # 9.1-11.9 / 55-58 (the current tree spans window_s + window_rebase_every states, 20 s here); TU Delft
    # fixed-lag ATE unchanged (2.1-2.2 cm).
    window_s: float = 0.0
    window_rebase_every: int = 40
    # the new window's iSAM2 is filled over this many keyframes while the current one goes on (0: rebuilt in
    # one batch at the keyframe that triggers it; benchmarks/backend_scaling.py: 2 gives the lowest p99 that
    # leaves p50 alone)
    window_catchup_steps: int = 2
    # boundary landmarks of a rebase: a prior at their estimate with this sigma, or (slow) their own marginal
    window_boundary_sigma_m: float = 0.01
    window_boundary_sigma_rad: float = 0.002
    window_boundary_marginals: bool = False
    bias_window_s: float = 3.0
    estimate_velocity_bias: bool = True
    # the AHRS roll/pitch bias as a variable of every state (fgslam.factors.attitude): a prior of
    # ahrs_bias_prior_sigma_rad on the first, a random walk of ahrs_bias_walk_rad_per_sqrt_s between states
    estimate_ahrs_bias: bool = True
    ahrs_bias_prior_sigma_rad: float = 0.01
    ahrs_bias_walk_rad_per_sqrt_s: float = 1e-4

    def __post_init__(self) -> None:
        from fgslam.errors import ConfigError

        if self.factorization not in ("CHOLESKY", "QR"):
            raise ConfigError(f"backend.factorization: must be CHOLESKY or QR, got {self.factorization!r}")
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
