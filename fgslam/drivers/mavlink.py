"""MAVLink autopilot driver (pymavlink): live links, ``.tlog`` replay, and every NED/FRD conversion in one place.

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

Streams (message → :class:`~fgslam.types.Measurement`):

* ``HIGHRES_IMU`` (SI), ``SCALED_IMU``/``2``/``3`` (mG, mrad/s) → ``IMU``, FRD → FLU; the specific force keeps its
  sign convention (+9.81 m/s^2 on FLU z at rest);
* ``ATTITUDE`` / ``ATTITUDE_QUATERNION`` → ``ATTITUDE`` (ZYX Euler of ``R_world_body``);
* ``DISTANCE_SENSOR`` (cm, downward-facing only) → ``ALTITUDE`` (m);
* ``OPTICAL_FLOW_RAD`` → ``NAVDATA``: body FLU velocities ``v = (flow - gyro) / dt * distance`` (flat ground,
  sensor axes = body FRD axes), stamped at the middle of the integration interval, ``vz_mps = 0`` (flow does
  not measure it), the latest attitude, ``altitude_m`` = the flow's distance (or the latest DISTANCE_SENSOR);
* ``LOCAL_POSITION_NED`` → ``GROUND_TRUTH`` with the latest attitude: the autopilot's own estimate, a reference
  for evaluation only, never fused; also returned by ``ground_truth()``;
* ``TIMESYNC`` maps the autopilot's time since boot to our clock (:class:`ClockMapper`); we also answer its
  requests, so an autopilot can map the ``time_usec`` of our ODOMETRY (sent on our clock) to its own.

Each sensor is fed by one message type, the first of its candidates that arrives (e.g. ATTITUDE_QUATERNION or
ATTITUDE); the others still update the driver's state (latest attitude, latest distance).

Bad bytes never crash the parser: :class:`MavlinkDecoder` counts each bad frame as a
:class:`~fgslam.errors.MavlinkFrameError` and each unusable message as a
:class:`~fgslam.errors.MavlinkMessageError` (or raises the first one with ``strict=True``).
"""

from __future__ import annotations

import heapq
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from fgslam.errors import MavlinkConnectionError, MavlinkError, MavlinkFrameError, MavlinkMessageError
from fgslam.geometry import euler_from_rot, make_T, quat_wxyz_from_rot, rot_from_euler, rot_from_quat_wxyz
from fgslam.types import (
    Attitude,
    GroundTruthPose,
    Imu,
    Measurement,
    Navdata,
    Sensor,
    SonarAltitude,
    Trajectory,
)

# --- frames ---------------------------------------------------------------------------------------------------

R_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""Rotation taking NED coordinates to ENU (it is its own inverse: also ``R_NED_ENU``)."""
R_FLU_FRD = np.diag([1.0, -1.0, -1.0])
"""Rotation taking FRD coordinates to FLU (its own inverse: also ``R_FRD_FLU``)."""

STANDARD_GRAVITY_MPS2 = 9.80665
MG_TO_MPS2 = STANDARD_GRAVITY_MPS2 / 1000.0
MRAD_TO_RAD = 1.0e-3
CM_TO_M = 0.01
UNIX_EPOCH_THRESHOLD_US = 10**15
"""``time_usec`` values above this (year 2001 in µs) are UNIX time, below it time since boot."""

POSE_MESSAGES = ("odometry", "vision_position_estimate")
LOCAL_FRAMES = ("local_frd", "local_ned")

DEFAULT_RATES_HZ: Mapping[str, float] = MappingProxyType({
    "HIGHRES_IMU": 200.0,
    "ATTITUDE": 50.0,
    "ATTITUDE_QUATERNION": 50.0,
    "DISTANCE_SENSOR": 25.0,
    "OPTICAL_FLOW_RAD": 50.0,
    "LOCAL_POSITION_NED": 50.0,
})
"""Message rates the driver asks for with ``MAV_CMD_SET_MESSAGE_INTERVAL``."""

_SENSOR_CANDIDATES: Mapping[str, Sensor] = MappingProxyType({
    "HIGHRES_IMU": Sensor.IMU,
    "SCALED_IMU": Sensor.IMU,
    "SCALED_IMU2": Sensor.IMU,
    "SCALED_IMU3": Sensor.IMU,
    "ATTITUDE_QUATERNION": Sensor.ATTITUDE,
    "ATTITUDE": Sensor.ATTITUDE,
    "DISTANCE_SENSOR": Sensor.ALTITUDE,
    "OPTICAL_FLOW_RAD": Sensor.NAVDATA,
    "LOCAL_POSITION_NED": Sensor.GROUND_TRUTH,
})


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


# --- time -----------------------------------------------------------------------------------------------------

class ClockMapper:
    """Maps a remote clock (an autopilot's time, ns) to ours: ``local_ns = remote_ns - offset_ns``.

    Two estimates: one-way (``offset = max(remote - local arrival)``, tight when some messages arrive with little
    delay) and round trip (TIMESYNC: ``offset = tc1 - (ts1 + now) / 2`` of the fastest of the recent exchanges),
    preferred when there is one. A remote clock jumping back by more than ``reset_jump_ns`` (a reboot) resets
    both. Clock rate differences are not modelled (see :class:`WindowedClock` for recorded files).
    """

    def __init__(self, window: int = 16, reset_jump_ns: int = 2_000_000_000) -> None:
        self.window = window
        self.reset_jump_ns = reset_jump_ns
        self.resets = 0
        self._one_way_ns: int | None = None
        self._roundtrips: deque[tuple[int, int]] = deque(maxlen=window)
        self._last_remote_ns: int | None = None

    def _check_reset(self, remote_ns: int) -> None:
        if self._last_remote_ns is not None and remote_ns < self._last_remote_ns - self.reset_jump_ns:
            self._one_way_ns = None
            self._roundtrips.clear()
            self.resets += 1
        self._last_remote_ns = remote_ns

    def observe_one_way(self, remote_ns: int, local_arrival_ns: int) -> None:
        """A message stamped ``remote_ns`` arrived at ``local_arrival_ns``."""
        self._check_reset(remote_ns)
        d = remote_ns - local_arrival_ns
        if self._one_way_ns is None or d > self._one_way_ns:
            self._one_way_ns = d

    def observe_roundtrip(self, remote_ns: int, local_sent_ns: int, local_received_ns: int) -> None:
        """A TIMESYNC reply: our request left at ``local_sent_ns``, the remote stamped ``remote_ns``."""
        if local_received_ns < local_sent_ns:
            return
        self._check_reset(remote_ns)
        rtt = local_received_ns - local_sent_ns
        self._roundtrips.append((rtt, remote_ns - (local_sent_ns + local_received_ns) // 2))

    @property
    def offset_ns(self) -> int | None:
        """Current ``remote - local`` offset, or ``None`` before any observation."""
        if self._roundtrips:
            return min(self._roundtrips)[1]
        return self._one_way_ns

    @property
    def synced(self) -> bool:
        """True when the offset comes from a TIMESYNC round trip."""
        return bool(self._roundtrips)

    def map(self, remote_ns: int, local_arrival_ns: int) -> int:
        """Observe a message and return its capture time on our clock (never after its arrival)."""
        self.observe_one_way(remote_ns, local_arrival_ns)
        return min(self.to_local(remote_ns), local_arrival_ns)

    def to_local(self, remote_ns: int) -> int:
        """Our time of a remote timestamp (requires an observation first)."""
        off = self.offset_ns
        if off is None:
            raise MavlinkError("clock mapper has no observation yet")
        return remote_ns - off

    def to_remote(self, local_ns: int) -> int:
        """The remote time of one of ours."""
        off = self.offset_ns
        if off is None:
            raise MavlinkError("clock mapper has no observation yet")
        return local_ns + off


class WindowedClock(ClockMapper):
    """A remote-clock mapper for recorded files, whose two clocks may not run at the same rate (SITL, drift).

    First every :meth:`map` call records ``(arrival, remote - arrival)`` and returns the arrival time; after
    :meth:`fit`, the offset used for a message is the largest ``remote - arrival`` (the least delayed message)
    within ``window_s`` of its arrival, so the mapping follows a clock that wanders.
    """

    def __init__(self, window_s: float = 10.0) -> None:
        super().__init__()
        self.window_ns = int(window_s * 1e9)
        self._samples: list[tuple[int, int]] = []
        self._bin_start_ns = 0
        self._bin_offsets: np.ndarray | None = None

    def fit(self) -> None:
        """Freeze the samples into 1-s bins of the windowed maximum offset."""
        if not self._samples:
            return
        a = np.array(self._samples, dtype=np.int64)
        self._bin_start_ns = int(a[:, 0].min())
        idx = (a[:, 0] - self._bin_start_ns) // 1_000_000_000
        bins = np.full(int(idx.max()) + 1, np.iinfo(np.int64).min, dtype=np.int64)
        np.maximum.at(bins, idx, a[:, 1])
        half = max(int(self.window_ns // 1_000_000_000), 0)
        padded = np.concatenate([np.full(half, bins.min()), bins, np.full(half, bins.min())])
        windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)
        self._bin_offsets = windows.max(axis=1)
        self._one_way_ns = int(np.median(a[:, 1]))

    def map(self, remote_ns: int, local_arrival_ns: int) -> int:
        """Arrival time while collecting; the capture time on our clock once fitted."""
        if self._bin_offsets is None:
            self._samples.append((local_arrival_ns, remote_ns - local_arrival_ns))
            return local_arrival_ns
        i = min(max((local_arrival_ns - self._bin_start_ns) // 1_000_000_000, 0), len(self._bin_offsets) - 1)
        return min(remote_ns - int(self._bin_offsets[i]), local_arrival_ns)


# --- decoding -------------------------------------------------------------------------------------------------

def _finite(msg: Any, *names: str) -> list[float]:
    values = [float(getattr(msg, n)) for n in names]
    for n, v in zip(names, values, strict=True):
        if not math.isfinite(v):
            raise MavlinkMessageError(f"{msg.get_type()}: non-finite {n} ({v})")
    return values


class MavlinkDecoder:
    """MAVLink bytes → messages → :class:`~fgslam.types.Measurement` records on our clock (no I/O).

    ``feed(data, now_ns)`` parses a chunk of a byte stream (any split), converts what it can and counts the rest:
    :attr:`error_counts` by error class name, :attr:`problems` (the latest messages), :attr:`message_counts`
    by message type, :attr:`skipped` by reason (valid but unusable samples, e.g. out-of-range distance).
    With ``strict=True`` the first bad frame or message raises its typed error instead.
    Messages from ``own_system``/``own_component`` (our own echo) are ignored.
    """

    def __init__(self, *, strict: bool = False, own_system: int = -1, own_component: int = -1,
                 clock_boot: ClockMapper | None = None, clock_unix: ClockMapper | None = None,
                 max_problems: int = 50) -> None:
        self.strict = strict
        self.own = (own_system, own_component)
        self.clock_boot = clock_boot if clock_boot is not None else ClockMapper()
        self.clock_unix = clock_unix if clock_unix is not None else ClockMapper()
        self.message_counts: Counter[str] = Counter()
        self.error_counts: Counter[str] = Counter()
        self.skipped: Counter[str] = Counter()
        self.measurement_counts: Counter[str] = Counter()
        self.problems: deque[str] = deque(maxlen=max_problems)
        self.stream_source: dict[Sensor, str] = {}
        self.peer: tuple[int, int] | None = None
        self.timesync_requests: list[int] = []
        self.command_acks: dict[int, int] = {}
        self.sent_timesync_ns: deque[int] = deque(maxlen=32)
        self.R_world_body: np.ndarray | None = None
        self.distance_m: float | None = None
        self._reference: list[tuple[int, GroundTruthPose]] = []
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self._handlers: dict[str, Callable[[Any, int], list[Measurement]]] = {
            "HEARTBEAT": self._on_heartbeat,
            "TIMESYNC": self._on_timesync,
            "COMMAND_ACK": self._on_command_ack,
            "HIGHRES_IMU": self._on_highres_imu,
            "SCALED_IMU": self._on_scaled_imu,
            "SCALED_IMU2": self._on_scaled_imu,
            "SCALED_IMU3": self._on_scaled_imu,
            "ATTITUDE": self._on_attitude,
            "ATTITUDE_QUATERNION": self._on_attitude_quaternion,
            "DISTANCE_SENSOR": self._on_distance_sensor,
            "OPTICAL_FLOW_RAD": self._on_optical_flow_rad,
            "LOCAL_POSITION_NED": self._on_local_position_ned,
        }

    # -- errors and bytes

    @property
    def errors_total(self) -> int:
        return sum(self.error_counts.values())

    def _error(self, exc: MavlinkError) -> None:
        self.error_counts[type(exc).__name__] += 1
        self.problems.append(str(exc))
        if self.strict:
            raise exc

    def parse(self, data: bytes | bytearray) -> list[Any]:
        """The complete MAVLink messages in ``data`` (continuing the previous chunk); bad frames are counted."""
        out: list[Any] = []
        try:
            msgs = self._parser.parse_buffer(data) or []
        except mavlink2.MAVError as exc:
            self._reset_parser()
            self._error(MavlinkFrameError(str(exc)))
            return out
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self._error(MavlinkFrameError(f"bad frame ({msg.reason}), {len(msg.data)} bytes"))
            else:
                out.append(msg)
        return out

    def _reset_parser(self) -> None:
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True

    def decode_frame(self, frame: bytes | bytearray) -> Any | None:
        """Decode exactly one frame (as stored in a .tlog); a bad frame is counted and gives ``None``."""
        try:
            return self._parser.decode(bytearray(frame))
        except (mavlink2.MAVError, IndexError, TypeError) as exc:
            self._error(MavlinkFrameError(str(exc)))
            return None

    def feed(self, data: bytes | bytearray, now_ns: int) -> list[Measurement]:
        """Parse ``data`` (arrived at ``now_ns`` on our clock) and convert every usable message."""
        out: list[Measurement] = []
        for msg in self.parse(data):
            out.extend(self.convert_safe(msg, now_ns))
        return out

    def convert_safe(self, msg: Any, now_ns: int) -> list[Measurement]:
        """:meth:`convert`, with a bad message counted instead of raised (unless strict)."""
        try:
            return self.convert(msg, now_ns)
        except MavlinkMessageError as exc:
            self._error(exc)
            return []

    def convert(self, msg: Any, now_ns: int) -> list[Measurement]:
        """Measurements of one decoded message that arrived at ``now_ns``; :class:`MavlinkMessageError` if unusable."""
        kind = msg.get_type()
        self.message_counts[kind] += 1
        if (msg.get_srcSystem(), msg.get_srcComponent()) == self.own:
            self.skipped["own_message"] += 1
            return []
        handler = self._handlers.get(kind)
        if handler is None:
            return []
        out = handler(msg, now_ns)
        for m in out:
            self.measurement_counts[m.sensor.value] += 1
        return out

    # -- time

    def _t_boot_ms(self, time_boot_ms: int, now_ns: int) -> int:
        return self.clock_boot.map(int(time_boot_ms) * 1_000_000, now_ns)

    def _t_usec(self, time_usec: int, now_ns: int) -> int:
        if time_usec <= 0:
            return now_ns
        clock = self.clock_unix if time_usec > UNIX_EPOCH_THRESHOLD_US else self.clock_boot
        return clock.map(int(time_usec) * 1000, now_ns)

    def _feeds(self, sensor: Sensor, kind: str) -> bool:
        """Whether message type ``kind`` is the one feeding ``sensor`` (the first candidate seen wins)."""
        chosen = self.stream_source.setdefault(sensor, kind)
        if chosen != kind:
            self.skipped[f"{kind}_duplicate_of_{chosen}"] += 1
            return False
        return True

    # -- handlers

    def _on_heartbeat(self, msg: Any, now_ns: int) -> list[Measurement]:
        if self.peer is None and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID and msg.type != mavlink2.MAV_TYPE_GCS:
            self.peer = (msg.get_srcSystem(), msg.get_srcComponent())
        return []

    def _on_timesync(self, msg: Any, now_ns: int) -> list[Measurement]:
        tc1, ts1 = int(msg.tc1), int(msg.ts1)
        if tc1 == 0:
            self.timesync_requests.append(ts1)
        elif ts1 in self.sent_timesync_ns:
            self.clock_boot.observe_roundtrip(tc1, ts1, now_ns)
        else:
            self.skipped["timesync_reply_unknown"] += 1
        return []

    def _on_command_ack(self, msg: Any, now_ns: int) -> list[Measurement]:
        self.command_acks[int(msg.command)] = int(msg.result)
        return []

    def _on_highres_imu(self, msg: Any, now_ns: int) -> list[Measurement]:
        acc = _finite(msg, "xacc", "yacc", "zacc")
        gyro = _finite(msg, "xgyro", "ygyro", "zgyro")
        if not self._feeds(Sensor.IMU, msg.get_type()):
            return []
        t = self._t_usec(msg.time_usec, now_ns)
        w, a = frd_to_flu(gyro), frd_to_flu(acc)
        return [Measurement(t, Sensor.IMU, Imu(*w.tolist(), *a.tolist()))]

    def _on_scaled_imu(self, msg: Any, now_ns: int) -> list[Measurement]:
        if not self._feeds(Sensor.IMU, msg.get_type()):
            return []
        t = self._t_boot_ms(msg.time_boot_ms, now_ns)
        acc = np.array([msg.xacc, msg.yacc, msg.zacc], dtype=float) * MG_TO_MPS2
        gyro = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=float) * MRAD_TO_RAD
        w, a = frd_to_flu(gyro), frd_to_flu(acc)
        return [Measurement(t, Sensor.IMU, Imu(*w.tolist(), *a.tolist()))]

    def _on_attitude(self, msg: Any, now_ns: int) -> list[Measurement]:
        roll, pitch, yaw = euler_enu_flu_from_ned_frd(*_finite(msg, "roll", "pitch", "yaw"))
        self.R_world_body = rot_from_euler(roll, pitch, yaw)
        if not self._feeds(Sensor.ATTITUDE, msg.get_type()):
            return []
        t = self._t_boot_ms(msg.time_boot_ms, now_ns)
        return [Measurement(t, Sensor.ATTITUDE, Attitude(roll, pitch, yaw))]

    def _on_attitude_quaternion(self, msg: Any, now_ns: int) -> list[Measurement]:
        q = quat_enu_flu_from_ned_frd(_finite(msg, "q1", "q2", "q3", "q4"))
        R = rot_from_quat_wxyz(q)
        self.R_world_body = R
        if not self._feeds(Sensor.ATTITUDE, msg.get_type()):
            return []
        t = self._t_boot_ms(msg.time_boot_ms, now_ns)
        roll, pitch, yaw = (float(v) for v in euler_from_rot(R))
        return [Measurement(t, Sensor.ATTITUDE, Attitude(roll, pitch, yaw))]

    def _on_distance_sensor(self, msg: Any, now_ns: int) -> list[Measurement]:
        if msg.orientation != mavlink2.MAV_SENSOR_ROTATION_PITCH_270:
            self.skipped["distance_not_downward"] += 1
            return []
        if not (msg.min_distance <= msg.current_distance <= msg.max_distance) or msg.current_distance == 0:
            self.skipped["distance_out_of_range"] += 1
            return []
        d_m = distance_cm_to_m(msg.current_distance)
        self.distance_m = d_m
        if not self._feeds(Sensor.ALTITUDE, msg.get_type()):
            return []
        t = self._t_boot_ms(msg.time_boot_ms, now_ns)
        return [Measurement(t, Sensor.ALTITUDE, SonarAltitude(d_m))]

    def _on_optical_flow_rad(self, msg: Any, now_ns: int) -> list[Measurement]:
        ix, iy, ixg, iyg, dist = _finite(msg, "integrated_x", "integrated_y", "integrated_xgyro",
                                         "integrated_ygyro", "distance")
        if msg.quality == 0 or msg.integration_time_us == 0:
            self.skipped["flow_invalid"] += 1
            return []
        distance = dist if dist > 0.0 else self.distance_m
        if distance is None or self.R_world_body is None:
            self.skipped["flow_without_distance_or_attitude"] += 1
            return []
        if not self._feeds(Sensor.NAVDATA, msg.get_type()):
            return []
        vx, vy = body_velocity_from_flow(ix, iy, ixg, iyg, int(msg.integration_time_us), distance)
        t_end = self._t_usec(msg.time_usec, now_ns)
        t = t_end - int(msg.integration_time_us) * 500
        roll, pitch, yaw = (float(v) for v in euler_from_rot(self.R_world_body))
        return [Measurement(t, Sensor.NAVDATA, Navdata(vx, vy, 0.0, roll, pitch, yaw, float(distance)))]

    def _on_local_position_ned(self, msg: Any, now_ns: int) -> list[Measurement]:
        p = ned_to_enu(_finite(msg, "x", "y", "z"))
        if not self._feeds(Sensor.GROUND_TRUTH, msg.get_type()):
            return []
        t = self._t_boot_ms(msg.time_boot_ms, now_ns)
        R = self.R_world_body if self.R_world_body is not None else np.eye(3)
        q = quat_wxyz_from_rot(R)
        pose = GroundTruthPose(*(float(v) for v in p), *(float(v) for v in q))
        self._reference.append((t, pose))
        return [Measurement(t, Sensor.GROUND_TRUTH, pose)]

    def reference_trajectory(self) -> Trajectory | None:
        """The LOCAL_POSITION_NED poses seen so far (the autopilot's estimate, in fgslam frames), or ``None``."""
        if not self._reference:
            return None
        ref = sorted(self._reference, key=lambda it: it[0])
        return Trajectory(np.array([t for t, _ in ref], dtype=np.int64),
                          np.array([p[:3] for _, p in ref]), np.array([p[3:] for _, p in ref]),
                          name="autopilot LOCAL_POSITION_NED")

    def stats(self) -> dict[str, Any]:
        """Counts as plain JSON-able values."""
        return {
            "messages": dict(sorted(self.message_counts.items())),
            "measurements": dict(sorted(self.measurement_counts.items())),
            "errors": dict(sorted(self.error_counts.items())),
            "skipped": dict(sorted(self.skipped.items())),
            "stream_source": {s.value: k for s, k in self.stream_source.items()},
            "clock_offset_ns": self.clock_boot.offset_ns,
            "clock_synced": self.clock_boot.synced,
        }


class _TimeOrderBuffer:
    """Re-orders measurements that arrive slightly out of time order; late ones are clamped (1 ns after the last
    one out, so that the stream stays strictly increasing and a reader keeps them) and counted."""

    def __init__(self) -> None:
        self._heap: list[tuple[int, int, Measurement]] = []
        self._seq = 0
        self.last_t_ns: int | None = None
        self.last_raw_ns: int | None = None
        self.late = 0

    def push(self, m: Measurement) -> None:
        heapq.heappush(self._heap, (m.t_ns, self._seq, m))
        self._seq += 1

    def pop_ready(self, until_ns: int | None = None) -> list[Measurement]:
        out: list[Measurement] = []
        while self._heap and (until_ns is None or self._heap[0][0] <= until_ns):
            t, _, m = heapq.heappop(self._heap)
            if self.last_raw_ns is not None and t < self.last_raw_ns:
                self.late += 1  # behind a sample already out (equal stamps are not late, only made distinct)
            self.last_raw_ns = t if self.last_raw_ns is None else max(self.last_raw_ns, t)
            if self.last_t_ns is not None and t <= self.last_t_ns:
                m = m._replace(t_ns=self.last_t_ns + 1)
            self.last_t_ns = m.t_ns
            out.append(m)
        return out


# --- live driver ----------------------------------------------------------------------------------------------

class MavlinkDriver:
    """A live MAVLink link to an autopilot (a :class:`~fgslam.drivers.base.Driver`).

    ``connection`` is any pymavlink connection string: ``udpin:0.0.0.0:14550`` (listen; the autopilot sends
    to us), ``udpout:192.168.1.1:14550``, ``tcp:127.0.0.1:5760``, ``tcpin:...`` or a serial device
    (``/dev/ttyACM0`` with ``baud``). ``open()`` waits up to ``heartbeat_timeout_s`` for the autopilot's HEARTBEAT
    (sending ours at 1 Hz), then asks for ``rates_hz`` (message name → Hz) with MAV_CMD_SET_MESSAGE_INTERVAL,
    re-sent up to 3 times until acknowledged. ``stream()`` yields measurements in time order on our clock
    (``clock_ns``, default ``time.monotonic_ns``), held back ``reorder_window_s`` to sort them, and ends after
    ``duration_s`` or when nothing arrived for ``idle_timeout_s`` (:attr:`end_reason` says which), or on close.
    Heartbeats, TIMESYNC requests and answers are sent from within ``stream()``; ``send_pose`` may be called
    from any thread.
    """

    name = "mavlink"

    def __init__(self, connection: str = "udpin:0.0.0.0:14550", *, baud: int = 115200, source_system: int = 1,
                 source_component: int = mavlink2.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY,
                 rates_hz: Mapping[str, float] | None = None, pose_message: str = "odometry",
                 frame: str = "local_frd", heartbeat_timeout_s: float = 10.0, idle_timeout_s: float | None = 5.0,
                 duration_s: float | None = None, reorder_window_s: float = 0.02, timesync_period_s: float = 1.0,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        if pose_message not in POSE_MESSAGES:
            raise MavlinkError(f"unknown pose_message {pose_message!r} (known: {', '.join(POSE_MESSAGES)})")
        _local_frame(frame)
        rates = dict(DEFAULT_RATES_HZ if rates_hz is None else rates_hz)
        for msg_name in rates:
            if not hasattr(mavlink2, f"MAVLINK_MSG_ID_{msg_name}"):
                raise MavlinkError(f"rates_hz: unknown MAVLink message {msg_name!r}")
        self.connection = connection
        self.baud = baud
        self.source_system = source_system
        self.source_component = source_component
        self.rates_hz = rates
        self.pose_message = pose_message
        self.frame = frame
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.idle_timeout_s = idle_timeout_s
        self.duration_s = duration_s
        self.reorder_window_ns = int(reorder_window_s * 1e9)
        self.timesync_period_ns = int(timesync_period_s * 1e9)
        self.clock_ns = clock_ns
        self.decoder = MavlinkDecoder(own_system=source_system, own_component=source_component)
        self.reset_counter = 0
        self.poses_sent = 0
        self.end_reason = ""
        self._conn: Any = None
        self._mav: Any = None
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._buffer = _TimeOrderBuffer()
        self._next_heartbeat_ns = 0
        self._next_timesync_ns = 0
        self._interval_tries = 0
        self._next_interval_ns = 0

    # -- lifecycle

    def open(self) -> None:
        """Connect, wait for the autopilot's heartbeat and request the message rates. Idempotent."""
        if self._conn is not None:
            return
        from pymavlink import mavutil

        try:
            self._conn = mavutil.mavlink_connection(self.connection, baud=self.baud, source_system=self.source_system,
                                                    source_component=self.source_component)
        except (OSError, ValueError, RuntimeError) as exc:
            raise MavlinkConnectionError(f"cannot open MAVLink connection {self.connection!r}: {exc}") from exc
        self._closed.clear()
        self._mav = mavlink2.MAVLink(self._conn, srcSystem=self.source_system, srcComponent=self.source_component)
        deadline = self.clock_ns() + int(self.heartbeat_timeout_s * 1e9)
        while self.decoder.peer is None:
            if self.clock_ns() > deadline:
                self.close()
                raise MavlinkConnectionError(f"no autopilot heartbeat on {self.connection!r} within "
                                             f"{self.heartbeat_timeout_s:g} s")
            self._pump(0.05)
        self._interval_tries = 0
        self._next_interval_ns = 0
        self._periodic(self.clock_ns())

    def close(self) -> None:
        """Close the link. Idempotent."""
        self._closed.set()
        with self._lock:
            if self._conn is not None:
                try:
                    self._conn.close()
                except OSError:
                    pass
            self._conn = None
            self._mav = None

    def __enter__(self) -> MavlinkDriver:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- I/O

    def _send(self, fn_name: str, *args: Any, **kwargs: Any) -> None:
        with self._lock:
            if self._mav is not None:
                getattr(self._mav, fn_name)(*args, **kwargs)

    def _periodic(self, now_ns: int) -> None:
        """Heartbeat (1 Hz), TIMESYNC requests and answers, message-interval requests until acknowledged."""
        if now_ns >= self._next_heartbeat_ns:
            self._send("heartbeat_send", mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                       mavlink2.MAV_STATE_ACTIVE)
            self._next_heartbeat_ns = now_ns + 1_000_000_000
        for ts1 in self.decoder.timesync_requests:
            self._send("timesync_send", self.clock_ns(), ts1)
        self.decoder.timesync_requests.clear()
        peer = self.decoder.peer
        if peer is None:
            return
        if now_ns >= self._next_timesync_ns:
            t = self.clock_ns()
            self.decoder.sent_timesync_ns.append(t)
            self._send("timesync_send", 0, t)
            self._next_timesync_ns = now_ns + self.timesync_period_ns
        acked = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL in self.decoder.command_acks
        if now_ns >= self._next_interval_ns and not acked and self._interval_tries < 3:
            # one COMMAND_ACK cannot tell which message it answers: re-send them all until the first ack
            for name, rate in self.rates_hz.items():
                interval_us = 1e6 / rate if rate > 0 else -1.0
                self._send("command_long_send", peer[0], peer[1], mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                           float(getattr(mavlink2, f"MAVLINK_MSG_ID_{name}")), float(interval_us), 0, 0, 0, 0, 0)
            self._interval_tries += 1
            self._next_interval_ns = now_ns + 1_000_000_000

    def _pump(self, timeout_s: float) -> int:
        """Wait up to ``timeout_s`` for bytes, decode all that are waiting; returns the number of bytes."""
        conn = self._conn
        if conn is None:
            return 0
        self._periodic(self.clock_ns())
        try:
            ready = conn.select(timeout_s)
        except (OSError, ValueError):
            ready = False
        if not ready:
            return 0
        total = 0
        for _ in range(256):
            try:
                data = conn.recv(65535)
            except OSError as exc:
                self.decoder.error_counts["MavlinkConnectionError"] += 1
                self.decoder.problems.append(f"recv: {exc}")
                break
            if not data:
                break
            if isinstance(data, str):
                data = data.encode("latin-1")
            total += len(data)
            for m in self.decoder.feed(data, self.clock_ns()):
                self._buffer.push(m)
        return total

    def stream(self) -> Iterator[Measurement]:
        """Measurements in time order until ``duration_s``, ``idle_timeout_s`` without data, or :meth:`close`."""
        self.open()
        t_start = last_data = self.clock_ns()
        self.end_reason = ""
        while not self._closed.is_set():
            now = self.clock_ns()
            if self.duration_s is not None and now - t_start > self.duration_s * 1e9:
                self.end_reason = "duration"
                break
            if self._pump(0.01):
                last_data = now
            elif self.idle_timeout_s is not None and now - last_data > self.idle_timeout_s * 1e9:
                self.end_reason = "idle"
                break
            yield from self._buffer.pop_ready(self.clock_ns() - self.reorder_window_ns)
        if not self.end_reason:
            self.end_reason = "closed"
        yield from self._buffer.pop_ready(None)

    def mark_discontinuity(self) -> int:
        """Bump ``reset_counter`` (e.g. after a loop closure moved the pose); returns the new value."""
        self.reset_counter = (self.reset_counter + 1) % 256
        return self.reset_counter

    def send_pose(self, t_ns: int, T_world_body: np.ndarray, velocity: np.ndarray | None = None,
                  covariance: np.ndarray | None = None, reset_counter: int | None = None, quality: int = 100, *,
                  angular_velocity_radps: np.ndarray | None = None,
                  velocity_covariance: np.ndarray | None = None) -> None:
        """Send the fused pose to the autopilot as ODOMETRY (default) or VISION_POSITION_ESTIMATE.

        ``t_ns`` is on our clock (the autopilot maps it with TIMESYNC); ``velocity`` is the world-frame linear
        velocity (m/s), ``covariance`` 6x6 over world ``[x, y, z]`` and body ``[roll, pitch, yaw]`` (see
        :func:`odometry_fields`); ``reset_counter`` (default: the driver's, see :meth:`mark_discontinuity`);
        ``quality`` in -1 (failed) .. 100 (best). Estimator type is MAV_ESTIMATOR_TYPE_VIO.
        """
        if reset_counter is not None:
            self.reset_counter = int(reset_counter) % 256
        f = odometry_fields(t_ns, T_world_body, velocity, angular_velocity_radps, covariance, velocity_covariance,
                            self.frame)
        q = int(min(max(int(quality), -1), 100))
        if self.pose_message == "odometry":
            self._send("odometry_send", f.time_usec, f.frame_id, f.child_frame_id, f.x, f.y, f.z, list(f.q),
                       f.vx, f.vy, f.vz, f.rollspeed, f.pitchspeed, f.yawspeed, list(f.pose_covariance),
                       list(f.velocity_covariance), self.reset_counter, mavlink2.MAV_ESTIMATOR_TYPE_VIO, q)
        else:
            roll, pitch, yaw = (float(v) for v in euler_from_rot(rot_from_quat_wxyz(np.array(f.q))))
            self._send("vision_position_estimate_send", f.time_usec, f.x, f.y, f.z, roll, pitch, yaw,
                       list(f.pose_covariance), self.reset_counter)
        self.poses_sent += 1

    def ground_truth(self) -> Trajectory | None:
        """The autopilot's LOCAL_POSITION_NED poses received so far (a reference, not independent truth)."""
        return self.decoder.reference_trajectory()

    def stats(self) -> dict[str, Any]:
        """Decoder counts plus link figures."""
        s = self.decoder.stats()
        s.update({"poses_sent": self.poses_sent, "late_reordered": self._buffer.late, "end_reason": self.end_reason,
                  "peer": list(self.decoder.peer) if self.decoder.peer else None})
        return s


# --- .tlog replay ---------------------------------------------------------------------------------------------

def frame_length(buf: bytes | bytearray | memoryview, pos: int) -> int | None:
    """Length of the MAVLink frame starting at ``buf[pos]`` from its header, or ``None`` if not a frame start."""
    if pos + 3 > len(buf):
        return None
    magic = buf[pos]
    if magic == mavlink2.PROTOCOL_MARKER_V1:
        return mavlink2.HEADER_LEN_V1 + buf[pos + 1] + 2
    if magic == mavlink2.PROTOCOL_MARKER_V2:
        signed = buf[pos + 2] & mavlink2.MAVLINK_IFLAG_SIGNED
        return mavlink2.HEADER_LEN_V2 + buf[pos + 1] + 2 + (mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN if signed else 0)
    return None


def iter_tlog(data: bytes | bytearray, on_error: Callable[[MavlinkFrameError], None]) -> Iterator[tuple[int, bytes]]:
    """``(unix_time_us, frame)`` records of a .tlog (``[uint64 big-endian µs][one MAVLink frame]`` repeated).

    A record that is not followed by a frame start is reported to ``on_error`` and the reader re-synchronises on
    the next byte position where a plausible timestamp (within a day of the last good one) precedes a frame start.
    """
    pos, n = 0, len(data)
    last_us: int | None = None
    while pos + 8 < n:
        t_us = int.from_bytes(data[pos:pos + 8], "big")
        length = frame_length(data, pos + 8)
        plausible = last_us is None or abs(t_us - last_us) < 86_400_000_000
        if length is not None and plausible and pos + 8 + length <= n:
            yield t_us, bytes(data[pos + 8:pos + 8 + length])
            last_us = t_us
            pos += 8 + length
            continue
        if length is not None and plausible:
            on_error(MavlinkFrameError(f"tlog: truncated frame at byte {pos + 8} ({n - pos - 8} of {length} bytes)"))
            return
        start = pos
        pos += 1
        while pos + 8 < n:
            if data[pos + 8] in (mavlink2.PROTOCOL_MARKER_V1, mavlink2.PROTOCOL_MARKER_V2):
                t_next = int.from_bytes(data[pos:pos + 8], "big")
                if last_us is None or abs(t_next - last_us) < 86_400_000_000:
                    break
            pos += 1
        on_error(MavlinkFrameError(f"tlog: {pos - start} bytes without a record at byte {start}"))


class MavlinkLogReader:
    """Replay of a MAVLink telemetry log (``.tlog``) as a :class:`~fgslam.drivers.base.Driver`.

    Measurements are stamped on the log's clock (UNIX ns at which the ground station logged each message); the
    messages' own ``time_boot_ms``/``time_usec`` are mapped to it with a :class:`WindowedClock` fitted on a first
    pass over the whole file, so the stamps are capture times, not reception times. ``strict=True`` raises the
    first bad record or message; otherwise they are counted in :meth:`summary` and :attr:`problems`.
    """

    name = "mavlink-tlog"

    def __init__(self, path: str | Path, strict: bool = False) -> None:
        self.path = Path(path)
        self.strict = strict
        self._data: bytes | None = None
        self._measurements: list[Measurement] | None = None
        self._decoder: MavlinkDecoder | None = None
        self._records: list[tuple[int, str]] = []

    def open(self) -> None:
        """Read the file. Idempotent."""
        if self._data is not None:
            return
        try:
            self._data = self.path.read_bytes()
        except OSError as exc:
            raise MavlinkError(f"{self.path}: cannot read ({exc})") from exc

    def close(self) -> None:
        """Drop the file contents. Idempotent."""
        self._data = None
        self._measurements = None

    def __enter__(self) -> MavlinkLogReader:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _decode_all(self) -> tuple[list[Measurement], MavlinkDecoder]:
        self.open()
        assert self._data is not None
        if self._measurements is not None and self._decoder is not None:
            return self._measurements, self._decoder
        # first pass: collect (arrival, remote) pairs of both remote clocks
        clock_boot, clock_unix = WindowedClock(), WindowedClock()
        trainer = MavlinkDecoder(clock_boot=clock_boot, clock_unix=clock_unix)
        for t_us, frame in iter_tlog(self._data, lambda e: None):
            msg = trainer.decode_frame(frame)
            if msg is not None:
                trainer.convert_safe(msg, t_us * 1000)
        clock_boot.fit()
        clock_unix.fit()
        # second pass: convert on the fitted clocks
        dec = MavlinkDecoder(strict=self.strict, clock_boot=clock_boot, clock_unix=clock_unix)
        out: list[Measurement] = []
        records: list[tuple[int, str]] = []
        for t_us, frame in iter_tlog(self._data, dec._error):
            msg = dec.decode_frame(frame)
            if msg is None:
                continue
            records.append((t_us, msg.get_type()))
            out.extend(dec.convert_safe(msg, t_us * 1000))
        out.sort(key=lambda m: m.t_ns)
        self._measurements, self._decoder, self._records = out, dec, records
        return out, dec

    @property
    def problems(self) -> list[str]:
        """The latest problems found (bad records, bad messages)."""
        return list(self._decoder.problems) if self._decoder is not None else []

    def stream(self) -> Iterator[Measurement]:
        """All measurements of the log in time order."""
        measurements, _ = self._decode_all()
        yield from measurements

    def ground_truth(self) -> Trajectory | None:
        """The autopilot's LOCAL_POSITION_NED estimate (a reference), or ``None`` if the log has none."""
        _, dec = self._decode_all()
        return dec.reference_trajectory()

    def send_pose(self, *args: object, **kwargs: object) -> None:
        """A log cannot take poses; does nothing."""
        return None

    def summary(self) -> dict[str, Any]:
        """Message counts, rates and time span of the log, measurement counts, errors, as JSON-able values."""
        measurements, dec = self._decode_all()
        by_type: dict[str, list[int]] = {}
        for t_us, kind in self._records:
            by_type.setdefault(kind, []).append(t_us)
        messages = {}
        for kind, ts in sorted(by_type.items()):
            span_s = (max(ts) - min(ts)) / 1e6
            messages[kind] = {"count": len(ts), "rate_hz": (len(ts) - 1) / span_s if span_s > 0 else 0.0}
        all_t = [t for t, _ in self._records]
        t0, t1 = (min(all_t), max(all_t)) if all_t else (0, 0)
        sensors: dict[str, dict[str, float]] = {}
        for sensor in Sensor:
            ts_ns = [m.t_ns for m in measurements if m.sensor is sensor]
            if ts_ns:
                span = (ts_ns[-1] - ts_ns[0]) / 1e9
                sensors[sensor.value] = {"count": len(ts_ns), "rate_hz": (len(ts_ns) - 1) / span if span > 0 else 0.0}
        return {
            "path": str(self.path),
            "records": len(self._records),
            "start_unix_s": t0 / 1e6,
            "end_unix_s": t1 / 1e6,
            "duration_s": (t1 - t0) / 1e6,
            "messages": messages,
            "measurements": sensors,
            "stream_source": {s.value: k for s, k in dec.stream_source.items()},
            "errors": dict(sorted(dec.error_counts.items())),
            "skipped": dict(sorted(dec.skipped.items())),
            "clock_offset_s": (dec.clock_boot.offset_ns or 0) / 1e9,
            "problems": list(dec.problems)[:10],
        }


def open_mavlink(connection: str = "udpin:0.0.0.0:14550", **kwargs: Any) -> MavlinkDriver | MavlinkLogReader:
    """A :class:`MavlinkLogReader` for an existing ``.tlog`` file, else a live :class:`MavlinkDriver`."""
    p = Path(connection)
    if p.suffix.lower() == ".tlog" and p.is_file():
        return MavlinkLogReader(p, **kwargs)
    return MavlinkDriver(connection, **kwargs)


__all__ = [
    "DEFAULT_RATES_HZ", "R_ENU_NED", "R_FLU_FRD", "ClockMapper", "MavlinkDecoder", "MavlinkDriver",
    "WindowedClock",
    "MavlinkLogReader", "OdometryFields", "body_velocity_from_flow", "covariance_from_urt21", "distance_cm_to_m",
    "enu_to_ned", "euler_enu_flu_from_ned_frd", "euler_ned_frd_from_enu_flu", "flow_from_body_velocity",
    "flu_to_frd", "frame_length", "frd_to_flu", "iter_tlog", "ned_to_enu", "odometry_fields", "open_mavlink",
    "pose_from_odometry", "quat_enu_flu_from_ned_frd", "quat_ned_frd_from_enu_flu", "rot_enu_flu_from_ned_frd",
    "rot_ned_frd_from_enu_flu", "urt21_from_covariance",
]
