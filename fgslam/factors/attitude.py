"""Attitude prior: roll and pitch from the onboard AHRS, yaw left free.

GTSAM's native ``AttitudeFactorPose3(key, nRef, model, bMeasured)`` constrains the direction of world up
(``nRef`` = +z) as seen in the body (``bMeasured`` = R_world_body^T e_z computed from the measured roll and
pitch): two degrees of freedom, independent of yaw, so the AHRS's drifting yaw never enters the graph.

**With the AHRS's bias as a variable** (:func:`biased_attitude_factor`): the AR.Drone's roll and pitch carry a
constant offset of a few tenths of a degree (0.8 deg on the TU Delft flight), a camera over a plane cannot
tell a small roll from a sideways shift of ``height x roll``, so a biased tilt prior moves the map sideways by
millimetres per metre of height. The bias ``b`` (roll, pitch) becomes a ``Point2`` variable of each state,
tied to its neighbour's by a random walk (:func:`ahrs_bias_walk`), and the measured angles are the state's
roll/pitch (ZYX Euler, as the AHRS reports them) plus ``b``; vision, the floor and the sonar then tell
the bias from the tilt. It is a ``gtsam.CustomFactor`` (~10 us per linearisation, one per state).
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from fgslam.factors.noise import robust
from fgslam.geometry import rot_from_euler, wrap_angle

WORLD_UP = np.array([0.0, 0.0, 1.0])


def up_in_body(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """World up expressed in the body frame for a given roll and pitch (yaw does not change it)."""
    return rot_from_euler(roll_rad, pitch_rad, 0.0).T @ WORLD_UP


def biased_attitude_factor(pose_key: int, bias_key: int, roll_rad: float, pitch_rad: float, sigma_rad: float,
                           kernel: str | None = None, k: float | None = None) -> gtsam.NonlinearFactor:
    """Measured (roll, pitch) = the pose's ZYX roll/pitch + the bias ``Point2`` at ``bias_key``; error in rad."""
    if not all(math.isfinite(v) for v in (roll_rad, pitch_rad, sigma_rad)) or sigma_rad <= 0:
        raise ValueError(f"attitude factor needs finite angles and positive sigma, got {roll_rad}, {pitch_rad}, "
                         f"{sigma_rad}")
    measured = (float(roll_rad), float(pitch_rad))

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        keys = this.keys()
        R = values.atPose3(keys[0]).rotation().matrix()
        b = values.atPoint2(keys[1])
        roll = math.atan2(R[2, 1], R[2, 2])
        pitch = -math.asin(max(-1.0, min(1.0, R[2, 0])))
        if H is not None:
            # d(roll, pitch) / d(body rotation): the first two rows of the inverse Euler-rate matrix
            sr, cr, tp = math.sin(roll), math.cos(roll), math.tan(pitch)
            H[0] = np.array([[1.0, sr * tp, cr * tp, 0.0, 0.0, 0.0], [0.0, cr, -sr, 0.0, 0.0, 0.0]])
            H[1] = np.eye(2)
        return wrap_angle(np.array([roll + b[0] - measured[0], pitch + b[1] - measured[1]]))

    model = robust(gtsam.noiseModel.Isotropic.Sigma(2, sigma_rad), kernel, k)
    return gtsam.CustomFactor(model, [pose_key, bias_key], error)


def ahrs_bias_prior(bias_key: int, sigma_rad: float, bias_rad: np.ndarray | None = None) -> gtsam.NonlinearFactor:
    """Prior on an AHRS bias variable (zero unless ``bias_rad`` is given)."""
    b = np.zeros(2) if bias_rad is None else np.asarray(bias_rad, dtype=float)
    return gtsam.PriorFactorPoint2(bias_key, b, gtsam.noiseModel.Isotropic.Sigma(2, sigma_rad))


def ahrs_bias_walk(key_from: int, key_to: int, walk_rad_per_sqrt_s: float, dt_s: float, kernel: str | None = None,
                   k: float | None = None) -> gtsam.NonlinearFactor:
    """Random walk between the AHRS bias of consecutive states ``dt_s`` apart (robust: a step may pass)."""
    sigma = max(walk_rad_per_sqrt_s * math.sqrt(max(dt_s, 0.0)), 1e-7)
    return gtsam.BetweenFactorPoint2(key_from, key_to, np.zeros(2),
                                     robust(gtsam.noiseModel.Isotropic.Sigma(2, sigma), kernel, k))


def attitude_factor(key: int, roll_rad: float, pitch_rad: float, sigma_rad: float, kernel: str | None = None,
                    k: float | None = None) -> gtsam.NonlinearFactor:
    """Roll/pitch prior on pose ``key`` with an isotropic ``sigma_rad`` on the tilt error."""
    if not all(math.isfinite(v) for v in (roll_rad, pitch_rad, sigma_rad)) or sigma_rad <= 0:
        raise ValueError(f"attitude factor needs finite angles and positive sigma, got {roll_rad}, {pitch_rad}, "
                         f"{sigma_rad}")
    model = robust(gtsam.noiseModel.Isotropic.Sigma(2, sigma_rad), kernel, k)
    return gtsam.AttitudeFactorPose3(key, gtsam.Unit3(WORLD_UP), model,
                                     gtsam.Unit3(up_in_body(roll_rad, pitch_rad)))
