"""A bench suite: the YAML file of ``fgslam bench`` and the cells it names.

A suite is logs x seeds x methods x config overrides (see docs/bench.md for every key)::

    name: smoke
    scenarios: [translate-y-2m, hover-60s]   # simulated with fgslam simulate's machinery
    trajectories: [flights/a.tum]            # TUM files, simulated too (paths relative to the suite file)
    flights: {generator: smooth, seeds: [101, 102], duration_s: 40}   # generated flights (fgslam.sim.flights)
    logs: [runs/*/log]                       # recorded log folders (globs); seeds do not apply to them
    seeds: [0, 1]
    methods: [isam2, replace]
    timeout_s: 600

Simulated logs are identified by a content hash of everything that makes them (the scenario or the TUM file's
bytes, the seed, the resolved ``sim`` config, the fgslam version), so every method of a seed shares one log and a
second suite with the same flights finds them in the cache. Bad keys raise :class:`~fgslam.errors.SuiteError`.

A *sets file* holds several suites that share keys: ``sets: {tuning: {...}, evaluation: {...}}`` beside the
shared keys, each set with a ``role`` (``tuning`` or ``evaluation``). Loading one set (``load_suite("FILE#SET")``)
checks the whole file's split (:func:`check_split`): the tuning and the evaluation sets share no (flight, sim
seed) and no generated-flight seed, and an evaluation set has no ``grid``; else :class:`~fgslam.errors.SplitError`.
"""

from __future__ import annotations

import dataclasses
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
from fgslam.errors import FgslamError, SplitError, SuiteError

# hidden methods for fault injection (tests, docs/bench.md): raise, hang past the time limit, kill their own worker
# with SIGKILL, or raise on the first attempt only and then run navdata (the retry succeeds)
FAULT_METHODS: tuple[str, ...] = ("fault:raise", "fault:hang", "fault:kill", "fault:flaky")
# suite keys and what each holds
SUITE_KEYS: dict[str, str] = {
    "name": "a name for the suite (str)",
    "scenarios": "scenario names to simulate (list)",
    "trajectories": "TUM files to simulate (list of paths)",
    "flights": "generated flights to simulate: {generator: smooth, seeds: [int], duration_s: 40, dir: path}",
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
    "role": "tuning or evaluation (a set's role; a suite with a grid is a tuning run)",
    "split": "a sets file whose evaluation sets a tuning suite must not touch (path)",
}
# the keys of a sets file besides the shared suite keys
SETS_KEY = "sets"
ROLES: tuple[str, ...] = ("tuning", "evaluation")
FLIGHT_KEYS: tuple[str, ...] = ("generator", "seeds", "duration_s", "dir")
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
    set_name: str = ""  # the set of a sets file ("" for a plain suite)
    role: str = ""  # "tuning", "evaluation" or "" (not said)
    flights: tuple[tuple[str, int], ...] = ()  # the generated flights: (generator, flight seed)
    split: str = ""  # a sets file this suite was checked against (absolute path), if any

    @property
    def is_tuning(self) -> bool:
        """A tuning run: its role says so, or it sweeps a grid."""
        return self.role == "tuning" or bool(self.grid)

    def require_tuning_allowed(self) -> None:
        """Raise :class:`~fgslam.errors.SplitError` if this is an evaluation set (a tuning entry point's check)."""
        if self.role == "evaluation":
            where = f"{self.source}" if self.source else self.name
            raise SplitError(f"{where}: is an evaluation set; tuning may not run on it (use the tuning set)")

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
    flight_ids: list[tuple[str, int]] = []
    for label, gen, fseed, path in _flight_files(data.get("flights"), source, base):
        logs += [LogSpec("trajectory", label, str(path), seed=s, sim=sim) for s in seeds]
        flight_ids.append((gen, fseed))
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
        raise SuiteError(f"{source or 'suite'}: names no log (give scenarios, trajectories, flights or logs)")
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
    role = data.get("role") or ""
    if role not in ("", *ROLES):
        raise SuiteError(f"{_where(source, 'role')}: expected one of {', '.join(ROLES)}, got {role!r}")
    if role == "evaluation" and grid:
        raise SplitError(f"{_where(source, 'grid')}: an evaluation set may not sweep a grid (a grid is tuning)")
    split = data.get("split")
    if split is not None and not isinstance(split, str):
        raise SuiteError(f"{_where(source, 'split')}: expected the path of a sets file, got {split!r}")
    suite = Suite(name, tuple(logs), tuple(methods), tuple(seeds), float(timeout_s), retries, baseline, metric,
                  config, tuple(grid), source, role=role, flights=tuple(flight_ids),
                  split=str((base / split).resolve()) if split else "")
    # every combination of overrides must make a valid config (a typo in a key fails here, not in a worker)
    for combo in itertools.product(*[vals for _, vals in grid]) if grid else [()]:
        cell = Cell(logs[0], methods[0], tuple(zip([k for k, _ in grid], combo, strict=True)))
        try:
            merge(Config(), suite.cell_config(cell))
        except FgslamError as exc:
            raise SuiteError(_where(source, f"config/grid: {exc}")) from None
    if suite.split and (suite.is_tuning or role == "evaluation"):
        # a standalone suite against a sets file: a tuning run touches no evaluation set (and the reverse)
        other = "evaluation" if suite.is_tuning else "tuning"
        for s in load_sets(suite.split).values():
            if s.role == other:
                _check_disjoint(suite if other == "evaluation" else s, s if other == "evaluation" else suite,
                                source or name)
    return suite


def default_flights_dir() -> Path:
    """Where generated flights' TUM files go when a suite gives no ``flights.dir``: ``$FGSLAM_FLIGHTS_DIR``, else
    ``$XDG_CACHE_HOME/fgslam/flights`` (``~/.cache/fgslam/flights``)."""
    import os

    if os.environ.get("FGSLAM_FLIGHTS_DIR"):
        return Path(os.environ["FGSLAM_FLIGHTS_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "fgslam" / "flights"


def _flight_files(raw: Any, source: str, base: Path) -> list[tuple[str, str, int, Path]]:
    """(label, generator, flight seed, TUM file) of each flight a ``flights`` key names, the files written (once:
    named by the hash of their text) into its ``dir``."""
    from fgslam.sim.flights import GENERATORS, flight_tum

    blocks = [] if raw is None else raw if isinstance(raw, list) else [raw]
    out: list[tuple[str, str, int, Path]] = []
    for block in blocks:
        if not isinstance(block, dict):
            raise SuiteError(f"{_where(source, 'flights')}: expected a mapping {{generator, seeds, duration_s}}")
        unknown = [k for k in block if k not in FLIGHT_KEYS]
        if unknown:
            raise SuiteError(f"{_where(source, f'flights.{unknown[0]}')}: unknown key (known: "
                             f"{', '.join(FLIGHT_KEYS)})")
        gen = block.get("generator", "smooth")
        if gen not in GENERATORS:
            raise SuiteError(f"{_where(source, 'flights.generator')}: unknown generator {gen!r} (known: "
                             f"{', '.join(GENERATORS)})")
        fseeds = _list_of(block, "seeds", int, f"{source}: flights" if source else "flights")
        if not fseeds:
            raise SuiteError(f"{_where(source, 'flights.seeds')}: required, at least one flight seed")
        dur = block.get("duration_s", 40.0)
        if isinstance(dur, bool) or not isinstance(dur, int | float) or not dur > 0:
            raise SuiteError(f"{_where(source, 'flights.duration_s')}: expected a positive number, got {dur!r}")
        folder = (base / block["dir"]).resolve() if block.get("dir") else default_flights_dir()
        for fs in fseeds:
            label = f"{gen}-{fs}" if float(dur) == 40.0 else f"{gen}-{fs}-{float(dur):g}s"
            try:
                out.append((label, gen, fs, flight_tum(gen, fs, float(dur), folder)))
            except (ValueError, OSError) as exc:
                raise SuiteError(f"{_where(source, 'flights')}: flight {fs}: {exc}") from None
    return out


def flight_identity(log: LogSpec) -> tuple[str, str]:
    """What makes a log's flight the same flight: the scenario's name, the TUM file's content (a generated flight
    and the same file given under ``trajectories`` are one flight) or the recorded log's folder."""
    if log.kind == "trajectory":
        return ("tum", hashlib.sha256(Path(log.path).read_bytes()).hexdigest())
    return (log.kind, log.label if log.kind == "scenario" else log.path)


def _check_disjoint(tuning: Suite, evaluation: Suite, where: str) -> None:
    """SplitError unless ``tuning`` and ``evaluation`` share no (flight, sim seed) and no generated-flight seed."""
    ev = {(flight_identity(lg), lg.seed) for lg in evaluation.logs}
    for lg in tuning.logs:
        if (flight_identity(lg), lg.seed) in ev:
            seed = f" with sim seed {lg.seed}" if lg.seed is not None else ""
            raise SplitError(f"{where}: the tuning set {tuning.set_name or tuning.name!r} and the evaluation set "
                             f"{evaluation.set_name or evaluation.name!r} share the flight {lg.label!r}{seed}")
    ev_seeds = {seed for _gen, seed in evaluation.flights}
    shared = sorted({seed for _gen, seed in tuning.flights} & ev_seeds)
    if shared:
        raise SplitError(f"{where}: the tuning set {tuning.set_name or tuning.name!r} and the evaluation set "
                         f"{evaluation.set_name or evaluation.name!r} share generated-flight seeds {shared}")


def check_split(sets: dict[str, Suite], source: str = "") -> None:
    """Every tuning set against every evaluation set (:func:`_check_disjoint`); raises SplitError."""
    for t in (s for s in sets.values() if s.role == "tuning"):
        for e in (s for s in sets.values() if s.role == "evaluation"):
            _check_disjoint(t, e, source or "sets")


def _deep_merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(out.get(k), dict) and isinstance(v, dict) else v
    return out


def parse_sets(data: Any, source: str = "", base_dir: str | Path = ".") -> dict[str, Suite]:
    """The suites of a sets file (shared keys + ``sets: {name: {role: ..., keys}}``), checked by
    :func:`check_split`. A set's keys override the shared ones (mappings such as ``sim`` merged key by key); its
    role defaults to its name when that is ``tuning`` or ``evaluation``."""
    if not isinstance(data, dict) or not isinstance(data.get(SETS_KEY), dict) or not data[SETS_KEY]:
        raise SuiteError(f"{_where(source, SETS_KEY)}: expected a mapping of set names to suites")
    shared = {k: v for k, v in data.items() if k != SETS_KEY}
    if "split" in shared or "role" in shared:
        raise SuiteError(f"{_where(source, 'split' if 'split' in shared else 'role')}: not a shared key of a sets "
                         "file (a set's role goes in the set; the file is its own split)")
    sets: dict[str, Suite] = {}
    for set_name, body in data[SETS_KEY].items():
        where = f"{source}#{set_name}" if source else f"#{set_name}"
        if not isinstance(body, dict):
            raise SuiteError(f"{where}: expected a mapping (the set's suite keys)")
        merged = _deep_merge(shared, body)
        merged.setdefault("role", set_name if set_name in ROLES else None)
        if merged["role"] not in ROLES:
            raise SuiteError(f"{where}: role: required, one of {', '.join(ROLES)}")
        if "split" in body:
            raise SuiteError(f"{where}: split: not a key of a set (the file is its own split)")
        suite = parse_suite(merged, where, base_dir)
        sets[str(set_name)] = dataclasses.replace(suite, set_name=str(set_name))
    check_split(sets, source)
    return sets


def _read_yaml(p: Path) -> Any:
    import yaml

    try:
        text = p.read_text()
    except OSError as exc:
        raise SuiteError(f"{p}: cannot read the suite file ({exc.strerror or exc})") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise SuiteError(f"{p}: not valid YAML ({str(exc).splitlines()[0]})") from None


def load_sets(path: str | Path) -> dict[str, Suite]:
    """Every set of a sets file, checked (:func:`parse_sets`)."""
    p = Path(path)
    return parse_sets(_read_yaml(p), str(p), p.parent)


def split_path(path: str | Path, set_name: str | None = None) -> tuple[Path, str | None]:
    """``FILE#SET`` as (FILE, SET); ``set_name``, when given, wins."""
    text = str(path)
    if set_name is None and "#" in Path(text).name:
        text, set_name = text.rsplit("#", 1)
    return Path(text), set_name or None


def load_suite(path: str | Path, set_name: str | None = None) -> Suite:
    """Read and check a suite file (YAML); paths in it are relative to its folder.

    A sets file needs a set: ``set_name`` or ``FILE#SET`` (``fgslam bench benchmarks/suites/compare.yaml#tuning``);
    the whole file's split is checked first."""
    p, set_name = split_path(path, set_name)
    data = _read_yaml(p)
    if isinstance(data, dict) and SETS_KEY in data:
        sets = parse_sets(data, str(p), p.parent)
        if set_name is None:
            raise SuiteError(f"{p}: a sets file ({', '.join(sets)}): name one, as {p}#SET")
        if set_name not in sets:
            raise SuiteError(f"{p}: no set {set_name!r} (sets: {', '.join(sets)})")
        return sets[set_name]
    if set_name is not None:
        raise SuiteError(f"{p}: has no '{SETS_KEY}:' key, so no set {set_name!r}")
    return parse_suite(data, str(p), p.parent)


__all__ = ["DEFAULT_TIMEOUT_S", "FAULT_METHODS", "ROLES", "SUITE_KEYS", "Cell", "LogSpec", "Suite", "check_split",
           "default_flights_dir", "flight_identity", "load_sets", "load_suite", "parse_sets", "parse_suite",
           "split_path"]
