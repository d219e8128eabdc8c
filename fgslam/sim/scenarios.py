"""Named simulation scenarios modelled on the experiments of the 2016 thesis (chapters 4.3 and 5).

Every scenario starts at the world origin heading +x, hovers 1 s, moves, and hovers 1 s at the
end (the hover and still scenarios hold for their whole duration). The world comes from the
:class:`~fgslam.sim.world.WorldSpec` of the scenario; ``sensor_overrides`` are
:class:`~fgslam.sim.sensors.SensorModelConfig` fields, ``render_overrides`` renderer options
(:class:`~fgslam.sim.render.RenderConfig`: ``exposure_ms``, ``rolling_shutter_ms``, ``auto_exposure``, ...) and
``sim_overrides`` top-level ``sim`` keys (``noise_profile``, ``time_jitter_ms``). The ``blur-``,
``rolling-shutter-``, ``auto-exposure-`` and ``harsh-`` scenarios are flights of the others with effects that
the estimator's models do not have (issue 21).

The ``ramp-``, ``steps-``, ``uneven-`` and ``checkerboard-`` scenarios fly the same paths as their base scenario
over a floor that is not the estimator's plane z = 0 or whose texture repeats (``WorldSpec.floor``, see
:mod:`fgslam.sim.world`); ``fgslam simulate --world`` (config ``sim.world.floor``) puts any scenario over any floor.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fgslam.errors import ScenarioError
from fgslam.sim.sensors import SensorModelConfig, noise_profile
from fgslam.sim.trajectory import HoverOscillation, SimTrajectory, Waypoint, min_jerk_trajectory, static_trajectory
from fgslam.sim.world import TargetSpec, WorldSpec

DEFAULT_HEIGHT_M = 1.0
HOLD_S = 1.0


@dataclass(frozen=True)
class Scenario:
    """A named flight: how to build its trajectory from an rng, the world, and sensor/render overrides."""

    name: str
    description: str
    duration_s: float
    build_trajectory: Callable[[np.random.Generator], SimTrajectory]
    world: WorldSpec = field(default_factory=WorldSpec)
    sensor_overrides: dict[str, Any] = field(default_factory=dict)
    render_overrides: dict[str, Any] = field(default_factory=dict)
    camera: str = "bottom"
    sim_overrides: dict[str, Any] = field(default_factory=dict)

    def trajectory(self, seed: int | np.random.Generator = 0) -> SimTrajectory:
        """The scenario's trajectory for an int seed or a Generator (only hover oscillations use it)."""
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        return self.build_trajectory(rng)

    def repeated(self, n: int) -> Scenario:
        """This scenario flown ``n`` times back to back (``NAME-xN``), for a flight long enough to soak the online
        pipeline; only a scenario that ends where it starts, at rest, can be repeated (ScenarioError when it is
        built otherwise; see :meth:`~fgslam.sim.trajectory.SimTrajectory.repeated`)."""
        if n < 1:
            raise ScenarioError(f"--repeat must be at least 1, got {n}")
        if n == 1:
            return self
        build_one = self.build_trajectory

        def build(rng: np.random.Generator) -> SimTrajectory:
            try:
                return build_one(rng).repeated(n)
            except ValueError as exc:
                raise ScenarioError(f"scenario {self.name!r} cannot be repeated: {exc}") from None

        return dataclasses.replace(self, name=f"{self.name}-x{n}", duration_s=n * self.duration_s,
                                   description=f"{self.description} (flown {n} times)", build_trajectory=build)

    def sensor_config(self, base: SensorModelConfig | None = None) -> SensorModelConfig:
        """``base`` (when None: the config of the scenario's ``noise_profile``, default if it sets none) with this
        scenario's ``sensor_overrides`` applied."""
        base = base if base is not None else noise_profile(self.sim_overrides.get("noise_profile", "default"))
        known = {f.name for f in dataclasses.fields(SensorModelConfig)}
        unknown = sorted(set(self.sensor_overrides) - known)
        if unknown:
            raise ScenarioError(f"scenario {self.name!r}: unknown sensor settings {unknown}")
        return dataclasses.replace(base, **self.sensor_overrides)


def _line(target_m: tuple[float, float, float], *, height_m: float = DEFAULT_HEIGHT_M, move_s: float,
          name: str) -> Callable[[np.random.Generator], SimTrajectory]:
    """Straight minimum-jerk move from (0, 0, height) to ``target_m``, 1 s holds, no oscillation."""

    def build(rng: np.random.Generator) -> SimTrajectory:
        return min_jerk_trajectory((0.0, 0.0, height_m), [Waypoint(target_m, hold_s=HOLD_S, move_s=move_s)],
                                   initial_hold_s=HOLD_S, name=name)

    return build


def _back_and_forth(rng: np.random.Generator) -> SimTrajectory:
    h = DEFAULT_HEIGHT_M
    return min_jerk_trajectory((0.0, 0.0, h), [Waypoint((0.0, 2.0, h), hold_s=HOLD_S, move_s=6.0),
                                               Waypoint((0.0, 0.0, h), hold_s=HOLD_S, move_s=6.0)],
                               initial_hold_s=HOLD_S, name="back-and-forth-y-2m")


def _hover(duration_s: float, height_m: float, oscillation: HoverOscillation, name: str
           ) -> Callable[[np.random.Generator], SimTrajectory]:
    def build(rng: np.random.Generator) -> SimTrajectory:
        return min_jerk_trajectory((0.0, 0.0, height_m), [], initial_hold_s=duration_s,
                                   oscillation=oscillation, rng=rng, name=name)

    return build


def _fixed(rng: np.random.Generator) -> SimTrajectory:
    return static_trajectory((0.0, 0.0, 0.81), 30.0, name="fixed-81cm")


def _square(rng: np.random.Generator) -> SimTrajectory:
    h = DEFAULT_HEIGHT_M
    corners = [(1.0, 0.0, h), (1.0, 1.0, h), (0.0, 1.0, h), (0.0, 0.0, h)]
    waypoints = [Waypoint(c, hold_s=0.5 if i < 3 else HOLD_S, move_s=3.0) for i, c in enumerate(corners)]
    return min_jerk_trajectory((0.0, 0.0, h), waypoints, initial_hold_s=HOLD_S, name="square-loop-4m")


def _moving_target(rng: np.random.Generator) -> SimTrajectory:
    osc = HoverOscillation(amplitude_m=0.02, z_amplitude_m=0.01, yaw_amplitude_rad=math.radians(0.5))
    return min_jerk_trajectory((0.0, 0.0, DEFAULT_HEIGHT_M), [Waypoint((0.2, 0.0, DEFAULT_HEIGHT_M), hold_s=3.0,
                                                                         move_s=6.0)],
                               initial_hold_s=HOLD_S, oscillation=osc, rng=rng, name="moving-target")


def _line_duration(move_s: float) -> float:
    return 2 * HOLD_S + move_s


_HOVER_OSC = HoverOscillation(amplitude_m=0.03, z_amplitude_m=0.03, yaw_amplitude_rad=math.radians(1.0))
_STILL_OSC = HoverOscillation(amplitude_m=0.01, z_amplitude_m=0.005, yaw_amplitude_rad=math.radians(0.3))
_GAP = (1.0, 2.0, -1.5, 1.5)

SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("translate-x-2m", "5.1.2: 2.00 m straight along +x at 1.0 m over a textured floor with posters",
                 _line_duration(6.0), _line((2.0, 0.0, DEFAULT_HEIGHT_M), move_s=6.0, name="translate-x-2m"),
                 WorldSpec(posters_per_m2=1.0)),
        Scenario("translate-y-2m", "5.1.2: 2.00 m straight along +y at 1.0 m over a textured floor with posters",
                 _line_duration(6.0), _line((0.0, 2.0, DEFAULT_HEIGHT_M), move_s=6.0, name="translate-y-2m"),
                 WorldSpec(posters_per_m2=1.0)),
        Scenario("cluttered-y-2m",
                 "5.1.3: 2.00 m along +y at 1.1 m over 12 random boxes (0.1-0.45 m tall, none at take-off), "
                 "sparse posters",
                 _line_duration(6.0),
                 _line((0.0, 2.0, 1.1), height_m=1.1, move_s=6.0, name="cluttered-y-2m"),
                 WorldSpec(posters_per_m2=0.1, random_boxes=12, random_box_region_m=(-1.0, 1.0, -0.6, 2.6),
                           box_keepout_m=(0.0, 0.0, 0.35))),
        Scenario("back-and-forth-y-2m", "5.2: out 2 m along +y and back to the start at 1.0 m, textured floor",
                 3 * HOLD_S + 12.0, _back_and_forth, WorldSpec(posters_per_m2=1.0)),
        Scenario("hover-60s", "5.3.1: 60 s hover at 0.6 m with a few cm of oscillation and ~1 deg yaw wobble",
                 60.0, _hover(60.0, 0.6, _HOVER_OSC, "hover-60s"), WorldSpec(posters_per_m2=1.0)),
        Scenario("fixed-81cm", "5.3.2: held perfectly still at 0.81 m for 30 s; navdata drift, altitude reads +15 cm",
                 30.0, _fixed, WorldSpec(posters_per_m2=1.0), sensor_overrides={"navdata_altitude_offset_m": 0.15}),
        Scenario("square-loop-4m", "square loop with 1 m sides (4 m perimeter) at 1.0 m, heading +x, back to start",
                 2 * HOLD_S + 4 * 3.0 + 3 * 0.5, _square, WorldSpec(posters_per_m2=1.0)),
        Scenario("texture-gap", "5.3.3: 3 m along +x at 1.0 m crossing 1 m of untextured floor (x in 1..2 m)",
                 _line_duration(9.0), _line((3.0, 0.0, DEFAULT_HEIGHT_M), move_s=9.0, name="texture-gap"),
                 WorldSpec(posters_per_m2=0.5, untextured_patches=(_GAP,))),
        Scenario("moving-target", "4.3: a 30 cm target slides 0.6 m on the floor under a slowly moving drone at 1.0 m",
                 HOLD_S + 6.0 + 3.0, _moving_target,
                 WorldSpec(posters_per_m2=0.5,
                           target=TargetSpec(path=((0.0, -0.2, -0.2, 0.0), (1.0, -0.2, -0.2, 0.0),
                                                   (8.0, 0.3, 0.2, 0.6)), size_m=(0.30, 0.30)))),
        Scenario("neon-flicker", "5.4: 10 s near-still hover at 1.0 m above posters under 100 Hz neon flicker",
                 10.0, _hover(10.0, DEFAULT_HEIGHT_M, _STILL_OSC, "neon-flicker"), WorldSpec(posters_per_m2=2.0),
                 render_overrides={"flicker": True}),
        # worlds that break the model (fgslam.sim.world FLOOR_KINDS): the same flights over other floors
        Scenario("ramp-back-and-forth-y-2m",
                 "back-and-forth-y-2m over a ramp: +0.15 m over y 0.4..1.9 m, then a plateau (the floor is not z = 0)",
                 3 * HOLD_S + 12.0, _back_and_forth, WorldSpec(posters_per_m2=1.0, floor="ramp")),
        Scenario("steps-back-and-forth-y-2m",
                 "back-and-forth-y-2m over two 0.10 m steps (vertical risers at y = 0.6 m and 1.4 m)",
                 3 * HOLD_S + 12.0, _back_and_forth, WorldSpec(posters_per_m2=1.0, floor="steps")),
        Scenario("uneven-square-loop-4m",
                 "square-loop-4m over an uneven floor: smooth +-0.10 m bumps at ~1 m scale (flat at take-off)",
                 2 * HOLD_S + 4 * 3.0 + 3 * 0.5, _square, WorldSpec(posters_per_m2=1.0, floor="uneven")),
        Scenario("checkerboard-square-loop-4m",
                 "square-loop-4m over a flat floor of repeating 1 m checkerboard mats (8 cm squares, no posters)",
                 2 * HOLD_S + 4 * 3.0 + 3 * 0.5, _square, WorldSpec(floor="checkerboard")),
        Scenario("blur-square-loop-4m", "square-loop-4m with 8 ms motion blur (exposure centred on the stamp)",
                 2 * HOLD_S + 4 * 3.0 + 3 * 0.5, _square, WorldSpec(posters_per_m2=1.0),
                 render_overrides={"exposure_ms": 8.0}),
        Scenario("rolling-shutter-square-loop-4m",
                 "square-loop-4m through a rolling shutter reading its rows out in 10.8 ms (stamp: first row)",
                 2 * HOLD_S + 4 * 3.0 + 3 * 0.5, _square, WorldSpec(posters_per_m2=1.0),
                 render_overrides={"rolling_shutter_ms": 10.8}),
        Scenario("auto-exposure-translate-y-2m",
                 "translate-y-2m with auto-exposure steps (gain jumps 20-40 % about every 3 s, settles in ~0.6 s)",
                 _line_duration(6.0), _line((0.0, 2.0, DEFAULT_HEIGHT_M), move_s=6.0,
                                            name="auto-exposure-translate-y-2m"),
                 WorldSpec(posters_per_m2=1.0), render_overrides={"auto_exposure": True}),
        Scenario("harsh-back-and-forth-y-2m",
                 "back-and-forth-y-2m with the harsh noise profile: doubled noise and drift, bias jumps",
                 3 * HOLD_S + 12.0, _back_and_forth, WorldSpec(posters_per_m2=1.0),
                 sim_overrides={"noise_profile": "harsh"}),
    )
}


def get_scenario(name: str) -> Scenario:
    """The registered scenario ``name``; :class:`~fgslam.errors.ScenarioError` listing the known ones if unknown."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ScenarioError(f"unknown scenario {name!r}; known: {', '.join(sorted(SCENARIOS))}") from None


def scenario_from_trajectory_file(path: str | Path) -> Scenario:
    """A ``custom`` scenario flying the TUM trajectory in ``path`` over the default textured floor.

    The file is read (and validated, raising :class:`~fgslam.errors.TrajectoryError`) once, here.
    """
    traj = SimTrajectory.from_tum(path)

    def build(rng: np.random.Generator) -> SimTrajectory:
        return traj

    return Scenario("custom", f"trajectory from {Path(path)}", traj.duration_s, build, WorldSpec())
