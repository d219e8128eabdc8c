"""``ArdroneDriver``: a Parrot AR.Drone 2.0 (or the ``fake-drone`` peer) as a :class:`~fgslam.drivers.base.Driver`.

Links (ports configurable; the drone uses 5554 navdata, 5555 video, 5556 AT at 192.168.1.1):

* navdata, UDP: the driver sends ``01 00 00 00`` to the navdata port; the drone answers in bootstrap mode; the
  driver then sends ``AT*CONFIG general:navdata_demo FALSE`` (and the full option mask) and ``AT*CTRL 5`` and
  the drone streams every option at 200 Hz. Datagrams are checksum-verified, stale/duplicate sequence numbers
  dropped; after ``navdata_timeout_s`` of silence the driver re-sends the trigger (reconnect), re-configures and
  maps the drone clock afresh (a rebooted drone's clock starts again); ``stream()`` goes on across the gap.
* AT, UDP: a sender thread sends queued commands, repeats the current PCMD and sends COMWDG every
  ``at_period_s`` (30 ms, the SDK's cadence). :meth:`move`, :meth:`flat_trim`, :meth:`set_camera` queue commands.
* Flight commands (:meth:`takeoff`, :meth:`land`, :meth:`emergency`): one lost datagram must not leave the drone
  flying, so AT*REF is re-sent every cycle until the navdata confirms it (take-off: ``ardrone_state`` FLY bit 0
  set; land: the control state LANDING/LANDED or the FLY bit clear; emergency: bit 31 set), else
  :class:`~fgslam.errors.DriverCommandError` after ``command_timeout_s`` (an unconfirmed land goes on being
  re-sent). Only a driver that commanded the take-off ever lands the drone by itself: on :meth:`close` (the end of
  a run, Ctrl-C, SIGTERM, a crash of the estimator) and when navdata is silent for ``link_lost_s`` while flying
  it lands it (``failsafe="land"``, waiting up to ``landed_timeout_s`` for the FLY bit to clear) or makes it hover
  (``failsafe="hover"``).
* video, TCP: PaVE frames, decoded with PyAV; reconnects on a dropped connection. At most ``frame_queue_size``
  decoded frames wait for the reader; when it is behind, the oldest is dropped (``stats.video_dropped_behind``);
  navdata is never dropped unless its own ``queue_size`` queue is full (``navdata_errors["QueueFull"]``).

Time: navdata times come from the time option (drone clock, unwrapped across its 2048 s wrap) mapped to the host
clock with a lower-envelope offset (minimum of receive time minus drone time, allowed to grow 100 ppm for clock
drift). PaVE timestamps (ms, same drone clock) are aligned with the latest navdata drone time and mapped with the
same offset, so frames land on the navdata clock. ``stream()`` merges all measurements in time order through a
``reorder_s`` buffer. See :mod:`.navdata` for units and frames.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import queue
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, fields
from typing import Any

from fgslam.drivers.ardrone.at import AT_PERIOD_S, VIDEO_CHANNEL_BOTTOM, VIDEO_CHANNEL_FRONT, AtEncoder
from fgslam.drivers.ardrone.navdata import (
    CTRL_LANDED,
    CTRL_LANDING,
    STATE_EMERGENCY,
    STATE_FLYING,
    SequenceFilter,
    decode_navdata,
    navdata_time_to_s,
    packet_measurements,
)
from fgslam.drivers.ardrone.pave import H264Decoder, PaveDeframer
from fgslam.errors import DriverCommandError, DriverError, NavdataError
from fgslam.types import CameraFrame, Measurement, Sensor, Trajectory

NAVDATA_TRIGGER = b"\x01\x00\x00\x00"
NAVDATA_FULL_MASK = (1 << 28) - 1
DRONE_WRAP_NS = 2048 * 1_000_000_000
CLOCK_DRIFT_ALLOWANCE = 1e-4
# the drone clock is taken to have jumped back when receive - drone time exceeds the envelope by this for
# CLOCK_JUMP_PACKETS packets in a row (one late datagram is a Wi-Fi delay, not a jump)
CLOCK_JUMP_S = 0.5
CLOCK_JUMP_PACKETS = 10
FAILSAFES = ("land", "hover")
# land REFs sent at least when a take-off timed out (0.3 ** 10: all lost once in 170 000 at 30 % loss)
WITHDRAW_SENDS = 10

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ArdroneConfig:
    """Connection settings; ports default to the drone's (navdata 5554, video 5555, AT 5556)."""

    # the drone's address: the AR.Drone's own Wi-Fi access point
    host: str = "192.168.1.1"
    # navdata UDP port: the drone's
    navdata_port: int = 5554
    # video (PaVE) TCP port: the drone's
    video_port: int = 5555
    # AT command UDP port: the drone's
    at_port: int = 5556
    # receive the video stream (false: navdata only)
    video: bool = True
    # the camera's pictures in color (BGR) instead of gray (the H.264 luma plane): the front-end uses gray, and
    # color doubles the log writer's PNG time (decision log)
    video_color: bool = False
    # the drone's reduced navdata_demo mode: off, the full navdata at 200 Hz
    navdata_demo: bool = False
    video_channel: str | None = None  # "front" / "bottom" / None (leave as is)
    # DriverError when no navdata has come this long after open (initial value)
    connect_timeout_s: float = 5.0
    # navdata silence after which the driver reconnects: 100 missed samples at 200 Hz
    navdata_timeout_s: float = 0.5
    # AT command cadence: the SDK's 30 ms
    at_period_s: float = AT_PERIOD_S
    # buffer that merges navdata and video into time order (initial value)
    reorder_s: float = 0.15
    # navdata measurements queued for the reader at most: 100 s at 200 Hz
    queue_size: int = 20000
    frame_queue_size: int = 4  # decoded frames waiting for the reader; the oldest is dropped beyond this
    # take-off / land / emergency: AT*REF re-sent every at_period_s until navdata confirms, at most this long
    command_timeout_s: float = 2.0
    # after a landing is acknowledged, how long close() waits for the FLY bit to clear
    landed_timeout_s: float = 10.0
    # what a driver that commanded the take-off does on close or a lost link: land, or hover in place
    failsafe: str = "land"
    # navdata silence while flying (after our take-off) that engages the failsafe
    link_lost_s: float = 1.5

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> ArdroneConfig:
        """Config from driver options; ``port_base`` sets navdata/video/AT to base, base+1, base+2."""
        kw = dict(kwargs)
        base = kw.pop("port_base", None)
        if base is not None:
            base = int(base)
            kw.setdefault("navdata_port", base)
            kw.setdefault("video_port", base + 1)
            kw.setdefault("at_port", base + 2)
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(kw) - set(known))
        if unknown:
            raise DriverError(f"ardrone driver: unknown options {unknown} (known: port_base, {', '.join(known)})")
        try:
            for k in ("navdata_port", "video_port", "at_port", "queue_size", "frame_queue_size"):
                if k in kw:
                    kw[k] = int(kw[k])
            for k in ("connect_timeout_s", "navdata_timeout_s", "at_period_s", "reorder_s", "command_timeout_s",
                      "landed_timeout_s", "link_lost_s"):
                if k in kw:
                    kw[k] = float(kw[k])
            for k in ("video", "navdata_demo", "video_color"):
                if k in kw and isinstance(kw[k], str):
                    kw[k] = kw[k].lower() in ("1", "true", "yes", "on")
        except ValueError as exc:
            raise DriverError(f"ardrone driver: bad option value ({exc})") from exc
        if kw.get("video_channel") not in (None, "front", "bottom"):
            raise DriverError(f"ardrone driver: video_channel must be front or bottom, got {kw['video_channel']!r}")
        if kw.get("failsafe", "land") not in FAILSAFES:
            raise DriverError(f"ardrone driver: failsafe must be land or hover, got {kw['failsafe']!r}")
        return cls(**kw)


@dataclass
class _ClockMap:
    """Drone clock (unwrapped ns) -> host ns, lower-envelope offset with a drift allowance."""

    offset_ns: int | None = None
    last_drone_ns: int | None = None
    last_raw_ns: int | None = None
    wraps: int = 0
    jumps: int = 0
    _above: int = 0  # packets in a row above the envelope by more than CLOCK_JUMP_S
    # (first drone ns after the last forward jump, the offset before it): a datagram sent before the jump that
    # arrives after it is mapped with the old offset, not put CLOCK_JUMP_S+ in the past and dropped as late
    _before_jump: tuple[int, int] | None = None

    def unwrap(self, raw_ns: int) -> int:
        if self.last_raw_ns is not None and raw_ns < self.last_raw_ns - DRONE_WRAP_NS // 2:
            self.wraps += 1
        self.last_raw_ns = raw_ns
        return self.wraps * DRONE_WRAP_NS + raw_ns

    def update(self, drone_ns: int, host_ns: int) -> int:
        cand = host_ns - drone_ns
        if self._before_jump is not None and drone_ns < self._before_jump[0]:
            return drone_ns + self._before_jump[1]  # sent before the forward jump, delayed past it
        if self.offset_ns is None or self.last_drone_ns is None:
            self.offset_ns = cand
        else:
            grown = self.offset_ns + int(max(0, drone_ns - self.last_drone_ns) * CLOCK_DRIFT_ALLOWANCE)
            if cand < grown - CLOCK_JUMP_S * 1e9:
                self.jumps += 1  # the drone clock jumped forward: the envelope follows it at once
                self._before_jump = (drone_ns, self.offset_ns)
            self._above = self._above + 1 if cand > grown + CLOCK_JUMP_S * 1e9 else 0
            if self._above >= CLOCK_JUMP_PACKETS:
                # it jumped back (not one late datagram): start the envelope again
                self.jumps += 1
                self._above = 0
                self._before_jump = None  # older drone times belong to the new segment now
                grown = cand
            self.offset_ns = min(grown, cand)
        # a reordered (older) datagram does not move the drift allowance's reference back
        self.last_drone_ns = drone_ns if self.last_drone_ns is None else max(self.last_drone_ns, drone_ns)
        return drone_ns + self.offset_ns

    def reset(self) -> None:
        self.offset_ns = None
        self.last_drone_ns = None
        self.last_raw_ns = None
        self.wraps = 0
        self._before_jump = None


@dataclass
class DriverStats:
    """Counters of one driver session."""

    navdata_datagrams: int = 0
    navdata_packets: int = 0
    navdata_dropped_sequence: int = 0  # duplicates and datagrams older than the sequence window
    navdata_late: int = 0  # accepted behind a newer datagram (reordered or delayed by the link)
    # measurements that came out of the merge buffer behind a newer one of their stream (later than reorder_s):
    # left out, never re-stamped
    late_dropped: int = 0
    navdata_errors: Counter[str] = field(default_factory=Counter)
    reconnects: int = 0
    at_commands: int = 0
    video_frames: int = 0
    video_pictures: int = 0
    video_undecodable: int = 0
    video_connects: int = 0
    video_dropped_behind: int = 0  # decoded frames dropped because the reader was behind (oldest first)
    last_drone_state: int = 0
    last_sequence: int = 0
    # measurements handed to the reader by stream(), per stream: what a recording of the run must hold
    accepted: Counter[str] = field(default_factory=Counter)
    clock_jumps: int = 0
    ref_sent: int = 0  # AT*REF datagrams sent (every repetition)
    # per flight command: how often asked, confirmed, timed out, and the slowest confirmation (s)
    commands: dict[str, dict[str, float]] = field(default_factory=dict)
    failsafe_events: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["navdata_errors"] = dict(self.navdata_errors)
        d["accepted"] = dict(self.accepted)
        d["commands"] = {k: dict(v) for k, v in self.commands.items()}
        d["failsafe_events"] = list(self.failsafe_events)
        return d


@dataclass
class _RefGoal:
    """A flight command in progress: the REF re-sent each AT cycle until ``confirmed(state_bits, ctrl)``."""

    name: str
    ref: Callable[[], bytes]
    confirmed: Callable[[int, int | None], bool]
    # REFs to send before navdata may confirm: a landing that withdraws a take-off must reach the drone (its
    # higher sequence number then makes the drone ignore a take-off REF still on its way)
    min_sends: int = 1
    t0: float = field(default_factory=time.monotonic)
    sent: int = 0
    first_sent: float | None = None  # only navdata received after the first REF went can confirm it
    done: threading.Event = field(default_factory=threading.Event)

    def confirmed_by(self, bits: int, ctrl: int | None, rx_mono: float) -> bool:
        return (self.sent >= self.min_sends and self.first_sent is not None and rx_mono > self.first_sent
                and self.confirmed(bits, ctrl))


class ArdroneDriver:
    """AR.Drone 2.0 driver: ``with ArdroneDriver(host="127.0.0.1") as d: for m in d.stream(): ...``.

    Yields NAVDATA (body FLU velocities, attitude, altitude estimate, battery %, control state), ATTITUDE,
    ALTITUDE (raw sonar range), IMU (phys measures) and CAMERA (BGR frames) measurements.
    """

    name = "ardrone"

    def __init__(self, config: ArdroneConfig | None = None, **kwargs: Any) -> None:
        self.config = config if config is not None else ArdroneConfig.from_kwargs(**kwargs)
        self.stats = DriverStats()
        self._host_mono0 = time.monotonic_ns()
        self._host_wall0 = time.time_ns()
        self._queue: queue.Queue[Measurement] = queue.Queue(self.config.queue_size)
        # frames apart: a reader that falls behind must not pile up decoded images (0.7 MB each) in memory
        self._frames: deque[Measurement] = deque()
        self._frames_lock = threading.Lock()
        self._stop = threading.Event()
        self._receivers_done = threading.Event()  # set by close() once the receive threads have ended
        self._first_navdata = threading.Event()
        self._configured = threading.Event()
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()
        self._at = AtEncoder()
        self._at_pending: list[bytes] = []
        self._pcmd: tuple[float, float, float, float] | None = None
        self._clock = _ClockMap()
        self._last_nav_raw_ns: int | None = None
        self._last_nav_drone_ns: int | None = None
        self._last_t: dict[Sensor, int] = {}
        self._nav_sock: socket.socket | None = None
        self._at_sock: socket.socket | None = None
        self._open = False
        self._goal: _RefGoal | None = None
        self._hover = False  # PCMD hover repeated every cycle (the hover failsafe)
        self._state_bits: int | None = None  # the newest navdata's ardrone_state
        self._ctrl: int | None = None  # the newest navdata's control state (demo option)
        self._last_rx_mono = time.monotonic()
        self.commanded_flight = False  # this driver took off: only then does it land the drone by itself
        self._failsafe_engaged = False

    # --- Driver protocol -------------------------------------------------------------------------------------
    def open(self) -> None:
        """Start the links and wait for the first navdata (``DriverError`` after ``connect_timeout_s``)."""
        if self._open:
            return
        cfg = self.config
        try:
            self._nav_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._nav_sock.settimeout(0.05)
            self._at_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._nav_sock.connect((cfg.host, cfg.navdata_port))
            self._at_sock.connect((cfg.host, cfg.at_port))
        except OSError as exc:
            self._close_sockets()
            raise DriverError(f"ardrone: cannot open UDP links to {cfg.host}: {exc}") from exc
        self._stop.clear()
        self._receivers_done.clear()
        self._open = True
        targets = [self._navdata_loop, self._at_loop] + ([self._video_loop] if cfg.video else [])
        self._threads = [threading.Thread(target=t, name=f"ardrone-{t.__name__}", daemon=True) for t in targets]
        for t in self._threads:
            t.start()
        if not self._first_navdata.wait(cfg.connect_timeout_s):
            self.close()
            raise DriverError(f"ardrone: no navdata from {cfg.host}:{cfg.navdata_port} within "
                              f"{cfg.connect_timeout_s:g} s (is the drone on and this host on its Wi-Fi?)")

    def close(self) -> None:
        """Land (or hover: ``failsafe``) a drone this driver took off, then stop the threads and close the sockets
        (idempotent)."""
        if self._open and not self._stop.is_set() and self.commanded_flight and self.flying():
            self._failsafe("close")
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        self._receivers_done.set()
        self._close_sockets()
        self._open = False

    def _close_sockets(self) -> None:
        for s in (self._nav_sock, self._at_sock):
            if s is not None:
                s.close()
        self._nav_sock = self._at_sock = None

    def __enter__(self) -> ArdroneDriver:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stream(self) -> Iterator[Measurement]:
        """Measurements in time order until :meth:`close` (a ``reorder_s`` buffer merges the links)."""
        if not self._open:
            self.open()
        heap: list[tuple[int, int, Measurement]] = []
        tie = itertools.count()
        delay_ns = int(self.config.reorder_s * 1e9)
        while True:
            stopped = self._stop.is_set()
            # a receive thread may be between counting a datagram and queueing it when the stop comes: the stream
            # ends only after those threads have, so every accepted packet is handed over
            done = self._receivers_done.is_set()
            try:
                m = self._queue.get(timeout=0.02)
                heapq.heappush(heap, (m.t_ns, next(tie), m))
                while True:
                    m = self._queue.get_nowait()
                    heapq.heappush(heap, (m.t_ns, next(tie), m))
            except queue.Empty:
                pass
            with self._frames_lock:
                frames = list(self._frames)
                self._frames.clear()
            for m in frames:
                heapq.heappush(heap, (m.t_ns, next(tie), m))
            horizon = self.host_ns() - delay_ns
            while heap and (stopped or heap[0][0] <= horizon):
                m = heapq.heappop(heap)[2]
                last = self._last_t.get(m.sensor)
                if last is not None and m.t_ns <= last:
                    if m.t_ns < last:
                        self.stats.late_dropped += 1  # behind its stream by more than reorder_s: not re-stamped
                        continue
                    m = m._replace(t_ns=last + 1)  # the same stamp twice: made distinct
                self._last_t[m.sensor] = m.t_ns
                self.stats.accepted[m.sensor.value] += 1
                yield m
            if done and not heap and self._queue.empty() and not self._frames:
                return

    def ground_truth(self) -> Trajectory | None:
        return None

    def send_pose(self, *args: object, **kwargs: object) -> None:
        """The AR.Drone takes no external pose; nothing is sent."""
        return None

    # --- commands --------------------------------------------------------------------------------------------
    def flying(self) -> bool:
        """Whether the newest navdata says the drone flies (FLY bit; True before any navdata: assume the worst)."""
        bits = self._state_bits
        return bits is None or bool(bits & STATE_FLYING)

    def _command(self, name: str, ref: Callable[[], bytes], confirmed: Callable[[int, int | None], bool],
                 wait: bool, timeout_s: float | None, keep_on_timeout: bool, min_sends: int = 1) -> None:
        """Re-send ``ref`` every AT cycle until ``confirmed``; with ``wait``, block until then or raise
        :class:`DriverCommandError` after ``timeout_s`` (``keep_on_timeout``: go on re-sending after that)."""
        goal = _RefGoal(name, ref, confirmed, min_sends=min_sends)
        rec = self.stats.commands.setdefault(name, {"asked": 0, "confirmed": 0, "timed_out": 0,
                                                    "max_confirm_s": 0.0})
        rec["asked"] += 1
        with self._lock:
            self._goal = goal
        if not wait:
            return
        limit = self.config.command_timeout_s if timeout_s is None else timeout_s
        if not goal.done.wait(limit):
            rec["timed_out"] += 1
            if not keep_on_timeout and self._goal is goal:
                # a REF already sent may still arrive: withdraw the take-off by landing (re-sent until confirmed)
                self.land(wait=False, min_sends=WITHDRAW_SENDS)
            bits = self._state_bits
            raise DriverCommandError(
                f"ardrone: {name} not confirmed by navdata within {limit:g} s ({goal.sent} AT*REF sent, "
                f"ardrone_state {'none received' if bits is None else hex(bits)})")

    def _confirmed(self, goal: _RefGoal) -> None:
        rec = self.stats.commands[goal.name]
        rec["confirmed"] += 1
        rec["max_confirm_s"] = max(rec["max_confirm_s"], time.monotonic() - goal.t0)
        goal.done.set()

    def takeoff(self, wait: bool = True, timeout_s: float | None = None) -> None:
        """Take off: AT*REF take-off re-sent until the FLY bit is set (``DriverCommandError`` after the timeout,
        and the take-off is withdrawn by a land command: a REF still on its way must not start a flight later)."""
        if self._state_bits is not None and self._state_bits & STATE_EMERGENCY:
            raise DriverCommandError("ardrone: cannot take off: the drone is in its emergency state")
        self.commanded_flight = True
        self._failsafe_engaged = False
        with self._lock:
            self._pcmd = None
            self._hover = False
        self._command("take-off", self._at.takeoff, lambda bits, ctrl: bool(bits & STATE_FLYING), wait, timeout_s,
                      keep_on_timeout=False)

    def land(self, wait: bool = True, timeout_s: float | None = None, min_sends: int = 1) -> None:
        """Land: AT*REF land re-sent until navdata shows the landing (control state LANDING/LANDED or the FLY bit
        clear); on a timeout it goes on being re-sent."""
        with self._lock:
            self._pcmd = None
            self._hover = False

        def landing(bits: int, ctrl: int | None) -> bool:
            return not bits & STATE_FLYING or ctrl in (CTRL_LANDING, CTRL_LANDED)

        self._command("land", self._at.land, landing, wait, timeout_s, keep_on_timeout=True, min_sends=min_sends)

    def wait_landed(self, timeout_s: float | None = None) -> bool:
        """Wait until the FLY bit clears (up to ``landed_timeout_s``); True once landed."""
        end = time.monotonic() + (self.config.landed_timeout_s if timeout_s is None else timeout_s)
        while time.monotonic() < end:
            bits = self._state_bits
            if bits is not None and not bits & STATE_FLYING:
                return True
            time.sleep(0.01)
        return False

    def emergency(self, wait: bool = True, timeout_s: float | None = None) -> None:
        """Cut the motors: AT*REF with the emergency bit re-sent until ``ardrone_state`` bit 31 is set; then REF
        without it (the drone toggles on the bit's rising edge)."""
        with self._lock:
            self._pcmd = None
            self._hover = False
        self._command("emergency", self._at.emergency, lambda bits, ctrl: bool(bits & STATE_EMERGENCY), wait,
                      timeout_s, keep_on_timeout=True)

    def flat_trim(self) -> None:
        with self._lock:
            self._at_pending.append(self._at.ftrim())

    def move(self, roll: float = 0.0, pitch: float = 0.0, gaz: float = 0.0, yaw: float = 0.0) -> None:
        """Progressive command repeated at the AT cadence until :meth:`hover` or :meth:`land`."""
        with self._lock:
            self._pcmd = (roll, pitch, gaz, yaw)

    def hover(self, repeat: bool = False) -> None:
        """Stop moving: PCMD hover once (``repeat``: every AT cycle, the hover failsafe)."""
        with self._lock:
            self._pcmd = None
            self._hover = repeat
            self._at_pending.append(self._at.pcmd(hover=True))

    def _failsafe(self, reason: str) -> None:
        """Land (waiting for the FLY bit to clear) or hover, as ``failsafe`` says; never raises."""
        what = self.config.failsafe
        self.stats.failsafe_events.append(f"{reason}: {what}")
        log.warning("ardrone: %s: %s", reason, "landing" if what == "land" else "hovering")
        try:
            if what == "hover":
                self.hover(repeat=True)
                time.sleep(3 * self.config.at_period_s)
                return
            self.land(wait=True)
            if not self.wait_landed():
                log.error("ardrone: the FLY bit did not clear within %g s of the landing",
                          self.config.landed_timeout_s)
        except DriverCommandError as exc:
            log.error("%s", exc)

    def set_camera(self, channel: str) -> None:
        """Stream the ``front`` or ``bottom`` camera (``AT*CONFIG video:video_channel``)."""
        if channel not in ("front", "bottom"):
            raise DriverError(f"camera must be front or bottom, got {channel!r}")
        value = VIDEO_CHANNEL_FRONT if channel == "front" else VIDEO_CHANNEL_BOTTOM
        with self._lock:
            self._at_pending.append(self._at.config("video:video_channel", str(value)))

    # --- time ------------------------------------------------------------------------------------------------
    def host_ns(self) -> int:
        """Host clock: wall time at start advanced by the monotonic clock."""
        return self._host_wall0 + time.monotonic_ns() - self._host_mono0

    def _emit(self, m: Measurement) -> None:
        if m.sensor is Sensor.CAMERA:
            with self._frames_lock:
                if len(self._frames) >= self.config.frame_queue_size:
                    self._frames.popleft()
                    self.stats.video_dropped_behind += 1
                self._frames.append(m)
            return
        try:
            # never blocks: this thread also confirms the flight commands (a stalled reader must not delay a land)
            self._queue.put_nowait(m)
        except queue.Full:
            self.stats.navdata_errors["QueueFull"] += 1

    # --- threads ---------------------------------------------------------------------------------------------
    def _configure_commands(self) -> list[bytes]:
        with self._lock:
            cmds = [self._at.config("general:navdata_demo", "TRUE" if self.config.navdata_demo else "FALSE")]
            if not self.config.navdata_demo:
                cmds.append(self._at.config("general:navdata_options", str(NAVDATA_FULL_MASK)))
            if self.config.video_channel is not None:
                ch = VIDEO_CHANNEL_FRONT if self.config.video_channel == "front" else VIDEO_CHANNEL_BOTTOM
                cmds.append(self._at.config("video:video_channel", str(ch)))
            cmds.append(self._at.ctrl())
        return cmds

    def _navdata_loop(self) -> None:
        sock = self._nav_sock
        assert sock is not None
        seq = SequenceFilter()
        last_rx = last_trigger = -1e9
        connected = False
        while not self._stop.is_set():
            now = time.monotonic()
            silent_s = now - self._last_rx_mono
            if self.commanded_flight and not self._failsafe_engaged and silent_s > self.config.link_lost_s \
                    and self.flying():
                # no navdata while flying: land (or hover) blind; the REF is re-sent until navdata confirms it
                self._failsafe_engaged = True
                reason = f"navdata lost for {self.config.link_lost_s:g} s while flying"
                self.stats.failsafe_events.append(f"{reason}: {self.config.failsafe}")
                log.warning("ardrone: %s: %s", reason, self.config.failsafe)
                if self.config.failsafe == "land":
                    self.land(wait=False)
                else:
                    self.hover(repeat=True)
            if now - last_rx > self.config.navdata_timeout_s and now - last_trigger > self.config.navdata_timeout_s:
                if connected:
                    # silent: re-send the trigger and re-configure when it answers; the drone may have rebooted
                    # (its clock restarted), so the clock map starts again from the first datagram
                    self.stats.reconnects += 1
                    connected = False
                    seq.reset()
                    self._configured.clear()
                    self._clock.reset()
                    self._last_nav_raw_ns = self._last_nav_drone_ns = None
                try:
                    sock.send(NAVDATA_TRIGGER)
                except OSError:
                    pass
                last_trigger = now
            try:
                data = sock.recv(8192)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.wait(0.05):
                    return
                continue
            host = self.host_ns()
            last_rx = time.monotonic()
            connected = True
            self.stats.navdata_datagrams += 1
            try:
                pkt = decode_navdata(data)
            except NavdataError as exc:
                self.stats.navdata_errors[type(exc).__name__] += 1
                continue
            if not seq.accept(pkt.sequence):
                self.stats.navdata_dropped_sequence += 1
                continue
            self.stats.navdata_packets += 1
            self._last_rx_mono = last_rx
            newest = seq.newest_accepted
            if not newest:
                # reordered or delayed: its measurements go on (stamped by the drone clock, put in time order by
                # stream()); the drone's state and the command confirmations come from the newest datagram only
                self.stats.navdata_late += 1
                self._late_navdata(pkt, host)
                continue
            self.stats.last_drone_state = pkt.drone_state
            self.stats.last_sequence = pkt.sequence
            demo = pkt.options.get("demo")
            with self._lock:
                self._state_bits = pkt.drone_state
                if demo is not None:
                    self._ctrl = int(demo["ctrl_state"]) & 0xFFFF
                goal = self._goal
                if goal is not None and not goal.done.is_set() and goal.confirmed_by(pkt.drone_state, self._ctrl,
                                                                                      last_rx):
                    self._confirmed(goal)
            if not self._configured.is_set():
                self._configured.set()
                cmds = self._configure_commands()
                with self._lock:
                    self._at_pending.extend(cmds)
            t_ns = host
            time_opt = pkt.options.get("time")
            if time_opt is not None:
                raw_s = navdata_time_to_s(int(time_opt["time"]))
                raw_ns = int(round(raw_s * 1e9))
                drone_ns = self._clock.unwrap(raw_ns)
                t_ns = self._clock.update(drone_ns, host)
                self.stats.clock_jumps = self._clock.jumps
                self._last_nav_raw_ns, self._last_nav_drone_ns = raw_ns, drone_ns
            for m in packet_measurements(pkt, t_ns):
                self._emit(m)
            self._first_navdata.set()

    def _late_navdata(self, pkt: Any, host: int) -> None:
        """The measurements of a datagram that came after a newer one, at its own drone time."""
        time_opt = pkt.options.get("time")
        t_ns = host
        if time_opt is not None:
            raw_ns = int(round(navdata_time_to_s(int(time_opt["time"])) * 1e9))
            t_ns = self._clock.update(self._clock.unwrap(raw_ns), host)
        for m in packet_measurements(pkt, t_ns):
            self._emit(m)

    def _at_loop(self) -> None:
        sock = self._at_sock
        assert sock is not None
        period = self.config.at_period_s
        while not self._stop.wait(period):
            with self._lock:
                cmds = self._at_pending
                self._at_pending = []
                goal = self._goal
                if goal is not None:
                    if not goal.done.is_set():
                        cmds.append(goal.ref())  # re-sent every cycle until navdata confirms it
                        goal.sent += 1
                        if goal.first_sent is None:
                            goal.first_sent = time.monotonic()
                        self.stats.ref_sent += 1
                    elif goal.name == "emergency":
                        cmds.append(self._at.land())  # the emergency bit back to 0: the next rising edge toggles
                        self.stats.ref_sent += 1
                        self._goal = None
                    else:
                        self._goal = None
                if self._pcmd is not None:
                    cmds.append(self._at.pcmd(*self._pcmd))
                elif self._hover:
                    cmds.append(self._at.pcmd(hover=True))
                cmds.append(self._at.comwdg())
            datagram = b""
            for c in cmds:
                if len(datagram) + len(c) > 1024:
                    self._send_at(sock, datagram)
                    datagram = b""
                datagram += c
            self._send_at(sock, datagram)
            self.stats.at_commands += len(cmds)

    @staticmethod
    def _send_at(sock: socket.socket, datagram: bytes) -> None:
        if datagram:
            try:
                sock.send(datagram)
            except OSError:
                pass

    def _frame_time_ns(self, timestamp_ms: int, host: int) -> int:
        """PaVE drone-clock ms -> host ns, through the navdata clock (host receive time before any navdata)."""
        if self._last_nav_raw_ns is None or self._last_nav_drone_ns is None or self._clock.offset_ns is None:
            return host
        raw_ns = (timestamp_ms * 1_000_000) % DRONE_WRAP_NS
        diff = (raw_ns - self._last_nav_raw_ns + DRONE_WRAP_NS // 2) % DRONE_WRAP_NS - DRONE_WRAP_NS // 2
        return self._last_nav_drone_ns + diff + self._clock.offset_ns

    def _video_loop(self) -> None:
        cfg = self.config
        while not self._stop.is_set():
            try:
                conn = socket.create_connection((cfg.host, cfg.video_port), timeout=1.0)
            except OSError:
                if self._stop.wait(0.2):
                    return
                continue
            self.stats.video_connects += 1
            conn.settimeout(0.1)
            deframer = PaveDeframer()
            decoder = H264Decoder(color=cfg.video_color)
            try:
                while not self._stop.is_set():
                    try:
                        chunk = conn.recv(65536)
                    except TimeoutError:
                        continue
                    if not chunk:
                        break
                    host = self.host_ns()
                    for frame in deframer.feed(chunk):
                        self.stats.video_frames += 1
                        pics = decoder.decode(frame.payload)
                        if not pics:
                            self.stats.video_undecodable += 1
                        for pic in pics:
                            self.stats.video_pictures += 1
                            t_ns = self._frame_time_ns(frame.timestamp_ms, host)
                            self._emit(Measurement(t_ns, Sensor.CAMERA, CameraFrame(pic, "cam0")))
            except OSError:
                pass
            finally:
                conn.close()


__all__ = ["ArdroneConfig", "ArdroneDriver", "DriverStats"]
