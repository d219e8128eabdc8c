"""MAVLink frame conversions: NED<->ENU, FRD<->FLU, rotations, quaternions, Euler, flow, covariance, ODOMETRY."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from fgslam.drivers.mavlink import (
    R_FLU_FRD,
    ClockMapper,
    body_velocity_from_flow,
    covariance_from_urt21,
    distance_cm_to_m,
    enu_to_ned,
    euler_enu_flu_from_ned_frd,
    flow_from_body_velocity,
    flu_to_frd,
    frd_to_flu,
    ned_to_enu,
    odometry_fields,
    pose_from_odometry,
    quat_enu_flu_from_ned_frd,
    quat_ned_frd_from_enu_flu,
    rot_enu_flu_from_ned_frd,
    rot_ned_frd_from_enu_flu,
    urt21_from_covariance,
)
from fgslam.errors import MavlinkError, MavlinkMessageError
from fgslam.geometry import euler_from_rot, make_T, rot_from_euler, rot_from_quat_wxyz


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    return rot_from_euler(rng.uniform(-1.4, 1.4, n), rng.uniform(-1.4, 1.4, n), rng.uniform(-np.pi, np.pi, n))


def test_ned_enu_axes_and_round_trip() -> None:
    np.testing.assert_allclose(ned_to_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])  # north 1, east 2, down 3
    v = np.random.default_rng(0).normal(size=(50, 3))
    np.testing.assert_allclose(enu_to_ned(ned_to_enu(v)), v)


def test_frd_flu_axes_and_round_trip() -> None:
    np.testing.assert_allclose(frd_to_flu([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    v = np.random.default_rng(1).normal(size=(50, 3))
    np.testing.assert_allclose(flu_to_frd(frd_to_flu(v)), v)


def test_rotation_round_trip_and_known_headings() -> None:
    R = _random_rotations(np.random.default_rng(2), 100)
    np.testing.assert_allclose(rot_ned_frd_from_enu_flu(rot_enu_flu_from_ned_frd(R)), R, atol=1e-12)
    # heading north in NED (yaw 0) is yaw +90 deg in ENU: body forward points along world +y
    R_enu = rot_enu_flu_from_ned_frd(np.eye(3))
    np.testing.assert_allclose(R_enu @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(R_enu @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=1e-12)  # body up = world up


def test_quaternion_round_trip() -> None:
    rng = np.random.default_rng(3)
    for _ in range(100):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        back = quat_ned_frd_from_enu_flu(quat_enu_flu_from_ned_frd(q))
        assert min(np.linalg.norm(back - q), np.linalg.norm(back + q)) < 1e-12
        np.testing.assert_allclose(rot_from_quat_wxyz(quat_enu_flu_from_ned_frd(q)),
                                   rot_enu_flu_from_ned_frd(rot_from_quat_wxyz(q)), atol=1e-12)


@pytest.mark.parametrize("q", [[0.0, 0.0, 0.0, 0.0], [math.nan, 0.0, 0.0, 1.0]])
def test_bad_quaternion_is_a_typed_error(q: list[float]) -> None:
    with pytest.raises(MavlinkMessageError):
        quat_enu_flu_from_ned_frd(q)


def test_euler_closed_form_matches_matrices() -> None:
    rng = np.random.default_rng(4)
    for _ in range(100):
        roll, pitch, yaw = rng.uniform(-1.4, 1.4), rng.uniform(-1.4, 1.4), rng.uniform(-np.pi, np.pi)
        expected = euler_from_rot(rot_enu_flu_from_ned_frd(rot_from_euler(roll, pitch, yaw)))
        got = euler_enu_flu_from_ned_frd(roll, pitch, yaw)
        np.testing.assert_allclose(got[:2], expected[:2], atol=1e-9)
        assert abs(math.remainder(got[2] - expected[2], 2 * math.pi)) < 1e-9
        back = euler_enu_flu_from_ned_frd(*got)
        np.testing.assert_allclose([back[0], back[1]], [roll, pitch], atol=1e-12)
        assert abs(math.remainder(back[2] - yaw, 2 * math.pi)) < 1e-12


def test_distance_sensor_cm_to_m() -> None:
    assert distance_cm_to_m(123) == pytest.approx(1.23)
    assert distance_cm_to_m(0) == 0.0


def test_flow_round_trip_and_signs() -> None:
    ix, iy, ixg, iyg = flow_from_body_velocity(0.5, -0.2, 0.1, -0.05, 0.02, 1.5)
    assert iy - iyg > 0  # forward motion: positive flow about y
    assert ix - ixg < 0  # motion to the right (FLU -y, FRD +y): negative flow about x
    vx, vy = body_velocity_from_flow(ix, iy, ixg, iyg, 20000, 1.5)
    assert (vx, vy) == pytest.approx((0.5, -0.2))
    with pytest.raises(MavlinkMessageError):
        body_velocity_from_flow(ix, iy, ixg, iyg, 0, 1.5)


def test_covariance_urt21_round_trip_and_unknown() -> None:
    A = np.random.default_rng(5).normal(size=(6, 6))
    C = A @ A.T
    np.testing.assert_allclose(covariance_from_urt21(urt21_from_covariance(C)), C)
    unknown = urt21_from_covariance(None)
    assert len(unknown) == 21 and math.isnan(unknown[0]) and covariance_from_urt21(unknown) is None


@pytest.mark.parametrize("frame", ["local_frd", "local_ned"])
def test_odometry_fields_round_trip(frame: str) -> None:
    rng = np.random.default_rng(6)
    for R in _random_rotations(rng, 30):
        T = make_T(R, rng.normal(size=3))
        v_world = rng.normal(size=3)
        cov = np.diag([1e-4, 4e-4, 9e-4, 1e-3, 2e-3, 3e-3])
        cov[0, 1] = cov[1, 0] = 5e-5
        f = odometry_fields(123_456_789, T, v_world, np.array([0.1, 0.2, 0.3]), cov, None, frame)
        assert f.time_usec == 123_456
        assert f.child_frame_id == mavlink2.MAV_FRAME_BODY_FRD
        np.testing.assert_allclose(pose_from_odometry(f.x, f.y, f.z, f.q, f.frame_id), T, atol=1e-9)
        # the velocity is in body FRD: back to the world through the pose
        v_back = R @ R_FLU_FRD @ np.array([f.vx, f.vy, f.vz])
        np.testing.assert_allclose(v_back, v_world, atol=1e-9)
        np.testing.assert_allclose([f.rollspeed, f.pitchspeed, f.yawspeed], [0.1, -0.2, -0.3])
        C = covariance_from_urt21(f.pose_covariance)
        assert C is not None
        np.testing.assert_allclose(np.diag(C), np.diag(cov)[[1, 0, 2, 3, 4, 5]] if frame == "local_ned"
                                   else np.diag(cov))
        assert C[0, 1] == pytest.approx(5e-5 if frame == "local_ned" else -5e-5)
        assert math.isnan(f.velocity_covariance[0])


def test_local_frd_is_world_with_y_and_z_flipped() -> None:
    f = odometry_fields(0, make_T(np.eye(3), [1.0, 2.0, 3.0]), frame="local_frd")
    assert (f.frame_id, f.x, f.y, f.z) == (mavlink2.MAV_FRAME_LOCAL_FRD, 1.0, -2.0, -3.0)
    assert f.q == pytest.approx((1.0, 0.0, 0.0, 0.0))  # FLU body aligned with the world is FRD aligned with FRD
    f = odometry_fields(0, make_T(np.eye(3), [1.0, 2.0, 3.0]), frame="local_ned")
    assert (f.frame_id, f.x, f.y, f.z) == (mavlink2.MAV_FRAME_LOCAL_NED, 2.0, 1.0, -3.0)
    with pytest.raises(MavlinkError):
        odometry_fields(0, np.eye(4), frame="local_enu")


def test_clock_mapper_one_way_round_trip_and_reset() -> None:
    c = ClockMapper()
    offset = 5_000_000_000
    for k, latency in enumerate([3_000_000, 1_000_000, 2_000_000]):
        local = 10**9 * (k + 1)
        c.observe_one_way(local - latency + offset, local)
    assert c.offset_ns == offset - 1_000_000 and not c.synced
    c.observe_roundtrip(remote_ns=20 * 10**9 + offset + 500_000, local_sent_ns=20 * 10**9,
                        local_received_ns=20 * 10**9 + 1_000_000)
    assert c.synced and c.offset_ns == offset
    assert c.to_local(c.to_remote(123)) == 123
    c.observe_one_way(1_000, 30 * 10**9)  # remote clock went back: reboot
    assert c.resets == 1 and not c.synced
