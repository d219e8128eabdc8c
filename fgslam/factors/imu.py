"""IMU preintegration (GTSAM's ``PreintegratedCombinedMeasurements`` / ``CombinedImuFactor``).

For sources that give raw IMU (EuRoC, MAVLink autopilots): the samples between two states are preintegrated
on the bias estimate of the first state; the factor ties pose, velocity and bias of both states (``X``, ``V``,
``B`` keys). The world is z up, so gravity is ``(0, 0, -g)`` (``MakeSharedU``); IMU samples are body-frame (FLU)
angular rate (rad/s) and specific force (m/s^2, +g on z at rest).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np


@dataclass(frozen=True)
class ImuNoiseConfig:
    """Continuous-time IMU noise (densities) and bias random walks, SI units; defaults: a MEMS IMU (ADIS16448)."""

    # gyro white noise density: the ADIS16448's (EuRoC sensor.yaml)
    gyro_noise_density_radps_sqrt_hz: float = 1.6968e-4
    # accelerometer white noise density: the ADIS16448's (EuRoC sensor.yaml)
    accel_noise_density_mps2_sqrt_hz: float = 2.0e-3
    # gyro bias random walk: the ADIS16448's (EuRoC sensor.yaml)
    gyro_bias_walk_radps2_sqrt_hz: float = 1.9393e-5
    # accelerometer bias random walk: the ADIS16448's (EuRoC sensor.yaml)
    accel_bias_walk_mps3_sqrt_hz: float = 3.0e-3
    # preintegration's integration noise sigma (dimensionless): GTSAM's ImuFactor examples (covariance 1e-8)
    integration_sigma: float = 1e-4
    # gravity: the standard 9.81 m/s^2
    gravity_mps2: float = 9.81


def preintegration_params(noise: ImuNoiseConfig | None = None) -> gtsam.PreintegrationCombinedParams:
    """GTSAM parameters for a z-up world."""
    n = noise or ImuNoiseConfig()
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(n.gravity_mps2)
    p.setGyroscopeCovariance(np.eye(3) * n.gyro_noise_density_radps_sqrt_hz**2)
    p.setAccelerometerCovariance(np.eye(3) * n.accel_noise_density_mps2_sqrt_hz**2)
    p.setIntegrationCovariance(np.eye(3) * n.integration_sigma**2)
    p.setBiasOmegaCovariance(np.eye(3) * n.gyro_bias_walk_radps2_sqrt_hz**2)
    p.setBiasAccCovariance(np.eye(3) * n.accel_bias_walk_mps3_sqrt_hz**2)
    return p


def preintegrate(t_ns: np.ndarray, imu: np.ndarray, t_from_ns: int, t_to_ns: int,
                 params: gtsam.PreintegrationCombinedParams,
                 bias: gtsam.imuBias.ConstantBias | None = None) -> gtsam.PreintegratedCombinedMeasurements:
    """Preintegrate the samples of ``imu`` ((N, 6): w [rad/s], a [m/s^2]) over ``[t_from_ns, t_to_ns]``.

    Each sample is held until the next one (zero-order hold); the first and last intervals are cut at the ends.
    """
    pim = gtsam.PreintegratedCombinedMeasurements(params, bias or gtsam.imuBias.ConstantBias())
    t = np.asarray(t_ns, dtype=np.int64)
    i0 = max(int(np.searchsorted(t, t_from_ns, side="right")) - 1, 0)
    i1 = int(np.searchsorted(t, t_to_ns, side="left"))
    for i in range(i0, min(i1, len(t))):
        start = max(int(t[i]), t_from_ns)
        end = min(int(t[i + 1]) if i + 1 < len(t) else t_to_ns, t_to_ns)
        dt = (end - start) / 1e9
        if dt > 0:
            pim.integrateMeasurement(imu[i, 3:6], imu[i, 0:3], dt)
    return pim


def imu_factor(pim: gtsam.PreintegratedCombinedMeasurements, pose_i: int, vel_i: int, pose_j: int, vel_j: int,
               bias_i: int, bias_j: int) -> gtsam.CombinedImuFactor:
    """The combined IMU factor between states i and j (bias random walk included)."""
    return gtsam.CombinedImuFactor(pose_i, vel_i, pose_j, vel_j, bias_i, bias_j, pim)
