"""The navdata velocity calibration as a graph variable: the factor's error and Jacobians, and the integrator."""

from __future__ import annotations

import gtsam
import numpy as np

from fgslam.backend.config import NavdataNoiseConfig
from fgslam.factors.keys import N, X
from fgslam.factors.navdata import NavdataIntegrator, calibrated_odometry_factor, calibration_translation


def _integrated(scale=(1.0, 1.0), bias=(0.0, 0.0), airborne=True) -> NavdataIntegrator:
    integ = NavdataIntegrator(NavdataNoiseConfig())
    integ.reset(0, 0.01, -0.02, 0.3, vel_bias_mps=np.array([bias[0], bias[1], 0.0]), vel_scale=np.array(scale))
    rng = np.random.default_rng(3)
    for k in range(1, 41):
        v = rng.normal(0.0, 0.3, 3)
        integ.add(k * 5_000_000, *v, 0.01, -0.02, 0.3 + 0.004 * k, airborne=airborne)
    return integ


def test_the_calibrated_translation_is_the_integrators_under_that_calibration() -> None:
    raw = _integrated()
    c = np.array([1.2, 0.9, 0.03, -0.05])
    corrected = _integrated(scale=c[:2], bias=c[2:])
    p, _ = calibration_translation(c, raw._P_axes, raw._R_dt, raw._p_fixed)
    np.testing.assert_allclose(p, corrected.delta().translation(), atol=1e-12)


def test_landed_samples_take_no_calibration() -> None:
    landed = _integrated(scale=(1.5, 1.5), bias=(0.1, 0.1), airborne=False)
    plain = _integrated(airborne=False)
    np.testing.assert_allclose(landed.delta().translation(), plain.delta().translation(), atol=1e-12)
    assert not landed.horizontal_motion


def test_calibrated_factor_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(0)
    R = gtsam.Rot3.RzRyRx(0.01, -0.02, 0.3).matrix()
    f = calibrated_odometry_factor(X(0), X(1), N(0), R, rng.normal(size=(3, 3)) * 0.1,
                                   rng.normal(size=(3, 3)) * 0.1, np.full(6, 0.01))
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, 0.2, 0.3), np.array([1.0, 2.0, 3.0])))
    v.insert(X(1), gtsam.Pose3(gtsam.Rot3.RzRyRx(0.12, 0.18, 0.6), np.array([1.1, 2.05, 3.0])))
    v.insert(N(0), np.array([1.1, 0.9, 0.01, -0.02]))
    A, _ = f.linearize(v).jacobian()
    e0 = f.unwhitenedError(v)
    cols = []
    for key, dim in ((X(0), 6), (X(1), 6), (N(0), 4)):
        for d in range(dim):
            dx = np.zeros(dim)
            dx[d] = 1e-6
            vv = gtsam.Values(v)
            vv.update(key, v.atPose3(key).retract(dx) if dim == 6 else v.atVector(key) + dx)
            cols.append((f.unwhitenedError(vv) - e0) / 1e-6)
    np.testing.assert_allclose(A * 0.01, np.array(cols).T, atol=1e-5)


def test_the_factor_is_zero_at_the_integrated_pose() -> None:
    integ = _integrated()
    f = integ.calibrated_factor(X(0), X(1), N(0))
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3())
    v.insert(X(1), integ.delta())
    v.insert(N(0), np.array([1.0, 1.0, 0.0, 0.0]))
    np.testing.assert_allclose(f.unwhitenedError(v), np.zeros(6), atol=1e-9)
