# Back-end settings for the TU Delft AR.Drone 2.0 flight (getExpData10_29_25.mat) augmented with rendered camera
# frames (`fgslam simulate --augment`): the camera is rendered with the OptiTrack orientation, the attitude is the
# real AHRS. Figures behind each value: docs/decisions.md ("The TU Delft flight's remaining error" and the
# "TU Delft config" entries).
# Use: fgslam replay LOG --method fixed-lag --out RUN --config datasets/tud_ardrone2.yaml
backend:
  # AHRS bias: the AR.Drone drift the 2016 thesis measured (Table B.1: 0.06 rad in a minute, a first bias up to
  # 0.044 rad); the drone tilts into the wind by up to 9 deg while its AHRS reads level
  ahrs_bias_prior_sigma_rad: 0.044
  ahrs_bias_walk_rad_per_sqrt_s: 0.008
  # added to every sonar range: altd reads 3.1 cm short of OptiTrack on this flight (benchmarks/noise_models.py);
  # measured on the flight it scores, the one real flight with motion capture
  sonar_offset_m: 0.031
