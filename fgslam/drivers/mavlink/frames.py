"""MAVLink frames and units to fgslam's (NED/FRD -> z-up world, FLU body), and the ODOMETRY fields.

Frames. MAVLink speaks NED (world: x north, y east, z down) and FRD (body: x forward, y right, z down); fgslam
speaks a z-up world (ENU-like) and an FLU body (``docs/architecture.md``). All conversions live in this module
and nowhere else:

* world: ``p_enu = R_ENU_NED @ p_ned`` (swap x/y, negate z); body: ``v_flu = R_FLU_FRD @ v_frd`` (negate y, z);
* rotations: ``R_enu_flu = R_ENU_NED @ R_ned_frd @ R_FLU_FRD``; the same for quaternions; ZYX Euler angles:
  ``roll_flu = roll_frd``, ``pitch_flu = -pitch_frd``, ``yaw_enu = pi/2 - yaw_ned``;
* the pose sent back (ODOMETRY) uses ``frame="local_frd"`` by default: ``MAV_FRAME_LOCAL_FRD`` for the pose
  (x along the world x axis, which fgslam's world takes as the heading at the start, y right, z down, i.e.
  ``p_frd = R_FLU_FRD @ p_world``) and ``MAV_FRAME_BODY_FRD`` for the velocities, which is what ArduPilot
  accepts for external odometry and what PX4 accepts as "FRD, arbitrary heading". ``frame="local_ned"`` sends
  ``MAV_FRAME_LOCAL_NED`` instead (for a world whose x really points east).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from fgslam.errors import MavlinkError, MavlinkMessageError
from fgslam.geometry import make_T, quat_wxyz_from_rot, rot_from_quat_wxyz

R_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""Rotation taking NED coordinates to ENU (it is its own inverse: also ``R_NED_ENU``)."""
R_FLU_FRD = np.diag([1.0, -1.0, -1.0])
"""Rotation taking FRD coordinates to FLU (its own inverse: also ``R_FRD_FLU``)."""

STANDARD_GRAVITY_MPS2 = 9.80665
MG_TO_MPS2 = STANDARD_GRAVITY_MPS2 / 1000.0
MRAD_TO_RAD = 1.0e-3
CM_TO_M = 0.01

LOCAL_FRAMES = ("local_frd", "local_ned")


def ned_to_enu(v_ned: np.ndarray | list[float] | tuple[float, ...]) -> np.ndarray:
    """NED vector(s) (3,) or (N, 3) to ENU."""
    return np.asarray(v_ned, dtype=float) @ R_ENU_NED.T


def enu_to_ned(v_enu: np.ndarray | list[float] | tuple[float, ...]) -> np.ndarray:
    """ENU vector(s) (3,) or (N, 3) to NED."""
    return np.asarray(v_enu, dtype=float) @ R_ENU_NED.T


def frd_to_flu(v_frd: np.ndarray | list[float] | tuple[float, ...]) -> np.ndarray:
    """Body FRD vector(s) (3,) or (N, 3) to FLU."""
    return np.asarray(v_frd, dtype=float) @ R_FLU_FRD.T


def flu_to_frd(v_flu: np.ndarray | list[float] | tuple[float, ...]) -> np.ndarray:
    """Body FLU vector(s) (3,) or (N, 3) to FRD."""
    return np.asarray(v_flu, dtype=float) @ R_FLU_FRD.T


def rot_enu_flu_from_ned_frd(R_ned_frd: np.ndarray) -> np.ndarray:
    """``R_world_body`` (ENU world, FLU body) of an NED/FRD attitude matrix (or (N, 3, 3) stack)."""
    return R_ENU_NED @ np.asarray(R_ned_frd, dtype=float) @ R_FLU_FRD


def rot_ned_frd_from_enu_flu(R_enu_flu: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rot_enu_flu_from_ned_frd`."""
    return R_ENU_NED @ np.asarray(R_enu_flu, dtype=float) @ R_FLU_FRD


def _check_quat(q_wxyz: np.ndarray | list[float] | tuple[float, ...], what: str) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=float).reshape(4)
    n = float(np.linalg.norm(q))
    if not np.all(np.isfinite(q)) or n < 1e-6:
        raise MavlinkMessageError(f"{what}: invalid quaternion {q.tolist()}")
    return q / n


def quat_enu_flu_from_ned_frd(q_wxyz: np.ndarray | list[float] | tuple[float, ...]) -> np.ndarray:
    """Quaternion (w, x, y, z), ``w >= 0``, of ``R_world_body`` (ENU/FLU) from an NED/FRD one (MAVLink ``q``)."""
    q = _check_quat(q_wxyz, "quaternion")
    return quat_wxyz_from_rot(rot_enu_flu_from_ned_frd(rot_from_quat_wxyz(q)))


def quat_ned_frd_from_enu_flu(q_wxyz: np.ndarray | list[float] | tuple[float, ...]) -> np.ndarray:
    """Inverse of :func:`quat_enu_flu_from_ned_frd`."""
    q = _check_quat(q_wxyz, "quaternion")
    return quat_wxyz_from_rot(rot_ned_frd_from_enu_flu(rot_from_quat_wxyz(q)))


def euler_enu_flu_from_ned_frd(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float]:
    """ZYX Euler angles of ``R_world_body`` (ENU/FLU) from MAVLink's NED/FRD ones (``ATTITUDE``)."""
    yaw = math.remainder(math.pi / 2.0 - yaw_rad, 2.0 * math.pi)
    return float(roll_rad), float(-pitch_rad), float(yaw)


def euler_ned_frd_from_enu_flu(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float]:
    """Inverse of :func:`euler_enu_flu_from_ned_frd` (the map is an involution)."""
    return euler_enu_flu_from_ned_frd(roll_rad, pitch_rad, yaw_rad)


def distance_cm_to_m(distance_cm: float) -> float:
    """DISTANCE_SENSOR ``current_distance`` (cm) to metres."""
    return float(distance_cm) * CM_TO_M


def body_velocity_from_flow(integrated_x_rad: float, integrated_y_rad: float, integrated_xgyro_rad: float,
                            integrated_ygyro_rad: float, integration_time_us: int,
                            distance_m: float) -> tuple[float, float]:
    """Body FLU ``(vx_mps, vy_mps)`` from OPTICAL_FLOW_RAD, for a downward sensor whose axes are the body FRD axes.

    MAVLink: a sensor motion along +x (FRD) gives positive ``integrated_y``, along +y negative ``integrated_x``;
    the gyro part (``integrated_*gyro``) is the rotation-induced flow, removed first.
    """
    dt_s = integration_time_us * 1e-6
    if not (dt_s > 0.0 and distance_m > 0.0 and math.isfinite(distance_m)):
        raise MavlinkMessageError(f"OPTICAL_FLOW_RAD: needs integration_time_us > 0 and distance > 0 "
                                  f"(got {integration_time_us} us, {distance_m} m)")
    vx_frd = (integrated_y_rad - integrated_ygyro_rad) / dt_s * distance_m
    vy_frd = -(integrated_x_rad - integrated_xgyro_rad) / dt_s * distance_m
    return float(vx_frd), float(-vy_frd)


def flow_from_body_velocity(vx_mps: float, vy_mps: float, gyro_x_frd_radps: float, gyro_y_frd_radps: float,
                            dt_s: float, distance_m: float) -> tuple[float, float, float, float]:
    """Inverse of :func:`body_velocity_from_flow`: ``(integrated_x, integrated_y, xgyro, ygyro)`` in rad."""
    vy_frd = -vy_mps
    xgyro = gyro_x_frd_radps * dt_s
    ygyro = gyro_y_frd_radps * dt_s
    return (xgyro - vy_frd / distance_m * dt_s, ygyro + vx_mps / distance_m * dt_s, xgyro, ygyro)


def _local_frame(frame: str) -> tuple[int, np.ndarray]:
    """(MAV_FRAME id, ``R_local_world``) of a pose frame name; ``R_local_world`` is its own inverse."""
    if frame == "local_frd":
        return mavlink2.MAV_FRAME_LOCAL_FRD, R_FLU_FRD
    if frame == "local_ned":
        return mavlink2.MAV_FRAME_LOCAL_NED, R_ENU_NED
    raise MavlinkError(f"unknown pose frame {frame!r} (known: {', '.join(LOCAL_FRAMES)})")


def _frame_name(frame_id: int) -> str:
    if frame_id == mavlink2.MAV_FRAME_LOCAL_FRD:
        return "local_frd"
    if frame_id == mavlink2.MAV_FRAME_LOCAL_NED:
        return "local_ned"
    raise MavlinkMessageError(f"unsupported pose frame_id {frame_id}")


def urt21_from_covariance(cov: np.ndarray | None) -> list[float]:
    """Upper-right triangle (row-major, 21 values) of a 6x6 covariance; ``None`` → NaN first (MAVLink: unknown)."""
    if cov is None:
        return [math.nan] + [0.0] * 20
    C = np.asarray(cov, dtype=float).reshape(6, 6)
    return [float(C[i, j]) for i in range(6) for j in range(i, 6)]


def covariance_from_urt21(values: list[float] | tuple[float, ...] | np.ndarray) -> np.ndarray | None:
    """Symmetric 6x6 covariance from 21 upper-right-triangle values; ``None`` when the first is NaN (unknown)."""
    a = np.asarray(values, dtype=float).reshape(21)
    if math.isnan(a[0]):
        return None
    C = np.zeros((6, 6))
    k = 0
    for i in range(6):
        for j in range(i, 6):
            C[i, j] = C[j, i] = a[k]
            k += 1
    return C


@dataclass(frozen=True)
class OdometryFields:
    """The numeric fields of an ODOMETRY message (MAVLink frames), see :func:`odometry_fields`."""

    time_usec: int
    frame_id: int
    child_frame_id: int
    x: float
    y: float
    z: float
    q: tuple[float, float, float, float]
    vx: float
    vy: float
    vz: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float
    pose_covariance: tuple[float, ...]
    velocity_covariance: tuple[float, ...]


def odometry_fields(t_ns: int, T_world_body: np.ndarray, velocity_world_mps: np.ndarray | None = None,
                    angular_velocity_body_radps: np.ndarray | None = None, covariance: np.ndarray | None = None,
                    velocity_covariance: np.ndarray | None = None, frame: str = "local_frd") -> OdometryFields:
    """Convert a pose of fgslam's frames to ODOMETRY fields.

    ``T_world_body`` (world z-up, body FLU), ``velocity_world_mps`` (3,) in the world frame,
    ``angular_velocity_body_radps`` (3,) in the body FLU frame; ``covariance`` 6x6 over
    ``[x, y, z]`` (world, m) and ``[roll, pitch, yaw]`` (small body rotations, rad); ``velocity_covariance`` 6x6 over
    ``[v_world, w_body]``. Unknown values are NaN (velocities) or a NaN first covariance element, as MAVLink asks.
    The pose is in ``frame`` (``local_frd`` or ``local_ned``), the velocities in ``MAV_FRAME_BODY_FRD``.
    """
    frame_id, W = _local_frame(frame)
    T = np.asarray(T_world_body, dtype=float).reshape(4, 4)
    if not np.all(np.isfinite(T)):
        raise MavlinkError("send_pose: T_world_body has non-finite values")
    R = T[:3, :3]
    p_local = W @ T[:3, 3]
    q = quat_wxyz_from_rot(W @ R @ R_FLU_FRD)
    if velocity_world_mps is None:
        v_frd = np.full(3, math.nan)
    else:
        v_frd = R_FLU_FRD @ R.T @ np.asarray(velocity_world_mps, dtype=float).reshape(3)
    if angular_velocity_body_radps is None:
        w_frd = np.full(3, math.nan)
    else:
        w_frd = R_FLU_FRD @ np.asarray(angular_velocity_body_radps, dtype=float).reshape(3)
    pose_cov = None
    if covariance is not None:
        J = np.zeros((6, 6))
        J[:3, :3], J[3:, 3:] = W, R_FLU_FRD
        pose_cov = J @ np.asarray(covariance, dtype=float).reshape(6, 6) @ J.T
    vel_cov = None
    if velocity_covariance is not None:
        J = np.zeros((6, 6))
        J[:3, :3], J[3:, 3:] = R_FLU_FRD @ R.T, R_FLU_FRD
        vel_cov = J @ np.asarray(velocity_covariance, dtype=float).reshape(6, 6) @ J.T
    return OdometryFields(
        time_usec=max(int(t_ns) // 1000, 0), frame_id=frame_id, child_frame_id=mavlink2.MAV_FRAME_BODY_FRD,
        x=float(p_local[0]), y=float(p_local[1]), z=float(p_local[2]),
        q=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
        vx=float(v_frd[0]), vy=float(v_frd[1]), vz=float(v_frd[2]),
        rollspeed=float(w_frd[0]), pitchspeed=float(w_frd[1]), yawspeed=float(w_frd[2]),
        pose_covariance=tuple(urt21_from_covariance(pose_cov)),
        velocity_covariance=tuple(urt21_from_covariance(vel_cov)),
    )


def pose_from_odometry(x: float, y: float, z: float, q_wxyz: np.ndarray | list[float] | tuple[float, ...],
                       frame_id: int) -> np.ndarray:
    """``T_world_body`` (fgslam frames) of an ODOMETRY pose; the inverse of :func:`odometry_fields`."""
    _, W = _local_frame(_frame_name(frame_id))
    q = _check_quat(q_wxyz, "ODOMETRY")
    R = W @ rot_from_quat_wxyz(q) @ R_FLU_FRD
    return make_T(R, W @ np.array([x, y, z], dtype=float))
