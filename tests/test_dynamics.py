"""The AR.Drone response model (fgslam/sim/dynamics.py): step responses against its time constants, signs, limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgslam.sim.dynamics import DroneDynamics, DynamicsConfig, NavdataNoise, flu_to_pcmd, pcmd_to_flu


def flying(**cfg: float) -> DroneDynamics:
    d = DroneDynamics(DynamicsConfig(disturbance_accel_std_mps2=0.0, **cfg), seed=0)
    d.state.mode = "flying"
    d.state.p_m[2] = 1.0
    return d


def test_pitch_step_response_matches_its_time_constant() -> None:
    d = flying()
    d.command(0.0, -1.0, 0.0, 0.0)  # pitch -1: nose down, full tilt forward
    c = d.config
    d.advance(c.attitude_tau_s)
    # first order: 1 - exp(-1) of the step after one time constant (Euler at 200 Hz: within 2 %)
    assert d.state.pitch_rad == pytest.approx(c.euler_angle_max_rad * (1 - math.exp(-1)), rel=0.02)
    d.advance(5 * c.attitude_tau_s)
    assert d.state.pitch_rad == pytest.approx(c.euler_angle_max_rad, rel=0.01)
    assert d.state.v_mps[0] > 0.0  # forward


def test_vertical_speed_and_yaw_rate_step_responses() -> None:
    d = flying()
    c = d.config
    d.command(0.0, 0.0, 0.5, 0.5)
    d.advance(c.vz_tau_s)
    assert d.state.v_mps[2] == pytest.approx(0.5 * c.control_vz_max_mps * (1 - math.exp(-1)), rel=0.02)
    # PCMD yaw > 0 turns clockwise seen from above: a negative FLU yaw rate
    assert d.state.yaw_rate_radps == pytest.approx(-0.5 * c.control_yaw_radps, rel=0.01)


def test_terminal_speed_is_tilt_over_drag() -> None:
    d = flying()
    c = d.config
    d.command(1.0, 0.0, 0.0, 0.0)  # roll +1: bank right, fly towards -y
    d.advance(15.0)
    v_terminal = c.gravity_mps2 * math.tan(c.euler_angle_max_rad) / c.drag_per_s
    assert d.state.v_mps[1] == pytest.approx(-v_terminal, rel=0.01)
    assert abs(d.state.v_mps[0]) < 1e-6


def test_hover_flag_holds_velocity_at_the_flow_error() -> None:
    d = flying()
    d.state.v_mps[:2] = (1.0, -0.5)
    d.hover_velocity_error_mps = np.array([0.05, 0.0])
    d.command(0.3, 0.3, 0.0, 0.0, hover=True)
    d.advance(6.0)
    # the drone zeroes what its optical flow measures (with the drag helping): it drifts against the flow's error
    c = d.config
    assert d.state.v_mps[0] == pytest.approx(-0.05 / (1 + c.drag_per_s * c.hover_tau_s), abs=0.003)
    assert d.state.v_mps[1] == pytest.approx(0.0, abs=0.01)


def test_takeoff_land_and_floor() -> None:
    d = DroneDynamics(DynamicsConfig(disturbance_accel_std_mps2=0.0))
    d.advance(1.0)
    assert d.state.p_m[2] == 0.0  # landed: nothing moves
    d.set_mode("takeoff")
    d.advance(4.0)
    assert 0.7 < d.state.p_m[2] < 1.0
    d.set_mode("landing")
    d.advance(4.0)
    assert d.state.p_m[2] == 0.0
    with pytest.raises(ValueError):
        d.set_mode("cruise")


def test_pcmd_mapping_round_trips_and_clamps() -> None:
    c = DynamicsConfig()
    flu = pcmd_to_flu(0.2, -0.4, 0.5, 0.1, c)
    assert flu_to_pcmd(*flu, c) == pytest.approx((0.2, -0.4, 0.5, 0.1))
    assert pcmd_to_flu(3.0, 0, 0, 0, c)[0] == pytest.approx(c.euler_angle_max_rad)


def test_deterministic_given_the_seed_and_noise_levels() -> None:
    def run(seed: int) -> np.ndarray:
        d = DroneDynamics(seed=seed)
        d.state.mode = "flying"
        d.state.p_m[2] = 1.0
        d.advance(5.0)
        return d.state.p_m.copy()

    assert np.array_equal(run(3), run(3))
    assert not np.array_equal(run(3), run(4))
    n = NavdataNoise(seed=0)
    d = flying()
    vx = np.array([n.navdata(d.state, 3).vx_mps for _ in range(2000)])
    # white noise about the sensor model's 0.025 m/s around the per-flight bias
    assert np.std(vx) == pytest.approx(n.config.navdata_vel_noise_std_mps, rel=0.1)
