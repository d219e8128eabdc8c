"""A bench suite: the YAML file of ``fgslam bench`` and the cells it names.

A suite is logs x seeds x methods x config overrides (see docs/bench.md for every key)::

    name: smoke
    scenarios: [translate-y-2m, hover-60s]   # simulated with fgslam simulate's machinery
    trajectories: [flights/a.tum]            # TUM files, simulated too (paths relative to the suite file)
    logs: [runs/*/log]                       # recorded log folders (globs); seeds do not apply to them
    seeds: [0, 1]
    methods: [isam2, replace]
    timeout_s: 600

Simulated logs are identified by a content hash of everything that makes them (the scenario or the TUM file's
bytes, the seed, the resolved ``sim`` config, the fgslam version), so every method of a seed shares one log and a
second suite with the same flights finds them in the cache. Bad keys raise :class:`~fgslam.errors.SuiteError`.
"""

from __future__ import annotations

import functools
import glob
import hashlib
import itertools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fgslam import __version__
from fgslam.errors import FgslamError, SuiteError

# hidden methods for fault injection (tests, docs/bench.md): raise, hang past the time limit, kill their own worker
# with SIGKILL, or raise on the first attempt only and then run navdata (the retry succeeds)
FAULT_METHODS: tuple[str, ...] = ("fault:raise", "fault:hang", "fault:kill", "fault:flaky")
# suite keys and what each holds
SUITE_KEYS: dict[str, str] = {
    "name": "a name for the suite (str)",
    "scenarios": "scenario names to simulate (list)",
    "trajectories": "TUM files to simulate (list of paths)",
    "logs": "recorded log folders (list of paths or globs)",
    "seeds": "simulation seeds (list of int)",
    "methods": "fusion methods (list)",
    "timeout_s": "time limit of one cell, seconds",
    "retries": "retries of a failed cell (int, default 1)",
    "baseline": "the method ratios are taken to (default: the first)",
    "metric": "the metric of summary.md and the plots (default ate_rmse_m)",
    "sim": "simulate's settings (the sim section of a config: world, sensors and noise, camera)",
    "config": "config overrides of every cell (sections of 'fgslam config dump')",
    "grid": "config overrides to sweep: {dotted.key: [values]}",
}
DEFAULT_TIMEOUT_S = 600.0


@dataclass(frozen=True)
class LogSpec:
    """One log of a suite: a scenario or TUM trajectory to simulate with ``seed``, or a recorded log folder."""

    kind: str  # "scenario", "trajectory" or "log"
    label: str  # the name in results: scenario name, TUM file stem, or the path as written
    path: str = ""  # the TUM file (trajectory) or the log folder (log), absolute
    seed: int | None = None  # None for a recorded log
    sim: dict[str, Any] = field(default_factory=dict, hash=False, compare=False)

    @property
    def simulated(self) -> bool:
        return self.kind != "log"

    def sim_inputs(self) -> dict[str, Any]:
        """Everything that makes the simulated log (what its cache key hashes)."""
        from fgslam.config import SimConfig, to_dict
        from fgslam.sim.simulate import resolve_sim_config

        cfg = resolve_sim_config(self.scenario(), SimConfig(), self.sim, None)
        sim = to_dict(cfg)
        sim.pop("workers", None)  # how many render threads: not in the log's content
        if sim.get("world") == {"floor": None}:
            sim.pop("world")  # the scenario's own floor: the keys of the logs cached before floors had kinds
        what: dict[str, Any] = {"scenario": self.label} if self.kind == "scenario" else {
            "trajectory_sha256": hashlib.sha256(Path(self.path).read_bytes()).hexdigest()}
        return {**what, "seed": self.seed, "sim": sim, "fgslam": __version__}

    def cache_key(self) -> str:
        """The content hash naming this log in the cache (16 hex digits of a SHA-256)."""
        return _cache_key(self.kind, self.label, self.path, self.seed, json.dumps(self.sim, sort_keys=True))

    def scenario(self) -> Any:
        from fgslam.sim.scenarios import get_scenario, scenario_from_trajectory_file

        return get_scenario(self.label) if self.kind == "scenario" else scenario_from_trajectory_file(self.path)


@dataclass(frozen=True)
class Cell:
    """One unit of work: a method on one log with one set of config overrides."""

    log: LogSpec
    method: str
    overrides: tuple[tuple[str, Any], ...] = ()  # (dotted key, value) of the grid

    @property
    def overrides_label(self) -> str:
        return ",".join(f"{k}={v}" for k, v in self.overrides)

    @property
    def group(self) -> str:
        """What summary.md groups by: the log, and the overrides when there are any."""
        return self.log.label + (f" [{self.overrides_label}]" if self.overrides else "")

    @property
    def id(self) -> str:
        """A readable, stable name: method, log, seed, overrides, and a hash of all of them (file-name safe)."""
        # a simulated log by its cache key: other sim settings or another TUM file make other cells
        what = self.log.cache_key() if self.log.simulated else self.log.path
        key = json.dumps([self.log.kind, self.log.label, what, self.log.seed, self.method,
                          [list(o) for o in self.overrides]], default=str)
        digest = hashlib.sha256(key.encode()).hexdigest()[:10]
        seed = f"-s{self.log.seed}" if self.log.seed is not None else ""
        slug = re.sub(r"[^A-Za-z0-9._-]+", "_", f"{self.method}-{Path(self.log.label).name}{seed}")
        return f"{slug}-{digest}"


@dataclass(frozen=True)
class Suite:
    """A parsed suite file: its logs, seeds, methods, overrides, and the cells they make."""

    name: str
    logs: tuple[LogSpec, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...] = (0,)
    timeout_s: float = DEFAULT_TIMEOUT_S
    retries: int = 1
    baseline: str = ""
    metric: str = "ate_rmse_m"
    config: dict[str, Any] = field(default_factory=dict)
    grid: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    source: str = ""  # the suite file

    def cells(self) -> list[Cell]:
        """Every cell, logs outermost, so that the cells of one log run close together (its log is fresh)."""
        keys = [k for k, _ in self.grid]
        combos = list(itertools.product(*[vals for _, vals in self.grid])) if self.grid else [()]
        return [Cell(log, method, tuple(zip(keys, combo, strict=True)))
                for log in self.logs for combo in combos for method in self.methods]

    def cell_config(self, cell: Cell) -> dict[str, Any]:
        """The config overrides of one cell (the suite's ``config``, then its grid values) as one nested dict."""
        out = json.loads(json.dumps(self.config))
        for key, value in cell.overrides:
            _set_dotted(out, key, value)
        return out


@functools.cache
def _cache_key(kind: str, label: str, path: str, seed: int | None, sim_json: str) -> str:
    # memoised: a cell's id uses it, and a TUM file need be read once
    spec = LogSpec(kind, label, path, seed, json.loads(sim_json))
    text = json.dumps(spec.sim_inputs(), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _set_dotted(d: dict[str, Any], key: str, value: Any) -> None:
    *parents, last = key.split(".")
    for p in parents:
        d = d.setdefault(p, {})
    d[last] = value


def _where(source: str, key: str) -> str:
    return f"{source}: {key}" if source else key


def _list_of(data: dict[str, Any], key: str, kind: type, source: str) -> list[Any]:
    value = data.get(key)
    if value is None:
        return []
    if not isinstance(value, list):
        value = [value]
    for v in value:
        if kind is int and (isinstance(v, bool) or not isinstance(v, int)):
            raise SuiteError(f"{_where(source, key)}: expected integers, got {v!r}")
        if kind is str and not isinstance(v, str):
            raise SuiteError(f"{_where(source, key)}: expected strings, got {v!r}")
    return list(value)


def parse_suite(data: Any, source: str = "", base_dir: str | Path = ".") -> Suite:
    """A :class:`Suite` from the mapping of a suite file; paths are relative to ``base_dir``.

    Every problem raises :class:`~fgslam.errors.SuiteError` naming ``source`` and the key."""
    from fgslam.backend.run import METHODS
    from fgslam.config import Config, SimConfig, merge
    from fgslam.sim.scenarios import SCENARIOS

    if not isinstance(data, dict):
        raise SuiteError(f"{source or 'suite'}: the top level must be a mapping (name, scenarios, methods, ...)")
    unknown = [k for k in data if k not in SUITE_KEYS]
    if unknown:
        raise SuiteError(f"{_where(source, str(unknown[0]))}: unknown key (known: {', '.join(SUITE_KEYS)})")
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise SuiteError(f"{_where(source, 'name')}: required, a non-empty string")
    base = Path(base_dir)

    sim = data.get("sim") or {}
    if not isinstance(sim, dict):
        raise SuiteError(f"{_where(source, 'sim')}: expected a mapping (the sim section of a config)")
    try:
        merge(SimConfig(), sim, "sim")
    except FgslamError as exc:
        raise SuiteError(_where(source, str(exc))) from None

    seeds = _list_of(data, "seeds", int, source) or [0]
    logs: list[LogSpec] = []
    for sc in _list_of(data, "scenarios", str, source):
        if sc not in SCENARIOS:
            raise SuiteError(f"{_where(source, 'scenarios')}: unknown scenario {sc!r} (known: "
                             f"{', '.join(sorted(SCENARIOS))})")
        logs += [LogSpec("scenario", sc, seed=s, sim=sim) for s in seeds]
    for tr in _list_of(data, "trajectories", str, source):
        path = (base / tr).resolve()
        if not path.is_file():
            raise SuiteError(f"{_where(source, 'trajectories')}: no such TUM file {tr!r}")
        logs += [LogSpec("trajectory", Path(tr).stem, str(path), seed=s, sim=sim) for s in seeds]
    for pattern in _list_of(data, "logs", str, source):
        matches = sorted(glob.glob(str(base / pattern)))
        folders = [m for m in matches if (Path(m) / "meta.yaml").is_file()]
        if not folders:
            raise SuiteError(f"{_where(source, 'logs')}: {pattern!r} matches no log folder (a folder with meta.yaml;"
                             " convert other recordings with 'fgslam convert' first)")
        for f in folders:
            label = str(Path(f).relative_to(base)) if Path(f).is_relative_to(base) else f
            logs.append(LogSpec("log", label, str(Path(f).resolve())))
    if not logs:
        raise SuiteError(f"{source or 'suite'}: names no log (give scenarios, trajectories or logs)")
    labels = [(lg.label, lg.seed) for lg in logs]
    dup = next((lb for lb in labels if labels.count(lb) > 1), None)
    if dup is not None:
        raise SuiteError(f"{source or 'suite'}: the log {dup[0]!r} is named twice (rename a TUM file)")

    methods = _list_of(data, "methods", str, source)
    if not methods:
        raise SuiteError(f"{_where(source, 'methods')}: required, at least one method")
    for m in methods:
        if m not in METHODS and m not in FAULT_METHODS:
            raise SuiteError(f"{_where(source, 'methods')}: unknown method {m!r} (known: {', '.join(sorted(METHODS))})")
    methods = list(dict.fromkeys(methods))

    timeout_s = data.get("timeout_s", DEFAULT_TIMEOUT_S)
    if isinstance(timeout_s, bool) or not isinstance(timeout_s, int | float) or not timeout_s > 0:
        raise SuiteError(f"{_where(source, 'timeout_s')}: expected a positive number of seconds, got {timeout_s!r}")
    retries = data.get("retries", 1)
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise SuiteError(f"{_where(source, 'retries')}: expected an integer >= 0, got {retries!r}")
    baseline = data.get("baseline", methods[0])
    if baseline not in methods:
        raise SuiteError(f"{_where(source, 'baseline')}: {baseline!r} is not one of the suite's methods")
    metric = data.get("metric", "ate_rmse_m")
    if not isinstance(metric, str):
        raise SuiteError(f"{_where(source, 'metric')}: expected a metric name, got {metric!r}")

    config = data.get("config") or {}
    if not isinstance(config, dict):
        raise SuiteError(f"{_where(source, 'config')}: expected a mapping of config sections")
    grid_raw = data.get("grid") or {}
    if not isinstance(grid_raw, dict):
        raise SuiteError(f"{_where(source, 'grid')}: expected a mapping {{dotted.key: [values]}}")
    grid: list[tuple[str, tuple[Any, ...]]] = []
    for key, values in grid_raw.items():
        vals = values if isinstance(values, list) else [values]
        if not vals:
            raise SuiteError(f"{_where(source, f'grid.{key}')}: needs at least one value")
        grid.append((str(key), tuple(vals)))
    suite = Suite(name, tuple(logs), tuple(methods), tuple(seeds), float(timeout_s), retries, baseline, metric,
                  config, tuple(grid), source)
    # every combination of overrides must make a valid config (a typo in a key fails here, not in a worker)
    for combo in itertools.product(*[vals for _, vals in grid]) if grid else [()]:
        cell = Cell(logs[0], methods[0], tuple(zip([k for k, _ in grid], combo, strict=True)))
        try:
            merge(Config(), suite.cell_config(cell))
        except FgslamError as exc:
            raise SuiteError(_where(source, f"config/grid: {exc}")) from None
    return suite


def load_suite(path: str | Path) -> Suite:
    """Read and check a suite file (YAML); paths in it are relative to its folder."""
    import yaml

    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise SuiteError(f"{p}: cannot read the suite file ({exc.strerror or exc})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise SuiteError(f"{p}: not valid YAML ({str(exc).splitlines()[0]})") from None
    return parse_suite(data, str(p), p.parent)


__all__ = ["DEFAULT_TIMEOUT_S", "FAULT_METHODS", "SUITE_KEYS", "Cell", "LogSpec", "Suite", "load_suite", "parse_suite"]
