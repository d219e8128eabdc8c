"""A loosely coupled EKF: the fusion most users would otherwise pick (the ``ekf`` method).

State (8): position ``p_world`` (3) [m], yaw [rad], navdata body-velocity bias ``b_v`` (3) [m/s] and
yaw-rate bias ``b_wz`` [rad/s]. Roll and pitch are not estimated: the AHRS's (navdata and attitude stream)
are taken as they are, as every AR.Drone user does.

* **Prediction** (inputs held between samples, zero-order): ``p' = R(roll, pitch, yaw) (v_nav - b_v)``,
  ``yaw' = wz_nav - b_wz`` with ``wz_nav`` the rate of change of the navdata yaw; biases random-walk.
* **Updates**: the sonar range (tilt-compensated, chi-square gated against its outliers) on z; the visual
  pose (the ``vo`` method's PnP pose) on x, y, z and yaw, at its image's capture time.
* **Delayed measurements** (a visual pose arrives ``visual_delay_s`` after its image) are handled by
  state-history replay, as robot_localization's ``smooth_lagged_data``: every event (input or measurement)
  and the filter state after it are kept for ``history_s``; a measurement older than the newest event
  rewinds the filter to the last state before it, is inserted, and the later events are re-applied.
  Processing a log with delays therefore gives the same final state as processing it in time order.

``ekf-fe`` is the same filter fed the new front-end's PnP poses, arriving by the latency model of
:mod:`fgslam.backend.latency` (``arrival_ns``). One pose is published per navdata sample, as the filter held it
then. :class:`Ekf` is the filter,
:class:`LaggedEkf` the history/replay around it, :func:`run_ekf` the method on a log.
"""

from __future__ import annotations

import bisect
import math
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from fgslam.backend.baseline_config import EkfConfig
from fgslam.errors import FgslamError
from fgslam.geometry import make_T, rot_from_euler, wrap_angle
from fgslam.types import PoseEstimate, Sensor

if TYPE_CHECKING:
    from fgslam.backend.method import MethodOutput
    from fgslam.config import Config
    from fgslam.frontend.vo2016 import VisualPose
    from fgslam.io.logformat import LogReader

N_STATE = 8
IX_P = slice(0, 3)
IX_YAW = 3
IX_BV = slice(4, 7)
IX_BWZ = 7


class NavInput(NamedTuple):
    """A navdata sample: body (FLU) velocity [m/s], AHRS roll, pitch, yaw [rad], onboard altitude [m]."""

    vx_mps: float
    vy_mps: float
    vz_mps: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    altitude_m: float


class AttitudeInput(NamedTuple):
    """An AHRS roll/pitch sample [rad] (held as the attitude used to rotate velocities)."""

    roll_rad: float
    pitch_rad: float


class SonarMeasurement(NamedTuple):
    """Raw ultrasonic range along the body -z axis [m]."""

    range_m: float


class VisualMeasurement(NamedTuple):
    """A visual pose's x, y, z [m] and yaw [rad]."""

    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float


EventData = NavInput | AttitudeInput | SonarMeasurement | VisualMeasurement
# order of events at equal stamps
_PRIORITY: dict[type, int] = {NavInput: 0, AttitudeInput: 1, SonarMeasurement: 2, VisualMeasurement: 3}


class Event(NamedTuple):
    """Something the filter consumes at ``t_ns`` (its capture time)."""

    t_ns: int
    data: EventData

    @property
    def key(self) -> tuple[int, int]:
        return (self.t_ns, _PRIORITY[type(self.data)])


def _rot_y_x(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """``Ry(pitch) Rx(roll)``."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    return np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])


class Ekf:
    """The filter itself, events in time order (no history). ``None`` state until the first navdata."""

    def __init__(self, config: EkfConfig | None = None) -> None:
        self.config = config or EkfConfig()
        self.x = np.zeros(N_STATE)
        self.P = np.eye(N_STATE)
        self.t_ns: int | None = None
        self.v_body_mps = np.zeros(3)
        self.wz_radps = 0.0
        self.roll_rad = 0.0
        self.pitch_rad = 0.0
        self._nav_yaw_rad: float | None = None
        self._nav_t_ns: int | None = None
        self.vz_reported = False
        self.counts = {"sonar_used": 0, "sonar_gated": 0, "visual_used": 0, "visual_gated": 0,
                       "before_navdata": 0}

    @property
    def initialised(self) -> bool:
        return self.t_ns is not None

    def copy_state(self) -> tuple[Any, ...]:
        """Everything that evolves, for the history."""
        return (self.x.copy(), self.P.copy(), self.t_ns, self.v_body_mps.copy(), self.wz_radps, self.roll_rad,
                self.pitch_rad, self._nav_yaw_rad, self._nav_t_ns, self.vz_reported, dict(self.counts))

    def restore_state(self, s: tuple[Any, ...]) -> None:
        """Go back to a state from :meth:`copy_state`."""
        (x, P, self.t_ns, v, self.wz_radps, self.roll_rad, self.pitch_rad, self._nav_yaw_rad,
         self._nav_t_ns, self.vz_reported, counts) = s
        self.x = x.copy()
        self.P = P.copy()
        self.v_body_mps = v.copy()
        self.counts = dict(counts)

    # -- steps ----------------------------------------------------------------------------------------
    def apply(self, ev: Event) -> None:
        """Consume one event: predict to its time, then use it."""
        d = ev.data
        if not self.initialised:
            if isinstance(d, NavInput):
                self._initialise(ev.t_ns, d)
            else:
                self.counts["before_navdata"] += 1
            return
        self.predict_to(ev.t_ns)
        if isinstance(d, NavInput):
            self._set_input(ev.t_ns, d)
        elif isinstance(d, AttitudeInput):
            self.roll_rad, self.pitch_rad = d.roll_rad, d.pitch_rad
        elif isinstance(d, SonarMeasurement):
            if self.config.use_sonar:
                self._update_sonar(d)
        else:
            self._update_visual(d)

    def _initialise(self, t_ns: int, nav: NavInput) -> None:
        c = self.config
        self.t_ns = t_ns
        # the world frame starts at x = y = 0 with the navdata yaw (as the vo's first keyframe)
        self.x = np.zeros(N_STATE)
        self.x[2] = nav.altitude_m
        self.x[IX_YAW] = nav.yaw_rad
        self.P = np.diag([1e-6, 1e-6, 0.1**2, 1e-6, c.velocity_bias0_mps**2, c.velocity_bias0_mps**2,
                          c.velocity_bias0_mps**2, c.yaw_rate_bias0_radps**2])
        self._nav_yaw_rad = nav.yaw_rad
        self._nav_t_ns = t_ns
        self.v_body_mps = np.array([nav.vx_mps, nav.vy_mps, nav.vz_mps])
        self.vz_reported = nav.vz_mps != 0.0
        self.wz_radps = 0.0
        self.roll_rad, self.pitch_rad = nav.roll_rad, nav.pitch_rad

    def _set_input(self, t_ns: int, nav: NavInput) -> None:
        assert self._nav_yaw_rad is not None and self._nav_t_ns is not None
        dt_s = (t_ns - self._nav_t_ns) / 1e9
        if dt_s > 0:
            dyaw = float(wrap_angle(nav.yaw_rad - self._nav_yaw_rad))
            # the interval just predicted used the rate of the one before: its yaw takes the measured increment
            # instead (with irregular stamps, rate x next interval turns the navdata yaw noise into a random walk)
            self.x[IX_YAW] = float(wrap_angle(self.x[IX_YAW] + dyaw - self.wz_radps * dt_s))
            self.wz_radps = dyaw / dt_s
        self._nav_yaw_rad = nav.yaw_rad
        self._nav_t_ns = t_ns
        self.v_body_mps = np.array([nav.vx_mps, nav.vy_mps, nav.vz_mps])
        self.vz_reported = self.vz_reported or nav.vz_mps != 0.0
        self.roll_rad, self.pitch_rad = nav.roll_rad, nav.pitch_rad

    def predict_to(self, t_ns: int) -> None:
        """Propagate the state with the held inputs up to ``t_ns``."""
        assert self.t_ns is not None
        dt = (t_ns - self.t_ns) / 1e9
        if dt <= 0:
            return
        c = self.config
        yaw = float(self.x[IX_YAW])
        cy, sy = math.cos(yaw), math.sin(yaw)
        Ryz = _rot_y_x(self.roll_rad, self.pitch_rad)
        R = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]]) @ Ryz
        dR = np.array([[-sy, -cy, 0.0], [cy, -sy, 0.0], [0.0, 0.0, 0.0]]) @ Ryz  # d R / d yaw
        v = self.v_body_mps - self.x[IX_BV]
        self.x[IX_P] += R @ v * dt
        self.x[IX_YAW] = float(wrap_angle(yaw + (self.wz_radps - self.x[IX_BWZ]) * dt))
        F = np.eye(N_STATE)
        F[IX_P, IX_YAW] = dR @ v * dt
        F[IX_P, IX_BV] = -R * dt
        F[IX_YAW, IX_BWZ] = -dt
        vz_noise = c.vz_noise_mps if self.vz_reported else max(c.vz_noise_mps, c.vz_unreported_noise_mps)
        Qv = R @ np.diag([c.velocity_noise_mps**2, c.velocity_noise_mps**2, vz_noise**2]) @ R.T
        Q = np.zeros((N_STATE, N_STATE))
        Q[IX_P, IX_P] = Qv * dt
        Q[IX_YAW, IX_YAW] = c.yaw_rate_noise_radps**2 * dt
        Q[IX_BV, IX_BV] = np.eye(3) * c.velocity_bias_rw_mps_per_sqrt_s**2 * dt
        Q[IX_BWZ, IX_BWZ] = c.yaw_rate_bias_rw_radps_per_sqrt_s**2 * dt
        self.P = F @ self.P @ F.T + Q
        self.t_ns = t_ns

    def _update(self, innovation: np.ndarray, H: np.ndarray, Rm: np.ndarray, gate_chi2: float) -> bool:
        S = H @ self.P @ H.T + Rm
        S_inv = np.linalg.inv(S)
        if gate_chi2 > 0 and float(innovation @ S_inv @ innovation) > gate_chi2:
            return False
        K = self.P @ H.T @ S_inv
        self.x = self.x + K @ innovation
        self.x[IX_YAW] = float(wrap_angle(self.x[IX_YAW]))
        IKH = np.eye(N_STATE) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ Rm @ K.T  # Joseph form
        return True

    def _update_sonar(self, m: SonarMeasurement) -> None:
        c = self.config
        height_m = m.range_m * math.cos(self.roll_rad) * math.cos(self.pitch_rad)
        H = np.zeros((1, N_STATE))
        H[0, 2] = 1.0
        ok = self._update(np.array([height_m - self.x[2]]), H, np.array([[c.sonar_sigma_m**2]]), c.sonar_gate_chi2)
        self.counts["sonar_used" if ok else "sonar_gated"] += 1

    def _update_visual(self, m: VisualMeasurement) -> None:
        c = self.config
        H = np.zeros((4, N_STATE))
        H[0, 0] = H[1, 1] = H[2, 2] = H[3, IX_YAW] = 1.0
        innovation = np.array([m.x_m - self.x[0], m.y_m - self.x[1], m.z_m - self.x[2],
                               float(wrap_angle(m.yaw_rad - self.x[IX_YAW]))])
        Rm = np.diag([c.visual_sigma_xy_m**2, c.visual_sigma_xy_m**2, c.visual_sigma_z_m**2,
                      c.visual_sigma_yaw_rad**2])
        ok = self._update(innovation, H, Rm, c.visual_gate_chi2)
        self.counts["visual_used" if ok else "visual_gated"] += 1

    def pose(self) -> np.ndarray:
        """``T_world_body``: estimated position and yaw, AHRS roll and pitch."""
        return make_T(rot_from_euler(self.roll_rad, self.pitch_rad, self.x[IX_YAW]), self.x[IX_P])


class LaggedEkf:
    """:class:`Ekf` with a state history: late measurements rewind, are inserted and the later events re-applied.

    :meth:`process` takes events in *arrival* order and returns the published pose for a navdata input
    that is the newest event (``None`` otherwise).
    """

    def __init__(self, config: EkfConfig | None = None) -> None:
        self.config = config or EkfConfig()
        self.ekf = Ekf(self.config)
        self._events: list[Event] = []
        self._keys: list[tuple[int, int]] = []
        self._states: list[tuple[Any, ...]] = []  # filter state *after* each event
        self.replays = 0
        self.replayed_events = 0
        self.too_old = 0

    def process(self, ev: Event) -> PoseEstimate | None:
        """Consume one event (possibly older than the newest); a navdata input gives the published pose."""
        key = ev.key
        if not self._keys or key >= self._keys[-1]:
            self.ekf.apply(ev)
            self._push(ev)
            self._trim(ev.t_ns)
            if isinstance(ev.data, NavInput) and self.ekf.initialised:
                return PoseEstimate(ev.t_ns, self.ekf.pose())
            return None
        # a late event: rewind to the state before it, insert it, re-apply the later events
        i = bisect.bisect_right(self._keys, key)
        if i == 0:
            self.too_old += 1
            return None
        self.ekf.restore_state(self._states[i - 1])
        later = self._events[i:]
        del self._events[i:], self._keys[i:], self._states[i:]
        self.replays += 1
        self.replayed_events += len(later)
        for e in (ev, *later):
            self.ekf.apply(e)
            self._push(e)
        return None

    def _push(self, ev: Event) -> None:
        self._events.append(ev)
        self._keys.append(ev.key)
        self._states.append(self.ekf.copy_state())

    def _trim(self, now_ns: int) -> None:
        horizon_ns = now_ns - int(self.config.history_s * 1e9)
        n = bisect.bisect_left(self._keys, (horizon_ns, -1))
        if n > 1:
            del self._events[:n - 1], self._keys[:n - 1], self._states[:n - 1]

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Current ``(x, P)``."""
        return self.ekf.x.copy(), self.ekf.P.copy()


def log_events(reader: LogReader, visual: Sequence[VisualPose], config: EkfConfig,
               arrival_ns: Sequence[int] | None = None) -> list[tuple[int, Event]]:
    """Every event of a log with its *arrival* time, in arrival order.

    Navdata, attitude and sonar arrive when captured; a visual pose ``visual_delay_s`` after its image, or at
    ``arrival_ns[k]`` when given (one per pose of ``visual``, the latency model of :mod:`fgslam.backend.latency`).
    """
    from fgslam.backend.replace import RateLimiter, yaw_of

    out: list[tuple[int, int, Event]] = []
    t_nav = reader.times(Sensor.NAVDATA).tolist()
    nav = reader.values(Sensor.NAVDATA)
    for t, row in zip(t_nav, nav, strict=True):
        out.append((t, 0, Event(t, NavInput(*(float(v) for v in row[:7])))))
    for t, row in zip(reader.times(Sensor.ATTITUDE).tolist(), reader.values(Sensor.ATTITUDE), strict=True):
        out.append((t, 1, Event(t, AttitudeInput(float(row[0]), float(row[1])))))
    for t, row in zip(reader.times(Sensor.ALTITUDE).tolist(), reader.values(Sensor.ALTITUDE), strict=True):
        if math.isfinite(float(row[0])):
            out.append((t, 2, Event(t, SonarMeasurement(float(row[0])))))
    limiter = RateLimiter(config.visual_rate_hz)
    delay_ns = int(round(config.visual_delay_s * 1e9))
    arrive = list(arrival_ns) if arrival_ns is not None else [int(v.t_ns) + delay_ns for v in visual]
    if len(arrive) != len(visual):
        raise FgslamError(f"ekf: {len(arrive)} arrival times for {len(visual)} visual poses")
    for k in sorted(range(len(visual)), key=lambda k: int(visual[k].t_ns)):
        v = visual[k]
        if not limiter.keep(int(v.t_ns)):
            continue
        T = v.T_world_body
        out.append((int(arrive[k]), 3, Event(int(v.t_ns), VisualMeasurement(
            float(T[0, 3]), float(T[1, 3]), float(T[2, 3]), yaw_of(T)))))
    out.sort(key=lambda a: (a[0], a[1]))
    return [(a, e) for a, _, e in out]


def fuse_ekf(events: Sequence[tuple[int, Event]], config: EkfConfig | None = None
             ) -> tuple[list[PoseEstimate], dict[str, Any]]:
    """Run :class:`LaggedEkf` on ``(arrival_t_ns, event)`` pairs in arrival order; published poses and counters."""
    f = LaggedEkf(config)
    out: list[PoseEstimate] = []
    for _, ev in events:
        p = f.process(ev)
        if p is not None:
            out.append(p)
    stats: dict[str, Any] = dict(f.ekf.counts)
    stats.update({"replays": f.replays, "replayed_events": f.replayed_events, "measurements_too_old": f.too_old})
    return out, stats


def run_ekf(reader: LogReader, config: Config, visual: Sequence[VisualPose] | None = None,
            arrival_ns: Sequence[int] | None = None, name: str = "ekf") -> MethodOutput:
    """The ``ekf`` method on a log: its visual poses (computed with ``config.vo`` unless given), navdata, sonar;
    ``arrival_ns``: when each visual pose arrives (default: ``ekf.visual_delay_s`` after its image)."""
    from fgslam.backend.method import MethodOutput
    from fgslam.frontend.vo2016 import visual_poses
    from fgslam.io.tum import trajectory_from_poses

    if len(reader.times(Sensor.NAVDATA)) == 0:
        raise FgslamError(f"{reader.path}: the ekf method needs a navdata stream")
    t0 = time.perf_counter()
    if visual is None:
        visual = visual_poses(reader, config.vo)
    t1 = time.perf_counter()
    poses, stats = fuse_ekf(log_events(reader, visual, config.ekf, arrival_ns), config.ekf)
    stats["fusion_wall_s"] = time.perf_counter() - t1
    stats["frontend_wall_s"] = t1 - t0
    traj = trajectory_from_poses([p.t_ns for p in poses], [p.T_world_body for p in poses], name=name)
    return MethodOutput(traj, stats)


__all__ = ["AttitudeInput", "Ekf", "EkfConfig", "Event", "LaggedEkf", "NavInput", "SonarMeasurement",
           "VisualMeasurement", "fuse_ekf", "log_events", "run_ekf"]
