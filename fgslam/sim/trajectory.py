"""Smooth simulated drone trajectories ``T_world_body(t)`` with analytic derivatives.

A :class:`SimTrajectory` holds a C2 cubic spline of the body position in the world frame and a
:class:`scipy.spatial.transform.RotationSpline` of ``R_world_body``. Time is float seconds from 0
to :attr:`SimTrajectory.duration_s`; queries outside that interval are clamped to it (the drone
holds its first / last pose).

Builders produce drone-like motion: :func:`min_jerk_trajectory` moves through waypoints with
minimum-jerk position and yaw profiles and hold times, and (by default) derives roll and pitch
from the acceleration as a quadrotor does: its thrust ``m (a + g z_world)`` is along the body z
axis, so the body z axis is parallel to ``a + g z_world``. With FLU body axes and ZYX Euler
angles, accelerating forward (+x) gives a *positive* pitch (nose down) with
``tan(pitch) = a_x / g``, and accelerating left (+y) gives a *negative* roll.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from fgslam.errors import TrajectoryError
from fgslam.geometry import make_T, quat_wxyz_from_rot
from fgslam.types import Trajectory, s_to_ns

GRAVITY_MPS2 = 9.81


class SimTrajectory:
    """A smooth pose ``T_world_body(t)`` over ``[0, duration_s]`` with vectorised queries.

    Build it with :meth:`from_samples`, :meth:`from_tum`, :func:`min_jerk_trajectory` or
    :func:`static_trajectory`; ``name`` is free text for logs.
    """

    def __init__(self, position_spline: CubicSpline, rotation_spline: RotationSpline,
                 duration_s: float, name: str = "") -> None:
        if not (duration_s > 0.0 and math.isfinite(duration_s)):
            raise ValueError(f"trajectory duration must be positive and finite, got {duration_s}")
        self._pos = position_spline
        self._vel = position_spline.derivative(1)
        self._acc = position_spline.derivative(2)
        self._rot = rotation_spline
        self._duration_s = float(duration_s)
        self._period_s: float | None = None  # a repeated trajectory: the splines cover one lap of this length
        self.name = name

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_samples(cls, t_s: np.ndarray, positions_m: np.ndarray, rotations: Rotation | np.ndarray,
                     name: str = "") -> SimTrajectory:
        """Interpolate timed samples: positions (N, 3) and rotations (a Rotation or (N, 3, 3) matrices).

        Times must be strictly increasing; they are shifted so the trajectory starts at 0.
        """
        t = np.asarray(t_s, dtype=float).reshape(-1)
        p = np.asarray(positions_m, dtype=float).reshape(-1, 3)
        rot = rotations if isinstance(rotations, Rotation) else Rotation.from_matrix(np.asarray(rotations, float))
        if rot.single:
            raise ValueError("rotations must be a stack of N rotations, not a single one")
        if len(t) < 2:
            raise ValueError(f"a trajectory needs at least 2 samples, got {len(t)}")
        if len(p) != len(t) or len(rot) != len(t):
            raise ValueError(f"sample counts disagree: t {len(t)}, positions {len(p)}, rotations {len(rot)}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise ValueError("times and positions must be finite")
        if np.any(np.diff(t) <= 0.0):
            raise ValueError("sample times must be strictly increasing")
        t = t - t[0]
        return cls(CubicSpline(t, p, axis=0), RotationSpline(t, rot), float(t[-1]), name)

    @classmethod
    def from_tum(cls, path: str | Path) -> SimTrajectory:
        """Read a TUM trajectory file (``t x y z qx qy qz qw`` per row, seconds; ``#`` comments).

        Raises :class:`~fgslam.errors.TrajectoryError` (with the 1-based line number when a row is at
        fault) on an unreadable file, a malformed row, a non-increasing time, a quaternion whose norm
        is not within 1 % of 1, or fewer than 2 rows.
        """
        path = Path(path)
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise TrajectoryError(path, f"cannot read trajectory file: {exc}") from exc
        rows: list[list[float]] = []
        prev_t = -math.inf
        for lineno, raw in enumerate(text.splitlines(), start=1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            fields = line.replace(",", " ").split()
            if len(fields) != 8:
                raise TrajectoryError(path, f"expected 8 values 't x y z qx qy qz qw', got {len(fields)}", lineno)
            try:
                values = [float(f) for f in fields]
            except ValueError:
                raise TrajectoryError(path, f"non-numeric value in row: {line!r}", lineno) from None
            if not all(math.isfinite(v) for v in values):
                raise TrajectoryError(path, "non-finite value in row", lineno)
            if values[0] <= prev_t:
                raise TrajectoryError(path, f"time {values[0]} does not increase (previous {prev_t})", lineno)
            qnorm = math.sqrt(sum(v * v for v in values[4:8]))
            if abs(qnorm - 1.0) > 0.01:
                raise TrajectoryError(path, f"quaternion norm {qnorm:.6g} is not 1", lineno)
            prev_t = values[0]
            rows.append(values)
        if len(rows) < 2:
            raise TrajectoryError(path, f"a trajectory needs at least 2 rows, got {len(rows)}")
        data = np.asarray(rows)
        rot = Rotation.from_quat(data[:, 4:8])  # scalar-last (x, y, z, w), as TUM stores it
        return cls.from_samples(data[:, 0], data[:, 1:4], rot, name=path.stem)

    # ------------------------------------------------------------------ queries
    @property
    def duration_s(self) -> float:
        """Length of the trajectory in seconds (it starts at 0)."""
        return self._duration_s

    def _clamp(self, t_s: np.ndarray | float) -> np.ndarray:
        t = np.clip(np.asarray(t_s, dtype=float), 0.0, self._duration_s)
        if self._period_s is None:
            return t
        lap_t = np.mod(t, self._period_s)
        return np.where((lap_t == 0.0) & (t > 0.0), self._period_s, lap_t)  # a lap's end is its end, not 0

    def repeated(self, n: int) -> SimTrajectory:
        """This trajectory flown ``n`` times back to back (``n * duration_s`` long), e.g. for a long soak flight.

        It must end where it starts and at rest (within :data:`CLOSED_POSITION_TOLERANCE_M`,
        :data:`CLOSED_ANGLE_TOLERANCE_RAD` and :data:`CLOSED_SPEED_TOLERANCE_MPS`), or the laps would jump:
        ValueError otherwise.
        """
        if n < 1:
            raise ValueError(f"repeat count must be at least 1, got {n}")
        if self._period_s is not None:
            raise ValueError("the trajectory is already repeated")
        d = self._duration_s
        gap_m = float(np.linalg.norm(self._pos(d) - self._pos(0.0)))
        gap_rad = float((self._rot(d) * self._rot(0.0).inv()).magnitude())
        speed_mps = max(float(np.linalg.norm(self._vel(t))) for t in (0.0, d))
        if gap_m > CLOSED_POSITION_TOLERANCE_M or gap_rad > CLOSED_ANGLE_TOLERANCE_RAD or \
                speed_mps > CLOSED_SPEED_TOLERANCE_MPS:
            raise ValueError(f"only a closed trajectory can be repeated: it ends {gap_m:.3f} m and "
                             f"{math.degrees(gap_rad):.2f} deg from its start, moving at up to {speed_mps:.3f} m/s")
        out = copy.copy(self)
        out._duration_s = n * d
        out._period_s = d
        out.name = f"{self.name} x{n}" if n > 1 else self.name
        return out

    def moved(self, x_m: float, y_m: float, yaw_rad: float) -> SimTrajectory:
        """This trajectory started at another place of the world: every pose left-multiplied by the planar
        transform ``(x_m, y_m, yaw_rad)`` (a rotation about the world z axis, then a translation in x, y).

        Body-frame quantities (body velocity, angular velocity, roll, pitch) are unchanged; world-frame ones
        (position, velocity, acceleration, yaw) are moved. ``fgslam simulate --start``.
        """
        out = copy.copy(self)
        out._pos = _MovedVector(self._pos, x_m, y_m, yaw_rad, translate=True)
        out._vel = _MovedVector(self._vel, x_m, y_m, yaw_rad, translate=False)
        out._acc = _MovedVector(self._acc, x_m, y_m, yaw_rad, translate=False)
        out._rot = _MovedRotation(self._rot, yaw_rad)
        return out

    def position(self, t_s: np.ndarray | float) -> np.ndarray:
        """Body origin in the world frame (m), shape ``t.shape + (3,)``."""
        return self._pos(self._clamp(t_s))

    def velocity_world(self, t_s: np.ndarray | float) -> np.ndarray:
        """Velocity of the body origin in the world frame (m/s); zero outside the time range."""
        t = np.asarray(t_s, dtype=float)
        inside = ((t >= 0.0) & (t <= self._duration_s))[..., None]
        return np.where(inside, self._vel(self._clamp(t)), 0.0)

    def acceleration_world(self, t_s: np.ndarray | float) -> np.ndarray:
        """Acceleration of the body origin in the world frame (m/s^2); zero outside the time range."""
        t = np.asarray(t_s, dtype=float)
        inside = ((t >= 0.0) & (t <= self._duration_s))[..., None]
        return np.where(inside, self._acc(self._clamp(t)), 0.0)

    def velocity_body(self, t_s: np.ndarray | float) -> np.ndarray:
        """Velocity expressed in the body FLU frame, ``R_world_body^T v_world`` (m/s), shape (N, 3)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        return self.rotation(t).inv().apply(self.velocity_world(t))

    def rotation(self, t_s: np.ndarray | float) -> Rotation:
        """``R_world_body`` at the given time(s)."""
        return self._rot(self._clamp(t_s))

    def euler(self, t_s: np.ndarray | float) -> np.ndarray:
        """ZYX Euler angles ``(roll, pitch, yaw)`` (rad), shape (N, 3) for an array of times."""
        return self.rotation(np.atleast_1d(np.asarray(t_s, dtype=float))).as_euler("ZYX")[..., ::-1]

    def angular_velocity_body(self, t_s: np.ndarray | float) -> np.ndarray:
        """Angular velocity of the body relative to the world, in the body frame (rad/s)."""
        t = np.asarray(t_s, dtype=float)
        inside = ((t >= 0.0) & (t <= self._duration_s))[..., None]
        return np.where(inside, self._rot(self._clamp(t), 1), 0.0)

    def pose(self, t_s: float) -> np.ndarray:
        """4x4 ``T_world_body`` at one time."""
        return make_T(self.rotation(float(t_s)).as_matrix(), self.position(float(t_s)))

    def sample_times_s(self, rate_hz: float) -> np.ndarray:
        """Times ``k / rate_hz`` for ``k = 0, 1, ...`` up to and including ``duration_s``."""
        n = int(math.floor(self._duration_s * rate_hz + 1e-9)) + 1
        return np.arange(n) / rate_hz

    def to_trajectory(self, rate_hz: float = 120.0) -> Trajectory:
        """Sample into a :class:`fgslam.types.Trajectory` (t_ns of sample k = round(k * 1e9 / rate))."""
        t = self.sample_times_s(rate_hz)
        q = quat_wxyz_from_rot(self.rotation(t).as_matrix())
        t_ns = np.array([s_to_ns(k / rate_hz) for k in range(len(t))], dtype=np.int64)
        return Trajectory(t_ns, self.position(t), q, name=self.name)

    def path_length_m(self, rate_hz: float = 120.0) -> float:
        """Length of the position path sampled at ``rate_hz`` (m)."""
        p = self.position(self.sample_times_s(rate_hz))
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


class _MovedVector:
    """A world-frame vector spline (position or a derivative) rotated about z by ``yaw_rad`` and, for the
    position, translated by ``(x_m, y_m)``; called like the spline."""

    def __init__(self, spline: object, x_m: float, y_m: float, yaw_rad: float, translate: bool) -> None:
        self._spline = spline
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        self._R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self._t = np.array([x_m, y_m, 0.0]) if translate else np.zeros(3)

    def __call__(self, t_s: np.ndarray | float) -> np.ndarray:
        v = np.asarray(self._spline(t_s))  # type: ignore[operator]
        return v @ self._R.T + self._t


class _MovedRotation:
    """``R_world_body`` left-multiplied by a yaw rotation; the angular rate (order 1, body frame) is unchanged."""

    def __init__(self, spline: RotationSpline, yaw_rad: float) -> None:
        self._spline = spline
        self._Rz = Rotation.from_euler("z", yaw_rad)

    def __call__(self, t_s: np.ndarray | float, order: int = 0) -> Rotation | np.ndarray:
        if order == 0:
            return self._Rz * self._spline(t_s)
        return self._spline(t_s, order)


# a trajectory repeated by SimTrajectory.repeated must end this close to its start, this slow
CLOSED_POSITION_TOLERANCE_M = 0.01
CLOSED_ANGLE_TOLERANCE_RAD = math.radians(1.0)
CLOSED_SPEED_TOLERANCE_MPS = 0.01


# ---------------------------------------------------------------------- builders
@dataclass(frozen=True)
class Waypoint:
    """A target of one minimum-jerk segment.

    ``position_m`` and ``yaw_rad`` (absolute, not wrapped: 2*pi is a full turn) are reached after
    ``move_s`` seconds; when ``move_s`` is None the duration is chosen so the peak speed is
    ``max_speed_mps`` and the peak yaw rate ``max_yaw_rate_radps``. The drone then holds for ``hold_s``.
    """

    position_m: tuple[float, float, float]
    yaw_rad: float = 0.0
    hold_s: float = 1.0
    move_s: float | None = None
    max_speed_mps: float = 0.5
    max_yaw_rate_radps: float = 0.5


@dataclass(frozen=True)
class HoverOscillation:
    """Small seeded hovering motion added to a trajectory: a sum of a few low-frequency sinusoids.

    Each axis gets ``n_components`` sinusoids of random frequency in ``[min_freq_hz, max_freq_hz]``
    and phase; their amplitudes are scaled so the axis's RMS is ``amplitude_m / sqrt(2)`` (a single
    sinusoid of amplitude ``amplitude_m``). ``z_amplitude_m`` and ``yaw_amplitude_rad`` work the same.
    The oscillation is shifted to be zero at t = 0, so the trajectory still starts where asked.
    """

    amplitude_m: float = 0.03
    z_amplitude_m: float = 0.02
    yaw_amplitude_rad: float = math.radians(1.0)
    n_components: int = 3
    min_freq_hz: float = 0.05
    max_freq_hz: float = 0.4


def _min_jerk_profile(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Minimum-jerk blend s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 and its first two derivatives in tau."""
    s = tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)
    ds = 30.0 * tau ** 2 * (1.0 - tau) ** 2
    dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau)
    return s, ds, dds


def _sinusoid_sum(t: np.ndarray, amplitude: float, osc: HoverOscillation, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Value, first and second derivative of one seeded sum of sinusoids, zero at t = 0."""
    k = max(int(osc.n_components), 1)
    freqs = rng.uniform(osc.min_freq_hz, osc.max_freq_hz, k)
    phases = rng.uniform(0.0, 2.0 * np.pi, k)
    weights = rng.uniform(0.5, 1.0, k)
    amps = amplitude * weights / np.sqrt(np.sum(weights ** 2))
    w = 2.0 * np.pi * freqs
    arg = np.outer(t, w) + phases
    x = np.sin(arg) @ amps - np.sin(phases) @ amps
    dx = np.cos(arg) @ (amps * w)
    ddx = -np.sin(arg) @ (amps * w ** 2)
    return x, dx, ddx


def attitude_from_acceleration(acceleration_world_mps2: np.ndarray, yaw_rad: np.ndarray,
                               gravity_mps2: float = GRAVITY_MPS2) -> Rotation:
    """Quadrotor attitude with body z along ``a + g z_world`` and ZYX Euler yaw ``yaw_rad``.

    ``x_body = normalize(y_c x z_body)`` with ``y_c = (-sin yaw, cos yaw, 0)``, then
    ``y_body = z_body x x_body``; ``x_body`` stays in the vertical plane of the heading, so the ZYX
    yaw of the result is exactly ``yaw_rad``.
    """
    a = np.asarray(acceleration_world_mps2, dtype=float).reshape(-1, 3)
    yaw = np.asarray(yaw_rad, dtype=float).reshape(-1)
    thrust = a + np.array([0.0, 0.0, gravity_mps2])
    norm = np.linalg.norm(thrust, axis=1, keepdims=True)
    if np.any(thrust[:, 2] <= 0.0):
        raise ValueError("downward acceleration at or beyond free fall: the attitude is undefined")
    z_b = thrust / norm
    y_c = np.stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)], axis=1)
    x_b = np.cross(y_c, z_b)
    x_b /= np.linalg.norm(x_b, axis=1, keepdims=True)
    y_b = np.cross(z_b, x_b)
    return Rotation.from_matrix(np.stack([x_b, y_b, z_b], axis=2))


def min_jerk_trajectory(start_position_m: Sequence[float], waypoints: Sequence[Waypoint], *,
                        start_yaw_rad: float = 0.0, initial_hold_s: float = 1.0,
                        oscillation: HoverOscillation | None = None, rng: np.random.Generator | None = None,
                        attitude_from_accel: bool = True, sample_rate_hz: float = 100.0,
                        gravity_mps2: float = GRAVITY_MPS2, name: str = "") -> SimTrajectory:
    """Drone-like trajectory: hold, then minimum-jerk moves (position and yaw) through ``waypoints``.

    Position, velocity and acceleration are computed analytically on a ``sample_rate_hz`` grid
    (plus the hover ``oscillation``, which needs ``rng``); roll and pitch follow from the
    acceleration (``attitude_from_accel``) or stay zero. Both are then splined.
    """
    if oscillation is not None and rng is None:
        raise ValueError("a hover oscillation needs an rng")
    start = np.asarray(start_position_m, dtype=float).reshape(3)
    # Segment table: (t0, duration, p0, p1, yaw0, yaw1); holds are segments with p0 == p1.
    segments: list[tuple[float, float, np.ndarray, np.ndarray, float, float]] = []
    t_now, p_now, yaw_now = 0.0, start, float(start_yaw_rad)
    if initial_hold_s > 0.0:
        segments.append((t_now, initial_hold_s, p_now, p_now, yaw_now, yaw_now))
        t_now += initial_hold_s
    for wp in waypoints:
        p_next = np.asarray(wp.position_m, dtype=float).reshape(3)
        dist = float(np.linalg.norm(p_next - p_now))
        dyaw = abs(wp.yaw_rad - yaw_now)
        move = wp.move_s
        if move is None:  # minimum-jerk peak rate is 1.875 x the mean rate
            move = max(1.875 * dist / wp.max_speed_mps, 1.875 * dyaw / wp.max_yaw_rate_radps, 0.5)
        if move <= 0.0:
            raise ValueError(f"waypoint move time must be positive, got {move}")
        segments.append((t_now, move, p_now, p_next, yaw_now, wp.yaw_rad))
        t_now += move
        p_now, yaw_now = p_next, float(wp.yaw_rad)
        if wp.hold_s > 0.0:
            segments.append((t_now, wp.hold_s, p_now, p_now, yaw_now, yaw_now))
            t_now += wp.hold_s
    duration = t_now
    if duration <= 0.0:
        raise ValueError("trajectory has zero duration: give an initial hold or waypoints")

    n = int(math.ceil(duration * sample_rate_hz)) + 1
    t = np.linspace(0.0, duration, n)
    pos = np.repeat(start[None, :], n, axis=0)
    vel = np.zeros((n, 3))
    acc = np.zeros((n, 3))
    yaw = np.full(n, float(start_yaw_rad))
    for t0, dur, p0, p1, y0, y1 in segments:
        sel = t >= t0 - 1e-12
        tau = np.clip((t[sel] - t0) / dur, 0.0, 1.0)
        s, ds, dds = _min_jerk_profile(tau)
        moving = (tau < 1.0)[:, None]
        pos[sel] = p0 + s[:, None] * (p1 - p0)
        vel[sel] = np.where(moving, ds[:, None] * (p1 - p0) / dur, 0.0)
        acc[sel] = np.where(moving, dds[:, None] * (p1 - p0) / dur ** 2, 0.0)
        yaw[sel] = y0 + s * (y1 - y0)
    if oscillation is not None:
        assert rng is not None
        for axis, amp in ((0, oscillation.amplitude_m), (1, oscillation.amplitude_m), (2, oscillation.z_amplitude_m)):
            x, dx, ddx = _sinusoid_sum(t, amp, oscillation, rng)
            pos[:, axis] += x
            vel[:, axis] += dx
            acc[:, axis] += ddx
        yaw = yaw + _sinusoid_sum(t, oscillation.yaw_amplitude_rad, oscillation, rng)[0]
    if attitude_from_accel:
        rot = attitude_from_acceleration(acc, yaw, gravity_mps2)
    else:
        rot = Rotation.from_euler("z", yaw[:, None])
    # Clamped end conditions carry the analytic start/end velocities into the spline.
    spline = CubicSpline(t, pos, axis=0, bc_type=((1, vel[0]), (1, vel[-1])))
    return SimTrajectory(spline, RotationSpline(t, rot), duration, name)


def static_trajectory(position_m: Sequence[float], duration_s: float, yaw_rad: float = 0.0,
                      name: str = "") -> SimTrajectory:
    """A body held perfectly still at ``position_m`` with level attitude and yaw ``yaw_rad``."""
    p = np.asarray(position_m, dtype=float).reshape(1, 3)
    t = np.array([0.0, float(duration_s)])
    rot = Rotation.from_euler("z", [[yaw_rad], [yaw_rad]])
    return SimTrajectory.from_samples(t, np.repeat(p, 2, axis=0), rot, name)
