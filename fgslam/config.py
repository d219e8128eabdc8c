"""Typed configuration sections, loaded from YAML and validated on load.

Each part of fgslam owns the frozen dataclass of its settings (units in the field names); this module
composes them into :class:`Config` and provides the YAML round trip:

* :func:`load_config` reads a YAML file (or dict) *over the defaults*: a file needs only the keys it changes;
  an unknown key, a wrong type or a non-finite number raises :class:`~fgslam.errors.ConfigError` naming
  the key (``sim.sensors.navdata_rate_hz``);
* :func:`dump_config` writes the resolved configuration (what ``fgslam config dump`` prints, and what every
  run writes next to its outputs as ``config.yaml``).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import yaml

from fgslam.backend.baseline_config import EkfConfig, ReplaceConfig
from fgslam.backend.config import Isam2Config
from fgslam.errors import ConfigError
from fgslam.eval.compare_config import CompareConfig
from fgslam.frontend.config import FrontendConfig
from fgslam.frontend.vo2016 import Vo2016Config
from fgslam.sim.render import RenderConfig
from fgslam.sim.sensors import NOISE_PROFILES, SensorModelConfig
from fgslam.sim.world import check_floor_kind

T = TypeVar("T")


@dataclass(frozen=True)
class SimCameraConfig:
    """Which simulated camera: the ucl_drone ``bottom`` camera or the AR.Drone ``front`` camera.

    ``distortion`` renders with the real ardrone_autonomy calibration (K and plumb-bob distortion);
    without it the bottom camera is the ucl_drone pinhole (fx = fy = 529.1, cx = 350.6, cy = 182.2).
    """

    model: str = "bottom"
    distortion: bool = False
    rate_hz: float = 30.0

    def __post_init__(self) -> None:
        if self.model not in ("bottom", "front"):
            raise ConfigError(f"sim.camera.model: must be 'bottom' or 'front', got {self.model!r}")
        if not self.rate_hz > 0:
            raise ConfigError(f"sim.camera.rate_hz: must be positive, got {self.rate_hz}")


@dataclass(frozen=True)
class SimWorldConfig:
    """The simulated world, over the scenario's own :class:`~fgslam.sim.world.WorldSpec`.

    ``floor``: ``flat`` (the plane z = 0), ``ramp`` (0.15 m over 1.5 m of +y), ``steps`` (two 0.10 m risers
    along +y), ``uneven`` (smooth +-0.10 m bumps) or ``checkerboard`` (flat, repeating 1 m checkerboard mats);
    see :mod:`fgslam.sim.world`. ``null``: the scenario's own floor (flat but for the ``ramp-``, ``steps-``,
    ``uneven-`` and ``checkerboard-`` scenarios). ``fgslam simulate --world`` sets it.
    """

    floor: str | None = None

    def __post_init__(self) -> None:
        if self.floor is not None:
            check_floor_kind(self.floor, "sim.world.floor")


@dataclass(frozen=True)
class SimConfig:
    """Settings of ``fgslam simulate``: camera, world floor, renderer, sensor models and how the log is written.

    ``noise_profile`` names the sensor model that ``sensors`` starts from (``default``, ``tud``, ``harsh``: see
    :func:`~fgslam.sim.sensors.noise_profile`); :func:`~fgslam.sim.simulate.resolve_sim_config` applies it, under
    the ``sensors`` keys a scenario, config file or flag sets (a plain :func:`merge` only records the name).
    ``time_jitter_ms``: std of the Gaussian jitter on the navdata and camera stamps written to the log (the data is
    sampled at the true times; stamps stay strictly increasing per stream); 0 = exact stamps.
    """

    camera: SimCameraConfig = field(default_factory=SimCameraConfig)
    world: SimWorldConfig = field(default_factory=SimWorldConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    sensors: SensorModelConfig = field(default_factory=SensorModelConfig)
    png_compression: int = 1
    workers: int = 2
    # sensor model the sensors section starts from: default (the estimator's own model), tud or harsh
    noise_profile: str = "default"
    # std of the jitter on the navdata and camera stamps (ms): 0, exact stamps
    time_jitter_ms: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.png_compression <= 9:
            raise ConfigError(f"sim.png_compression: must be 0..9, got {self.png_compression}")
        if self.workers < 1:
            raise ConfigError(f"sim.workers: must be >= 1, got {self.workers}")
        if self.noise_profile not in NOISE_PROFILES:
            raise ConfigError(f"sim.noise_profile: must be one of {', '.join(NOISE_PROFILES)}, "
                              f"got {self.noise_profile!r}")
        if not (math.isfinite(self.time_jitter_ms) and self.time_jitter_ms >= 0.0):
            raise ConfigError(f"sim.time_jitter_ms: must be a non-negative number, got {self.time_jitter_ms}")
        period_ms = 1e3 / self.camera.rate_hz
        for name in ("exposure_ms", "rolling_shutter_ms"):
            value = getattr(self.render, name)
            if value > period_ms:
                raise ConfigError(f"sim.render.{name}: must be at most the frame period ({period_ms:.1f} ms at "
                                  f"{self.camera.rate_hz:g} Hz), got {value:g}")


@dataclass(frozen=True)
class Config:
    """The whole configuration. Sections are added by the parts that own them."""

    sim: SimConfig = field(default_factory=SimConfig)
    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    vo: Vo2016Config = field(default_factory=Vo2016Config)
    backend: Isam2Config = field(default_factory=Isam2Config)
    replace: ReplaceConfig = field(default_factory=ReplaceConfig)
    ekf: EkfConfig = field(default_factory=EkfConfig)
    compare: CompareConfig = field(default_factory=CompareConfig)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and convert it (lists to tuples, ints to floats)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{key}: invalid value {value!r}")
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping (section), got {type(value).__name__}")
        return _build(tp, value, key)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected true/false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{key}: must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected a list of {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        return {str(k): _coerce(v, args[1], f"{key}.{k}") if args else v for k, v in value.items()}
    if tp is Any:
        return value
    raise ConfigError(f"{key}: unsupported setting type {_type_name(tp)}")


def _build(cls: type[T], data: dict[str, Any], prefix: str, base: T | None = None) -> T:
    """Instantiate the dataclass ``cls`` from ``data`` over ``base`` (or the defaults)."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for k in data:
        if k not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(f"{prefix + '.' if prefix else ''}{k}: unknown key (known here: {known})")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        tp = hints[name]
        current = getattr(base, name) if base is not None else None
        if dataclasses.is_dataclass(tp) and isinstance(value, dict):
            kwargs[name] = _build(tp, value, key, current)
        else:
            kwargs[name] = _coerce(value, tp, key)
    try:
        if base is not None:
            return dataclasses.replace(base, **kwargs)  # type: ignore[type-var]
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{prefix or 'config'}: {exc}") from exc


def merge(base: T, overrides: dict[str, Any], prefix: str = "") -> T:
    """A copy of the dataclass ``base`` with ``overrides`` (a possibly nested dict) applied and validated."""
    return _build(type(base), overrides, prefix, base)


def load_config(source: str | Path | dict[str, Any] | None = None, base: Config | None = None) -> Config:
    """Load a YAML file (or a dict) over ``base`` (default: the defaults). ``None`` returns the defaults."""
    base = base or Config()
    if source is None:
        return base
    if isinstance(source, dict):
        return merge(base, source)
    path = Path(source)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config file ({exc.strerror or exc})") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from exc
    if data is None:
        return base
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of sections")
    try:
        return merge(base, data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


def to_dict(obj: Any) -> Any:
    """Plain-YAML form of a config dataclass (tuples become lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def dump_config(config: Any, path: str | Path | None = None) -> str:
    """YAML text of a config (a whole :class:`Config` or one section); written to ``path`` if given."""
    text = yaml.safe_dump(to_dict(config), sort_keys=False, default_flow_style=False)
    if path is not None:
        Path(path).write_text(text)
    return text


def user_section(path: str | Path | None, section: str) -> dict[str, Any]:
    """The keys a user's YAML sets in one section (the whole file is validated first, naming a bad key)."""
    if path is None:
        return {}
    load_config(path)
    raw = yaml.safe_load(Path(path).read_text()) or {}
    return dict(raw.get(section) or {})
