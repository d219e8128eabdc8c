"""Tests of fgslam.sim.trajectory and fgslam.sim.scenarios."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fgslam.errors import ScenarioError, TrajectoryError
from fgslam.sim.scenarios import SCENARIOS, get_scenario, scenario_from_trajectory_file
from fgslam.sim.trajectory import (
    HoverOscillation,
    SimTrajectory,
    Waypoint,
    attitude_from_acceleration,
    min_jerk_trajectory,
)


def _wavy_samples() -> tuple[np.ndarray, np.ndarray, Rotation]:
    t = np.linspace(0.0, 10.0, 201)
    p = np.stack([np.sin(0.5 * t), 0.3 * np.cos(0.7 * t), 1.0 + 0.1 * t], axis=1)
    rot = Rotation.from_euler("ZYX", np.stack([0.4 * np.sin(0.3 * t), 0.1 * np.sin(t), 0.05 * np.cos(0.8 * t)], 1))
    return t, p, rot


def test_spline_reproduces_samples() -> None:
    t, p, rot = _wavy_samples()
    traj = SimTrajectory.from_samples(t + 5.0, p, rot)  # shifted to start at 0
    assert traj.duration_s == pytest.approx(10.0)
    np.testing.assert_allclose(traj.position(t), p, atol=1e-12)
    assert np.max((traj.rotation(t) * rot.inv()).magnitude()) < 1e-9
    np.testing.assert_allclose(traj.pose(2.5)[:3, 3], p[50], atol=1e-12)
    assert traj.euler(t).shape == (len(t), 3)


def test_derivatives_match_finite_differences() -> None:
    t, p, rot = _wavy_samples()
    traj = SimTrajectory.from_samples(t, p, rot)
    tq = np.linspace(1.0, 9.0, 37)
    h = 1e-5
    v_fd = (traj.position(tq + h) - traj.position(tq - h)) / (2 * h)
    a_fd = (traj.velocity_world(tq + h) - traj.velocity_world(tq - h)) / (2 * h)
    np.testing.assert_allclose(traj.velocity_world(tq), v_fd, atol=1e-6)
    np.testing.assert_allclose(traj.acceleration_world(tq), a_fd, atol=1e-5)
    # body-frame angular velocity: R(t)^T R(t + h) ~ exp(h w_body)
    w_fd = (traj.rotation(tq - h).inv() * traj.rotation(tq + h)).as_rotvec() / (2 * h)
    np.testing.assert_allclose(traj.angular_velocity_body(tq), w_fd, atol=1e-5)
    # and it matches the analytic curve closely
    v_true = np.stack([0.5 * np.cos(0.5 * tq), -0.21 * np.sin(0.7 * tq), np.full_like(tq, 0.1)], 1)
    np.testing.assert_allclose(traj.velocity_world(tq), v_true, atol=1e-4)


def test_min_jerk_trajectory_derivatives_and_endpoints() -> None:
    traj = min_jerk_trajectory((0.0, 0.0, 1.0), [Waypoint((1.0, 2.0, 1.5), yaw_rad=1.0, move_s=4.0, hold_s=1.0)],
                               oscillation=HoverOscillation(), rng=np.random.default_rng(3))
    assert traj.duration_s == pytest.approx(6.0)
    np.testing.assert_allclose(traj.position(0.0), [0.0, 0.0, 1.0], atol=1e-12)
    tq = np.linspace(0.5, 5.5, 41)
    h = 1e-5
    w_fd = (traj.rotation(tq - h).inv() * traj.rotation(tq + h)).as_rotvec() / (2 * h)
    np.testing.assert_allclose(traj.angular_velocity_body(tq), w_fd, atol=1e-4)
    a_fd = (traj.velocity_world(tq + h) - traj.velocity_world(tq - h)) / (2 * h)
    np.testing.assert_allclose(traj.acceleration_world(tq), a_fd, atol=1e-4)


def test_attitude_tilts_toward_acceleration_in_flu() -> None:
    g = 9.81
    rot = attitude_from_acceleration(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]]),
                                     np.zeros(3), g)
    rpy = rot.as_euler("ZYX")[:, ::-1]
    # forward acceleration: pitch positive (nose down in FLU), tan(pitch) = a / g
    assert rpy[0, 1] == pytest.approx(math.atan(1.0 / g))
    assert abs(rpy[0, 0]) < 1e-12
    # leftward acceleration: roll negative (left side down)
    assert rpy[1, 0] == pytest.approx(-math.atan(1.0 / g))
    np.testing.assert_allclose(rpy[2], 0.0, atol=1e-12)
    # the thrust axis is along a + g z and the yaw is kept
    rot = attitude_from_acceleration(np.array([[0.5, -0.7, 0.3]]), np.array([2.0]), g)
    z_b = rot.as_matrix()[0][:, 2]
    expected = np.array([0.5, -0.7, 0.3 + g])
    np.testing.assert_allclose(z_b, expected / np.linalg.norm(expected), atol=1e-12)
    assert rot.as_euler("ZYX")[0, 0] == pytest.approx(2.0)


def test_forward_move_pitches_nose_down_then_up() -> None:
    traj = min_jerk_trajectory((0.0, 0.0, 1.0), [Waypoint((2.0, 0.0, 1.0), move_s=4.0)])
    rpy = traj.euler(np.array([1.5, 4.5]))  # accelerating, then braking
    assert rpy[0, 1] > math.radians(2.0)
    assert rpy[1, 1] < -math.radians(2.0)
    # the nose-down body x axis points forward and down
    x_b = traj.rotation(1.5).as_matrix()[:, 0]
    assert x_b[0] > 0.0 and x_b[2] < 0.0


def _write_tum(path: Path, traj: SimTrajectory, rate_hz: float = 50.0) -> np.ndarray:
    t = traj.sample_times_s(rate_hz)
    p = traj.position(t)
    q = traj.rotation(t).as_quat()  # x y z w
    with path.open("w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for ti, pi, qi in zip(t, p, q, strict=True):
            f.write(f"{ti + 1000.0:.9f} {' '.join(f'{v:.12f}' for v in pi)} {' '.join(f'{v:.12f}' for v in qi)}\n")
    return t


def test_tum_round_trip(tmp_path: Path) -> None:
    src = min_jerk_trajectory((0.0, 0.0, 1.0), [Waypoint((1.0, 0.5, 1.2), yaw_rad=0.5, move_s=3.0)])
    path = tmp_path / "traj.tum"
    t = _write_tum(path, src)
    back = SimTrajectory.from_tum(path)
    assert back.duration_s == pytest.approx(src.duration_s, abs=1e-6)
    np.testing.assert_allclose(back.position(t), src.position(t), atol=1e-9)
    assert np.max((back.rotation(t) * src.rotation(t).inv()).magnitude()) < 1e-9
    tq = np.linspace(0.5, 4.5, 9)
    np.testing.assert_allclose(back.position(tq), src.position(tq), atol=1e-5)


@pytest.mark.parametrize(("body", "line", "fragment"), [
    ("0 0 0 0 0 0 0 1\n0.1 1 2 3 0 0 0\n", 2, "8 values"),
    ("0 0 0 0 0 0 0 1\n# comment\n0.1 1 2 x 0 0 0 1\n", 3, "non-numeric"),
    ("0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n", 3, "does not increase"),
    ("0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 2\n", 2, "quaternion"),
    ("0 0 0 0 0 0 0 1\n0.1 0 0 0 nan 0 0 1\n", 2, "non-finite"),
])
def test_tum_malformed_rows(tmp_path: Path, body: str, line: int, fragment: str) -> None:
    path = tmp_path / "bad.tum"
    path.write_text(body)
    with pytest.raises(TrajectoryError) as info:
        SimTrajectory.from_tum(path)
    assert info.value.line == line
    assert fragment in str(info.value)


def test_tum_too_short_and_missing(tmp_path: Path) -> None:
    path = tmp_path / "one.tum"
    path.write_text("# only one row\n0 0 0 0 0 0 0 1\n")
    with pytest.raises(TrajectoryError, match="at least 2"):
        SimTrajectory.from_tum(path)
    with pytest.raises(TrajectoryError, match="cannot read"):
        SimTrajectory.from_tum(tmp_path / "missing.tum")


def test_every_scenario_builds() -> None:
    for name, scenario in SCENARIOS.items():
        assert scenario.name == name
        assert "\n" not in scenario.description and scenario.description
        traj = scenario.trajectory(seed=1)
        assert traj.duration_s == pytest.approx(scenario.duration_s)
        np.testing.assert_allclose(traj.position(0.0)[:2], 0.0, atol=1e-9)
        assert abs(traj.euler(0.0)[0, 2]) < math.radians(2.0)
        assert 0.3 < traj.position(0.0)[2] < 1.5
        scenario.sensor_config()  # overrides are valid config fields


def test_translate_y_path_length_is_two_metres() -> None:
    traj = get_scenario("translate-y-2m").trajectory(0)
    assert traj.path_length_m(120.0) == pytest.approx(2.0, abs=1e-3)
    np.testing.assert_allclose(traj.position(traj.duration_s), [0.0, 2.0, 1.0], atol=1e-9)
    p = traj.position(traj.sample_times_s(120.0))
    np.testing.assert_allclose(p[:, [0, 2]], [[0.0, 1.0]] * len(p), atol=1e-9)


def test_loops_return_to_start() -> None:
    for name in ("back-and-forth-y-2m", "square-loop-4m"):
        traj = get_scenario(name).trajectory(0)
        np.testing.assert_allclose(traj.position(traj.duration_s), traj.position(0.0), atol=1e-9)
    traj = get_scenario("back-and-forth-y-2m").trajectory(0)
    assert np.max(traj.position(traj.sample_times_s(50.0))[:, 1]) == pytest.approx(2.0, abs=1e-6)
    assert get_scenario("square-loop-4m").trajectory(0).path_length_m() == pytest.approx(4.0, abs=1e-3)


def test_hover_is_seeded_and_small() -> None:
    s = get_scenario("hover-60s")
    a, b, c = s.trajectory(1), s.trajectory(1), s.trajectory(2)
    t = a.sample_times_s(20.0)
    np.testing.assert_array_equal(a.position(t), b.position(t))
    assert not np.allclose(a.position(t), c.position(t))
    dev = a.position(t) - a.position(0.0)
    assert 0.005 < np.max(np.abs(dev[:, :2])) < 0.15


def test_unknown_scenario() -> None:
    with pytest.raises(ScenarioError, match="translate-y-2m"):
        get_scenario("no-such-scenario")


def test_scenario_from_trajectory_file(tmp_path: Path) -> None:
    src = min_jerk_trajectory((0.0, 0.0, 1.0), [Waypoint((1.0, 0.0, 1.0), move_s=2.0)])
    path = tmp_path / "t.tum"
    _write_tum(path, src)
    scenario = scenario_from_trajectory_file(path)
    assert scenario.name == "custom"
    assert scenario.duration_s == pytest.approx(src.duration_s, abs=1e-6)
    np.testing.assert_allclose(scenario.trajectory(0).position(1.0), src.position(1.0), atol=1e-6)
    with pytest.raises(TrajectoryError):
        scenario_from_trajectory_file(tmp_path / "missing.tum")


def test_scenario_trajectory_accepts_a_generator() -> None:
    s = get_scenario("neon-flicker")
    a = s.trajectory(np.random.default_rng(4))
    b = s.trajectory(np.random.default_rng(4))
    t = a.sample_times_s(10.0)
    np.testing.assert_array_equal(a.position(t), b.position(t))
