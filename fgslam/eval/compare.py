"""Compare fusion methods on one log: the same visual front-end output, several fusions, one table.

:func:`compare` runs each method of ``methods`` on the log and writes

* ``OUT/<method>/trajectory.tum`` and ``OUT/<method>/metrics.json`` (the figures of ``fgslam replay``'s
  ``metrics.json``: the method's stats plus, with ground truth, :func:`~fgslam.eval.metrics.trajectory_metrics`);
* ``OUT/compare.json`` = ``{"log": ..., "methods": {NAME: metrics}}`` and ``OUT/config.yaml``;
* ``OUT/reference/``: the log's ``reference.tum`` (the recording's own estimate, kept by ``fgslam convert``)
  scored the same way, when there is one;
* the PNG plots of :mod:`fgslam.eval.plots` (top view, x/y/z/yaw over time per method, error over time, ATE bars).

The 2016 visual poses (the ``vo`` method) are computed once and shared by ``vo``, ``replace`` and ``ekf``, so
that those differ only in their fusion; the new front-end's PnP poses (run alone over the log,
:mod:`fgslam.frontend.standalone`) are computed once and shared by ``replace-fe`` and ``ekf-fe``; other methods
(``isam2``, ``navdata``, ...) run through :data:`fgslam.backend.run.METHODS`. ``wall_s`` of a method that uses
shared visual poses includes the time they took (what the method would cost alone); ``fusion_wall_s`` is its
own part.

**Two kinds of rows** (issue 21, "like for like"; ``rows`` in each method's metrics, a column of the table):

* ``2016``: ``vo``, ``replace``, ``ekf`` as the thesis ran them: the 2016 odometry's poses, reaching the fusions
  ``replace.visual_delay_s`` / ``ekf.visual_delay_s`` (0.3 s, the thesis's measurement) after their image;
* ``like-for-like``: :data:`LIKE_FOR_LIKE_METHODS` (``isam2``, ``fixed-lag``, ``isam2-imu``, ``isam2-smart``,
  ``replace-fe``, ``ekf-fe``): the new front-end, every visual input usable only from its image's capture time plus
  one latency model, ``compare.like_for_like_latency`` (default 0.3 s, :mod:`fgslam.backend.latency`), which
  replaces ``backend.replay_latency`` for these rows. ``replace-fe`` / ``ekf-fe`` against ``isam2`` is then the
  fusion alone; ``replace`` against ``replace-fe`` the front-end alone.

Each method's metrics record its ``visual_latency`` (``{"mode": none|fixed|measured, "seconds": ...}``; None for a
method without visual input).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fgslam.config import Config, dump_config
from fgslam.errors import FgslamError
from fgslam.types import Sensor, Trajectory

DEFAULT_METHODS: tuple[str, ...] = ("isam2", "replace-fe", "ekf-fe", "replace", "ekf", "vo", "navdata")
# the row of a log's reference.tum (the recording's own estimate, e.g. the AR.Drone driver's /ardrone/odometry)
REFERENCE_METHOD = "reference"
# methods that consume the shared 2016 visual poses (the faithful 2016 rows)
VISUAL_METHODS: tuple[str, ...] = ("vo", "replace", "ekf")
# methods that consume the shared poses of the new front-end run alone
FE_METHODS: tuple[str, ...] = ("replace-fe", "ekf-fe")
# the rows whose visual input is the new front-end under compare.like_for_like_latency
LIKE_FOR_LIKE_METHODS: tuple[str, ...] = ("isam2", "fixed-lag", "isam2-imu", "isam2-smart", *FE_METHODS)
# the "rows" value of each kind (metrics.json, the table's "rows" column)
ROWS_2016 = "2016"
ROWS_LIKE_FOR_LIKE = "like-for-like"
# the columns of the comparison table, in order
# ate_rmse_posyaw_m beside ate_rmse_m: a smoother that estimates the AHRS bias makes its later poses level while
# its first pose keeps the AHRS's tilt, which the first-pose anchoring turns the whole flight by; its vertical
# part (a height sensor's error is every method's) and the tilt error beside it
TABLE_COLUMNS: tuple[str, ...] = ("ate_rmse_m", "ate_rmse_posyaw_m", "ate_rmse_posyaw_z_m", "tilt_rmse_deg",
                                  "ate_rmse_se3_m", "final_position_error_m", "drift_percent", "max_jump_m",
                                  "rpe_trans_rmse_m", "wall_s")
# short headers of those columns (the table's caption names them in full)
TABLE_HEADERS: dict[str, str] = {
    "ate_rmse_m": "ATE (m)", "ate_rmse_posyaw_m": "ATE pos+yaw (m)", "ate_rmse_posyaw_z_m": "of it z (m)",
    "tilt_rmse_deg": "tilt (deg)", "ate_rmse_se3_m": "ATE SE3 (m)",
    "final_position_error_m": "final (m)", "drift_percent": "drift (%)", "max_jump_m": "max jump (m)",
    "rpe_trans_rmse_m": "RPE (m)", "wall_s": "wall (s)",
}


@dataclass
class CompareResult:
    """A finished comparison: where it was written, each method's metrics and trajectory, the plots."""

    path: Path
    log: str
    metrics: dict[str, dict[str, Any]]
    trajectories: dict[str, Trajectory]
    ground_truth: Trajectory | None
    plots: list[Path] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """The content of ``compare.json``."""
        return {"log": self.log, "methods": self.metrics}


def _check_methods(methods: Sequence[str]) -> list[str]:
    from fgslam.backend.run import METHODS

    if not methods:
        raise FgslamError("compare needs at least one method")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise FgslamError(f"unknown method {unknown[0]!r} (known: {', '.join(sorted(METHODS))})")
    return list(dict.fromkeys(methods))


def compare(log: str | Path, methods: Sequence[str] = DEFAULT_METHODS, out: str | Path = "compare",
            config: Config | None = None, plots: bool = True,
            progress: Callable[[str], None] | None = None, source: str | Path | None = None) -> CompareResult:
    """Run ``methods`` on the log at ``log``, write ``out`` (see the module doc) and return the result.
    ``source``: the recording the log was converted from, named as the log in the metrics."""
    import dataclasses

    from fgslam.backend.ekf import run_ekf
    from fgslam.backend.latency import Latency, parse_latency
    from fgslam.backend.replace import run_replace
    from fgslam.backend.run import METHODS, MethodOutput, run_fusion_fe
    from fgslam.eval.metrics import trajectory_metrics
    from fgslam.frontend.vo2016 import run_vo2016
    from fgslam.io.logformat import LogReader
    from fgslam.io.tum import trajectory_from_poses, write_tum

    names = _check_methods(methods)
    config = config or Config()
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        raise FgslamError(f"{out_dir}: exists and is not a folder")
    reader = LogReader(log)
    gt = reader.ground_truth()
    say = progress or (lambda _msg: None)
    log_name = str(Path(source if source is not None else log))

    # 1. the shared front-end output, once
    vo_run = None
    vo_wall_s = 0.0
    has_camera = reader.meta.camera is not None and Sensor.CAMERA in reader.streams
    if not has_camera:
        if "vo" in names:
            say("vo: skipped (the log has no camera)")
            names = [n for n in names if n != "vo"]
        # without a camera, replace and ekf run on their other sensors alone (no visual poses)
    elif any(n in VISUAL_METHODS for n in names):
        say("vo: the 2016 visual poses (shared by vo, replace, ekf)")
        t0 = time.perf_counter()
        vo_run = run_vo2016(reader, config.vo)
        vo_wall_s = time.perf_counter() - t0
    # the like-for-like rows: the new front-end's output under one latency model
    lfl_latency = parse_latency(config.compare.like_for_like_latency, "compare.like_for_like_latency")
    lfl_config = dataclasses.replace(config, backend=dataclasses.replace(
        config.backend, replay_latency=config.compare.like_for_like_latency))
    fe_run = None
    fe_wall_s = 0.0
    if has_camera and any(n in FE_METHODS for n in names):
        from fgslam.frontend.standalone import run_frontend_poses

        say("fe: the new front-end's poses, run alone (shared by replace-fe, ekf-fe)")
        t0 = time.perf_counter()
        fe_run = run_frontend_poses(reader, config.frontend)
        fe_wall_s = time.perf_counter() - t0

    def visual_latency(name: str) -> dict[str, Any] | None:
        if name in LIKE_FOR_LIKE_METHODS:
            return lfl_latency.describe() if has_camera else None
        if name in ("replace", "ekf"):
            delay = config.replace.visual_delay_s if name == "replace" else config.ekf.visual_delay_s
            return Latency("fixed", delay).describe() if has_camera else None
        if name == "vo":
            return Latency("none").describe()  # the poses themselves, stamped at their images' capture
        return None

    # 2. each method
    metrics: dict[str, dict[str, Any]] = {}
    trajectories: dict[str, Trajectory] = {}
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in names:
        say(name)
        t0 = time.perf_counter()
        if name == "vo" and vo_run is not None:
            poses = vo_run.poses
            res = MethodOutput(trajectory_from_poses([p.t_ns for p in poses], [p.T_world_body for p in poses],
                                                     name="vo"), dict(vo_run.stats))
        elif name == "replace" and (vo_run is not None or not has_camera):
            res = run_replace(reader, config, vo_run.poses if vo_run is not None else [])
        elif name == "ekf" and (vo_run is not None or not has_camera):
            res = run_ekf(reader, config, vo_run.poses if vo_run is not None else [])
        elif name in FE_METHODS:
            res = run_fusion_fe(reader, lfl_config, name.removesuffix("-fe"), fe_run)
        else:
            res = METHODS[name](reader, lfl_config if name in LIKE_FOR_LIKE_METHODS else config)
        own_s = time.perf_counter() - t0
        shared_s = vo_wall_s if name in VISUAL_METHODS else fe_wall_s if name in FE_METHODS else 0.0
        m: dict[str, Any] = {"log": log_name, "method": name, "wall_s": own_s + shared_s, **res.stats}
        if name in VISUAL_METHODS or name in FE_METHODS:
            m["fusion_wall_s"] = own_s if name != "vo" else 0.0
            m["frontend_wall_s"] = shared_s
        m["rows"] = (ROWS_2016 if name in VISUAL_METHODS else ROWS_LIKE_FOR_LIKE if name in LIKE_FOR_LIKE_METHODS
                     else None)
        m["visual_latency"] = visual_latency(name)
        if gt is not None and len(res.trajectory) > 0:
            m.update(trajectory_metrics(res.trajectory, gt))
            for extra, traj in res.extra.items():
                if len(traj) > 1:
                    m[extra] = trajectory_metrics(traj, gt)
        run_dir = out_dir / name
        run_dir.mkdir(parents=True, exist_ok=True)
        write_tum(run_dir / "trajectory.tum", res.trajectory)
        for extra, traj in res.extra.items():
            write_tum(run_dir / f"{extra}.tum", traj)
        (run_dir / "metrics.json").write_text(json.dumps(m, indent=2) + "\n")
        metrics[name] = m
        trajectories[name] = res.trajectory

    # the recording's own estimate (an on-board driver's odometry, an autopilot's), when convert kept one
    ref = reader.reference()
    if ref is not None:
        m = {"log": log_name, "method": REFERENCE_METHOD, "source": reader.meta.source}
        if gt is not None:
            m.update(trajectory_metrics(ref, gt))
        run_dir = out_dir / REFERENCE_METHOD
        run_dir.mkdir(parents=True, exist_ok=True)
        write_tum(run_dir / "trajectory.tum", ref)
        (run_dir / "metrics.json").write_text(json.dumps(m, indent=2) + "\n")
        metrics[REFERENCE_METHOD] = m
        trajectories[REFERENCE_METHOD] = ref

    result = CompareResult(out_dir, log_name, metrics, trajectories, gt)
    (out_dir / "compare.json").write_text(json.dumps(result.to_json(), indent=2) + "\n")
    dump_config(config, out_dir / "config.yaml")

    # 3. plots (navdata dead reckoning and the visual poses are drawn with each fused method)
    if plots:
        from fgslam.eval.plots import write_plots

        say("plots")
        navdata = trajectories.get("navdata")
        if navdata is None and "navdata" in METHODS:
            navdata = METHODS["navdata"](reader, config).trajectory
        visual = trajectories.get("vo")
        if visual is None and vo_run is not None:
            visual = trajectory_from_poses([p.t_ns for p in vo_run.poses], [p.T_world_body for p in vo_run.poses],
                                           name="vo")
        result.plots = write_plots(out_dir, trajectories, gt, metrics, navdata=navdata, visual=visual)
    return result


def row_kind(m: dict[str, Any]) -> str:
    """The table's ``rows`` cell of one method's metrics: ``2016`` or ``like-for-like`` and its visual latency
    (``2016, 0.3 s``), ``-`` for a method without visual input (``navdata``, ``reference``)."""
    kind = m.get("rows")
    lat = m.get("visual_latency")
    if kind is None:
        return "-"
    if not lat:
        return str(kind)
    when = f"{lat['seconds']:g} s" if lat.get("mode") == "fixed" else str(lat.get("mode"))
    return f"{kind}, {when}" if m.get("method") != "vo" else f"{kind}, poses"


def table_rows(metrics: dict[str, dict[str, Any]], columns: Sequence[str] = TABLE_COLUMNS) -> list[list[str]]:
    """The comparison table as text cells: one row per method, ``columns`` formatted (``-`` when missing)."""
    rows = []
    for name, m in metrics.items():
        cells = [name]
        for c in columns:
            v = m.get(c)
            cells.append("-" if v is None else f"{v:.4f}" if isinstance(v, float) else str(v))
        rows.append(cells)
    return rows


__all__ = ["DEFAULT_METHODS", "FE_METHODS", "LIKE_FOR_LIKE_METHODS", "REFERENCE_METHOD", "ROWS_2016",
           "ROWS_LIKE_FOR_LIKE", "TABLE_COLUMNS", "TABLE_HEADERS", "VISUAL_METHODS", "CompareResult", "compare",
           "row_kind", "table_rows"]
