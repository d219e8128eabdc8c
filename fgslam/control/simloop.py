"""The closed loop in-process, in simulated time: :class:`~fgslam.sim.dynamics.DroneDynamics` flown by a
:class:`~fgslam.control.controller.MissionRunner` on an estimate computed from the true state (no sockets, no
renderer, no wall clock). Tests use it (the controller's saturation, a mission whose estimate fails) and so does the
tuning of the gains (``docs/control.md``).

``estimate(t_s, state, navdata)`` returns the pose the controller sees (a :class:`PoseSample`, or None when the
estimate has failed); :func:`truth_estimate` is the perfect one, :class:`DeadReckoning` integrates the simulated
navdata (the ``navdata`` method's estimate).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fgslam.control.controller import Command, MissionRunner, PoseSample, PositionController
from fgslam.control.mission import Mission
from fgslam.geometry import rot_from_euler
from fgslam.sim.dynamics import DroneDynamics, DroneState, NavdataNoise
from fgslam.types import Navdata

Estimate = Callable[[float, DroneState, Navdata], PoseSample | None]
AT_PERIOD_S = 0.03


def truth_estimate(t_s: float, st: DroneState, nav: Navdata) -> PoseSample:
    return PoseSample(t_s, float(st.p_m[0]), float(st.p_m[1]), float(st.p_m[2]), float(st.yaw_rad))


class DeadReckoning:
    """Body velocity of navdata rotated by its yaw and attitude, integrated; z is navdata's altitude."""

    def __init__(self) -> None:
        self.p = np.zeros(2)
        self._t: float | None = None

    def __call__(self, t_s: float, st: DroneState, nav: Navdata) -> PoseSample:
        if self._t is not None:
            R = rot_from_euler(nav.roll_rad, nav.pitch_rad, nav.yaw_rad)
            v = R @ np.array([nav.vx_mps, nav.vy_mps, nav.vz_mps])
            self.p += v[:2] * (t_s - self._t)
        self._t = t_s
        return PoseSample(t_s, float(self.p[0]), float(self.p[1]), float(nav.altitude_m), float(nav.yaw_rad))


@dataclass
class SimFlight:
    """What :func:`fly_in_sim` flew: per control tick the time, true state, estimate, command and phase."""

    t_s: list[float] = field(default_factory=list)
    truth_m: list[np.ndarray] = field(default_factory=list)
    estimate_m: list[np.ndarray | None] = field(default_factory=list)
    commands: list[Command | None] = field(default_factory=list)
    setpoints: list[tuple[float, float, float, float] | None] = field(default_factory=list)
    phases: list[str] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    runner: Any = None
    tilt_max_rad: float = 0.0
    speed_max_mps: float = 0.0


def fly_in_sim(mission: Mission, estimate: Estimate = truth_estimate, seed: int = 0, max_s: float = 300.0,
               controller: PositionController | None = None, takeoff_s: float = 2.5) -> SimFlight:
    """Fly ``mission`` on the model: the runner at the AT cadence, the take-off confirmed after ``takeoff_s`` (as the
    fake confirms it), the landing done when the model reaches the floor."""
    dyn = DroneDynamics(seed=seed)
    noise = NavdataNoise(seed=seed + 1, dt_s=dyn.config.dt_s)
    runner = MissionRunner(mission, controller)
    out = SimFlight(runner=runner)
    per_tick = int(round(AT_PERIOD_S / dyn.config.dt_s))
    t = 0.0
    t_takeoff: float | None = None
    last_pose: PoseSample | None = None
    while t < max_s:
        st = dyn.state
        nav = noise.navdata(st, 3)
        pose = estimate(t, st, nav)
        if pose is not None:
            last_pose = pose
        age = None if last_pose is None else t - last_pose.t_s
        d = runner.update(t, last_pose, age)
        if d.action == "takeoff":
            t_takeoff = t
            dyn.set_mode("takeoff")
        elif d.action == "land":
            dyn.set_mode("landing")
        if runner.phase == "takeoff" and t_takeoff is not None and t - t_takeoff >= takeoff_s:
            dyn.set_mode("flying")
            runner.takeoff_confirmed(t)
        if d.command is not None:
            dyn.command(*d.command)
        elif d.action == "hover":
            dyn.command(0, 0, 0, 0, hover=True)
        elif runner.phase not in ("takeoff",):
            dyn.command(0, 0, 0, 0, hover=True)
        out.t_s.append(t)
        out.truth_m.append(st.p_m.copy())
        out.estimate_m.append(None if pose is None else pose.position)
        out.commands.append(d.command)
        out.setpoints.append(d.setpoint)
        out.phases.append(d.phase)
        out.steps.append(d.step)
        for _ in range(per_tick):
            dyn.hover_velocity_error_mps = noise.vel_bias
            dyn.step()
            noise.advance(dyn.config.dt_s)
            s = dyn.state
            out.tilt_max_rad = max(out.tilt_max_rad, math.hypot(s.roll_rad, s.pitch_rad))
            out.speed_max_mps = max(out.speed_max_mps, float(np.hypot(*s.v_mps[:2])))
        t += per_tick * dyn.config.dt_s
        if runner.phase == "land" and dyn.state.p_m[2] <= 0.0:
            dyn.set_mode("landed")
            runner.landed(t)
        if runner.phase == "done":
            break
    return out


__all__ = ["DeadReckoning", "SimFlight", "fly_in_sim", "truth_estimate"]
