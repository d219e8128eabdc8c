# Back-end settings for the TU Delft AR.Drone 2.0 flight (getExpData10_29_25.mat) augmented with rendered camera
# frames (`fgslam simulate --augment`), where the camera is rendered with the OptiTrack orientation while
# attitude.csv is the real AHRS: their roll differs by 0.5 deg at take-off and up to 9 deg later (pitch up to 2 deg),
# slowly (docs/datasets.md, "Noise models"). The AHRS bias variable of each state (estimate_ahrs_bias, on by
# default) is let follow that: a wide prior (0.1 rad) and a fast random walk (0.01 rad/sqrt(s); it ends at 6.7 /
# 2.1 deg on this flight), with a looser attitude prior than the simulated AHRS's 0.002 rad.
# Use: fgslam replay LOG --method isam2 --out RUN --config datasets/tud_ardrone2.yaml
backend:
  attitude_sigma_rad: 0.01
  ahrs_bias_prior_sigma_rad: 0.1
  ahrs_bias_walk_rad_per_sqrt_s: 0.01
