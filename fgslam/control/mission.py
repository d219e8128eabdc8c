"""Missions of ``fgslam fly``: a take-off height, hold and goto steps, and a landing (YAML).

::

    takeoff_height_m: 1.0
    steps:
      - hold: {x_m: 0.0, y_m: 0.0, z_m: 1.0, yaw_deg: 0.0, duration_s: 30}
      - goto: {x_m: 1.0, y_m: 0.0, z_m: 1.0, tolerance_m: 0.1, timeout_s: 20}
    land: true

Setpoints are in the frame of the estimate, whose origin is the take-off point (z up, x along the heading at
take-off). ``hold`` keeps the setpoint for ``duration_s``; ``goto`` flies to it and ends once the estimate is within
``tolerance_m`` (and ``yaw_tolerance_deg``, default 10) of it, or fails (the drone lands) after ``timeout_s``.
``yaw_deg`` defaults to 0, ``z_m`` to the take-off height. Optional top-level keys: ``takeoff_timeout_s`` (the
climb to ``takeoff_height_m`` after the confirmed take-off, default 15), ``max_speed_mps`` and ``max_tilt_deg``
(override the controller's limits). Any other key, a missing one or a bad value is a
:class:`~fgslam.errors.MissionError` naming it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fgslam.errors import MissionError

STEP_KINDS = ("hold", "goto")
_HOLD_KEYS = {"x_m", "y_m", "z_m", "yaw_deg", "duration_s"}
_GOTO_KEYS = {"x_m", "y_m", "z_m", "yaw_deg", "tolerance_m", "yaw_tolerance_deg", "timeout_s"}
_TOP_KEYS = {"takeoff_height_m", "steps", "land", "takeoff_timeout_s", "max_speed_mps", "max_tilt_deg", "name"}


@dataclass(frozen=True)
class Step:
    """One mission step: ``kind`` hold or goto, its setpoint (m, rad) and limits."""

    kind: str
    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float = 0.0
    duration_s: float = 0.0  # hold
    tolerance_m: float = 0.1  # goto
    yaw_tolerance_rad: float = math.radians(10.0)  # goto
    timeout_s: float = 30.0  # goto

    @property
    def setpoint(self) -> tuple[float, float, float, float]:
        return (self.x_m, self.y_m, self.z_m, self.yaw_rad)

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"kind": self.kind, "x_m": self.x_m, "y_m": self.y_m, "z_m": self.z_m,
                             "yaw_deg": math.degrees(self.yaw_rad)}
        if self.kind == "hold":
            d["duration_s"] = self.duration_s
        else:
            d.update(tolerance_m=self.tolerance_m, yaw_tolerance_deg=math.degrees(self.yaw_tolerance_rad),
                     timeout_s=self.timeout_s)
        return d


@dataclass(frozen=True)
class Mission:
    """A parsed mission (see the module docstring)."""

    takeoff_height_m: float
    steps: tuple[Step, ...]
    land: bool = True
    takeoff_timeout_s: float = 15.0
    max_speed_mps: float | None = None
    max_tilt_deg: float | None = None
    name: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "takeoff_height_m": self.takeoff_height_m, "land": self.land,
                "takeoff_timeout_s": self.takeoff_timeout_s, "max_speed_mps": self.max_speed_mps,
                "max_tilt_deg": self.max_tilt_deg, "steps": [s.to_json() for s in self.steps]}


def _num(d: dict[str, Any], key: str, where: str, default: float | None = None, positive: bool = False,
         non_negative: bool = False) -> float:
    if key not in d:
        if default is None:
            raise MissionError(f"{where}: missing key {key!r}")
        return float(default)
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
        raise MissionError(f"{where}.{key}: must be a number, got {v!r}")
    v = float(v)
    if positive and v <= 0:
        raise MissionError(f"{where}.{key}: must be > 0, got {v:g}")
    if non_negative and v < 0:
        raise MissionError(f"{where}.{key}: must be >= 0, got {v:g}")
    return v


def mission_from_dict(data: Any, source: str = "mission") -> Mission:
    """A :class:`Mission` from the YAML's mapping (:class:`MissionError` naming the bad key)."""
    if not isinstance(data, dict):
        raise MissionError(f"{source}: a mission is a mapping with takeoff_height_m, steps and land")
    unknown = sorted(set(map(str, data)) - _TOP_KEYS)
    if unknown:
        raise MissionError(f"{source}: unknown key {unknown[0]!r} (known: {', '.join(sorted(_TOP_KEYS))})")
    h = _num(data, "takeoff_height_m", source, positive=True)
    if h > 3.0:
        raise MissionError(f"{source}.takeoff_height_m: at most 3 m indoors, got {h:g}")
    raw_steps = data.get("steps")
    if not isinstance(raw_steps, list) or not raw_steps:
        raise MissionError(f"{source}.steps: must be a non-empty list of hold/goto steps")
    steps: list[Step] = []
    for i, raw in enumerate(raw_steps):
        where = f"{source}.steps[{i}]"
        if not isinstance(raw, dict) or len(raw) != 1:
            raise MissionError(f"{where}: must be one of {{hold: {{...}}}} or {{goto: {{...}}}}")
        kind, body = next(iter(raw.items()))
        if kind not in STEP_KINDS:
            raise MissionError(f"{where}: unknown step {kind!r} (known: {', '.join(STEP_KINDS)})")
        if not isinstance(body, dict):
            raise MissionError(f"{where}.{kind}: must be a mapping of x_m, y_m, z_m, ...")
        where = f"{where}.{kind}"
        known = _HOLD_KEYS if kind == "hold" else _GOTO_KEYS
        bad = sorted(set(map(str, body)) - known)
        if bad:
            raise MissionError(f"{where}: unknown key {bad[0]!r} (known: {', '.join(sorted(known))})")
        x, y = _num(body, "x_m", where), _num(body, "y_m", where)
        z = _num(body, "z_m", where, default=h, positive=True)
        yaw = math.radians(_num(body, "yaw_deg", where, default=0.0))
        if kind == "hold":
            steps.append(Step("hold", x, y, z, yaw, duration_s=_num(body, "duration_s", where, positive=True)))
        else:
            steps.append(Step("goto", x, y, z, yaw, tolerance_m=_num(body, "tolerance_m", where, default=0.1,
                                                                     positive=True),
                              yaw_tolerance_rad=math.radians(_num(body, "yaw_tolerance_deg", where, default=10.0,
                                                                  positive=True)),
                              timeout_s=_num(body, "timeout_s", where, default=30.0, positive=True)))
    land = data.get("land", True)
    if not isinstance(land, bool):
        raise MissionError(f"{source}.land: must be true or false, got {land!r}")
    ms = _num(data, "max_speed_mps", source, positive=True) if "max_speed_mps" in data else None
    mt = _num(data, "max_tilt_deg", source, positive=True) if "max_tilt_deg" in data else None
    return Mission(h, tuple(steps), land, _num(data, "takeoff_timeout_s", source, default=15.0, positive=True),
                   ms, mt, str(data.get("name", "")))


def load_mission(path: str | Path) -> Mission:
    """Read a mission YAML file (:class:`MissionError` when missing or malformed)."""
    import yaml

    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise MissionError(f"{p}: cannot read the mission: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise MissionError(f"{p}: not valid YAML: {str(exc).splitlines()[0]}") from None
    return mission_from_dict(data, source=p.name)


def square_mission(side_m: float = 4.0, height_m: float = 1.0, hold_s: float = 3.0, tolerance_m: float = 0.15,
                   timeout_s: float = 30.0) -> Mission:
    """A square of waypoints of ``side_m`` starting at the take-off point (each corner held ``hold_s``)."""
    corners = [(side_m, 0.0), (side_m, side_m), (0.0, side_m), (0.0, 0.0)]
    steps: list[Step] = [Step("hold", 0.0, 0.0, height_m, 0.0, duration_s=hold_s)]
    for x, y in corners:
        steps.append(Step("goto", x, y, height_m, 0.0, tolerance_m=tolerance_m, timeout_s=timeout_s))
        steps.append(Step("hold", x, y, height_m, 0.0, duration_s=hold_s))
    return Mission(height_m, tuple(steps), True, name=f"square-{side_m:g}m")


__all__ = ["Mission", "Step", "load_mission", "mission_from_dict", "square_mission"]
