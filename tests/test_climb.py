"""The take-off's climb from the IMU (fgslam.backend.climb) and its use by the iSAM2 fusion."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam.backend.climb import G_MPS2, TakeOffClimb
from fgslam.backend.config import Isam2Config
from fgslam.backend.isam2 import Isam2Fusion
from fgslam.errors import ConfigError
from fgslam.types import Imu, Measurement, Navdata, Sensor, SonarAltitude

F_REST = 9.12  # what the TU Delft AR.Drone's accelerometer reads at rest (1 g)


def _profile(t_s: float) -> tuple[float, float, float]:
    """Height, vertical velocity and acceleration of a take-off: rest until 1 s, 2 m/s^2 for 0.5 s, then 1 m/s up
    to 0.8 m, then a hover."""
    if t_s < 1.0:
        return 0.0, 0.0, 0.0
    if t_s < 1.5:
        d = t_s - 1.0
        return d * d, 2.0 * d, 2.0
    h = 0.25 + (t_s - 1.5)
    return (h, 1.0, 0.0) if h < 0.8 else (0.8, 0.0, 0.0)


def _f_z(a_mps2: float, rng: np.random.Generator, spikes: bool = False) -> float:
    f = F_REST * (1.0 + a_mps2 / G_MPS2) + rng.normal(0, 0.1)
    if spikes and rng.random() < 0.05:
        f += rng.choice([-1.5, 1.5])  # motors starting: single-sample spikes
    return f


def test_the_climb_is_integrated_from_the_rest_reference():
    rng = np.random.default_rng(0)
    climb = TakeOffClimb()
    for k in range(300):  # to 1.5 s at 200 Hz
        t = k * 0.005
        climb.add(int(t * 1e9), _f_z(_profile(t)[2], rng))
    assert climb.climbing and climb.reference_mps2 == pytest.approx(F_REST, abs=0.03)
    assert climb.t_start_ns is not None and 0.95 <= climb.t_start_ns / 1e9 < 1.06
    h, vz, _ = _profile(299 * 0.005)
    assert climb.height_m == pytest.approx(h, abs=0.02) and climb.vz_mps == pytest.approx(vz, abs=0.05)
    climb.end()
    climb.add(int(1.6e9), 20.0)
    assert climb.phase == "done" and climb.vz_mps == pytest.approx(vz, abs=0.05)


def test_rest_with_noise_and_motor_spikes_is_no_climb():
    rng = np.random.default_rng(1)
    climb = TakeOffClimb()
    for k in range(2000):
        climb.add(k * 5_000_000, _f_z(0.0, rng, spikes=True))
    assert climb.phase == "ground" and climb.vz_mps == 0.0


def test_the_climb_ends_by_itself():
    climb = TakeOffClimb(max_climb_s=0.5)
    for k in range(400):  # 1 s of rest, then a constant climb acceleration
        climb.add(k * 5_000_000, F_REST * (1.3 if k >= 200 else 1.0))
    assert climb.phase == "done"
    with pytest.raises(ValueError):
        TakeOffClimb(threshold_mps2=0.0)
    with pytest.raises(ConfigError, match="takeoff_imu"):
        Isam2Config(takeoff_imu_max_s=0.0)


def _take_off(config: Isam2Config, imu: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The take-off of :func:`_profile` as the AR.Drone logs it: navdata vz = 0, the sonar reads 0 below 0.3 m,
    an IMU at 200 Hz whose rest reads F_REST; no camera. (time s, fused height - true height m)."""
    rng = np.random.default_rng(2)
    fu = Isam2Fusion(None, None, config)
    ts, err = [], []
    for k in range(600):
        t_ns = k * 5_000_000
        h, _, a = _profile(t_ns / 1e9)
        sonar = h if h >= 0.3 else 0.0
        if imu:
            fu.process(Measurement(t_ns, Sensor.IMU, Imu(0.0, 0.0, 0.0, 0.0, 0.0, _f_z(a, rng))))
        out = fu.process(Measurement(t_ns, Sensor.NAVDATA, Navdata(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, sonar)))
        fu.process(Measurement(t_ns + 1, Sensor.ALTITUDE, SonarAltitude(sonar)))
        if out is not None:
            ts.append(t_ns / 1e9)
            err.append(out.T_world_body[2, 3] - h)
    return np.array(ts), np.array(err)


def test_the_fusion_follows_a_take_off_through_the_sonar_dead_zone_with_the_imu():
    """Until the sonar reads (0.3 m at 1.55 s) only the IMU measures the climb: with it the fused height follows
    within 3 cm; without it the estimate stays on the floor (25 cm behind when the sonar starts)."""
    cfg = Isam2Config(sensor_state_interval_s=0.1)
    t, err = _take_off(cfg)
    dead_zone = (t > 1.0) & (t < 1.55)
    assert np.abs(err[dead_zone]).max() < 0.03
    assert np.abs(err[t > 2.5]).max() < 0.01
    _, without = _take_off(cfg, imu=False)
    assert np.abs(without[dead_zone]).max() > 0.2
    _, off = _take_off(Isam2Config(sensor_state_interval_s=0.1, takeoff_imu_threshold_mps2=0.0))
    assert np.abs(off[dead_zone]).max() > 0.2


def _on_the_floor(config: Isam2Config, imu: bool, altitude_m: float = 0.0) -> tuple[list, Isam2Fusion]:
    """0.5 s at rest: the accelerometer sees gravity at roll 0.5 deg, pitch -0.3 deg (as this AR.Drone's reads 1 g:
    F_REST); the AHRS (navdata angles, relative to a flat trim) says 1.5 / 0.7 deg."""
    import math

    rng = np.random.default_rng(3)
    roll, pitch = math.radians(0.5), math.radians(-0.3)
    g_body = F_REST * np.array([-math.sin(pitch), math.sin(roll) * math.cos(pitch), math.cos(roll) * math.cos(pitch)])
    fu = Isam2Fusion(None, None, config)
    outs = []
    for k in range(100):
        t_ns = k * 5_000_000
        nav = Navdata(0.0, 0.0, 0.0, math.radians(1.5), math.radians(0.7), 0.0, altitude_m)
        outs.append(fu.process(Measurement(t_ns, Sensor.NAVDATA, nav)))
        if imu:
            fu.process(Measurement(t_ns, Sensor.IMU, Imu(0.0, 0.0, 0.0, *(g_body + rng.normal(0, 0.05, 3)))))
    return outs, fu


def _roll_pitch_deg(T: np.ndarray) -> np.ndarray:
    R = T[:3, :3]
    return np.degrees([np.arctan2(R[2, 1], R[2, 2]), -np.arcsin(R[2, 0])])


def test_a_drone_on_the_floor_takes_its_first_tilt_from_the_accelerometer():
    """Static alignment: the first state waits 0.1 s; its roll/pitch are gravity's in the accelerometer, not the
    AHRS's (to 0.07 deg from 20 samples of 0.05 m/s^2 noise), and the AHRS bias starts at their difference."""
    cfg = Isam2Config(sensor_state_interval_s=0.1)
    outs, fu = _on_the_floor(cfg, imu=True)
    first = next(i for i, o in enumerate(outs) if o is not None)
    assert first == 20  # 0.1 s at 200 Hz
    assert _roll_pitch_deg(outs[first].T_world_body) == pytest.approx([0.5, -0.3], abs=0.15)
    assert _roll_pitch_deg(outs[-1].T_world_body) == pytest.approx([0.5, -0.3], abs=0.15)
    assert np.degrees(fu.ahrs_bias_rad) == pytest.approx([1.0, 1.0], abs=0.15)
    # without an IMU (or with the alignment off) the AHRS's tilt, as before
    outs, _ = _on_the_floor(cfg, imu=False)
    first = next(i for i, o in enumerate(outs) if o is not None)
    assert first == 20 and _roll_pitch_deg(outs[first].T_world_body) == pytest.approx([1.5, 0.7], abs=0.01)
    outs, _ = _on_the_floor(Isam2Config(sensor_state_interval_s=0.1, static_alignment_s=0.0), imu=True)
    assert outs[0] is not None and _roll_pitch_deg(outs[0].T_world_body) == pytest.approx([1.5, 0.7], abs=0.01)
    # in the air the accelerometer sees thrust, not gravity: the AHRS's tilt (the output starts at the first state
    # 0.1 s on, tests/test_alignment.py)
    outs, _ = _on_the_floor(cfg, imu=True, altitude_m=0.8)
    first = next(i for i, o in enumerate(outs) if o is not None)
    assert first == 20 and _roll_pitch_deg(outs[first].T_world_body) == pytest.approx([1.5, 0.7], abs=0.01)
