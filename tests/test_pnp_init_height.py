"""``backend.pnp_init_sonar_gate_m``: a new state started from the front-end's PnP pose takes the sonar's height where
the two differ by more than the gate, and keeps the PnP height within it."""

from __future__ import annotations

from types import SimpleNamespace

import gtsam
import numpy as np

from fgslam.backend.config import Isam2Config
from fgslam.backend.isam2 import Isam2Fusion
from fgslam.geometry import T_BODY_CAM_BOTTOM
from fgslam.types import UCL_DRONE_BOTTOM, Attitude, Measurement, Navdata, Sensor, SonarAltitude


def _hovering(gate_m: float) -> Isam2Fusion:
    fu = Isam2Fusion(UCL_DRONE_BOTTOM.K, T_BODY_CAM_BOTTOM, Isam2Config(pnp_init_sonar_gate_m=gate_m))
    for k in range(400):  # 2 s at 1 m: navdata, sonar, attitude
        t_ns = k * 5_000_000
        fu.process(Measurement(t_ns, Sensor.NAVDATA, Navdata(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)))
        if k % 8 == 0:
            fu.process(Measurement(t_ns, Sensor.ALTITUDE, SonarAltitude(1.0)))
        if k % 4 == 0:
            fu.process(Measurement(t_ns, Sensor.ATTITUDE, Attitude(0.0, 0.0, 0.0)))
    return fu


def _init_z(fu: Isam2Fusion, pnp_z_m: float) -> float:
    T = np.eye(4)
    T[2, 3] = pnp_z_m
    frame = SimpleNamespace(t_ns=fu.states[-1].t_ns, pose=SimpleNamespace(T_world_body=T), obs_ids=np.zeros(0, int),
                            obs_uv_px=np.zeros((0, 2)))
    T_init = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 1.0]))
    sigmas = np.array([0.01, 0.01, 0.01, 0.1, 0.1, 0.25])  # the prediction's: a 0.8 m PnP pose is within 3 sigma
    return float(fu.vision.initial_pose(frame, T_init, sigmas).translation()[2])


def test_a_pnp_height_far_from_the_sonar_takes_the_sonar_height() -> None:
    fu = _hovering(0.1)
    assert abs(_init_z(fu, 0.8) - 1.0) < 1e-9  # 20 cm off: the front-end's map is offset
    assert abs(_init_z(fu, 0.95) - 0.95) < 1e-9  # within the gate: the PnP height stays


def test_off_by_default_the_pnp_height_stays() -> None:
    assert Isam2Config().pnp_init_sonar_gate_m == 0.0
    assert abs(_init_z(_hovering(0.0), 0.8) - 0.8) < 1e-9


def test_the_optimized_views_check_waits_for_two_optimized_views() -> None:
    from fgslam.factors.keys import X

    for flag, expect_none in ((False, False), (True, True)):
        fu = Isam2Fusion(UCL_DRONE_BOTTOM.K, T_BODY_CAM_BOTTOM, Isam2Config(landmark_check_optimized_views=flag))
        for k in range(400):
            t_ns = k * 5_000_000
            fu.process(Measurement(t_ns, Sensor.NAVDATA, Navdata(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)))
            if k % 8 == 0:
                fu.process(Measurement(t_ns, Sensor.ALTITUDE, SonarAltitude(1.0)))
        old = fu.states[-1].index
        new = old + 1  # a new state's initial value, not optimized yet
        values = gtsam.Values()
        values.insert(X(new), fu.estimate.atPose3(X(old)))
        uv = np.array([UCL_DRONE_BOTTOM.cx, UCL_DRONE_BOTTOM.cy])
        p = fu.vision.initial_landmark(7, [(old, uv), (new, uv)], values)
        assert (p is None) == expect_none
