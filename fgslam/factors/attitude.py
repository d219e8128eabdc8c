"""Attitude prior: roll and pitch from the onboard AHRS, yaw left free.

GTSAM's native ``AttitudeFactorPose3(key, nRef, model, bMeasured)`` constrains the direction of world up
(``nRef`` = +z) as seen in the body (``bMeasured`` = R_world_body^T e_z computed from the measured roll and
pitch): two degrees of freedom, independent of yaw, so the AHRS's drifting yaw never enters the graph.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from fgslam.factors.noise import robust
from fgslam.geometry import rot_from_euler

WORLD_UP = np.array([0.0, 0.0, 1.0])


def up_in_body(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """World up expressed in the body frame for a given roll and pitch (yaw does not change it)."""
    return rot_from_euler(roll_rad, pitch_rad, 0.0).T @ WORLD_UP


def attitude_factor(key: int, roll_rad: float, pitch_rad: float, sigma_rad: float, kernel: str | None = None,
                    k: float | None = None) -> gtsam.NonlinearFactor:
    """Roll/pitch prior on pose ``key`` with an isotropic ``sigma_rad`` on the tilt error."""
    if not all(math.isfinite(v) for v in (roll_rad, pitch_rad, sigma_rad)) or sigma_rad <= 0:
        raise ValueError(f"attitude factor needs finite angles and positive sigma, got {roll_rad}, {pitch_rad}, "
                         f"{sigma_rad}")
    model = robust(gtsam.noiseModel.Isotropic.Sigma(2, sigma_rad), kernel, k)
    return gtsam.AttitudeFactorPose3(key, gtsam.Unit3(WORLD_UP), model,
                                     gtsam.Unit3(up_in_body(roll_rad, pitch_rad)))
