"""iSAM2 with IMU preintegration: pose, velocity and IMU bias per state (issue #4), for sources with raw IMU.

:class:`ImuIsam2Fusion` is the smoother core (:class:`~fgslam.backend.smoother.core.Smoother`) with the IMU
motion model :class:`~fgslam.backend.plugins.imu.ImuPreintegration` instead of navdata odometry; the sonar,
attitude and landmark plug-ins are the same. ``ImuFusionConfig`` holds the IMU part's settings. A failed update
is recovered from as in the core (:mod:`fgslam.backend.smoother.recovery`, which copies velocities and IMU biases
too).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fgslam.backend.config import Isam2Config
from fgslam.backend.smoother.core import Smoother
from fgslam.errors import ConfigError
from fgslam.factors.imu import ImuNoiseConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ImuFusionConfig:
    """Settings of the IMU part (SI units); the rest comes from :class:`~fgslam.backend.config.Isam2Config`."""

    # IMU noise densities and bias random walks (ImuNoiseConfig)
    noise: ImuNoiseConfig = field(default_factory=ImuNoiseConfig)
    # the first this long of IMU, vehicle at rest, gives the start tilt and bias priors (initial value)
    init_static_s: float = 0.2
    # prior on the first roll/pitch: as the iSAM2 back-end's prior_tilt_sigma_rad
    init_tilt_sigma_rad: float = 0.02
    # prior on the first velocity, at zero (initial value)
    velocity_prior_sigma_mps: float = 0.05
    # prior on the first accelerometer bias: twice the simulated bias std (0.1 m/s^2)
    accel_bias_prior_sigma_mps2: float = 0.2
    # prior on the first gyro bias: twice the simulated bias std (0.005 rad/s)
    gyro_bias_prior_sigma_radps: float = 0.01
    # navdata odometry factors beside the IMU factor: off, the IMU replaces them
    use_navdata: bool = False
    # IMU samples kept behind the newest state (as backend.navdata_buffer_s)
    imu_buffer_s: float = 5.0
    # the static start sets the accelerometer bias prior to the mean specific force minus gravity (else 0)
    static_accel_bias: bool = True

    def __post_init__(self) -> None:
        from fgslam.errors import ConfigError

        for name in ("init_static_s", "init_tilt_sigma_rad", "velocity_prior_sigma_mps",
                     "accel_bias_prior_sigma_mps2", "gyro_bias_prior_sigma_radps", "imu_buffer_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"imu.{name}: must be positive, got {getattr(self, name)}")


class ImuIsam2Fusion(Smoother):
    """The smoother with :class:`~fgslam.backend.plugins.imu.ImuPreintegration` as its motion model (a
    configuration, no overrides; see the module docstring)."""

    name = "isam2-imu"

    def __init__(self, K_px: np.ndarray | None, T_body_cam: np.ndarray | None, config: Isam2Config | None = None,
                 T_world_body0: np.ndarray | None = None, imu: ImuFusionConfig | None = None) -> None:
        if config is not None and config.window_s > 0:
            raise ConfigError("backend.window_s: the IMU back-end has no fixed-lag variant (use 0)")
        from fgslam.backend.plugins.imu import ImuPreintegration

        self.imu_config = imu or ImuFusionConfig()
        super().__init__(K_px, T_body_cam, config, T_world_body0, motion=ImuPreintegration(self.imu_config))
        self.name = "isam2-imu"

    def velocity(self) -> np.ndarray | None:
        """World velocity (m/s) of the latest state."""
        return self.motion.velocity()

    def bias(self) -> gtsam.imuBias.ConstantBias | None:
        """IMU bias estimate of the latest state."""
        return self.motion.bias()
