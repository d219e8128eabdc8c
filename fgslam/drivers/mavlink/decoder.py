"""MAVLink bytes -> messages -> :class:`~fgslam.types.Measurement` records on our clock (no I/O).

Streams (message → :class:`~fgslam.types.Measurement`):

* ``HIGHRES_IMU`` (SI), ``SCALED_IMU``/``2``/``3`` (mG, mrad/s) → ``IMU``, FRD → FLU; the specific force keeps its
  sign convention (+9.81 m/s^2 on FLU z at rest);
* ``ATTITUDE`` / ``ATTITUDE_QUATERNION`` → ``ATTITUDE`` (ZYX Euler of ``R_world_body``);
* ``DISTANCE_SENSOR`` (cm, downward-facing only) → ``ALTITUDE`` (m);
* ``OPTICAL_FLOW_RAD`` → ``NAVDATA``: body FLU velocities ``v = (flow - gyro) / dt * distance`` (flat ground,
  sensor axes = body FRD axes), stamped at the middle of the integration interval, ``vz_mps = 0`` (flow does
  not measure it), the latest attitude, ``altitude_m`` = the flow's distance (or the latest DISTANCE_SENSOR);
* ``LOCAL_POSITION_NED``: the autopilot's own estimate, kept as a reference (:meth:`reference_trajectory`, a live
  run's ``reference.tum``), never fused and not ground truth; as ``GROUND_TRUTH`` measurements only with
  ``reference_measurements=True`` (the .tlog reader's default);
* ``attitude_source="imu"``: the ATTITUDE stream (and the attitude of the flow's NAVDATA) comes from our own
  complementary filter over the raw IMU (:class:`ImuAttitude`: gyro integration, tilt pulled towards the
  accelerometer's gravity), its heading started once from the autopilot's first attitude; the autopilot's
  ATTITUDE is then not fused. A companion that sends its poses back into the autopilot's EKF must not also fuse
  that EKF's attitude as an independent measurement (circular fusion). ``"autopilot"``: ATTITUDE /
  ATTITUDE_QUATERNION as before;
* ``filter_systems=True``: only the autopilot's system id (``autopilot_system``, or the first autopilot
  heartbeat's) is listened to, other systems are counted in ``skipped["other_system"]``; ``drop_duplicates=True``:
  a message whose (system, component, sequence, id) came among the source's last 64 is a duplicate datagram;
* ``TIMESYNC`` maps the autopilot's time since boot to our clock (:class:`ClockMapper`); we also answer its
  requests, so an autopilot can map the ``time_usec`` of our ODOMETRY (sent on our clock) to its own.

Each sensor is fed by one message type, the first of its candidates that arrives (e.g. ATTITUDE_QUATERNION or
ATTITUDE); the others still update the driver's state (latest attitude, latest distance).

Bad bytes never crash the parser: :class:`MavlinkDecoder` counts each bad frame as a
:class:`~fgslam.errors.MavlinkFrameError` and each unusable message as a
:class:`~fgslam.errors.MavlinkMessageError` (or raises the first one with ``strict=True``).
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from fgslam.drivers.mavlink.clock import UNIX_EPOCH_THRESHOLD_US, ClockMapper
from fgslam.drivers.mavlink.frames import (
    MG_TO_MPS2,
    MRAD_TO_RAD,
    body_velocity_from_flow,
    distance_cm_to_m,
    euler_enu_flu_from_ned_frd,
    frd_to_flu,
    ned_to_enu,
    quat_enu_flu_from_ned_frd,
)
from fgslam.errors import MavlinkError, MavlinkFrameError, MavlinkMessageError
from fgslam.geometry import euler_from_rot, quat_wxyz_from_rot, rot_from_euler, rot_from_quat_wxyz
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


def _finite(msg: Any, *names: str) -> list[float]:
    values = [float(getattr(msg, n)) for n in names]
    for n, v in zip(names, values, strict=True):
        if not math.isfinite(v):
            raise MavlinkMessageError(f"{msg.get_type()}: non-finite {n} ({v})")
    return values


class ImuAttitude:
    """Roll/pitch/yaw of ``R_world_body`` from raw IMU samples (FLU): gyro integration with the tilt pulled
    towards the accelerometer's gravity direction over ``tau_s`` (only while the specific force is within
    ``accel_gate_mps2`` of 1 g: thrust accelerations are not gravity); yaw integrates the gyro alone."""

    def __init__(self, tau_s: float = 2.0, accel_gate_mps2: float = 1.5) -> None:
        self.tau_s = tau_s
        self.accel_gate_mps2 = accel_gate_mps2
        self.R: np.ndarray | None = None
        self._t_ns: int | None = None
        self._yaw0: float | None = None

    def set_heading(self, yaw_rad: float) -> None:
        """The heading to start from (the autopilot's, once): the world frame of its LOCAL_POSITION_NED."""
        if self._yaw0 is None:
            self._yaw0 = float(yaw_rad)
            if self.R is not None:  # started before: turn it to that heading
                self.R = rot_from_euler(0.0, 0.0, self._yaw0 - float(euler_from_rot(self.R)[2])) @ self.R

    def update(self, t_ns: int, gyro_radps: np.ndarray, accel_mps2: np.ndarray) -> np.ndarray:
        """Advance to ``t_ns`` with one sample; returns ``R_world_body``."""
        a = np.asarray(accel_mps2, dtype=float)
        norm = float(np.linalg.norm(a))
        if self.R is None:
            up = a / norm if norm > 0 else np.array([0.0, 0.0, 1.0])
            roll, pitch = math.atan2(up[1], up[2]), math.atan2(-up[0], math.hypot(up[1], up[2]))
            self.R = rot_from_euler(roll, pitch, self._yaw0 or 0.0)
            self._t_ns = t_ns
            return self.R
        assert self._t_ns is not None
        dt = min(max((t_ns - self._t_ns) / 1e9, 0.0), 0.1)
        self._t_ns = max(t_ns, self._t_ns)
        phi = np.asarray(gyro_radps, dtype=float) * dt
        if norm > 0 and abs(norm - 9.80665) < self.accel_gate_mps2:
            u = self.R.T @ np.array([0.0, 0.0, 1.0])  # predicted up, in the body frame
            phi = phi + (dt / self.tau_s) * np.cross(a / norm, u)  # rotates the predicted up towards the measured
        self.R = self.R @ _exp_so3(phi)
        U, _, Vt = np.linalg.svd(self.R)
        self.R = U @ Vt
        return self.R


def _exp_so3(phi: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(phi))
    K = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    if theta < 1e-9:
        return np.eye(3) + K
    return np.eye(3) + math.sin(theta) / theta * K + (1 - math.cos(theta)) / theta**2 * (K @ K)


ATTITUDE_SOURCES = ("autopilot", "imu")
# arrival times kept per message type: a second of the fastest stream asked for (HIGHRES_IMU at 200 Hz) and more
ARRIVALS_KEPT = 256
# attitude samples made from the IMU at most this often (the autopilot's ATTITUDE rate)
IMU_ATTITUDE_PERIOD_NS = 20_000_000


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
                 max_problems: int = 50, attitude_source: str = "autopilot", filter_systems: bool = False,
                 autopilot_system: int = 0, drop_duplicates: bool = False,
                 reference_measurements: bool = True) -> None:
        if attitude_source not in ATTITUDE_SOURCES:
            raise MavlinkError(f"attitude_source must be one of {', '.join(ATTITUDE_SOURCES)}, got "
                               f"{attitude_source!r}")
        self.strict = strict
        self.attitude_source = attitude_source
        self.filter_systems = filter_systems
        self.autopilot_system = int(autopilot_system)
        self.drop_duplicates = drop_duplicates
        self.reference_measurements = reference_measurements
        self.imu_attitude = ImuAttitude()
        self._last_imu_attitude_ns: int | None = None
        self._recent: dict[tuple[int, int], deque[tuple[int, int]]] = {}
        # arrival times (our clock) of the latest messages of each type from the autopilot: the driver checks the
        # rates it asked for against them
        self.arrivals: dict[str, deque[int]] = {}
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
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == self.own:
            self.skipped["own_message"] += 1
            return []
        if self.filter_systems and not self._from_autopilot(msg, kind):
            self.skipped["other_system"] += 1
            return []
        if self.drop_duplicates:
            key = (int(msg.get_seq()), int(msg.get_msgId()))
            recent = self._recent.setdefault(src, deque(maxlen=64))
            if key in recent:
                self.skipped["duplicate"] += 1
                return []
            recent.append(key)
        arrivals = self.arrivals.get(kind)
        if arrivals is None:
            arrivals = self.arrivals[kind] = deque(maxlen=ARRIVALS_KEPT)
        arrivals.append(now_ns)
        handler = self._handlers.get(kind)
        if handler is None:
            return []
        out = handler(msg, now_ns)
        for m in out:
            self.measurement_counts[m.sensor.value] += 1
        return out

    def _from_autopilot(self, msg: Any, kind: str) -> bool:
        """Whether ``msg`` comes from the autopilot's system (a heartbeat may make it the autopilot)."""
        sysid = msg.get_srcSystem()
        if self.autopilot_system:
            return bool(sysid == self.autopilot_system)
        if self.peer is None:
            return kind == "HEARTBEAT"  # until an autopilot's heartbeat names the system, nothing else counts
        return bool(sysid == self.peer[0])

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
        if self.peer is None and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID and msg.type != mavlink2.MAV_TYPE_GCS \
                and (not self.autopilot_system or msg.get_srcSystem() == self.autopilot_system):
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
        return [Measurement(t, Sensor.IMU, Imu(*w.tolist(), *a.tolist())), *self._imu_attitude(t, w, a)]

    def _imu_attitude(self, t: int, w: np.ndarray, a: np.ndarray) -> list[Measurement]:
        """With ``attitude_source="imu"``: our own attitude from this IMU sample (an ATTITUDE every 20 ms)."""
        if self.attitude_source != "imu":
            return []
        R = self.imu_attitude.update(t, w, a)
        self.R_world_body = R
        last = self._last_imu_attitude_ns
        if last is not None and t - last < IMU_ATTITUDE_PERIOD_NS:
            return []
        self._last_imu_attitude_ns = t
        self.stream_source.setdefault(Sensor.ATTITUDE, "imu")
        roll, pitch, yaw = (float(v) for v in euler_from_rot(R))
        return [Measurement(t, Sensor.ATTITUDE, Attitude(roll, pitch, yaw))]

    def _on_scaled_imu(self, msg: Any, now_ns: int) -> list[Measurement]:
        if not self._feeds(Sensor.IMU, msg.get_type()):
            return []
        t = self._t_boot_ms(msg.time_boot_ms, now_ns)
        acc = np.array([msg.xacc, msg.yacc, msg.zacc], dtype=float) * MG_TO_MPS2
        gyro = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=float) * MRAD_TO_RAD
        w, a = frd_to_flu(gyro), frd_to_flu(acc)
        return [Measurement(t, Sensor.IMU, Imu(*w.tolist(), *a.tolist())), *self._imu_attitude(t, w, a)]

    def _on_attitude(self, msg: Any, now_ns: int) -> list[Measurement]:
        roll, pitch, yaw = euler_enu_flu_from_ned_frd(*_finite(msg, "roll", "pitch", "yaw"))
        if self.attitude_source == "imu":
            self.imu_attitude.set_heading(yaw)  # once: our attitude's heading starts at the autopilot's
            self.skipped["autopilot_attitude_not_fused"] += 1
            return []
        self.R_world_body = rot_from_euler(roll, pitch, yaw)
        if not self._feeds(Sensor.ATTITUDE, msg.get_type()):
            return []
        t = self._t_boot_ms(msg.time_boot_ms, now_ns)
        return [Measurement(t, Sensor.ATTITUDE, Attitude(roll, pitch, yaw))]

    def _on_attitude_quaternion(self, msg: Any, now_ns: int) -> list[Measurement]:
        q = quat_enu_flu_from_ned_frd(_finite(msg, "q1", "q2", "q3", "q4"))
        R = rot_from_quat_wxyz(q)
        if self.attitude_source == "imu":
            self.imu_attitude.set_heading(float(euler_from_rot(R)[2]))
            self.skipped["autopilot_attitude_not_fused"] += 1
            return []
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
        if not self.reference_measurements:
            return []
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
