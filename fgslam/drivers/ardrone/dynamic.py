"""``fake-drone --dynamics``: a loopback AR.Drone that flies the PCMDs it receives instead of a scripted flight.

:class:`DynamicFlight` has the :class:`~fgslam.drivers.ardrone.fake.FlightData` interface the fake serves from
(``navdata_at``, ``sonar_at``, ``imu_at``, ``render``) plus ``command`` (each PCMD the fake obeys) and ``set_ctrl``
(the fake's take-off / landing state). The true state is :class:`~fgslam.sim.dynamics.DroneDynamics`, integrated
lazily up to the wall clock (``time.monotonic``) in its ``dt_s`` steps (200 Hz) whenever the fake reads it or a
command arrives, under one lock; navdata, sonar (at 25 Hz) and IMU come from it through
:class:`~fgslam.sim.dynamics.NavdataNoise`; the camera is rendered from the true pose by the simulator's
:class:`~fgslam.sim.render.Renderer` over the world of a scenario (``translate-x-2m``'s textured floor with posters
by default; ``extent_m`` x0, x1, y0, y1: the floor built, by default 3 m around a 4 m square from the take-off
point), except below ``min_render_height_m`` (landed the bottom camera sees nothing usable: no frame is served).

The true path (``truth_out``, TUM, origin at the take-off point, the world frame the flight starts in: x along the
drone's heading at take-off) is appended at ``truth_rate_hz`` from the first take-off on, stamped with the host's
wall clock (``time.time()``: the clock an fgslam driver on the same host stamps its measurements with), and flushed
every ``TRUTH_FLUSH_S``, so a client can read it while the fake still runs.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from fgslam.drivers.ardrone.navdata import CTRL_FLYING, CTRL_LANDED, CTRL_LANDING, CTRL_TAKEOFF
from fgslam.geometry import quat_wxyz_from_rot, rot_from_euler
from fgslam.sim.dynamics import DroneDynamics, DynamicsConfig, NavdataNoise
from fgslam.types import Imu, Navdata

TRUTH_FLUSH_S = 0.5
_MODE_OF_CTRL = {CTRL_LANDED: "landed", CTRL_TAKEOFF: "takeoff", CTRL_FLYING: "flying", CTRL_LANDING: "landing"}


class DynamicFlight:
    """A flight that answers PCMD (see the module docstring); ``seed`` draws the sensor noise and disturbance."""

    def __init__(self, seed: int = 0, config: DynamicsConfig | None = None, scenario: str = "translate-x-2m",
                 truth_out: str | Path | None = None, truth_rate_hz: float = 100.0,
                 min_render_height_m: float = 0.25,
                 extent_m: tuple[float, float, float, float] = (-3.0, 7.0, -3.0, 7.0), render: bool = True) -> None:
        from fgslam.config import SimConfig
        from fgslam.sim.scenarios import get_scenario
        from fgslam.sim.simulate import camera_for, resolve_sim_config

        sc = get_scenario(scenario)
        self.sim_config = cfg = resolve_sim_config(sc, SimConfig(), None, None)
        seq = np.random.SeedSequence(seed)
        s_dyn, s_noise = seq.spawn(2)
        self.world_seed = int(seq.generate_state(1)[0])
        self.dynamics = DroneDynamics(config, seed=int(s_dyn.generate_state(1)[0]))
        self.noise = NavdataNoise(cfg.sensors, seed=int(s_noise.generate_state(1)[0]),
                                  dt_s=self.dynamics.config.dt_s)
        self.name = f"dynamics (seed {seed}, world of {sc.name})"
        self.duration_s = 1e9
        self.navdata_t_s = np.zeros(1)
        self.camera_rate_hz = cfg.camera.rate_hz
        model = cfg.camera.model
        self.channel = model
        self._camera, self._T_body_cam = camera_for(model, cfg.camera.distortion, cfg.camera.rate_hz)
        self.width, self.height = self._camera.width, self._camera.height
        self._world_spec = sc.world
        self._extent = tuple(float(v) for v in extent_m)
        self._renderers: dict[str, Any] = {}
        self._world: Any = None
        self._render_enabled = render
        if render:  # built now (seconds): the first frame must not stall the video link
            from fgslam.sim.world import World

            self._world = World(self._world_spec, seed=self.world_seed, extent_m=self._extent)
        self.min_render_height_m = float(min_render_height_m)
        self._lock = threading.RLock()
        self._mono0 = time.monotonic()
        self._wall0 = time.time() - self._mono0  # wall = mono + _wall0
        self._t_mono = self._mono0
        self._sonar_period = 1.0 / cfg.sensors.altitude_rate_hz
        self._next_sonar = 0.0
        self._sonar_m = 0.0
        self._truth_path = Path(truth_out) if truth_out is not None else None
        self._truth_file: TextIO | None = None
        self._truth_period = 1.0 / truth_rate_hz
        self._next_truth = 0.0
        self._last_flush = 0.0
        self._taken_off = False
        self.commands = 0
        if self._truth_path is not None:
            self._truth_path.parent.mkdir(parents=True, exist_ok=True)
            self._truth_file = self._truth_path.open("w")
            self._truth_file.write("# fgslam fake-drone --dynamics true path: t_s x y z qx qy qz qw (world FLU, "
                                   "origin at take-off)\n")

    # --- the state, integrated up to now ---------------------------------------------------------------------
    def _sync(self) -> None:
        now = time.monotonic()
        dyn = self.dynamics
        dt = dyn.config.dt_s
        while self._t_mono + dt <= now:
            dyn.hover_velocity_error_mps = self.noise.vel_bias
            dyn.step()
            self.noise.advance(dt)
            self._t_mono += dt
            st = dyn.state
            if st.t_s >= self._next_sonar:
                self._next_sonar = st.t_s + self._sonar_period
                self._sonar_m = self.noise.sonar(st) if st.mode != "landed" else 0.0
            if self._truth_file is not None and self._taken_off and st.t_s >= self._next_truth:
                self._next_truth = st.t_s + self._truth_period
                self._write_truth(self._t_mono + self._wall0)

    def _write_truth(self, wall_s: float) -> None:
        st = self.dynamics.state
        q = quat_wxyz_from_rot(rot_from_euler(st.roll_rad, st.pitch_rad, st.yaw_rad))
        assert self._truth_file is not None
        p = st.p_m
        self._truth_file.write(f"{wall_s:.6f} {p[0]:.5f} {p[1]:.5f} {p[2]:.5f} {q[1]:.6f} {q[2]:.6f} {q[3]:.6f} "
                               f"{q[0]:.6f}\n")
        if wall_s - self._last_flush >= TRUTH_FLUSH_S:
            self._truth_file.flush()
            self._last_flush = wall_s

    def close(self) -> None:
        with self._lock:
            if self._truth_file is not None:
                self._truth_file.close()
                self._truth_file = None

    # --- what the fake calls -------------------------------------------------------------------------------
    def command(self, roll: float, pitch: float, gaz: float, yaw: float, hover: bool) -> None:
        with self._lock:
            self._sync()
            self.dynamics.command(roll, pitch, gaz, yaw, hover=hover)
            self.commands += 1

    def set_ctrl(self, ctrl: int, emergency: bool) -> None:
        mode = "landed" if emergency else _MODE_OF_CTRL.get(ctrl, "flying")
        with self._lock:
            self._sync()
            if mode == "takeoff" and not self._taken_off:
                self._taken_off = True
                self._next_truth = self.dynamics.state.t_s
            self.dynamics.set_mode(mode)

    def true_pose(self) -> np.ndarray:
        with self._lock:
            self._sync()
            return self.dynamics.state.T_world_body()

    def navdata_at(self, t_s: float) -> Navdata:
        with self._lock:
            self._sync()
            st = self.dynamics.state
            return self.noise.navdata(st, CTRL_FLYING)

    def sonar_at(self, t_s: float) -> float:
        with self._lock:
            self._sync()
            return self._sonar_m

    def imu_at(self, t_s: float) -> Imu | None:
        with self._lock:
            self._sync()
            return self.noise.imu(self.dynamics.state, self.dynamics.accel_mps2)

    def render(self, t_s: float, channel: str) -> np.ndarray | None:
        if not self._render_enabled:
            return None
        T = self.true_pose()
        if T[2, 3] < self.min_render_height_m:
            return None
        from fgslam.sim.render import Renderer
        from fgslam.sim.simulate import camera_for

        r = self._renderers.get(channel)
        if r is None:
            cam, T_bc = camera_for(channel, self.sim_config.camera.distortion, self.sim_config.camera.rate_hz)
            r = self._renderers[channel] = Renderer(self._world, cam, T_bc, self.sim_config.render,
                                                    seed=self.world_seed)
        return r.render(T, time.monotonic() - self._mono0)

    @staticmethod
    def yaw_deg(T: np.ndarray) -> float:
        return math.degrees(math.atan2(T[1, 0], T[0, 0]))


__all__ = ["DynamicFlight"]
