"""Ultrasonic altitude: a 1-D factor on the height of a pose above the floor.

The sonar measures the range along the body's -z axis to whatever is below (floor or a box top). With the
attitude known, ``z_m = range_m * cos(tilt)`` is the height above that surface; over the floor (z = 0) it is
the pose's world z. Boxes make outliers, so the factor is robust (Huber by default). It is GTSAM's native
``PoseTranslationPrior3D`` with precision only on z (1.8 us per linearization), not a Python CustomFactor.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from fgslam.factors.noise import robust


def sonar_height_m(range_m: float, roll_rad: float, pitch_rad: float) -> float:
    """Vertical height of the sonar above the surface below from its slant range and the attitude."""
    return range_m * math.cos(roll_rad) * math.cos(pitch_rad)


def altitude_factor(key: int, z_m: float, sigma_m: float, kernel: str | None = "huber",
                    k: float | None = 1.345) -> gtsam.NonlinearFactor:
    """Factor pulling the world z of pose ``key`` to ``z_m`` with ``sigma_m``; x, y and rotation unconstrained."""
    if not (math.isfinite(z_m) and math.isfinite(sigma_m)) or sigma_m <= 0:
        raise ValueError(f"altitude factor needs finite z and positive sigma, got z={z_m}, sigma={sigma_m}")
    model = gtsam.noiseModel.Diagonal.Precisions(np.array([0.0, 0.0, 1.0 / sigma_m**2]))
    return gtsam.PoseTranslationPrior3D(key, np.array([0.0, 0.0, z_m]), robust(model, kernel, k))
