# Back-end settings for the TU Delft AR.Drone 2.0 flight (getExpData10_29_25.mat) augmented with rendered camera
# frames (`fgslam simulate --augment`), where the camera is rendered with the OptiTrack orientation while
# attitude.csv is the real AHRS: their roll differs by 0.5 deg at take-off and up to 9 deg later (pitch up to 2 deg),
# slowly (docs/datasets.md, "Noise models"). The AHRS bias variable of each state (estimate_ahrs_bias, on by
# default) is let follow that: a wide prior (0.1 rad) and a fast random walk (0.01 rad/sqrt(s); it ends at 6.7 /
# 2.1 deg on this flight), with a looser attitude prior than the simulated AHRS's 0.002 rad.
# The AR.Drone's altd reads 3.1-3.2 cm short of the OptiTrack height in flight (benchmarks/noise_models.py; measured
# on this flight, the only one with mocap): sonar_offset_m adds it back. Without it the fixed-lag ATE is 8-12 cm
# (augment seeds 0 / 1 / 2) instead of 2.1-2.2 cm: the sonar then disagrees with the take-off's IMU climb and with
# vision over the floor. Vision starts at the default 0.25 m: with the take-off climb from the IMU the states have
# their height before the sonar reads (0.15 m, this file's value before, gave 2.1 cm on seed 0, but 41 cm and 82
# recoveries on seed 1 without the static alignment, where vision from 18 cm above that floor turned the system
# indeterminate).
# Fixed-lag ATE over three augment seeds (0, 1, 2): 2.16 / 2.21 / 2.08 cm (docs/datasets.md); isam2 2.0 / 2.2 / 2.1.
# Use: fgslam replay LOG --method isam2 --out RUN --config datasets/tud_ardrone2.yaml
backend:
  attitude_sigma_rad: 0.01
  ahrs_bias_prior_sigma_rad: 0.1
  ahrs_bias_walk_rad_per_sqrt_s: 0.01
  sonar_offset_m: 0.031
