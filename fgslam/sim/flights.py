"""Seeded random flights of a small indoor drone: smooth minimum-jerk waypoint flights, deterministic in the seed.

:func:`random_flight` draws a :class:`Flight` (the ``smooth`` generator): a take-off hover of 1-3 s at the origin
heading +x, then moves to a few waypoints inside a 4 m x 4 m area (x -1..3 m, y -2..2 m, heights 0.6-1.5 m),
turns in place and with the moves, short holds, and a final hover of 1-3 s; it starts and ends at rest. Every
move is a minimum-jerk segment of :func:`fgslam.sim.trajectory.min_jerk_trajectory` whose time keeps its peak
speed <= ``max_speed_mps``, its peak acceleration <= ``max_accel_mps2`` and its peak yaw rate <=
``max_yaw_rate_radps``; the moves are then slowed evenly so that the flight lasts exactly ``duration_s``. Roll
and pitch follow from the acceleration (a quadrotor's attitude).

:meth:`Flight.tum_text` / :meth:`Flight.write_tum` give the TUM file (``t x y z qx qy qz qw``) that
``fgslam simulate --trajectory`` and a bench suite's ``trajectories`` fly; a suite's ``flights`` key
(docs/bench.md) names generated flights by seed and writes these files itself.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgslam.sim.trajectory import SimTrajectory, Waypoint, min_jerk_trajectory

# the generators a suite's ``flights: {generator: ...}`` may name
GENERATORS: tuple[str, ...] = ("smooth",)
# the peak of a minimum-jerk blend's first / second derivative in tau (speed = 1.875 d / T, accel = 5.7735 d / T^2)
_PEAK_RATE = 1.875
_PEAK_ACCEL = 10.0 / math.sqrt(3.0)


@dataclass(frozen=True)
class FlightSpec:
    """What a ``smooth`` flight may do (the defaults: a small indoor drone in a 4 m x 4 m room)."""

    duration_s: float = 40.0
    x_range_m: tuple[float, float] = (-1.0, 3.0)
    y_range_m: tuple[float, float] = (-2.0, 2.0)
    z_range_m: tuple[float, float] = (0.6, 1.5)
    max_speed_mps: float = 0.8
    max_accel_mps2: float = 0.5
    max_yaw_rate_radps: float = 0.6
    takeoff_hover_s: tuple[float, float] = (1.0, 3.0)
    final_hover_s: tuple[float, float] = (1.0, 3.0)
    hold_s: tuple[float, float] = (0.0, 1.5)  # a hold after each move
    min_move_m: float = 0.8  # a translation goes at least this far
    turn_in_place_p: float = 0.3  # the chance that a step is a yaw turn in place rather than a move
    min_move_s: float = 1.5


@dataclass(frozen=True)
class Flight:
    """A generated flight: its seed, its spec, the start and the waypoints (``min_jerk_trajectory``'s)."""

    seed: int
    spec: FlightSpec
    start_m: tuple[float, float, float]
    takeoff_hover_s: float
    waypoints: tuple[Waypoint, ...]
    generator: str = "smooth"
    name: str = field(default="")

    def rows(self) -> list[tuple[float, float, float, float, float]]:
        """The knots as ``(t_s, x, y, z, yaw_deg)`` rows (the form of benchmarks/compare.py's OWN_WAYPOINTS)."""
        t, (x, y, z) = 0.0, self.start_m
        out = [(0.0, x, y, z, 0.0)]
        if self.takeoff_hover_s > 0:
            t += self.takeoff_hover_s
            out.append((t, x, y, z, 0.0))
        for wp in self.waypoints:
            assert wp.move_s is not None
            t += wp.move_s
            out.append((t, *wp.position_m, math.degrees(wp.yaw_rad)))
            if wp.hold_s > 0:
                t += wp.hold_s
                out.append((t, *wp.position_m, math.degrees(wp.yaw_rad)))
        return out

    def trajectory(self, sample_rate_hz: float = 100.0) -> SimTrajectory:
        """The flight as a :class:`SimTrajectory` (attitude from the acceleration)."""
        return min_jerk_trajectory(self.start_m, list(self.waypoints), start_yaw_rad=0.0,
                                   initial_hold_s=self.takeoff_hover_s, sample_rate_hz=sample_rate_hz,
                                   name=self.name)

    def tum_text(self, rate_hz: float = 50.0) -> str:
        """The TUM text of the flight sampled at ``rate_hz`` (``t x y z qx qy qz qw``, seconds; a ``#`` header)."""
        traj = self.trajectory()
        t = traj.sample_times_s(rate_hz)
        p = traj.position(t)
        q = traj.rotation(t).as_quat()  # x, y, z, w: TUM's order
        lines = [f"# fgslam {self.generator} flight, seed {self.seed}, {self.spec.duration_s:g} s "
                 "(fgslam.sim.flights.random_flight)"]
        lines += [f"{ti:.4f} {pi[0]:.6f} {pi[1]:.6f} {pi[2]:.6f} {qi[0]:.9f} {qi[1]:.9f} {qi[2]:.9f} {qi[3]:.9f}"
                  for ti, pi, qi in zip(t, p, q, strict=True)]
        return "\n".join(lines) + "\n"

    def write_tum(self, path: str | Path, rate_hz: float = 50.0) -> Path:
        """Write :meth:`tum_text` to ``path``; the path."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(self.tum_text(rate_hz))
        return p


def _move_time(dist_m: float, dyaw_rad: float, spec: FlightSpec) -> float:
    """The shortest minimum-jerk move time within the speed, acceleration and yaw-rate limits."""
    return max(_PEAK_RATE * dist_m / spec.max_speed_mps, math.sqrt(_PEAK_ACCEL * dist_m / spec.max_accel_mps2),
               _PEAK_RATE * dyaw_rad / spec.max_yaw_rate_radps, spec.min_move_s)


def random_flight(seed: int, duration_s: float = 40.0, spec: FlightSpec | None = None) -> Flight:
    """A ``smooth`` flight drawn from ``seed`` (``numpy.random.default_rng(seed)``), ``duration_s`` long.

    The same seed, duration and spec always give the same flight. See the module docstring for its shape."""
    spec = spec if spec is not None else FlightSpec()
    spec = FlightSpec(**{**spec.__dict__, "duration_s": float(duration_s)})
    if not spec.duration_s >= spec.takeoff_hover_s[1] + spec.final_hover_s[1] + 2 * spec.min_move_s:
        raise ValueError(f"a flight of {duration_s} s is too short for its hovers and one move")
    rng = np.random.default_rng(seed)
    lo = np.array([spec.x_range_m[0], spec.y_range_m[0], spec.z_range_m[0]])
    hi = np.array([spec.x_range_m[1], spec.y_range_m[1], spec.z_range_m[1]])
    z0 = float(rng.uniform(spec.z_range_m[0], min(spec.z_range_m[1], spec.z_range_m[0] + 0.5)))
    start = np.array([0.0, 0.0, z0])
    takeoff = float(rng.uniform(*spec.takeoff_hover_s))
    final = float(rng.uniform(*spec.final_hover_s))
    budget = spec.duration_s - takeoff - final
    # (position, yaw, move_s, hold_s) of each step, drawn until the next would not fit
    steps: list[tuple[np.ndarray, float, float, float]] = []
    p, yaw, used = start, 0.0, 0.0
    while True:
        if steps and rng.uniform() < spec.turn_in_place_p:
            p_next = p
            turn = float(rng.choice([-1.0, 1.0]) * rng.uniform(math.radians(45), math.radians(180)))
        else:
            for _ in range(100):
                p_next = rng.uniform(lo, hi)
                if np.linalg.norm(p_next[:2] - p[:2]) >= spec.min_move_m:
                    break
            turn = float(rng.uniform(-math.radians(60), math.radians(60))) if rng.uniform() < 0.5 else 0.0
        move = _move_time(float(np.linalg.norm(p_next - p)), abs(turn), spec)
        hold = float(rng.uniform(*spec.hold_s))
        if used + move + hold > budget:
            break
        steps.append((p_next, yaw + turn, move, hold))
        p, yaw, used = p_next, yaw + turn, used + move + hold
    if not steps:  # not even one move fits: a straight move over the whole budget
        p_next = rng.uniform(lo, hi)
        steps.append((p_next, 0.0, budget, 0.0))
    # the time left over slows every move evenly (speeds only drop), and the last hold becomes the final hover
    moves = sum(s[2] for s in steps)
    holds = sum(s[3] for s in steps[:-1])
    scale = (budget - holds) / moves
    waypoints = [Waypoint(tuple(float(v) for v in pos), yaw_rad=float(y), move_s=m * scale,  # type: ignore[arg-type]
                          hold_s=h if i < len(steps) - 1 else final)
                 for i, (pos, y, m, h) in enumerate(steps)]
    return Flight(int(seed), spec, (0.0, 0.0, z0), takeoff, tuple(waypoints), "smooth",
                  name=f"smooth-{seed}")


def flight_tum(generator: str, seed: int, duration_s: float, folder: str | Path) -> Path:
    """The TUM file of a generated flight in ``folder``, written unless there: ``<generator>-<seed>-<hash>.tum``,
    the hash (12 hex digits of a SHA-256) of its text, so a changed generator makes another file."""
    if generator not in GENERATORS:
        raise ValueError(f"unknown flight generator {generator!r} (known: {', '.join(GENERATORS)})")
    text = random_flight(seed, duration_s).tum_text()
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    path = Path(folder) / f"{generator}-{seed}-{digest}.tum"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{np.random.default_rng().integers(1 << 30)}.tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return path


__all__ = ["GENERATORS", "Flight", "FlightSpec", "flight_tum", "random_flight"]
