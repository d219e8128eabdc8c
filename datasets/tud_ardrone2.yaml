# Back-end settings for the TU Delft AR.Drone 2.0 flight (getExpData10_29_25.mat) augmented with rendered camera
# frames (`fgslam simulate --augment`), where the camera is rendered with the OptiTrack orientation while
# attitude.csv is the real AHRS: their roll differs by 0.5 deg at take-off and up to 9 deg later (pitch up to 2 deg),
# slowly (docs/datasets.md, "Noise models"). The default attitude prior (0.01 rad) makes the graph follow the AHRS
# tilt against vision (1 deg at 0.8 m = 1.4 cm of position). Here the prior is looser. Use: fgslam replay LOG --method isam2 --out RUN --config datasets/tud_ardrone2.yaml
backend:
  attitude_sigma_rad: 0.05
