from __future__ import annotations

import math

import numpy as np
import pytest

from fgslam.geometry import (
    R_BODY_CAM_BOTTOM,
    R_BODY_CAM_FRONT,
    euler_from_rot,
    inv_T,
    make_T,
    quat_wxyz_from_rot,
    rot_from_euler,
    rot_from_quat_wxyz,
)
from fgslam.types import (
    UCL_DRONE_BOTTOM,
    CameraIntrinsics,
    Measurement,
    Navdata,
    Sensor,
    Trajectory,
    ns_to_s,
    s_to_ns,
)


def test_time_conversions_are_integer_ns():
    assert s_to_ns(1.5) == 1_500_000_000
    assert isinstance(s_to_ns(0.1), int)
    assert ns_to_s(2_500_000_000) == 2.5


def test_measurement_record_fields_and_units():
    m = Measurement(5, Sensor.NAVDATA, Navdata(0.1, -0.2, 0.0, 0.01, 0.02, 1.0, 0.8))
    assert m.t_ns == 5 and m.sensor is Sensor.NAVDATA
    assert m.data.vy_mps == -0.2 and m.data.altitude_m == 0.8
    assert math.isnan(m.data.battery_pct) and m.data.state == -1
    assert Sensor("navdata") is Sensor.NAVDATA and str(Sensor.CAMERA) == "cam0"


def test_camera_intrinsics_validate():
    assert UCL_DRONE_BOTTOM.K[0, 0] == 529.1 and UCL_DRONE_BOTTOM.K[1, 2] == 182.2
    assert not UCL_DRONE_BOTTOM.has_distortion
    with pytest.raises(ValueError, match="focal"):
        CameraIntrinsics(640, 360, -1.0, 1.0, 0, 0)
    with pytest.raises(ValueError, match="5 coefficients"):
        CameraIntrinsics(640, 360, 1.0, 1.0, 0, 0, (0.0, 0.0))  # type: ignore[arg-type]


def test_trajectory_path_length_and_shape_check():
    traj = Trajectory([0, 1, 2], [[0, 0, 0], [0, 1, 0], [0, 2, 0]], [[1, 0, 0, 0]] * 3)
    assert traj.path_length_m() == pytest.approx(2.0)
    with pytest.raises(ValueError, match="disagree"):
        Trajectory([0, 1], [[0, 0, 0]], [[1, 0, 0, 0]] * 2)


def test_euler_quaternion_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(20):
        rpy = rng.uniform([-1, -1.2, -3], [1, 1.2, 3])
        R = rot_from_euler(*rpy)
        np.testing.assert_allclose(euler_from_rot(R), rpy, atol=1e-9)
        q = quat_wxyz_from_rot(R)
        assert q[0] >= 0
        np.testing.assert_allclose(rot_from_quat_wxyz(q), R, atol=1e-12)
    # yaw about z: body x turns toward world y (ENU, counter-clockwise)
    np.testing.assert_allclose(rot_from_euler(0, 0, np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_transforms_and_camera_mounts():
    T = make_T(rot_from_euler(0.1, -0.2, 0.3), [1, 2, 3])
    np.testing.assert_allclose(T @ inv_T(T), np.eye(4), atol=1e-12)
    for R in (R_BODY_CAM_BOTTOM, R_BODY_CAM_FRONT):
        assert np.linalg.det(R) == pytest.approx(1.0)
    # bottom camera looks down, image x runs along -y_body (the long side along body y)
    np.testing.assert_allclose(R_BODY_CAM_BOTTOM @ [0, 0, 1], [0, 0, -1])
    np.testing.assert_allclose(R_BODY_CAM_BOTTOM @ [1, 0, 0], [0, -1, 0])
    np.testing.assert_allclose(R_BODY_CAM_FRONT @ [0, 0, 1], [1, 0, 0])
