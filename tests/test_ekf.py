"""The ``ekf`` method: delayed-measurement replay equals in-order processing; the filter corrects navdata."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgslam.backend.ekf import (
    AttitudeInput,
    Ekf,
    EkfConfig,
    Event,
    LaggedEkf,
    NavInput,
    SonarMeasurement,
    VisualMeasurement,
    fuse_ekf,
)
from fgslam.errors import ConfigError

BIAS_MPS = np.array([0.02, -0.06, 0.0])


def _truth(t_s: float) -> tuple[np.ndarray, float, np.ndarray]:
    """Position, yaw and world velocity of a slow curved flight."""
    p = np.array([0.5 * math.sin(0.4 * t_s), 0.3 * t_s, 1.0 + 0.1 * math.sin(t_s)])
    v = np.array([0.2 * math.cos(0.4 * t_s), 0.3, 0.1 * math.cos(t_s)])
    return p, 0.2 * t_s, v


def _events(seed: int = 0, duration_s: float = 4.0, delay_s: float = 0.3) -> list[tuple[int, Event]]:
    """(arrival_t_ns, event): navdata 200 Hz (biased), attitude 50 Hz, sonar 25 Hz, visual 10 Hz arriving late."""
    rng = np.random.default_rng(seed)
    out: list[tuple[int, int, Event]] = []
    for k in range(int(duration_s * 200) + 1):
        t_ns = k * 5_000_000
        p, yaw, v = _truth(t_ns / 1e9)
        c, s = math.cos(yaw), math.sin(yaw)
        v_body = np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]]) + BIAS_MPS + rng.normal(0, 0.02, 3)
        nav_yaw = yaw + 0.01 * t_ns / 1e9 + rng.normal(0, 0.001)
        out.append((t_ns, 0, Event(t_ns, NavInput(*v_body.tolist(), 0.0, 0.0, nav_yaw, p[2]))))
        if k % 4 == 1:
            out.append((t_ns + 1, 1, Event(t_ns + 1, AttitudeInput(0.0, 0.0))))
        if k % 8 == 2:
            out.append((t_ns + 2, 2, Event(t_ns + 2, SonarMeasurement(p[2] + rng.normal(0, 0.01)))))
        if k % 20 == 3 and k > 0:
            z = p + rng.normal(0, 0.01, 3)
            meas = VisualMeasurement(*z.tolist(), yaw + rng.normal(0, 0.005))
            out.append((t_ns + 3 + int(delay_s * 1e9), 3, Event(t_ns + 3, meas)))
    out.sort(key=lambda a: (a[0], a[1]))
    return [(a, e) for a, _, e in out]


def test_delayed_replay_equals_processing_in_order():
    late = _events(delay_s=0.3)
    in_order = sorted(late, key=lambda a: a[1].key)
    f_late = LaggedEkf()
    for _, ev in late:
        f_late.process(ev)
    f_ordered = Ekf()
    for _, ev in in_order:
        f_ordered.apply(ev)
    assert f_late.replays > 0
    x_late, P_late = f_late.state
    assert np.allclose(x_late, f_ordered.x, atol=1e-9, rtol=0)
    assert np.allclose(P_late, f_ordered.P, atol=1e-12, rtol=1e-9)
    assert f_late.ekf.counts == f_ordered.counts


def test_measurement_older_than_the_history_is_dropped():
    f = LaggedEkf(EkfConfig(history_s=0.1))
    for k in range(100):
        f.process(Event(k * 5_000_000, NavInput(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)))
    x_before, _ = f.state
    f.process(Event(10_000_000, VisualMeasurement(3.0, 3.0, 1.0, 0.0)))
    assert f.too_old == 1
    assert np.array_equal(f.state[0], x_before)


def test_ekf_corrects_navdata_drift_and_learns_the_bias():
    poses, stats = fuse_ekf(_events(duration_s=8.0))
    assert stats["visual_used"] > 50 and stats["replays"] > 50
    t_end = poses[-1].t_ns / 1e9
    p_true, yaw_true, _ = _truth(t_end)
    assert np.linalg.norm(poses[-1].T_world_body[:3, 3] - p_true) < 0.03
    assert math.atan2(poses[-1].T_world_body[1, 0], poses[-1].T_world_body[0, 0]) == pytest.approx(yaw_true, abs=0.02)
    # the late visual poses taught the filter the navdata's velocity bias
    f = LaggedEkf()
    for _, ev in _events(duration_s=8.0):
        f.process(ev)
    assert np.allclose(f.state[0][4:6], BIAS_MPS[:2], atol=0.015)


def test_config_is_validated():
    with pytest.raises(ConfigError, match="ekf.visual_sigma_xy_m"):
        EkfConfig(visual_sigma_xy_m=0.0)


def test_a_take_off_with_unreported_vz_is_followed_on_the_sonar_not_gated_out():
    """Real AR.Drone logs report vz = 0: with the reported-vz noise a 1 m/s take-off looks like sonar outliers."""
    from fgslam.backend.ekf import Ekf, EkfConfig, Event, NavInput, SonarMeasurement

    def take_off(config: EkfConfig) -> Ekf:
        f = Ekf(config)
        for k in range(801):  # 4 s: on the ground for 2 s, then up to 0.7 m at 1 m/s, vz reported as 0
            t_ns = k * 5_000_000
            z = min(0.7, max(0.0, k * 0.005 - 2.0))
            f.apply(Event(t_ns, NavInput(0.0, 0.0, 0.0, math.radians(2.0), math.radians(3.0), 0.0, z)))
            if k % 8 == 0:
                f.apply(Event(t_ns, SonarMeasurement(z)))
        return f

    f = take_off(EkfConfig())
    assert f.counts["sonar_gated"] == 0 and abs(f.x[2] - 0.7) < 0.01
    assert take_off(EkfConfig(vz_unreported_noise_mps=0.05)).counts["sonar_gated"] > 20


def test_yaw_follows_navdata_with_irregular_stamps() -> None:
    """Online stamps are irregular (0.3-10 ms apart): the yaw must still telescope to the navdata yaw."""
    import numpy as np

    from fgslam.backend.ekf import IX_YAW, Event, LaggedEkf, NavInput

    rng = np.random.default_rng(0)
    f = LaggedEkf()
    t = 0
    for k in range(3000):
        t += int(rng.uniform(0.3e6, 10e6))
        yaw = 0.0005 * k + float(rng.normal(0.0, 0.0017))
        f.process(Event(t, NavInput(0.0, 0.0, 0.0, 0.0, 0.0, yaw, 1.0)))
    assert abs(float(f.ekf.x[IX_YAW]) - 1.5) < 0.05
