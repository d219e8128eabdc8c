"""Position control of an AR.Drone on fgslam's estimate: a cascaded PID and the mission runner (no I/O, no clock).

:class:`PositionController` turns the estimate's pose (world FLU, the take-off point as origin) and a setpoint
``(x, y, z, yaw)`` into a PCMD ``(roll, pitch, gaz, yaw)`` in [-1, 1]:

* horizontal: a P loop on position gives a velocity setpoint, limited to ``max_speed_mps`` (its norm); a PI loop on
  velocity gives the acceleration, which becomes the tilt ``atan(a / g)`` in the heading frame (the estimate's yaw),
  limited to ``max_tilt_rad`` (its norm) and sent as a fraction of the drone's ``euler_angle_max`` (the drone's own
  attitude loop tracks it: :mod:`fgslam.sim.dynamics`). The velocity is the estimate's own, the derivative of its
  positions low-passed with ``velocity_tau_s``: a jumping estimate gives a jumping command, as on ucl_drone;
* vertical: P + I on height gives a vertical-speed setpoint (limited to ``max_vz_mps``) sent as ``gaz`` (the drone's
  vertical-speed loop tracks it);
* yaw: P on the wrapped yaw error gives a yaw rate (limited to ``max_yaw_rate_radps``).

Anti-windup: an integrator only integrates while its loop's output is not saturated, and is clamped to
``*_i_limit``. Tuning (``docs/control.md``): the gains were set on the model's time constants (velocity loop about
2.6 rad/s with the drone's drag, position loop 2.5 times slower) and checked on the tuning run (seed 0, the hover
and square missions in closed loop with isam2); the other seeds and estimators were not used for tuning.

:class:`MissionRunner` is the mission as a state machine fed one ``(t_s, pose)`` per control tick: wait for the
estimate, take off (the caller commands it, :meth:`MissionRunner.takeoff_confirmed`), climb to the take-off height,
the steps, land. A pose older than ``hover_after_s`` makes the drone hover on its own (PCMD flag 0) until a fresh
one comes; any failure (:meth:`MissionRunner.abort`: the estimate stale, not finite or far from the setpoint,
a goto's timeout, the caller's own reasons) switches to landing with the reason kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from fgslam.control.mission import Mission, Step
from fgslam.geometry import wrap_angle
from fgslam.sim.dynamics import DynamicsConfig

G_MPS2 = 9.81


@dataclass(frozen=True)
class ControllerConfig:
    """Gains (SI: 1/s, 1/s^2) and limits of :class:`PositionController`."""

    # position -> velocity setpoint (1/s): the outer loop, about 2.5 x slower than the velocity loop
    kp_xy_per_s: float = 0.9
    # velocity -> acceleration (1/s) and its integral (1/s^2): with the drone's 0.58 1/s drag about 2.5 rad/s
    kv_xy_per_s: float = 1.9
    ki_v_xy_per_s2: float = 0.3
    # limit of the velocity integrator's acceleration (m/s^2)
    i_limit_xy_mps2: float = 0.5
    # height -> vertical speed (1/s) and its integral (1/s^2)
    kp_z_per_s: float = 1.2
    ki_z_per_s2: float = 0.1
    i_limit_z_mps: float = 0.2
    # yaw -> yaw rate (1/s)
    kp_yaw_per_s: float = 1.5
    # limits: horizontal speed setpoint, tilt (norm of roll and pitch), vertical speed, yaw rate
    max_speed_mps: float = 0.8
    max_tilt_rad: float = math.radians(8.0)
    max_vz_mps: float = 0.5
    max_yaw_rate_radps: float = math.radians(60.0)
    # the low-pass of the velocity differentiated from the estimate's positions
    velocity_tau_s: float = 0.1
    # the drone's PCMD scale (its control:euler_angle_max, control_vz_max, control_yaw)
    drone: DynamicsConfig = DynamicsConfig()


class Command(NamedTuple):
    """A PCMD: normalised roll, pitch, gaz, yaw in [-1, 1] (the AR.Drone's signs, see fgslam.sim.dynamics)."""

    roll: float
    pitch: float
    gaz: float
    yaw: float


class PoseSample(NamedTuple):
    """The estimate at ``t_s`` (its measurement time): position (m) and yaw (rad)."""

    t_s: float
    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m, self.z_m])


class PositionController:
    """Cascaded PID on x, y, z, yaw (see the module docstring)."""

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.config = config or ControllerConfig()
        self.reset()

    def reset(self) -> None:
        self._i_xy = np.zeros(2)
        self._i_z = 0.0
        self._last: PoseSample | None = None
        self.v_est = np.zeros(3)
        self.saturated = {"speed": False, "tilt": False, "vz": False, "yaw_rate": False}

    def _velocity(self, pose: PoseSample) -> np.ndarray:
        last = self._last
        if last is not None and pose.t_s > last.t_s:
            dt = pose.t_s - last.t_s
            v = (pose.position - last.position) / dt
            a = dt / (self.config.velocity_tau_s + dt)
            self.v_est = self.v_est + a * (v - self.v_est)
        if last is None or pose.t_s > last.t_s:
            self._last = pose
        return self.v_est

    def update(self, pose: PoseSample, setpoint: tuple[float, float, float, float], dt_s: float) -> Command:
        """The PCMD for ``pose`` and ``setpoint`` (x, y, z [m], yaw [rad]); ``dt_s`` is the control period."""
        c = self.config
        v = self._velocity(pose)
        sp = np.asarray(setpoint[:3], dtype=float)
        e = sp - pose.position
        # horizontal: position P -> velocity setpoint (speed-limited) -> velocity PI -> acceleration -> tilt
        v_sp = c.kp_xy_per_s * e[:2]
        speed = float(np.hypot(*v_sp))
        self.saturated["speed"] = speed > c.max_speed_mps
        if self.saturated["speed"]:
            v_sp *= c.max_speed_mps / speed
        ev = v_sp - v[:2]
        a_des = c.kv_xy_per_s * ev + self._i_xy
        cy, sy = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
        a_head = np.array([cy * a_des[0] + sy * a_des[1], -sy * a_des[0] + cy * a_des[1]])
        pitch = math.atan2(a_head[0], G_MPS2)  # FLU pitch > 0: nose down, forward
        roll = -math.atan2(a_head[1], G_MPS2)  # FLU roll > 0: right side down, to the right (-y)
        tilt = math.hypot(roll, pitch)
        self.saturated["tilt"] = tilt > c.max_tilt_rad
        if self.saturated["tilt"]:
            roll, pitch = roll * c.max_tilt_rad / tilt, pitch * c.max_tilt_rad / tilt
        else:  # anti-windup: integrate only while the tilt is not saturated
            self._i_xy = np.clip(self._i_xy + c.ki_v_xy_per_s2 * ev * dt_s, -c.i_limit_xy_mps2, c.i_limit_xy_mps2)
        # vertical: P + I -> vertical speed
        vz = c.kp_z_per_s * e[2] + self._i_z
        self.saturated["vz"] = abs(vz) > c.max_vz_mps
        if self.saturated["vz"]:
            vz = math.copysign(c.max_vz_mps, vz)
        else:
            self._i_z = float(np.clip(self._i_z + c.ki_z_per_s2 * e[2] * dt_s, -c.i_limit_z_mps, c.i_limit_z_mps))
        # yaw: P -> yaw rate
        yr = c.kp_yaw_per_s * float(wrap_angle(setpoint[3] - pose.yaw_rad))
        self.saturated["yaw_rate"] = abs(yr) > c.max_yaw_rate_radps
        if self.saturated["yaw_rate"]:
            yr = math.copysign(c.max_yaw_rate_radps, yr)
        d = c.drone
        return Command(float(np.clip(roll / d.euler_angle_max_rad, -1, 1)),
                       float(np.clip(-pitch / d.euler_angle_max_rad, -1, 1)),
                       float(np.clip(vz / d.control_vz_max_mps, -1, 1)),
                       float(np.clip(-yr / d.control_yaw_radps, -1, 1)))


@dataclass(frozen=True)
class RunnerConfig:
    """The mission runner's failure limits."""

    # the newest pose older than this (s, by the caller's clock): hover (PCMD flag 0, the drone's own velocity hold)
    # instead of flying on a stale pose
    hover_after_s: float = 0.25
    # ... and older than this: the estimate failed, land
    pose_timeout_s: float = 1.5
    # the estimate this far from the current setpoint (m): something is wrong (a diverged estimate)
    max_setpoint_error_m: float = 3.0
    # the climb is done within this of the take-off height (m)
    climb_tolerance_m: float = 0.1
    # the time to wait for the first pose before the take-off (s)
    first_pose_timeout_s: float = 20.0


class Decision(NamedTuple):
    """What the runner says at one tick: the phase, the command to send (None: none), an action for the caller
    (``takeoff``, ``land``, ``hover``: PCMD flag 0 this tick, or None) and the setpoint and step index in force."""

    phase: str
    command: Command | None
    action: str | None
    setpoint: tuple[float, float, float, float] | None
    step: int


class MissionRunner:
    """The mission as a state machine (see the module docstring); phases: ``wait_pose``, ``takeoff``, ``climb``,
    ``step``, ``land``, ``done``."""

    def __init__(self, mission: Mission, controller: PositionController | None = None,
                 config: RunnerConfig | None = None) -> None:
        self.mission = mission
        self.controller = controller or PositionController()
        self.config = config or RunnerConfig()
        self.phase = "wait_pose"
        self.step_index = -1
        self.abort_reason: str | None = None
        self.events: list[dict[str, object]] = []  # (t_s, what): phases, steps, the abort
        self._t_phase = 0.0
        self._t0: float | None = None
        self._land_sent = False
        self._last_tick: float | None = None
        self.stale_ticks = 0  # control ticks that hovered because the newest pose was older than hover_after_s

    # --- from the caller -------------------------------------------------------------------------------------
    def takeoff_confirmed(self, t_s: float) -> None:
        if self.phase == "takeoff":
            self._enter("climb", t_s)

    def abort(self, t_s: float, reason: str) -> None:
        """A failure: land now (the first reason is kept)."""
        if self.phase in ("land", "done"):
            return
        if self.abort_reason is None:
            self.abort_reason = reason
            self.events.append({"t_s": t_s, "event": "abort", "reason": reason})
        self._enter("land" if self.phase not in ("wait_pose",) else "done", t_s)

    def landed(self, t_s: float) -> None:
        if self.phase == "land":
            self._enter("done", t_s)

    # --- the tick --------------------------------------------------------------------------------------------
    def _enter(self, phase: str, t_s: float, step: int | None = None) -> None:
        self.phase = phase
        self._t_phase = t_s
        if step is not None:
            self.step_index = step
        ev: dict[str, object] = {"t_s": t_s, "event": phase}
        if phase == "step":
            ev.update({"step": self.step_index, **self.mission.steps[self.step_index].to_json()})
        self.events.append(ev)

    @property
    def current_step(self) -> Step | None:
        if self.phase == "step" and 0 <= self.step_index < len(self.mission.steps):
            return self.mission.steps[self.step_index]
        return None

    def _setpoint(self) -> tuple[float, float, float, float] | None:
        s = self.current_step
        if s is not None:
            return s.setpoint
        if self.phase == "climb":
            return (0.0, 0.0, self.mission.takeoff_height_m, 0.0)
        return None

    def update(self, t_s: float, pose: PoseSample | None, pose_age_s: float | None) -> Decision:
        """One control tick at ``t_s``: ``pose`` the newest estimate (None before the first), ``pose_age_s`` how old
        it is by the caller's clock."""
        c = self.config
        dt = 0.03 if self._last_tick is None else max(1e-3, t_s - self._last_tick)
        self._last_tick = t_s
        if self._t0 is None:
            self._t0 = t_s
            self._t_phase = t_s
        if self.phase == "wait_pose":
            if pose is not None and pose_age_s is not None and pose_age_s < c.pose_timeout_s:
                self._enter("takeoff", t_s)
                return Decision("takeoff", None, "takeoff", None, -1)
            if t_s - self._t0 > c.first_pose_timeout_s:
                self.abort(t_s, f"no estimate within {c.first_pose_timeout_s:g} s")
            return Decision(self.phase, None, None, None, -1)
        if self.phase in ("land", "done"):
            action = None
            if self.phase == "land" and not self._land_sent:
                self._land_sent = True
                action = "land"
            return Decision(self.phase, None, action, None, self.step_index)
        if self.phase == "takeoff":
            return Decision("takeoff", None, None, None, -1)
        # climb or step: the estimate must be fresh, finite and near the setpoint
        if pose is None or pose_age_s is None or pose_age_s > c.pose_timeout_s:
            age = "none" if pose_age_s is None else f"{pose_age_s:.2f} s old"
            self.abort(t_s, f"estimate stale ({age})")
            return self.update(t_s, pose, pose_age_s)
        if not all(math.isfinite(v) for v in pose):
            self.abort(t_s, "estimate not finite")
            return self.update(t_s, pose, pose_age_s)
        sp = self._setpoint()
        assert sp is not None
        err = float(np.linalg.norm(pose.position - np.asarray(sp[:3])))
        if self.phase == "step" and self.current_step is not None and self.current_step.kind == "goto":
            # a goto's error starts as the leg's length: measure the distance to the leg instead
            err = min(err, self._leg_distance(pose))
        if err > c.max_setpoint_error_m:
            self.abort(t_s, f"estimate {err:.2f} m from the setpoint")
            return self.update(t_s, pose, pose_age_s)
        if self.phase == "climb":
            if abs(pose.z_m - self.mission.takeoff_height_m) < c.climb_tolerance_m:
                self._next_step(t_s)
            elif t_s - self._t_phase > self.mission.takeoff_timeout_s:
                self.abort(t_s, f"climb to {self.mission.takeoff_height_m:g} m not done in "
                                f"{self.mission.takeoff_timeout_s:g} s")
                return self.update(t_s, pose, pose_age_s)
        elif self.phase == "step":
            s = self.current_step
            assert s is not None
            elapsed = t_s - self._t_phase
            if s.kind == "hold" and elapsed >= s.duration_s:
                self._next_step(t_s)
            elif s.kind == "goto":
                d = float(np.linalg.norm(pose.position - np.asarray(s.setpoint[:3])))
                dyaw = abs(float(wrap_angle(s.yaw_rad - pose.yaw_rad)))
                if d <= s.tolerance_m and dyaw <= s.yaw_tolerance_rad:
                    self._next_step(t_s)
                elif elapsed > s.timeout_s:
                    self.abort(t_s, f"step {self.step_index} (goto) not reached in {s.timeout_s:g} s "
                                    f"({d:.2f} m off)")
                    return self.update(t_s, pose, pose_age_s)
        if self.phase in ("land", "done"):
            return self.update(t_s, pose, pose_age_s)
        sp = self._setpoint()
        assert sp is not None
        if pose_age_s > c.hover_after_s:
            self.stale_ticks += 1
            return Decision(self.phase, None, "hover", sp, self.step_index)
        cmd = self.controller.update(pose, sp, dt)
        return Decision(self.phase, cmd, None, sp, self.step_index)

    def _leg_distance(self, pose: PoseSample) -> float:
        """Distance of the estimate to the straight leg from the previous setpoint to the current goto's."""
        i = self.step_index
        prev = (self.mission.steps[i - 1].setpoint if i > 0 else (0.0, 0.0, self.mission.takeoff_height_m, 0.0))
        a, b = np.asarray(prev[:3]), np.asarray(self.mission.steps[i].setpoint[:3])
        ab = b - a
        L2 = float(ab @ ab)
        s = 0.0 if L2 == 0 else float(np.clip((pose.position - a) @ ab / L2, 0.0, 1.0))
        return float(np.linalg.norm(pose.position - (a + s * ab)))

    def _next_step(self, t_s: float) -> None:
        nxt = self.step_index + 1 if self.phase == "step" else 0
        if nxt >= len(self.mission.steps):
            if self.mission.land:
                self._enter("land", t_s)
            else:
                self._enter("done", t_s)
            return
        self._enter("step", t_s, step=nxt)


__all__ = ["Command", "ControllerConfig", "Decision", "MissionRunner", "PoseSample", "PositionController",
           "RunnerConfig"]
