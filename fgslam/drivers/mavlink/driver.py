"""The live MAVLink link to an autopilot: :class:`MavlinkDriver` (a :class:`~fgslam.drivers.base.Driver`)."""

from __future__ import annotations

import heapq
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from types import MappingProxyType
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from fgslam.drivers.mavlink.decoder import MavlinkDecoder
from fgslam.drivers.mavlink.frames import _local_frame, odometry_fields
from fgslam.errors import MavlinkConnectionError, MavlinkError
from fgslam.geometry import euler_from_rot, rot_from_quat_wxyz
from fgslam.types import (
    Measurement,
    Trajectory,
)

POSE_MESSAGES = ("odometry", "vision_position_estimate")
# SET_MESSAGE_INTERVAL: re-sent for each stream not yet seen at its rate, first after 0.1 s (a request that got
# through shows within a round trip and one period of an autopilot's 10 Hz default telemetry rate), the wait doubling
# to 1 s (a slow serial link is not flooded), for at most INTERVAL_GIVE_UP_S
INTERVAL_RETRY_FIRST_S = 0.1
INTERVAL_RETRY_MAX_S = 1.0
INTERVAL_GIVE_UP_S = 10.0
# a stream turned off (rate 0) cannot be confirmed by its rate: asked this many rounds (5 % loss: all lost once in
# 3 million)
INTERVAL_OFF_ROUNDS = 5
# a stream counts as at its rate when the last INTERVAL_CHECK_S held at least this share of the samples asked for
# (5 % loss keeps 95 %; an autopilot's default rate is a fifth to a half of what fgslam asks)
INTERVAL_CHECK_S = 0.5
INTERVAL_RATE_SHARE = 0.75

DEFAULT_RATES_HZ: Mapping[str, float] = MappingProxyType({
    "HIGHRES_IMU": 200.0,
    "ATTITUDE": 50.0,
    "ATTITUDE_QUATERNION": 50.0,
    "DISTANCE_SENSOR": 25.0,
    "OPTICAL_FLOW_RAD": 50.0,
    "LOCAL_POSITION_NED": 50.0,
})
"""Message rates the driver asks for with ``MAV_CMD_SET_MESSAGE_INTERVAL``."""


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


class MavlinkDriver:
    """A live MAVLink link to an autopilot (a :class:`~fgslam.drivers.base.Driver`).

    ``connection`` is any pymavlink connection string: ``udpin:0.0.0.0:14550`` (listen; the autopilot sends
    to us), ``udpout:192.168.1.1:14550``, ``tcp:127.0.0.1:5760``, ``tcpin:...`` or a serial device
    (``/dev/ttyACM0`` with ``baud``). ``open()`` waits up to ``heartbeat_timeout_s`` for the autopilot's HEARTBEAT
    (sending ours at 1 Hz), then asks for ``rates_hz`` (message name → Hz) with MAV_CMD_SET_MESSAGE_INTERVAL,
    re-sent for each stream until it arrives at the rate asked (one lost request must not leave a stream at its
    default rate; a COMMAND_ACK does not say which message it answers). ``stream()`` yields
    measurements in time order on our clock
    (``clock_ns``, default ``time.monotonic_ns``), held back ``reorder_window_s`` to sort them, and ends after
    ``duration_s`` or when nothing arrived for ``idle_timeout_s`` (:attr:`end_reason` says which), or on close.
    Heartbeats, TIMESYNC requests and answers are sent from within ``stream()``; ``send_pose`` may be called
    from any thread.

    No circular fusion: since the poses go back into the autopilot's EKF, the attitude fused comes from the raw
    IMU (``attitude_source="imu"``, see :mod:`.decoder`; ``"autopilot"`` fuses its ATTITUDE, for a link that sends
    nothing back), and LOCAL_POSITION_NED is a reference (:meth:`reference`, written as ``reference.tum``), not
    ground truth. Only the autopilot's system is listened to (``autopilot_system``, default the first autopilot
    heartbeat's; ``accept_other_systems=True`` listens to all), duplicate datagrams are dropped.
    """

    name = "mavlink"
    # the pipeline's pose sink sends the smoother's covariance with each pose
    takes_covariance = True

    def __init__(self, connection: str = "udpin:0.0.0.0:14550", *, baud: int = 115200, source_system: int = 1,
                 source_component: int = mavlink2.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY,
                 rates_hz: Mapping[str, float] | None = None, pose_message: str = "odometry",
                 frame: str = "local_frd", heartbeat_timeout_s: float = 10.0, idle_timeout_s: float | None = 5.0,
                 duration_s: float | None = None, reorder_window_s: float = 0.02, timesync_period_s: float = 1.0,
                 clock_ns: Callable[[], int] = time.monotonic_ns, attitude_source: str = "imu",
                 autopilot_system: int = 0, accept_other_systems: bool = False,
                 reference_measurements: bool = False) -> None:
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
        self.decoder = MavlinkDecoder(own_system=source_system, own_component=source_component,
                                      attitude_source=attitude_source, filter_systems=not accept_other_systems,
                                      autopilot_system=autopilot_system, drop_duplicates=True,
                                      reference_measurements=reference_measurements)
        self.accepted: Counter[str] = Counter()  # measurements handed to the reader, per stream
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
        self._interval_reset()
        self.interval_requests_sent = 0
        self.interval_unconfirmed: list[str] = []  # streams never seen at their rate (given up)

    def _interval_reset(self) -> None:
        self._interval_pending = {n: r for n, r in self.rates_hz.items() if r > 0}
        self._interval_off = [n for n, r in self.rates_hz.items() if r <= 0]  # asked once per retry round
        self._interval_first_ns: int | None = None
        self._next_interval_ns = 0
        self._interval_wait_s = INTERVAL_RETRY_FIRST_S
        self._interval_rounds = 0

    def _interval_confirmed(self, name: str, rate_hz: float, now_ns: int) -> bool:
        """Whether ``name`` arrived at ``rate_hz`` over the last INTERVAL_CHECK_S, all of it after the first request."""
        first = self._interval_first_ns
        if first is None or now_ns - first < INTERVAL_CHECK_S * 1e9:
            return False
        since = now_ns - int(INTERVAL_CHECK_S * 1e9)
        arrivals = self.decoder.arrivals.get(name, ())
        n = sum(1 for t in arrivals if t > since)
        return n >= INTERVAL_RATE_SHARE * rate_hz * INTERVAL_CHECK_S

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
        self._interval_reset()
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
        if now_ns < self._next_interval_ns:
            return
        for name in [n for n, r in self._interval_pending.items() if self._interval_confirmed(n, r, now_ns)]:
            del self._interval_pending[name]
        if self._interval_first_ns is not None and now_ns - self._interval_first_ns > INTERVAL_GIVE_UP_S * 1e9:
            if self._interval_pending:
                self.interval_unconfirmed = sorted(self._interval_pending)
            self._interval_pending.clear()
            self._interval_off.clear()
        if self._interval_pending or self._interval_off:
            # SET_MESSAGE_INTERVAL is idempotent: re-sent until the stream is seen at its rate (a lost request or a
            # lost ack must not leave a stream at the autopilot's default rate)
            for name in [*self._interval_pending, *self._interval_off]:
                rate = self.rates_hz[name]
                interval_us = 1e6 / rate if rate > 0 else -1.0
                self._send("command_long_send", peer[0], peer[1], mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                           float(getattr(mavlink2, f"MAVLINK_MSG_ID_{name}")), float(interval_us), 0, 0, 0, 0, 0)
                self.interval_requests_sent += 1
            if self._interval_first_ns is None:
                self._interval_first_ns = now_ns
            self._next_interval_ns = now_ns + int(self._interval_wait_s * 1e9)
            self._interval_wait_s = min(2 * self._interval_wait_s, INTERVAL_RETRY_MAX_S)
            self._interval_rounds += 1
            if self._interval_rounds >= INTERVAL_OFF_ROUNDS:
                self._interval_off.clear()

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
            yield from self._accepted(self._buffer.pop_ready(self.clock_ns() - self.reorder_window_ns))
        if not self.end_reason:
            self.end_reason = "closed"
        yield from self._accepted(self._buffer.pop_ready(None))

    def _accepted(self, ms: list[Measurement]) -> list[Measurement]:
        for m in ms:
            self.accepted[m.sensor.value] += 1
        return ms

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
        """None: the autopilot's estimate is no ground truth (see :meth:`reference`)."""
        return None

    def reference(self) -> Trajectory | None:
        """The autopilot's LOCAL_POSITION_NED poses received so far (its own estimate: a reference)."""
        return self.decoder.reference_trajectory()

    def stats(self) -> dict[str, Any]:
        """Decoder counts plus link figures."""
        s = self.decoder.stats()
        s.update({"interval_requests_sent": self.interval_requests_sent,
                  "interval_unconfirmed": list(self.interval_unconfirmed) + sorted(self._interval_pending),
                  "poses_sent": self.poses_sent, "late_reordered": self._buffer.late, "end_reason": self.end_reason,
                  "accepted": dict(self.accepted), "reset_counter": self.reset_counter,
                  "clock_resets": self.decoder.clock_boot.resets + self.decoder.clock_unix.resets,
                  "peer": list(self.decoder.peer) if self.decoder.peer else None})
        return s
