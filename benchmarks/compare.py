"""Fusion methods side by side: isam2, replace (the 2016 baseline), ekf, vo and navdata on simulated flights.

Simulates ``translate-y-2m``, ``back-and-forth-y-2m``, ``hover-60s``, ``square-loop-4m`` and a 40 s flight of
our own (a 2 m x 1.5 m rectangle with four 90-degree yaw turns, height 0.6-1.5 m, flown with
``fgslam simulate --trajectory``), runs every log x seed x method as a ``fgslam bench`` suite (cells in
``OUT/bench``: each method alone with compare's machinery, on a process pool or Ray; the simulated logs cached by
content hash, linked as ``OUT[/seed<N>]/logs/<name>``), draws compare's plots per log into
``OUT[/seed<N>]/compare/<name>`` and prints JSON: per log,
per method, the table's figures, plus ``replace`` at the thesis's 2.3 Hz visual rate (``replace@2.3Hz``, from
the same visual poses) and the ratios the compare issue asks for
(``ate_rmse_m(isam2) / ate_rmse_m(replace)``, ``/ ekf``, ``max_jump_m(isam2) / max_jump_m(replace)``).

``--tune-ekf`` instead runs the grid of EKF noise settings on ``square-loop-4m`` that chose the EKF defaults (or,
with ``--suite FILE --set tuning``, on every log of that set, ranked by the mean of the suite's metric).

**Tuning apart from scoring** (docs/bench.md, "Tuning and evaluation sets"): ``--suite
benchmarks/suites/compare.yaml --set evaluation`` runs that set of the sets file (generated flights 101-105 x sim
seeds 0, 1, 2; the tuning set is flights 1-5 and the named scenarios x sim seeds 7, 8) through ``fgslam bench``
and reports, per ratio of :data:`SET_RATIOS` whose methods the set has (``isam2 / replace``, ``isam2 / ekf``,
``isam2 / replace-fe``, ``isam2 / ekf-fe``), of ``ate_rmse_posyaw_m`` first (then ``ate_rmse_m``): the mean over
the set's flights x seeds, a 95 % interval (a two-stage percentile bootstrap, flights then seeds within them,
2000 resamples, fixed seed: ``fgslam.bench.report.cluster_interval``) and a row per flight; prints JSON (with the
suite file, set and role it came from), writes ``OUT/compare.json`` and ``OUT/summary.md``. A tuning run
(``--tune-ekf``) refuses an evaluation set with a one-line ``SplitError``; without ``--suite`` it checks its
scenario and seed against the evaluation sets of :data:`SPLIT_FILE`.

``first_tilt_floor`` per log is what the first pose's tilt alone costs the anchored ATE (see
:func:`first_tilt_floor`); ``--seeds 0 1 2`` runs several seeds and summarises each ratio over them.

    python benchmarks/compare.py --out results/compare [--seed 0 | --seeds 0 1 2] [--logs translate-y-2m own-40s]
        [--engine local|ray] [--workers N] [--resume]
    python benchmarks/compare.py --suite benchmarks/suites/compare.yaml --set evaluation --out results/eval
    python benchmarks/compare.py --suite benchmarks/suites/compare.yaml --set tuning --tune-ekf --out results/tune
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

SCENARIOS = ("translate-y-2m", "back-and-forth-y-2m", "hover-60s", "square-loop-4m")
OWN = "own-40s"
METHODS = ("isam2", "replace", "ekf", "vo", "navdata")
FIGURES = ("ate_rmse_m", "ate_rmse_posyaw_m", "ate_rmse_se3_m", "final_position_error_m", "drift_percent",
           "max_jump_m", "rpe_trans_rmse_m", "wall_s")
# the compare issue's goals: ate_rmse_m(isam2) <= 0.2 x replace's and <= 0.5 x ekf's
GOALS = {"ate_isam2_over_replace": 0.2, "ate_isam2_over_ekf": 0.5}
# issue 21's goals on the evaluation set (like for like; ATE on first position + yaw): isam2 <= 0.3 x replace's
# (the 2016 fusion as it was) and <= 0.5 x ekf-fe's (the same front-end's poses, as late, through an EKF)
SET_GOALS = {"isam2/replace": 0.3, "isam2/ekf-fe": 0.5}
# the AHRS samples after the first output's time that give the first pose's tilt (the back-end's alignment)
FIRST_TILT_WINDOW_S = 0.1
# the sets file of the comparison: its tuning set is what settings are chosen on, its evaluation sets are scored
SPLIT_FILE = Path(__file__).resolve().parent / "suites" / "compare.yaml"
# the ratios a set's report gives, (numerator, denominator) methods; one whose methods the set lacks is skipped
SET_RATIOS: tuple[tuple[str, str], ...] = (("isam2", "replace"), ("isam2", "ekf"), ("isam2", "replace-fe"),
                                           ("isam2", "ekf-fe"))
# the metrics of a set's ratios, the lead first: ATE anchored on the first position and yaw
SET_METRICS: tuple[str, ...] = ("ate_rmse_posyaw_m", "ate_rmse_m")
# (t_s, x_m, y_m, z_m, yaw_deg) waypoints of our own flight, joined by minimum-jerk segments
OWN_WAYPOINTS = (
    (0.0, 0.0, 0.0, 0.8, 0.0), (3.0, 0.0, 0.0, 0.8, 0.0), (9.0, 2.0, 0.0, 1.2, 0.0), (12.0, 2.0, 0.0, 1.2, 90.0),
    (18.0, 2.0, 1.5, 1.5, 90.0), (21.0, 2.0, 1.5, 1.5, 180.0), (27.0, 0.0, 1.5, 0.6, 180.0),
    (30.0, 0.0, 1.5, 0.6, 270.0), (36.0, 0.0, 0.0, 1.0, 270.0), (40.0, 0.0, 0.0, 1.0, 360.0),
)


def waypoints_tum(path: Path, waypoints: Any, rate_hz: float = 20.0, header: str | None = None) -> Path:
    """A TUM file (``t x y z qx qy qz qw``, seconds) flying ``waypoints`` (rows ``t_s, x, y, z, yaw_deg``) by
    minimum-jerk segments."""
    wp = np.asarray(waypoints, dtype=float)
    rows = []
    for t in np.arange(0.0, wp[-1, 0] + 1e-9, 1.0 / rate_hz):
        i = min(int(np.searchsorted(wp[:, 0], t, side="right")) - 1, len(wp) - 2)
        tau = (t - wp[i, 0]) / (wp[i + 1, 0] - wp[i, 0])
        s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        x, y, z, yaw_deg = wp[i, 1:] + s * (wp[i + 1, 1:] - wp[i, 1:])
        half = math.radians(yaw_deg) / 2
        rows.append(f"{t:.4f} {x:.6f} {y:.6f} {z:.6f} 0 0 {math.sin(half):.9f} {math.cos(half):.9f}")
    path.write_text((f"# {header}\n" if header else "") + "\n".join(rows) + "\n")
    return path


def own_trajectory_tum(path: Path, rate_hz: float = 20.0) -> Path:
    """Write our own 40 s flight as a TUM file (``t x y z qx qy qz qw``, seconds)."""
    return waypoints_tum(path, OWN_WAYPOINTS, rate_hz, header="fgslam benchmarks/compare.py: own 40 s flight")


def simulate_log(name: str, out: Path, seed: int) -> Path:
    """The scenario ``name`` with ``seed``, simulated into the bench cache (``out/bench/logs/<key>``) unless there."""
    from fgslam.bench.suite import LogSpec
    from fgslam.bench.work import simulate_log as simulate_into

    spec = LogSpec("scenario", name, seed=seed)
    dest = out / "bench" / "logs" / spec.cache_key()
    simulate_into({"dest": str(dest), "log": {"kind": spec.kind, "label": spec.label, "path": spec.path,
                                              "seed": seed, "sim": {}}})
    return dest


def compare_suite(out: Path, logs: list[str], seeds: list[int]) -> Any:
    """The fgslam bench suite of the comparison: ``logs`` (scenario names and/or :data:`OWN`) x ``seeds`` x
    :data:`METHODS`, ratios to replace."""
    from fgslam.bench.suite import parse_suite

    data: dict[str, Any] = {"name": "compare", "seeds": seeds, "methods": list(METHODS), "baseline": "replace",
                            "timeout_s": 3600, "scenarios": [n for n in logs if n != OWN]}
    if OWN in logs:
        (out / "logs").mkdir(parents=True, exist_ok=True)
        data["trajectories"] = [str(own_trajectory_tum(out / "logs" / f"{OWN}.tum"))]
    return parse_suite(data, "benchmarks/compare.py", out)


def run_bench(out: Path, logs: list[str], seeds: list[int], engine: str = "local", workers: int | None = None,
              address: str | None = None, resume: bool = False) -> dict[tuple[str, int], dict[str, Any]]:
    """Every log x seed x method as ``fgslam bench`` cells (in ``out/bench``); per (log, seed): the log folder and,
    per method, its row and its trajectory file."""
    from fgslam.bench.runner import run_suite
    from fgslam.progress import progress_bar

    suite = compare_suite(out, logs, seeds)
    total = len(suite.cells())
    with progress_bar("compare", "bench", False, unit="cells") as bar:
        def show(done: int, failed: int, remaining: int) -> None:
            if bar is not None:
                bar(done + failed, total, description=f"{done} done, {failed} failed, {remaining} remaining")

        res = run_suite(suite, out / "bench", engine, workers, address, resume, cache_dir=out / "bench" / "logs",
                        progress=show)
    per: dict[tuple[str, int], dict[str, Any]] = {}
    for row in res.rows:
        if row.get("error"):
            raise RuntimeError(f"{row['cell_id']}: {row['error']}")
        entry = per.setdefault((row["log"], row["seed"]), {"log": Path(row["log_path"]), "methods": {}})
        tum = out / "bench" / "runs" / row["cell_id"] / row["method"] / "trajectory.tum"
        entry["methods"][row["method"]] = {"row": row, "tum": tum}
    return per


def _link_log(link: Path, log: Path) -> None:
    """``link`` -> the folder ``log`` (a cached log, a cell's method folder): the old layout
    (``OUT[/seed<N>]/logs/<name>``, ``OUT[/seed<N>]/compare/<name>/<method>``) keeps working."""
    link.parent.mkdir(parents=True, exist_ok=True)
    if link.is_symlink() or not link.exists():
        link.unlink(missing_ok=True)
        link.symlink_to(log.resolve(), target_is_directory=True)


def _visual_poses_from_run(vo_tum: Path) -> list[Any]:
    from fgslam.frontend.vo2016 import VisualPose
    from fgslam.io.tum import poses_from_trajectory, read_tum

    traj = read_tum(vo_tum)
    return [VisualPose(int(t), T, 0) for t, T in zip(traj.t_ns.tolist(), poses_from_trajectory(traj), strict=True)]


def _replace_at(log: Path, vo_tum: Path, rate_hz: float) -> dict[str, Any]:
    from fgslam.backend.replace import run_replace
    from fgslam.config import Config
    from fgslam.eval.metrics import trajectory_metrics
    from fgslam.io.logformat import LogReader

    reader = LogReader(log)
    cfg = Config()
    cfg = dataclasses.replace(cfg, replace=dataclasses.replace(cfg.replace, visual_rate_hz=rate_hz))
    t0 = time.perf_counter()
    res = run_replace(reader, cfg, _visual_poses_from_run(vo_tum))
    m = trajectory_metrics(res.trajectory, reader.ground_truth())  # type: ignore[arg-type]
    m["wall_s"] = time.perf_counter() - t0
    m["visual_used"] = res.stats["visual_used"]
    return m


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b else None


def first_tilt_floor(log: Path, est_tum: Path) -> dict[str, Any] | None:
    """What the first pose's tilt alone costs ``ate_rmse_m``, which anchors the whole first pose.

    An estimator in the air knows its first roll/pitch only from the AHRS (nothing else measures tilt 0.1 s into
    a flight), so its first pose carries the AHRS's error there, and the anchoring turns the whole trajectory
    by it. This is the ``ate_rmse_m`` of a perfect estimate at ``est_tum``'s times (ground truth) whose first
    pose has the AHRS's mean roll/pitch error over the FIRST_TILT_WINDOW_S after the first time: a floor for
    any estimate whose later poses are level (their tilt right, as a smoother that estimates the AHRS bias
    makes them). None without an attitude stream or ground truth."""
    from fgslam.eval.metrics import anchor_to_first, interpolate
    from fgslam.geometry import euler_from_rot, quat_wxyz_from_rot, rot_from_euler, rot_from_quat_wxyz
    from fgslam.io.logformat import LogReader
    from fgslam.io.tum import read_tum
    from fgslam.types import Sensor

    reader = LogReader(log, load_images=False)
    gt = reader.ground_truth()
    if gt is None or Sensor.ATTITUDE not in reader.streams:
        return None
    t_est = read_tum(est_tum).t_ns
    t_att, att = reader.times(Sensor.ATTITUDE), reader.values(Sensor.ATTITUDE)
    sel = (t_att >= t_est[0]) & (t_att <= t_est[0] + FIRST_TILT_WINDOW_S * 1e9)
    if not sel.any():
        return None
    truth = np.array([euler_from_rot(rot_from_quat_wxyz(q)) for q in interpolate(gt, t_att[sel]).quats_wxyz])
    tilt_error = (att[sel, :2] - truth[:, :2]).mean(axis=0)
    perfect = interpolate(gt, t_est)
    rpy0 = euler_from_rot(rot_from_quat_wxyz(perfect.quats_wxyz[0]))
    quats = perfect.quats_wxyz.copy()
    quats[0] = quat_wxyz_from_rot(rot_from_euler(rpy0[0] + tilt_error[0], rpy0[1] + tilt_error[1], rpy0[2]))
    tilted = dataclasses.replace(perfect, quats_wxyz=quats)
    err = np.linalg.norm(anchor_to_first(tilted, perfect) - perfect.positions_m, axis=1)
    return {"first_tilt_error_deg": [round(math.degrees(float(a)), 4) for a in tilt_error],
            "ate_rmse_m": float(np.sqrt(np.mean(err**2)))}


def run(out: Path, logs: list[str], seed: int, cells: dict[tuple[str, int], dict[str, Any]]) -> dict[str, Any]:
    """The figures per log and method of one seed, from the bench cells (``run_bench``); the plots of each log into
    ``out/compare/<name>``."""
    from fgslam.eval.plots import write_plots
    from fgslam.io.logformat import LogReader
    from fgslam.io.tum import read_tum

    result: dict[str, Any] = {"seed": seed, "logs": {}}
    for name in logs:
        entry = cells[(name, seed)]
        log = entry["log"]
        _link_log(out / "logs" / name, log)
        metrics = {m: {k: v for k, v in c["row"].items()} for m, c in entry["methods"].items()}
        per: dict[str, Any] = {m: {k: metrics[m].get(k) for k in FIGURES} for m in METHODS if m in metrics}
        vo_tum, isam2_tum = entry["methods"]["vo"]["tum"], entry["methods"]["isam2"]["tum"]
        per["replace@2.3Hz"] = {k: v for k, v in _replace_at(log, vo_tum, 2.3).items()
                                if k in FIGURES or k == "visual_used"}
        isam2, rep, ekf = (metrics.get(m, {}) for m in ("isam2", "replace", "ekf"))
        floor = first_tilt_floor(log, isam2_tum)
        per["first_tilt_floor"] = floor
        per["ratios"] = {
            "ate_isam2_over_replace": _ratio(isam2.get("ate_rmse_m"), rep.get("ate_rmse_m")),
            "ate_isam2_over_replace_2.3Hz": _ratio(isam2.get("ate_rmse_m"), per["replace@2.3Hz"]["ate_rmse_m"]),
            "ate_isam2_over_ekf": _ratio(isam2.get("ate_rmse_m"), ekf.get("ate_rmse_m")),
            # the same anchored on the first position and yaw (ate_rmse_posyaw_m)
            "ate_posyaw_isam2_over_replace": _ratio(isam2.get("ate_rmse_posyaw_m"), rep.get("ate_rmse_posyaw_m")),
            "ate_posyaw_isam2_over_ekf": _ratio(isam2.get("ate_rmse_posyaw_m"), ekf.get("ate_rmse_posyaw_m")),
            # the lowest ate_isam2_over_replace a level estimate could reach: the first tilt's floor over replace
            "first_tilt_floor_over_replace": _ratio(floor["ate_rmse_m"] if floor else None, rep.get("ate_rmse_m")),
            "max_jump_isam2_over_replace": _ratio(isam2.get("max_jump_m"), rep.get("max_jump_m")),
            "max_jump_isam2_over_replace_2.3Hz": _ratio(isam2.get("max_jump_m"),
                                                        per["replace@2.3Hz"]["max_jump_m"]),
        }
        # the cells' own times (each method alone, its shared visual poses included), summed
        per["compare_wall_s"] = sum(c["row"]["cell_wall_s"] for c in entry["methods"].values())
        result["logs"][name] = per
        # the figures compare drew: every method's trajectory over the ground truth
        trajs = {m: read_tum(c["tum"]) for m, c in entry["methods"].items()}
        cmp_dir = out / "compare" / name
        write_plots(cmp_dir, trajs, LogReader(log, load_images=False).ground_truth(), metrics,
                    navdata=trajs.get("navdata"), visual=trajs.get("vo"))
        for m, c in entry["methods"].items():  # compare's OUT/<method>/ (trajectory.tum, metrics.json): the cell's
            _link_log(cmp_dir / m, c["tum"].parent)
        (cmp_dir / "compare.json").write_text(json.dumps({"log": name, "methods": metrics}, indent=2,
                                                         default=str) + "\n")
        print(json.dumps({name: per}), file=sys.stderr, flush=True)
    return result


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Per log and ratio over the seeds: each seed's value, the median, the worst, how many seeds meet the goal."""
    summary: dict[str, Any] = {}
    for name in runs[0]["logs"]:
        per: dict[str, Any] = {}
        for key in runs[0]["logs"][name]["ratios"]:
            vals = [r["logs"][name]["ratios"][key] for r in runs if r["logs"][name]["ratios"][key] is not None]
            if not vals:
                continue
            row: dict[str, Any] = {"per_seed": vals, "median": float(np.median(vals)), "max": max(vals)}
            goal = GOALS.get(key) or GOALS.get(key.replace("_posyaw", ""))
            if goal is not None and "floor" not in key:
                row["goal"] = goal
                row["seeds_meeting_goal"] = sum(v <= goal for v in vals)
            per[key] = row
        summary[name] = per
    return summary


EKF_GRID: dict[str, tuple[float, ...]] = {
    "velocity_noise_mps": (0.02, 0.05, 0.1), "visual_sigma_xy_m": (0.01, 0.02, 0.05),
    "velocity_bias_rw_mps_per_sqrt_s": (0.001, 0.003, 0.01), "yaw_rate_noise_radps": (0.002, 0.01)}


def tuning_suite(suite_file: Path | None, set_name: str | None, seed: int) -> Any:
    """The suite a tuning run may use: the set ``set_name`` of ``suite_file`` (refused with a SplitError when it is
    an evaluation set), or, without a file, ``square-loop-4m`` with ``seed`` checked against the evaluation sets of
    :data:`SPLIT_FILE` (a SplitError if they hold that scenario with that seed)."""
    from fgslam.bench.suite import load_suite, parse_suite
    from fgslam.errors import SuiteError

    if suite_file is not None:
        suite = load_suite(suite_file, set_name)
        suite.require_tuning_allowed()
        return suite
    if set_name is not None:
        raise SuiteError("--set needs --suite (the sets file)")
    return parse_suite({"name": "tune-ekf", "scenarios": ["square-loop-4m"], "seeds": [seed], "methods": ["ekf"],
                        "role": "tuning", "split": str(SPLIT_FILE)}, "benchmarks/compare.py --tune-ekf")


def _suite_log(spec: Any, out: Path) -> Path:
    """A suite's log: a recorded folder as it is, a simulated one in the bench cache (``out/bench/logs/<key>``)."""
    from fgslam.bench.work import simulate_log as simulate_into

    if not spec.simulated:
        return Path(spec.path)
    dest = out / "bench" / "logs" / spec.cache_key()
    simulate_into({"dest": str(dest), "log": {"kind": spec.kind, "label": spec.label, "path": spec.path,
                                              "seed": spec.seed, "sim": spec.sim}})
    return dest


def tune_ekf(out: Path, seed: int, suite: Any = None) -> dict[str, Any]:
    """The grid of EKF noise settings (:data:`EKF_GRID`) on every log of ``suite`` (a tuning suite, see
    :func:`tuning_suite`; default ``square-loop-4m`` with ``seed``): per setting the mean ATE over the logs
    (anchored, and on the first position and yaw), best first by the suite's metric when it has several logs, by
    ``ate_rmse_m`` on one."""
    from fgslam.backend.ekf import run_ekf
    from fgslam.config import Config
    from fgslam.eval.metrics import trajectory_metrics
    from fgslam.frontend.vo2016 import visual_poses
    from fgslam.io.logformat import LogReader

    suite = suite if suite is not None else tuning_suite(None, None, seed)
    suite.require_tuning_allowed()
    base = Config()
    keys = list(EKF_GRID)
    sums: dict[tuple[float, ...], dict[str, list[float]]] = {}
    for spec in suite.logs:
        reader = LogReader(_suite_log(spec, out))
        gt = reader.ground_truth()
        poses = visual_poses(reader, base.vo)
        for combo in itertools.product(*EKF_GRID.values()):
            ekf = dataclasses.replace(base.ekf, **dict(zip(keys, combo, strict=True)))
            m = trajectory_metrics(run_ekf(reader, dataclasses.replace(base, ekf=ekf), poses).trajectory, gt)  # type: ignore[arg-type]
            acc = sums.setdefault(combo, {"ate_rmse_m": [], "ate_rmse_posyaw_m": [], "max_jump_m": []})
            for k in acc:
                acc[k].append(float(m[k]))
    rows = [{**dict(zip(keys, combo, strict=True)), **{k: float(np.mean(v)) for k, v in acc.items()}}
            for combo, acc in sums.items()]
    rank = "ate_rmse_m" if len(suite.logs) == 1 else suite.metric
    rows.sort(key=lambda r: r.get(rank, r["ate_rmse_m"]))
    head: dict[str, Any] = ({"log": suite.logs[0].label, "seed": suite.logs[0].seed} if len(suite.logs) == 1 else
                            {"logs": [f"{lg.label}@{lg.seed}" for lg in suite.logs]})
    return {**head, "suite_file": suite.source, "set": suite.set_name or None, "role": suite.role or None,
            "ranked_by": rank, "grid": rows}


def set_ratios(rows: list[dict[str, Any]], metric: str, num: str, den: str) -> dict[str, list[tuple[int, float]]]:
    """Per flight (log label): ``(seed, metric(num) / metric(den))`` of every seed where both cells succeeded."""
    vals: dict[tuple[str, Any], dict[str, float]] = {}
    for r in rows:
        if not r.get("error") and isinstance(r.get(metric), int | float) and not isinstance(r.get(metric), bool):
            vals.setdefault((r["log"], r["seed"]), {})[r["method"]] = float(r[metric])
    out: dict[str, list[tuple[int, float]]] = {}
    for (log, seed), v in vals.items():
        if num in v and den in v and v[den] > 0 and math.isfinite(v[num]):
            out.setdefault(log, []).append((seed, v[num] / v[den]))
    return out


def evaluate_rows(rows: list[dict[str, Any]], methods: list[str]) -> dict[str, Any]:
    """The report of a set's cells: per metric of :data:`SET_METRICS` and ratio of :data:`SET_RATIOS` whose two
    methods are in ``methods``, the mean over flights x seeds, its 95 % interval (``cluster_interval``) and per
    flight the value of each seed and their mean; per method, the metric's mean and interval."""
    from fgslam.bench.report import cluster_interval

    result: dict[str, Any] = {"interval": "95 %, two-stage percentile bootstrap (flights, then seeds within a flight)"
                                          ", 2000 resamples, rng seed 0", "ratios": {}, "methods": {}}
    present = [(a, b) for a, b in SET_RATIOS if a in methods and b in methods]
    result["skipped_ratios"] = [f"{a}/{b}" for a, b in SET_RATIOS if (a, b) not in present]
    for metric in SET_METRICS:
        per_metric: dict[str, Any] = {}
        for a, b in present:
            by_flight = set_ratios(rows, metric, a, b)
            stats = cluster_interval([[v for _s, v in pairs] for pairs in by_flight.values()])
            goal = SET_GOALS.get(f"{a}/{b}") if metric == "ate_rmse_posyaw_m" else None
            per_metric[f"{a}/{b}"] = {
                **stats, **({"goal": goal} if goal is not None else {}),
                "per_flight": {f: {"mean": float(np.mean([v for _s, v in pairs])),
                                   "per_seed": {str(s): v for s, v in sorted(pairs)}}
                               for f, pairs in by_flight.items()}}
        result["ratios"][metric] = per_metric
        for m in methods:
            groups: dict[str, list[float]] = {}
            for r in rows:
                if r["method"] == m and not r.get("error") and isinstance(r.get(metric), int | float):
                    groups.setdefault(r["log"], []).append(float(r[metric]))
            result["methods"].setdefault(m, {})[metric] = cluster_interval(list(groups.values()))
    result["failed_cells"] = [{"cell_id": r["cell_id"], "error": r["error"]} for r in rows if r.get("error")]
    return result


def _f(x: Any) -> str:
    return "-" if x is None else f"{x:.3f}"


def set_summary_markdown(report: dict[str, Any]) -> str:
    """The text of ``OUT/summary.md`` of a set's report (:func:`run_set`)."""
    src = report["source"]
    lines = [f"# compare: {src['suite']} / {src['set']} ({src['role']})", "",
             f"Suite file `{src['suite_file']}`, set `{src['set']}`: {src['flights']} flights x sim seeds "
             f"{src['seeds']}, methods {', '.join(src['methods'])}; {src['cells']} cells, "
             f"{len(report['failed_cells'])} failed. Interval: {report['interval']}.", ""]
    if report["skipped_ratios"]:
        lines += [f"Ratios skipped (a method not in the set): {', '.join(report['skipped_ratios'])}.", ""]
    for metric, per in report["ratios"].items():
        if not per:
            continue
        lines += [f"## `{metric}` ratios", "", "| ratio | flights | cells | mean | 95 % interval | goal |",
                  "|---|---|---|---|---|---|"]
        for name, st in per.items():
            lines.append(f"| {name} | {st['n_flights']} | {st['n']} | {_f(st['mean'])} | {_f(st['lo'])} .. "
                         f"{_f(st['hi'])} | {st.get('goal', '-')} |")
        flights = list(dict.fromkeys(f for st in per.values() for f in st["per_flight"]))
        if flights:
            lines += ["", "| flight | " + " | ".join(per) + " |", "|---|" + "---|" * len(per)]
            for f in flights:
                cells = []
                for st in per.values():
                    pf = st["per_flight"].get(f)
                    cells.append("-" if pf is None else f"{_f(pf['mean'])} ("
                                 + ", ".join(_f(v) for v in pf["per_seed"].values()) + ")")
                lines.append(f"| {f} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## Per method", "", "| method | " + " | ".join(f"`{m}` mean (95 %)" for m in SET_METRICS) + " |",
              "|---|" + "---|" * len(SET_METRICS)]
    for m, per in report["methods"].items():
        lines.append(f"| {m} | " + " | ".join(f"{_f(per[k]['mean'])} ({_f(per[k]['lo'])} .. {_f(per[k]['hi'])})"
                                              for k in SET_METRICS) + " |")
    if report["failed_cells"]:
        lines += ["", "## Failed cells", ""] + [f"- {c['cell_id']}: {c['error']}" for c in report["failed_cells"]]
    return "\n".join(lines) + "\n"


def run_set(out: Path, suite_file: Path, set_name: str | None, engine: str = "local", workers: int | None = None,
            address: str | None = None, resume: bool = False) -> dict[str, Any]:
    """Run a set of a sets file (or a plain suite) as ``fgslam bench`` cells in ``out/bench`` and report its ratios
    (:func:`evaluate_rows`), with where it came from; writes ``out/summary.md``."""
    from fgslam.bench.runner import run_suite
    from fgslam.bench.suite import load_suite
    from fgslam.progress import progress_bar

    suite = load_suite(suite_file, set_name)
    total = len(suite.cells())
    with progress_bar("compare", suite.set_name or suite.name, False, unit="cells") as bar:
        def show(done: int, failed: int, remaining: int) -> None:
            if bar is not None:
                bar(done + failed, total, description=f"{done} done, {failed} failed, {remaining} remaining")

        res = run_suite(suite, out / "bench", engine, workers, address, resume, cache_dir=out / "bench" / "logs",
                        progress=show)
    report = evaluate_rows(res.rows, list(suite.methods))
    report["source"] = {"suite": suite.name, "suite_file": suite.source, "set": suite.set_name or None,
                        "role": suite.role or None, "flights": len({lg.label for lg in suite.logs}),
                        "seeds": list(suite.seeds), "methods": list(suite.methods), "cells": len(res.rows),
                        "bench": str(out / "bench")}
    report = {"source": report.pop("source"), **report}
    (out / "summary.md").write_text(set_summary_markdown(report))
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results/compare"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", type=int, nargs="+", help="several seeds (each in OUT/seed<N>), with a summary")
    ap.add_argument("--logs", nargs="*", default=[*SCENARIOS, OWN], help=f"scenario names and/or {OWN}")
    ap.add_argument("--tune-ekf", action="store_true", help="run the EKF noise grid instead")
    ap.add_argument("--suite", type=Path, help="a suite or sets file (benchmarks/suites/compare.yaml): run it "
                                              "instead of --logs x --seeds")
    ap.add_argument("--set", dest="set_name", help="the set of a sets file (tuning, evaluation, stress)")
    ap.add_argument("--engine", choices=("local", "ray"), default="local", help="fgslam bench's engine")
    ap.add_argument("--workers", type=int, help="cells at once (default: the CPUs)")
    ap.add_argument("--address", help="a Ray cluster to join (--engine ray)")
    ap.add_argument("--resume", action="store_true", help="keep the cells already in OUT/bench")
    args = ap.parse_args()
    from fgslam.errors import FgslamError

    try:
        if args.tune_ekf:  # checked before anything runs: a tuning run refuses an evaluation set
            tuning = tuning_suite(args.suite, args.set_name, args.seed)
        elif args.suite is not None:
            from fgslam.bench.suite import load_suite

            load_suite(args.suite, args.set_name)
    except FgslamError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(1) from None
    args.out.mkdir(parents=True, exist_ok=True)
    if args.tune_ekf:
        result = tune_ekf(args.out, args.seed, tuning)
    elif args.suite is not None:
        result = run_set(args.out, args.suite, args.set_name, args.engine, args.workers, args.address, args.resume)
    else:
        seeds = args.seeds or [args.seed]
        cells = run_bench(args.out, args.logs, seeds, args.engine, args.workers, args.address, args.resume)
        if args.seeds:
            runs = [run(args.out / f"seed{seed}", args.logs, seed, cells) for seed in args.seeds]
            result = {"seeds": args.seeds, "summary": summarise(runs), "runs": runs}
        else:
            result = run(args.out, args.logs, args.seed, cells)
    text = json.dumps(result, indent=2)
    (args.out / ("tune_ekf.json" if args.tune_ekf else "compare.json")).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
