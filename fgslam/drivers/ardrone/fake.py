"""``fake-drone``: a loopback AR.Drone 2.0 that serves a simulated scenario (or a log) on the drone's ports.

It speaks the real protocol: navdata datagrams built by :func:`~.navdata.encode_navdata` with the layout of the
real firmware 2.4.8 packet (28 options + checksum; demo-only at 15 Hz until the client sends
``general:navdata_demo FALSE``, then 200 Hz), PaVE-framed H.264 (PyAV libx264) on TCP, and AT commands parsed
from UDP. It obeys REF (take-off, land, emergency toggle), CONFIG ``general:navdata_demo`` and
``video:video_channel`` (0 front, 1 bottom), CTRL (acknowledge), COMWDG, and records every AT command it
received and a summary of everything it served (:meth:`FakeDrone.report`).

As the drone, it ignores an AT command whose sequence number is not above the last one it obeyed (except 1, which
restarts the count), and the emergency bit of REF toggles the emergency state on its rising edge only (a client
re-sends REF every 30 ms). ``FakeDroneConfig.faults`` (:class:`~fgslam.drivers.faults.FaultConfig`) injects loss,
reordering, duplicates, delay and jitter into the navdata datagrams and into the AT datagrams it receives (the
video, on TCP, only gets the delay and jitter: TCP neither loses nor reorders), and one jump of the drone clock
(navdata time option and PaVE timestamps); :meth:`FakeDrone.summary` says what was injected and the state the
drone ended in.

The flight plays from the start when the fake starts (``airborne=True``) or after a take-off; landing or an
emergency pauses it (the drone sits landed with zero velocity and altitude). Navdata and PaVE timestamps share one
drone clock (seconds since the fake's "boot").
"""

from __future__ import annotations

import dataclasses
import math
import random
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fgslam.drivers.ardrone.at import REF_EMERGENCY, REF_TAKEOFF, AtCommand, parse_at
from fgslam.drivers.ardrone.navdata import (
    CTRL_FLYING,
    CTRL_LANDED,
    CTRL_LANDING,
    CTRL_TAKEOFF,
    OPTION_LAYOUTS,
    STATE_CAMERA_READY,
    STATE_COM_WATCHDOG,
    STATE_COMMAND_ACK,
    STATE_EMERGENCY,
    STATE_FLYING,
    STATE_NAVDATA_BOOTSTRAP,
    STATE_NAVDATA_DEMO,
    STATE_THREADS_ON,
    STATE_VIDEO_ENABLED,
    encode_navdata,
    flu_to_demo,
    flu_to_phys,
    s_to_navdata_time,
)
from fgslam.drivers.ardrone.pave import FRAME_IDR, FRAME_P, H264Encoder, encode_pave
from fgslam.drivers.faults import ClockJump, FaultConfig, FaultyLink, fault_report
from fgslam.errors import DriverError
from fgslam.types import Imu, Navdata

DEMO_RATE_HZ = 15.0
TRANSITION_S = 1.0
COM_WATCHDOG_S = 2.0
CLIENT_TIMEOUT_S = 5.0
BOOT_OFFSET_S = 42.0


@dataclass
class FlightData:
    """What the fake flies: navdata/sonar/IMU samples on their own clocks and a frame source per camera.

    ``navdata`` rows are FLU/SI :class:`~fgslam.types.Navdata` fields (vx, vy, vz, roll, pitch, yaw, altitude,
    battery, state); ``render(t_s, channel)`` returns the image of camera ``front``/``bottom`` at flight time
    ``t_s`` (or None when there is no picture for that camera).
    """

    duration_s: float
    navdata_t_s: np.ndarray
    navdata: np.ndarray
    sonar_t_s: np.ndarray
    sonar_m: np.ndarray
    imu_t_s: np.ndarray | None
    imu: np.ndarray | None
    render: Any
    camera_rate_hz: float = 30.0
    width: int = 640
    height: int = 360
    channel: str = "bottom"
    name: str = ""

    @staticmethod
    def _at(t_arr: np.ndarray, t_s: float) -> int:
        return int(max(0, min(len(t_arr) - 1, np.searchsorted(t_arr, t_s, side="right") - 1)))

    def navdata_at(self, t_s: float) -> Navdata:
        row = self.navdata[self._at(self.navdata_t_s, t_s)]
        return Navdata(*(float(v) for v in row[:8]), state=int(row[8]))

    def sonar_at(self, t_s: float) -> float:
        return float(self.sonar_m[self._at(self.sonar_t_s, t_s)])

    def imu_at(self, t_s: float) -> Imu | None:
        if self.imu_t_s is None or self.imu is None:
            return None
        return Imu(*(float(v) for v in self.imu[self._at(self.imu_t_s, t_s)]))


def flight_from_scenario(name: Any, seed: int = 0) -> FlightData:
    """A simulated flight of scenario ``name`` (navdata, sonar, IMU; bottom and front cameras rendered on demand).

    ``name`` may also be a :class:`~fgslam.sim.scenarios.Scenario` (e.g. from
    :func:`~fgslam.sim.scenarios.scenario_from_trajectory_file`, for a flight of any length).
    """
    from fgslam.config import SimConfig, merge
    from fgslam.sim.render import Renderer
    from fgslam.sim.scenarios import get_scenario
    from fgslam.sim.sensors import simulate_sensors
    from fgslam.sim.simulate import camera_for, resolve_sim_config, world_extent
    from fgslam.sim.world import World

    sc = get_scenario(name) if isinstance(name, str) else name
    cfg = merge(resolve_sim_config(sc, SimConfig(), None, None), {"sensors": {"imu_enabled": True}}, "sim")
    seq = np.random.SeedSequence(seed)
    rng_traj, rng_sensors = (np.random.default_rng(s) for s in seq.spawn(2))
    world_seed = int(seq.generate_state(1)[0])
    traj = sc.trajectory(rng_traj)
    model = cfg.camera.model
    camera, T_body_cam = camera_for(model, cfg.camera.distortion, cfg.camera.rate_hz)
    world = World(sc.world, seed=world_seed, extent_m=world_extent(traj, camera, model))
    streams = simulate_sensors(traj, world.height_at, cfg.sensors, rng_sensors)
    renderers: dict[str, Any] = {model: Renderer(world, camera, T_body_cam, cfg.render, seed=world_seed)}
    lock = threading.Lock()

    def render(t_s: float, channel: str) -> np.ndarray | None:
        with lock:
            if channel not in renderers:
                cam, T = camera_for(channel, cfg.camera.distortion, cfg.camera.rate_hz)
                renderers[channel] = Renderer(world, cam, T, cfg.render, seed=world_seed)
            r = renderers[channel]
        return r.render(traj.pose(t_s), t_s)

    assert streams.imu_t_ns is not None
    return FlightData(duration_s=float(traj.duration_s), navdata_t_s=streams.navdata_t_ns / 1e9,
                      navdata=streams.navdata, sonar_t_s=streams.altitude_t_ns / 1e9, sonar_m=streams.altitude_m,
                      imu_t_s=streams.imu_t_ns / 1e9, imu=streams.imu, render=render,
                      camera_rate_hz=cfg.camera.rate_hz, width=camera.width, height=camera.height, channel=model,
                      name=sc.name)


def flight_from_log(path: str | Path) -> FlightData:
    """A flight replayed from an fgslam log (its camera is served on whichever channel is selected)."""
    import cv2

    from fgslam.io.logformat import LogReader
    from fgslam.types import Sensor

    reader = LogReader(path, load_images=False)
    if Sensor.NAVDATA not in reader.streams:
        raise DriverError(f"{path}: the log has no navdata stream to serve")
    nav_t = reader.times(Sensor.NAVDATA)
    t0 = int(nav_t[0])
    nav = np.asarray(reader.values(Sensor.NAVDATA), dtype=float)
    if nav.shape[1] < 9:
        pad = np.zeros((len(nav), 9 - nav.shape[1]))
        pad[:, 0] = 100.0
        pad[:, -1] = CTRL_FLYING
        nav = np.hstack([nav, pad[:, : 9 - nav.shape[1]]])
    if Sensor.ALTITUDE in reader.streams:
        son_t, son = (reader.times(Sensor.ALTITUDE) - t0) / 1e9, np.asarray(reader.values(Sensor.ALTITUDE))[:, 0]
    else:
        son_t, son = (nav_t - t0) / 1e9, nav[:, 6]
    imu_t = imu = None
    if Sensor.IMU in reader.streams:
        imu_t, imu = (reader.times(Sensor.IMU) - t0) / 1e9, np.asarray(reader.values(Sensor.IMU))
    files = reader.image_files() if Sensor.CAMERA in reader.streams else []
    cam_t = (reader.times(Sensor.CAMERA) - t0) / 1e9 if files else np.zeros(0)
    cam = reader.meta.camera
    width, height = (cam.width, cam.height) if cam is not None else (640, 360)
    rate = cam.rate_hz if cam is not None else 30.0

    def render(t_s: float, channel: str) -> np.ndarray | None:
        if not files:
            return None
        i = int(max(0, min(len(files) - 1, np.searchsorted(cam_t, t_s, side="right") - 1)))
        return cv2.imread(str(files[i]), cv2.IMREAD_UNCHANGED)

    duration = float((int(nav_t[-1]) - t0) / 1e9)
    return FlightData(duration_s=duration, navdata_t_s=(nav_t - t0) / 1e9, navdata=nav, sonar_t_s=son_t,
                      sonar_m=son, imu_t_s=imu_t, imu=imu, render=render, camera_rate_hz=rate, width=width,
                      height=height, name=str(path))


@dataclass(frozen=True)
class FakeDroneConfig:
    """Where and how the fake serves. Ports default to the drone's; tests use ``port_base`` on 127.0.0.1."""

    # serve on loopback (tests and local runs)
    host: str = "127.0.0.1"
    # navdata UDP port: the drone's
    navdata_port: int = 5554
    # video (PaVE) TCP port: the drone's
    video_port: int = 5555
    # AT command UDP port: the drone's
    at_port: int = 5556
    # navdata rate served: the drone's full navdata rate
    navdata_rate_hz: float = 200.0
    video_rate_hz: float | None = None  # None: the flight's camera rate
    # PaVE header size (bytes): 64, as most AR.Drone 2.0 firmwares (some 68)
    pave_header_size: int = 64
    # the flight plays from the start (false: after a take-off command)
    airborne: bool = True
    # serve this long, then stop (None: until stopped)
    duration_s: float | None = None
    start_s: float = 0.0  # flight time to start at (a drone restarted mid-flight resumes where it was)
    # how long a take-off or a landing takes (the control state TAKEOFF / LANDING meanwhile)
    transition_s: float = TRANSITION_S
    # link faults injected into navdata, the AT commands received, and the video (delay/jitter only)
    faults: FaultConfig = field(default_factory=FaultConfig)

    @classmethod
    def with_port_base(cls, port_base: int, **kwargs: Any) -> FakeDroneConfig:
        return cls(navdata_port=port_base, video_port=port_base + 1, at_port=port_base + 2, **kwargs)


@dataclass
class _DroneState:
    ctrl: int = CTRL_FLYING
    flight_t_s: float = 0.0
    transition_end: float = 0.0
    emergency: bool = False
    demo_mode: bool = True
    bootstrap: bool = True
    command_ack: bool = False
    channel: str = "bottom"
    last_at_mono: float = 0.0
    client: tuple[str, int] | None = None
    last_client_mono: float = 0.0
    sequence: int = 0
    at_sequence: int = 0  # the last AT sequence number obeyed
    ref_emergency_bit: bool = False  # the emergency bit of the last REF obeyed (the toggle is edge-triggered)
    commands_ignored: int = 0  # stale or repeated sequence numbers


@dataclass
class _Served:
    navdata: list[list[float]] = field(default_factory=list)
    frames: list[dict[str, Any]] = field(default_factory=list)
    demo_packets: int = 0


class FakeDrone:
    """The loopback peer: ``with FakeDrone(flight, config) as fake: ...; fake.report()``."""

    def __init__(self, flight: FlightData, config: FakeDroneConfig | None = None) -> None:
        self.flight = flight
        self.config = config or FakeDroneConfig()
        self.state = _DroneState(ctrl=CTRL_FLYING if self.config.airborne else CTRL_LANDED, channel=flight.channel,
                                 flight_t_s=min(max(self.config.start_s, 0.0), flight.duration_s))
        self.received: list[dict[str, Any]] = []
        self.served = _Served()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._socks: list[socket.socket] = []
        self._boot_mono = time.monotonic() - BOOT_OFFSET_S
        self._started_mono = 0.0
        self._last_tick = 0.0
        self._video_paused = threading.Event()
        self._navdata_paused = threading.Event()
        self.video_pauses = 0
        self.frames_withheld = 0
        f = self.config.faults
        self._nav_link = FaultyLink(f, self._send_navdata, "navdata")
        self._at_link = FaultyLink(dataclasses.replace(f, seed=f.seed + 1), self._handle_at, "commands")
        self._video_faults = FaultyLink(FaultConfig(delay_ms=0.0, jitter_ms=0.0, seed=f.seed + 2), lambda d: None,
                                        "video")
        self._video_rng = random.Random(f.seed + 3)
        self.clock_jump = ClockJump(f.clock_jump_s, f.clock_jump_at_s)

    def pause_video(self) -> None:
        """Stop sending video frames (the TCP connection stays open: a stall, not a disconnect)."""
        if not self._video_paused.is_set():
            self.video_pauses += 1
        self._video_paused.set()

    def pause_navdata(self) -> None:
        """Stop sending navdata (commands are still obeyed): the link lost in one direction."""
        self._navdata_paused.set()

    def resume_navdata(self) -> None:
        self._navdata_paused.clear()

    def resume_video(self) -> None:
        """Send video frames again (the next one is an IDR picture, as after a stall)."""
        self._video_paused.clear()

    # --- lifecycle -------------------------------------------------------------------------------------------
    def start(self) -> None:
        """Bind the three ports and start serving; :class:`DriverError` if a port is taken."""
        cfg = self.config
        try:
            self._nav = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._nav.bind((cfg.host, cfg.navdata_port))
            self._nav.settimeout(0.005)
            self._atsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._atsock.bind((cfg.host, cfg.at_port))
            self._atsock.settimeout(0.05)
            self._video = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._video.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._video.bind((cfg.host, cfg.video_port))
            self._video.listen(1)
            self._video.settimeout(0.1)
        except OSError as exc:
            self.stop()
            raise DriverError(f"fake-drone: cannot bind {cfg.host} ports {cfg.navdata_port}/{cfg.video_port}/"
                              f"{cfg.at_port}: {exc}") from exc
        finally:
            self._socks = [s for s in (getattr(self, n, None) for n in ("_nav", "_atsock", "_video")) if s]
        self._started_mono = self._last_tick = time.monotonic()
        self._threads = [threading.Thread(target=f, name=f"fake-drone-{f.__name__}", daemon=True)
                         for f in (self._navdata_loop, self._at_loop, self._video_loop)]
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        close_flight = getattr(self.flight, "close", None)
        if close_flight is not None:
            close_flight()
        self._nav_link.close()
        self._at_link.close()
        for s in self._socks:
            s.close()
        self._socks = []

    def __enter__(self) -> FakeDrone:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def signal_stop(self) -> None:
        """End serving now (safe from a signal handler: :meth:`stop` joins the threads later)."""
        self._stop.set()

    def wait(self, duration_s: float | None) -> None:
        """Serve for ``duration_s`` (None: until the flight ends and 1 s more), or until stopped."""
        limit = duration_s if duration_s is not None else self.flight.duration_s + 1.0
        self._stop.wait(limit)

    def wait_stopped(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s``; True once the fake has stopped (its ``duration_s`` ran out)."""
        return self._stop.wait(timeout_s)

    def drone_time_s(self) -> float:
        """The drone's clock (s since its boot), with the injected jump once it happened."""
        return time.monotonic() - self._boot_mono + self.clock_jump.offset_s()

    def vehicle_state(self) -> str:
        """``"emergency"``, ``"landed"`` or ``"flying"`` (taking off and landing count as flying)."""
        st = self.state
        if st.emergency:
            return "emergency"
        return "landed" if st.ctrl == CTRL_LANDED else "flying"

    def summary(self) -> dict[str, Any]:
        """The fake's last word: the state it ended in, the faults injected, the commands obeyed and ignored."""
        names: dict[str, int] = {}
        for c in self.received:
            names[c["name"]] = names.get(c["name"], 0) + 1
        links = {"navdata": self._nav_link, "commands": self._at_link}
        if self.config.faults.delay_ms or self.config.faults.jitter_ms:
            links["video"] = self._video_faults
        return {"state": self.vehicle_state(), **fault_report(links, self.clock_jump),
                "navdata_packets": len(self.served.navdata) + self.served.demo_packets,
                "frames": len(self.served.frames), "at_commands": len(self.received), "by_name": names,
                "commands_ignored": self.state.commands_ignored, "faults": self.config.faults.to_json()}

    # --- flight state ----------------------------------------------------------------------------------------
    def _advance(self) -> _DroneState:
        """Advance the flight clock and the take-off/landing transitions to now."""
        now = time.monotonic()
        st = self.state
        with self._lock:
            dt = now - self._last_tick
            self._last_tick = now
            if st.ctrl in (CTRL_TAKEOFF, CTRL_LANDING) and now >= st.transition_end:
                st.ctrl = CTRL_FLYING if st.ctrl == CTRL_TAKEOFF else CTRL_LANDED
            if st.client is not None and st.ctrl in (CTRL_FLYING, CTRL_TAKEOFF, CTRL_LANDING) and not st.emergency:
                st.flight_t_s = min(st.flight_t_s + dt, self.flight.duration_s)
            set_ctrl = getattr(self.flight, "set_ctrl", None)
            if set_ctrl is not None:  # a flight that flies (fake-drone --dynamics) follows take-off and landing
                set_ctrl(st.ctrl, st.emergency)
        return st

    def _drone_state_bits(self, st: _DroneState) -> int:
        bits = STATE_THREADS_ON | STATE_CAMERA_READY | STATE_VIDEO_ENABLED
        if st.ctrl != CTRL_LANDED and not st.emergency:
            bits |= STATE_FLYING
        if st.demo_mode:
            bits |= STATE_NAVDATA_DEMO
        if st.bootstrap:
            bits |= STATE_NAVDATA_BOOTSTRAP
        if st.command_ack:
            bits |= STATE_COMMAND_ACK
        if st.emergency:
            bits |= STATE_EMERGENCY
        if time.monotonic() - st.last_at_mono > COM_WATCHDOG_S:
            bits |= STATE_COM_WATCHDOG
        return bits

    def _sample(self, st: _DroneState) -> tuple[Navdata, float, Imu | None]:
        t = st.flight_t_s
        nav = self.flight.navdata_at(t)
        sonar = self.flight.sonar_at(t)
        imu = self.flight.imu_at(t)
        if st.ctrl == CTRL_LANDED or st.emergency:
            nav = nav._replace(vx_mps=0.0, vy_mps=0.0, vz_mps=0.0, altitude_m=0.0, state=CTRL_LANDED)
            sonar = 0.0
        else:
            nav = nav._replace(state=st.ctrl)
        return nav, sonar, imu

    def _packet(self, st: _DroneState) -> bytes:
        nav, sonar_m, imu = self._sample(st)
        drone_t = self.drone_time_s()
        demo = flu_to_demo(nav)
        with self._lock:
            st.sequence += 1
            seq = st.sequence
        if st.demo_mode:
            options: list[tuple[int | str, dict[str, Any]]] = [("demo", demo)]
            self.served.demo_packets += 1
        else:
            sonar_mm = int(round(sonar_m * 1000.0))
            options = []
            for tag, layout in OPTION_LAYOUTS.items():
                vals: dict[str, Any] = {}
                if tag == 0:
                    vals = demo
                elif layout.name == "time":
                    vals = {"time": s_to_navdata_time(drone_t)}
                elif layout.name == "raw_measures":
                    vals = {"alt_temp_raw": sonar_mm, "vbat_raw": 11686, "nb_echo": 1, "flag_echo_ini": 1}
                elif layout.name == "phys_measures" and imu is not None:
                    vals = flu_to_phys(imu)
                elif layout.name == "altitude":
                    vals = {"altitude_vision": demo["altitude"], "altitude_raw": sonar_mm,
                            "altitude_vz": demo["vz"]}
                elif layout.name == "video_stream":
                    vals = {"frame_number": len(self.served.frames)}
                options.append((tag, vals))
            row = [seq, drone_t, st.flight_t_s, *nav[:7], nav.battery_pct, nav.state, sonar_m]
            if imu is not None:
                row.extend(imu)
            self.served.navdata.append(row)
        return encode_navdata(self._drone_state_bits(st), seq, options)

    # --- threads ---------------------------------------------------------------------------------------------
    def _navdata_loop(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            st = self._advance()
            now = time.monotonic()
            if self._expired(now):
                self._stop.set()
                return
            idle = st.client is None or now - max(st.last_client_mono, st.last_at_mono) > CLIENT_TIMEOUT_S
            wait = 0.05 if idle else next_t - now
            if wait > 0:
                self._receive_trigger(min(max(wait, 0.0002), 0.05))
                if idle:
                    next_t = time.monotonic()
                continue
            rate = DEMO_RATE_HZ if st.demo_mode else self.config.navdata_rate_hz
            next_t = max(next_t + 1.0 / rate, now - 0.05)
            if not self._navdata_paused.is_set():
                self._nav_link.send(self._packet(st))

    def _send_navdata(self, data: bytes) -> None:
        """One navdata datagram to the current client (called by the fault link, maybe later)."""
        client = self.state.client
        if client is not None:
            self._nav.sendto(data, client)

    def _receive_trigger(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for a datagram on the navdata port (a client's wake-up / keep-alive)."""
        try:
            self._nav.settimeout(timeout_s)
            _, addr = self._nav.recvfrom(64)
        except (TimeoutError, OSError):
            return
        self.clock_jump.start()
        with self._lock:
            if self.state.client != addr:
                self.state.client = addr
                self.state.sequence = 0
                self.state.bootstrap = True
                self.state.demo_mode = True
            self.state.last_client_mono = time.monotonic()

    def _expired(self, now: float) -> bool:
        d = self.config.duration_s
        return d is not None and now - self._started_mono >= d

    def _at_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self._atsock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                return
            self._at_link.send(data)  # through the injected faults, then _handle_at

    def _handle_at(self, data: bytes) -> None:
        t = self.drone_time_s()
        for cmd in parse_at(data):
            obeyed = self._obey(cmd)
            self.received.append({"drone_time_s": t, **cmd.to_json(), "obeyed": obeyed})

    def _obey(self, cmd: AtCommand) -> bool:
        """Act on one command, as the drone: False when its sequence number is stale (ignored)."""
        st = self.state
        now = time.monotonic()
        with self._lock:
            if cmd.sequence != 1 and cmd.sequence <= st.at_sequence:
                st.commands_ignored += 1
                return False
            st.at_sequence = cmd.sequence
            st.last_at_mono = now
            if cmd.name == "REF" and cmd.args and isinstance(cmd.args[0], int):
                arg = cmd.args[0]
                rising = bool(arg & REF_EMERGENCY) and not st.ref_emergency_bit
                st.ref_emergency_bit = bool(arg & REF_EMERGENCY)
                if arg & REF_EMERGENCY:
                    if rising:
                        st.emergency = not st.emergency
                        if st.emergency:
                            st.ctrl = CTRL_LANDED
                elif arg & REF_TAKEOFF:
                    if st.ctrl == CTRL_LANDED and not st.emergency:
                        st.ctrl, st.transition_end = CTRL_TAKEOFF, now + self.config.transition_s
                elif st.ctrl in (CTRL_FLYING, CTRL_TAKEOFF):
                    st.ctrl, st.transition_end = CTRL_LANDING, now + self.config.transition_s
            elif cmd.name == "CONFIG" and len(cmd.args) >= 2:
                key, value = str(cmd.args[0]), str(cmd.args[1])
                st.command_ack = True
                if key == "general:navdata_demo":
                    st.demo_mode = value.upper() == "TRUE"
                    st.bootstrap = False
                elif key == "video:video_channel":
                    st.channel = "front" if value.strip() == "0" else "bottom"
            elif cmd.name == "CTRL" and cmd.args and cmd.args[0] == 5:
                st.command_ack = False
            elif cmd.name == "PCMD" and len(cmd.args) == 5 and hasattr(self.flight, "command"):
                # a flight that answers commands (fake-drone --dynamics): flag 0 is the drone's own hover
                self.flight.command(*(cmd.float_arg(i) for i in range(1, 5)), hover=cmd.args[0] == 0)
        return True

    def _video_loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._video.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.settimeout(1.0)
            try:
                self._serve_video(conn)
            except OSError:
                pass
            finally:
                conn.close()

    def _serve_video(self, conn: socket.socket) -> None:
        rate = self.config.video_rate_hz or self.flight.camera_rate_hz
        enc = H264Encoder(self.flight.width, self.flight.height, rate)
        enc_needs_idr = False
        next_t = time.monotonic()
        while not self._stop.is_set():
            delay = next_t - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                return
            next_t = max(next_t + 1.0 / rate, time.monotonic() - 0.1)
            st = self._advance()
            if self._video_paused.is_set():
                self.frames_withheld += 1
                enc_needs_idr = True
                continue
            if enc_needs_idr:
                # a decoder that lost frames needs a key frame to start again: a fresh encoder starts with one
                enc = H264Encoder(self.flight.width, self.flight.height, rate)
                enc_needs_idr = False
            capture_t = self.drone_time_s()
            img = self.flight.render(st.flight_t_s, st.channel)
            if img is None:
                continue
            f = self.config.faults
            if f.delay_ms or f.jitter_ms:
                # TCP delivers late rather than losing: the frame waits before it goes
                delay_s = max(0.0, f.delay_ms + self._video_rng.uniform(-f.jitter_ms, f.jitter_ms)) / 1e3
                self._video_faults.counts["offered"] += 1
                self._video_faults.counts["delayed"] += 1
                if self._stop.wait(delay_s):
                    return
            for payload, key in enc.encode(img):
                number = len(self.served.frames) + 1
                ts_ms = int(capture_t * 1000.0)
                conn.sendall(encode_pave(payload, number, ts_ms, FRAME_IDR if key else FRAME_P,
                                         self.flight.width, self.flight.height, self.config.pave_header_size))
                self.served.frames.append({"frame_number": number, "timestamp_ms": ts_ms, "flight_t_s": st.flight_t_s,
                                           "channel": st.channel, "type": "IDR" if key else "P",
                                           "size_bytes": len(payload), "mean": float(np.mean(img))})

    # --- report ----------------------------------------------------------------------------------------------
    def report(self) -> dict[str, Any]:
        """What the fake received (AT commands) and served (navdata rows, frames), with rates."""
        nav = self.served.navdata
        frames = self.served.frames

        def rate(times: list[float]) -> float:
            return (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else 0.0

        names: dict[str, int] = {}
        for c in self.received:
            names[c["name"]] = names.get(c["name"], 0) + 1
        seqs = [c["sequence"] for c in self.received]
        return {
            "flight": self.flight.name,
            "served": {
                "navdata_packets": len(nav), "demo_packets": self.served.demo_packets,
                "navdata_rate_hz": rate([r[1] for r in nav]),
                "frames": len(frames), "video_rate_hz": rate([f["timestamp_ms"] / 1e3 for f in frames]),
                "navdata_columns": ["sequence", "drone_time_s", "flight_t_s", "vx_mps", "vy_mps", "vz_mps",
                                    "roll_rad", "pitch_rad", "yaw_rad", "altitude_m", "battery_pct", "state",
                                    "sonar_m", "wx_radps", "wy_radps", "wz_radps", "ax_mps2", "ay_mps2", "az_mps2"],
                "navdata": nav, "frame_list": frames,
            },
            "received": {
                "at_commands": len(self.received), "by_name": names,
                "sequence_increasing": all(b > a for a, b in zip(seqs, seqs[1:], strict=False)),
                "commands": self.received,
            },
            "summary": self.summary(),
            "final_state": {"ctrl_state": self.state.ctrl, "emergency": self.state.emergency,
                            "channel": self.state.channel, "navdata_demo": self.state.demo_mode,
                            "flight_t_s": self.state.flight_t_s},
        }


def compare_recording(log_path: str | Path, report: dict[str, Any]) -> dict[str, Any]:
    """How a log recorded from the fake matches what the fake served (its :meth:`FakeDrone.report`).

    Navdata rows are matched by value (the served FLU values pass through float32 millimetre units, so the
    recorded values must equal the served ones quantised the same way); the offset between the recorded
    ``t_ns`` and the served drone time must be constant up to the clock-map jitter. Frames are matched by
    PaVE timestamp through that offset and compared by mean intensity (H.264 is lossy).
    """
    import cv2

    from fgslam.io.logformat import LogReader
    from fgslam.types import Sensor

    reader = LogReader(log_path, load_images=False)
    served = np.asarray(report["served"]["navdata"], dtype=float)
    rec_t = reader.times(Sensor.NAVDATA)
    rec = np.asarray(reader.values(Sensor.NAVDATA), dtype=float)[:, :7]
    sv = served[:, 3:10].copy()
    sv[:, :3] = np.float32(sv[:, :3] * 1e3).astype(float) * 1e-3  # mm/s as float32
    sv[:, 3:6] = np.float32(sv[:, 3:6] * 180_000.0 / math.pi).astype(float) * (math.pi / 180_000.0)
    sv[:, 6] = np.round(sv[:, 6] * 1e3) * 1e-3
    index: dict[float, list[int]] = {}
    for i, v in enumerate(sv[:, 0]):
        index.setdefault(round(float(v), 12), []).append(i)
    matched: list[tuple[int, int]] = []
    prev = -1
    for j, row in enumerate(rec):
        cands = [i for i in index.get(round(float(row[0]), 12), []) if i > prev]
        i = next((i for i in cands if np.allclose(sv[i], row, rtol=1e-9, atol=1e-9)), None)
        if i is not None:
            matched.append((j, i))
            prev = i
    out: dict[str, Any] = {"recorded_navdata": len(rec), "served_navdata": len(served), "matched": len(matched)}
    if not matched:
        return out
    js, is_ = (np.array(v) for v in zip(*matched, strict=True))
    offsets_s = rec_t[js] / 1e9 - served[is_, 1]
    out.update({
        "matched_in_order": bool(np.all(np.diff(is_) > 0)),
        "max_abs_diff": float(np.max(np.abs(sv[is_] - rec[js]))),
        "served_span_matched": [int(is_[0]), int(is_[-1])],
        "missing_in_span": int(is_[-1] - is_[0] + 1 - len(is_)),
        "time_offset_spread_ms": float((offsets_s.max() - offsets_s.min()) * 1e3),
    })
    offset_s = float(np.median(offsets_s))
    out["time_offset_s"] = offset_s  # recorded t_ns / 1e9 - served drone time, for scoring against the flight
    frames = report["served"]["frame_list"]
    if frames and Sensor.CAMERA in reader.streams:
        by_ts = {int(f["timestamp_ms"]): f for f in frames}
        cam_t = reader.times(Sensor.CAMERA)
        diffs: list[float] = []
        hits = 0
        for t_ns, path in zip(cam_t.tolist(), reader.image_files(), strict=True):
            ts = int(round((t_ns / 1e9 - offset_s) * 1e3))
            f = next((by_ts[k] for k in (ts, ts - 1, ts + 1) if k in by_ts), None)
            if f is None:
                continue
            hits += 1
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            diffs.append(abs(float(np.mean(img)) - f["mean"]))
        out.update({"recorded_frames": len(cam_t), "frames_matched_by_timestamp": hits,
                    "frame_mean_abs_diff_max": max(diffs) if diffs else None})
    return out


__all__ = ["FakeDrone", "FakeDroneConfig", "FlightData", "compare_recording", "flight_from_log",
           "flight_from_scenario"]
