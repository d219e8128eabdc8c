# Back-end settings for the TU Delft AR.Drone 2.0 flight (getExpData10_29_25.mat) augmented with rendered camera
# frames (`fgslam simulate --augment`): the camera is rendered with the OptiTrack orientation, the attitude is the
# real AHRS. Figures behind each value: docs/decisions.md ("TU Delft config" entries).
# Use: fgslam replay LOG --method isam2 --out RUN --config datasets/tud_ardrone2.yaml
backend:
  # AHRS roll/pitch sigma: looser than the default 0.002 rad, the rendered camera's tilt drifts off the AHRS's
  attitude_sigma_rad: 0.01
  # prior on the first AHRS bias: wide, the AHRS roll is 0.5 deg off OptiTrack at take-off and 9 deg later
  ahrs_bias_prior_sigma_rad: 0.1
  # AHRS bias random walk: fast, so the bias follows that slowly growing offset
  ahrs_bias_walk_rad_per_sqrt_s: 0.01
  # added to every sonar range: altd reads 3.1 cm short of OptiTrack on this flight (benchmarks/noise_models.py)
  sonar_offset_m: 0.031
