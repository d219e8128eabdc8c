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


# GTSAM's BarometricFactor is the native "z + bias = h" factor; it takes h as a pressure (kPa) whose standard-
# atmosphere height is h. A sonar height with a bias variable goes in as that pressure (no Python CustomFactor).
_HEIGHT_OF = gtsam.BarometricFactor(0, 1, 101.29, gtsam.noiseModel.Isotropic.Sigma(1, 1.0)).heightOut


def pressure_of_height_kpa(h_m: float) -> float:
    """The pressure whose height in GTSAM's standard atmosphere (``BarometricFactor.heightOut``) is ``h_m``
    (Newton on heightOut from the barometric formula's value; within 1e-9 m)."""
    p = 101.29 * (1.0 - h_m / 44330.0) ** 5.255
    for _ in range(6):
        dh = _HEIGHT_OF(p) - h_m
        if abs(dh) < 1e-10:
            break
        slope = (_HEIGHT_OF(p + 1e-4) - _HEIGHT_OF(p - 1e-4)) / 2e-4
        p -= dh / slope
    return p


def biased_altitude_factor(key: int, bias_key: int, z_m: float, sigma_m: float, kernel: str | None = "huber",
                           k: float | None = 1.345) -> gtsam.NonlinearFactor:
    """Factor on ``z(key) + bias(bias_key) = z_m`` (the sonar's height with its bias a variable, in m)."""
    if not (math.isfinite(z_m) and math.isfinite(sigma_m)) or sigma_m <= 0:
        raise ValueError(f"altitude factor needs finite z and positive sigma, got z={z_m}, sigma={sigma_m}")
    model = robust(gtsam.noiseModel.Isotropic.Sigma(1, sigma_m), kernel, k)
    return gtsam.BarometricFactor(key, bias_key, pressure_of_height_kpa(z_m), model)


def ground_floor_factor(landmark_key: int, bias_key: int, floor_z_m: float, sigma_m: float,
                        kernel: str | None = "huber", k: float | None = 1.345) -> gtsam.NonlinearFactor:
    """A landmark on the ground under a state: ``z(landmark) = floor_z_m - bias(bias_key)``, the state's sonar bias
    being minus the ground's height there (range = z - ground). A ``gtsam.CustomFactor`` (no native Point3 +
    double factor); error in m."""
    if not (math.isfinite(floor_z_m) and math.isfinite(sigma_m)) or sigma_m <= 0:
        raise ValueError(f"ground floor factor needs finite z and positive sigma, got {floor_z_m}, {sigma_m}")
    z0 = float(floor_z_m)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        keys = this.keys()
        pz = float(values.atPoint3(keys[0])[2])
        b = float(values.atDouble(keys[1]))
        if H is not None:
            H[0] = np.array([[0.0, 0.0, 1.0]])
            H[1] = np.array([[1.0]])
        return np.array([pz + b - z0])

    model = robust(gtsam.noiseModel.Isotropic.Sigma(1, sigma_m), kernel, k)
    return gtsam.CustomFactor(model, [landmark_key, bias_key], error)
