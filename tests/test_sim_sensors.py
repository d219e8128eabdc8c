"""Tests of fgslam.sim.sensors."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from fgslam.sim.scenarios import get_scenario
from fgslam.sim.sensors import (
    SensorModelConfig,
    SensorStreams,
    gauss_markov,
    sample_times,
    simulate_sensors,
    sonar_range,
)
from fgslam.sim.trajectory import SimTrajectory, Waypoint, min_jerk_trajectory, static_trajectory
from fgslam.types import Sensor


def flat_floor(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.zeros_like(np.asarray(x, dtype=float))


def box_floor(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A 0.4 m high box over x in [0.8, 1.2] (all y)."""
    x = np.asarray(x, dtype=float)
    return np.where((x >= 0.8) & (x <= 1.2), 0.4, 0.0)


def _simulate(traj: SimTrajectory, seed: int = 0, surface=flat_floor, **overrides: object) -> SensorStreams:
    return simulate_sensors(traj, surface, SensorModelConfig(**overrides), np.random.default_rng(seed))


def integrate_navdata_xy(streams: SensorStreams) -> np.ndarray:
    """Dead-reckoned (x, y) from navdata body velocities rotated by navdata yaw (the 2016 baseline)."""
    nav = streams.navdata
    dt = np.diff(streams.navdata_t_ns) * 1e-9
    yaw = nav[:-1, 5] - nav[0, 5]
    vx, vy = nav[:-1, 0], nav[:-1, 1]
    step = np.stack([np.cos(yaw) * vx - np.sin(yaw) * vy, np.sin(yaw) * vx + np.cos(yaw) * vy], 1) * dt[:, None]
    return np.vstack([np.zeros((1, 2)), np.cumsum(step, axis=0)])


def test_rates_and_timestamps_match_config() -> None:
    traj = static_trajectory((0.0, 0.0, 1.0), 10.0)
    cfg = dict(navdata_rate_hz=200.0, altitude_rate_hz=25.0, attitude_rate_hz=50.0, imu_rate_hz=333.0,
               groundtruth_rate_hz=120.0, imu_enabled=True)
    s = _simulate(traj, **cfg)
    for t_ns, rate in ((s.navdata_t_ns, 200.0), (s.altitude_t_ns, 25.0), (s.attitude_t_ns, 50.0),
                       (s.imu_t_ns, 333.0), (s.groundtruth_t_ns, 120.0)):
        assert t_ns is not None and t_ns.dtype == np.int64
        n = int(math.floor(10.0 * rate + 1e-9)) + 1
        assert len(t_ns) == n
        np.testing.assert_array_equal(t_ns, [round(k * 1e9 / rate) for k in range(n)])
    assert s.navdata.shape == (2001, 9) and s.altitude_m.shape == (251,)
    assert s.attitude.shape == (501, 3) and s.imu is not None and s.imu.shape == (3331, 6)
    assert s.groundtruth.shape == (1201, 7) and np.all(s.groundtruth[:, 3] >= 0.0)
    assert np.all(s.navdata[:, 8] == 3)
    assert np.all(np.diff(s.navdata[:, 7]) <= 0.0) and s.navdata[0, 7] > s.navdata[-1, 7]
    assert _simulate(traj).imu is None
    t_s, t_ns = sample_times(1.0, 30.0)
    assert len(t_s) == 31 and t_ns[1] == 33_333_333 and t_ns[2] == 66_666_667


def test_deterministic_by_seed() -> None:
    traj = get_scenario("hover-60s").trajectory(0)
    a, b, c = (_simulate(traj, seed, imu_enabled=True) for seed in (5, 5, 6))
    for f in dataclasses.fields(SensorStreams):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        np.testing.assert_array_equal(va, vb, err_msg=f.name)
    assert not np.array_equal(a.navdata, c.navdata)
    # the IMU switch does not change the other streams' realisation
    d = _simulate(traj, 5, imu_enabled=False)
    np.testing.assert_array_equal(a.navdata, d.navdata)
    np.testing.assert_array_equal(a.altitude_m, d.altitude_m)


def test_velocity_bias_statistics_over_seeds() -> None:
    traj = static_trajectory((0.0, 0.0, 1.0), 10.0)
    cfg = SensorModelConfig()
    starts, changes, means_err = [], [], []
    for seed in range(300):
        s = simulate_sensors(traj, flat_floor, cfg, np.random.default_rng(seed))
        bias = s.navdata_vel_bias_mps
        starts.append(bias[0])
        changes.append(bias[-1] - bias[0])
        means_err.append(s.navdata[:, :2].mean(axis=0) - bias.mean(axis=0))
    std0 = np.std(starts, axis=0)
    assert std0[0] == pytest.approx(0.01, rel=0.2)
    assert std0[1] == pytest.approx(0.06, rel=0.2)
    # over 10 s with tau = 60 s the bias is mostly the offset drawn at the start
    expected_change = math.sqrt(2.0 * (1.0 - math.exp(-10.0 / 60.0)))
    assert np.std(changes, axis=0)[1] / std0[1] == pytest.approx(expected_change, rel=0.25)
    assert np.std(changes, axis=0)[1] < 0.7 * std0[1]
    # white noise averages out: the mean reading is the bias
    assert np.max(np.abs(means_err)) < 0.01


def test_gauss_markov_is_stationary() -> None:
    x = gauss_markov(np.random.default_rng(0), 200_000, 0.01, np.array([2.0]), 0.5)
    assert np.std(x) == pytest.approx(2.0, rel=0.05)
    lag = int(0.5 / 0.01)
    rho = np.corrcoef(x[:-lag, 0], x[lag:, 0])[0, 1]
    assert rho == pytest.approx(math.exp(-1.0), abs=0.05)


def test_attitude_noise_bias_and_yaw_drift() -> None:
    traj = static_trajectory((0.0, 0.0, 1.0), 30.0, yaw_rad=0.3)
    biases, drifts = [], []
    for seed in range(100):
        s = _simulate(traj, seed)
        err = s.attitude[:, :2]  # true roll/pitch are 0
        biases.append(err.mean(axis=0))
        assert np.std(err - err.mean(axis=0)) == pytest.approx(math.radians(0.1), rel=0.2)
        drifts.append(s.navdata_yaw_drift_rad[-1])
        yaw_err = (s.navdata[:, 5] - 0.3 - s.navdata_yaw_drift_rad + np.pi) % (2 * np.pi) - np.pi
        assert np.std(yaw_err) < math.radians(0.2)
    assert np.std(biases) == pytest.approx(math.radians(0.3), rel=0.25)
    # drift after 30 s: about 0.3 deg/s * 30 s = 9 deg (1 sigma)
    assert math.radians(5.0) < np.std(drifts) < math.radians(14.0)


def test_sonar_over_a_box_reads_the_box_top() -> None:
    traj = min_jerk_trajectory((0.0, 0.0, 1.0), [Waypoint((2.0, 0.0, 1.0), move_s=8.0, hold_s=1.0)])
    s = _simulate(traj, surface=box_floor, sonar_outlier_probability=0.0)
    t = s.altitude_t_ns * 1e-9
    x = traj.position(t)[:, 0]
    over_box = (x > 0.9) & (x < 1.1)
    assert over_box.sum() > 3
    np.testing.assert_allclose(s.altitude_m[over_box], 0.6, atol=0.05)
    far = (x < 0.5) | (x > 1.5)
    np.testing.assert_allclose(s.altitude_m[far], 1.0 / np.cos(np.abs(traj.euler(t[far])[:, 1])), atol=0.05)
    # the true range divides by cos(tilt)
    r = sonar_range(traj, flat_floor, np.array([2.0]))
    assert r[0] == pytest.approx(1.0 / math.cos(traj.euler(2.0)[0, 1]), rel=1e-9)
    assert r[0] > 1.0
    # navdata altitude (onboard estimate) is vertical height, low-passed: it also follows the box
    nav_x = traj.position(s.navdata_t_ns * 1e-9)[:, 0]
    assert np.median(s.navdata[(nav_x > 0.95) & (nav_x < 1.1), 6]) == pytest.approx(0.6, abs=0.05)


def test_sonar_noise_outliers_and_clipping() -> None:
    traj = static_trajectory((0.0, 0.0, 1.0), 400.0)
    s = _simulate(traj, sonar_outlier_probability=0.01)
    rate = s.altitude_is_outlier.mean()
    assert rate == pytest.approx(0.01, abs=0.003)
    good = ~s.altitude_is_outlier
    assert np.std(s.altitude_m[good]) == pytest.approx(0.01, rel=0.1)
    bad = s.altitude_m[s.altitude_is_outlier]
    assert np.any(bad < 0.9) and np.any(bad > 1.1)
    assert s.altitude_m.min() >= 0.05 and s.altitude_m.max() <= 6.0
    high = _simulate(static_trajectory((0.0, 0.0, 9.0), 2.0), sonar_outlier_probability=0.0)
    assert np.all(high.altitude_m == 6.0)


def test_imu_at_rest_and_in_motion() -> None:
    rest = _simulate(static_trajectory((0.0, 0.0, 1.0), 20.0), imu_enabled=True)
    assert rest.imu is not None and rest.imu_accel_bias_mps2 is not None and rest.imu_gyro_bias_radps is not None
    mean = rest.imu.mean(axis=0)
    np.testing.assert_allclose(mean[3:] - rest.imu_accel_bias_mps2.mean(axis=0), [0.0, 0.0, 9.81], atol=0.005)
    np.testing.assert_allclose(mean[:3] - rest.imu_gyro_bias_radps.mean(axis=0), 0.0, atol=1e-3)
    assert mean[5] == pytest.approx(9.81, abs=0.5)
    # noiseless IMU in motion: specific force and body rate exactly as the trajectory says
    traj = min_jerk_trajectory((0.0, 0.0, 1.0), [Waypoint((1.0, 1.0, 1.2), yaw_rad=1.0, move_s=3.0)])
    zero = dict(imu_enabled=True, imu_gyro_noise_density_radps_per_sqrt_hz=0.0, imu_gyro_bias_std_radps=0.0,
                imu_gyro_bias_random_walk_radps2_per_sqrt_hz=0.0, imu_accel_noise_density_mps2_per_sqrt_hz=0.0,
                imu_accel_bias_std_mps2=0.0, imu_accel_bias_random_walk_mps3_per_sqrt_hz=0.0)
    s = _simulate(traj, **zero)
    assert s.imu is not None and s.imu_t_ns is not None
    t = s.imu_t_ns * 1e-9
    f_world = traj.rotation(t).apply(s.imu[:, 3:])
    np.testing.assert_allclose(f_world, traj.acceleration_world(t) + [0.0, 0.0, 9.81], atol=1e-9)
    np.testing.assert_allclose(s.imu[:, :3], traj.angular_velocity_body(t), atol=1e-12)
    # a quadrotor's specific force is along body z: no horizontal body components (up to the
    # splines' few mm/s^2 of ringing where the jerk jumps at the start and end of a move)
    np.testing.assert_allclose(s.imu[:, 3:5], 0.0, atol=5e-3)


def test_navdata_velocity_is_body_frame() -> None:
    traj = min_jerk_trajectory((0.0, 0.0, 1.0), [Waypoint((0.0, 0.0, 1.0), yaw_rad=math.pi / 2, move_s=2.0),
                                                 Waypoint((0.0, 2.0, 1.0), yaw_rad=math.pi / 2, move_s=4.0)])
    s = _simulate(traj, navdata_vel_noise_std_mps=0.0, navdata_vx_bias_std_mps=0.0, navdata_vy_bias_std_mps=0.0)
    t = s.navdata_t_ns * 1e-9
    mid = np.argmin(np.abs(t - 6.0))  # mid-move (level): flying +y in the world heading +y is body-forward
    assert s.navdata[mid, 0] == pytest.approx(traj.velocity_world(6.0)[1], rel=1e-6)
    assert abs(s.navdata[mid, 1]) < 1e-6


def test_translate_y_navdata_integration_drifts() -> None:
    traj = get_scenario("translate-y-2m").trajectory(0)
    cfg = get_scenario("translate-y-2m").sensor_config()
    errors = []
    for seed in range(50):
        s = simulate_sensors(traj, flat_floor, cfg, np.random.default_rng(seed))
        xy = integrate_navdata_xy(s)
        errors.append(np.linalg.norm(xy[-1] - traj.position(traj.duration_s)[:2]))
    median = float(np.median(errors))
    print(f"translate-y-2m navdata dead-reckoning end error: median {median * 100:.1f} cm, "
          f"90th pct {np.percentile(errors, 90) * 100:.1f} cm over 50 seeds")
    assert 0.03 < median < 1.0


def test_fixed_81cm_drifts_while_still() -> None:
    scenario = get_scenario("fixed-81cm")
    traj = scenario.trajectory(0)
    errors = []
    for seed in range(50):
        s = simulate_sensors(traj, flat_floor, scenario.sensor_config(), np.random.default_rng(seed))
        errors.append(np.linalg.norm(integrate_navdata_xy(s)[-1]))
        assert np.median(s.navdata[:, 6]) == pytest.approx(0.81 + 0.15, abs=0.01)
        assert np.median(s.altitude_m) == pytest.approx(0.81, abs=0.01)
    median = float(np.median(errors))
    print(f"fixed-81cm navdata dead-reckoning drift after 30 s: median {median * 100:.1f} cm over 50 seeds")
    assert median > 0.3


def test_sixty_second_flight_is_fast_and_measurements_merge() -> None:
    traj = get_scenario("hover-60s").trajectory(0)
    start = time.perf_counter()
    s = _simulate(traj, imu_enabled=True)
    elapsed = time.perf_counter() - start
    assert elapsed < 1.0, f"60 s of sensors took {elapsed:.2f} s"
    short = _simulate(static_trajectory((0.0, 0.0, 1.0), 1.0), imu_enabled=True)
    ms = short.measurements()
    assert len(ms) == 201 + 26 + 51 + 201 + 121
    assert all(a.t_ns <= b.t_ns for a, b in zip(ms, ms[1:], strict=False))
    assert {m.sensor for m in ms} == set(Sensor) - {Sensor.CAMERA, Sensor.BAROMETER}  # (the simulator has no barometer)
    assert s.navdata.shape[0] == 12001
