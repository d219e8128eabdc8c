"""Fusion methods side by side: isam2, replace (the 2016 baseline), ekf, vo and navdata on simulated flights.

Simulates ``translate-y-2m``, ``back-and-forth-y-2m``, ``hover-60s``, ``square-loop-4m`` and a 40 s flight of
our own (a 2 m x 1.5 m rectangle with four 90-degree yaw turns, height 0.6-1.5 m, flown with
``fgslam simulate --trajectory``), runs ``fgslam compare`` on each (plots included) and prints JSON: per log,
per method, the table's figures, plus ``replace`` at the thesis's 2.3 Hz visual rate (``replace@2.3Hz``, from
the same visual poses) and the ratios the compare issue asks for
(``ate_rmse_m(isam2) / ate_rmse_m(replace)``, ``/ ekf``, ``max_jump_m(isam2) / max_jump_m(replace)``).

``--tune-ekf`` instead runs the grid of EKF noise settings on ``square-loop-4m`` that chose the EKF defaults.

    python benchmarks/compare.py --out results/compare [--seed 0] [--logs translate-y-2m own-40s]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

SCENARIOS = ("translate-y-2m", "back-and-forth-y-2m", "hover-60s", "square-loop-4m")
OWN = "own-40s"
METHODS = ("isam2", "replace", "ekf", "vo", "navdata")
FIGURES = ("ate_rmse_m", "ate_rmse_se3_m", "final_position_error_m", "drift_percent", "max_jump_m",
           "rpe_trans_rmse_m", "wall_s")
# (t_s, x_m, y_m, z_m, yaw_deg) waypoints of our own flight, joined by minimum-jerk segments
OWN_WAYPOINTS = (
    (0.0, 0.0, 0.0, 0.8, 0.0), (3.0, 0.0, 0.0, 0.8, 0.0), (9.0, 2.0, 0.0, 1.2, 0.0), (12.0, 2.0, 0.0, 1.2, 90.0),
    (18.0, 2.0, 1.5, 1.5, 90.0), (21.0, 2.0, 1.5, 1.5, 180.0), (27.0, 0.0, 1.5, 0.6, 180.0),
    (30.0, 0.0, 1.5, 0.6, 270.0), (36.0, 0.0, 0.0, 1.0, 270.0), (40.0, 0.0, 0.0, 1.0, 360.0),
)


def own_trajectory_tum(path: Path, rate_hz: float = 20.0) -> Path:
    """Write our own 40 s flight as a TUM file (``t x y z qx qy qz qw``, seconds)."""
    wp = np.asarray(OWN_WAYPOINTS, dtype=float)
    rows = []
    for t in np.arange(0.0, wp[-1, 0] + 1e-9, 1.0 / rate_hz):
        i = min(int(np.searchsorted(wp[:, 0], t, side="right")) - 1, len(wp) - 2)
        tau = (t - wp[i, 0]) / (wp[i + 1, 0] - wp[i, 0])
        s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        x, y, z, yaw_deg = wp[i, 1:] + s * (wp[i + 1, 1:] - wp[i, 1:])
        half = math.radians(yaw_deg) / 2
        rows.append(f"{t:.4f} {x:.6f} {y:.6f} {z:.6f} 0 0 {math.sin(half):.9f} {math.cos(half):.9f}")
    path.write_text("# fgslam benchmarks/compare.py: own 40 s flight\n" + "\n".join(rows) + "\n")
    return path


def simulate_log(name: str, out: Path, seed: int) -> Path:
    """Simulate one of :data:`SCENARIOS` or our own flight into ``out / name`` (reused if already there)."""
    log = out / "logs" / name
    if (log / "meta.yaml").is_file():
        return log
    log.parent.mkdir(parents=True, exist_ok=True)
    if name == OWN:
        tum = own_trajectory_tum(out / "logs" / f"{OWN}.tum")
        cmd = ["fgslam", "simulate", "--trajectory", str(tum)]
    else:
        cmd = ["fgslam", "simulate", "--scenario", name]
    subprocess.run(cmd + ["--out", str(log), "--seed", str(seed), "--overwrite"], check=True,
                   stdout=subprocess.DEVNULL)
    return log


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


def run(out: Path, logs: list[str], seed: int) -> dict[str, Any]:
    """Simulate and compare every log; the figures per log and method."""
    from fgslam.eval.compare import compare

    result: dict[str, Any] = {"seed": seed, "logs": {}}
    for name in logs:
        log = simulate_log(name, out, seed)
        t0 = time.perf_counter()
        res = compare(log, METHODS, out / "compare" / name)
        per: dict[str, Any] = {m: {k: res.metrics[m].get(k) for k in FIGURES} for m in res.metrics}
        per["replace@2.3Hz"] = {k: v for k, v in _replace_at(log, out / "compare" / name / "vo" / "trajectory.tum",
                                                             2.3).items() if k in FIGURES or k == "visual_used"}
        isam2, rep, ekf = (res.metrics.get(m, {}) for m in ("isam2", "replace", "ekf"))
        per["ratios"] = {
            "ate_isam2_over_replace": _ratio(isam2.get("ate_rmse_m"), rep.get("ate_rmse_m")),
            "ate_isam2_over_replace_2.3Hz": _ratio(isam2.get("ate_rmse_m"), per["replace@2.3Hz"]["ate_rmse_m"]),
            "ate_isam2_over_ekf": _ratio(isam2.get("ate_rmse_m"), ekf.get("ate_rmse_m")),
            "max_jump_isam2_over_replace": _ratio(isam2.get("max_jump_m"), rep.get("max_jump_m")),
            "max_jump_isam2_over_replace_2.3Hz": _ratio(isam2.get("max_jump_m"),
                                                        per["replace@2.3Hz"]["max_jump_m"]),
        }
        per["compare_wall_s"] = time.perf_counter() - t0
        result["logs"][name] = per
        print(json.dumps({name: per}), file=sys.stderr, flush=True)
    return result


def tune_ekf(out: Path, seed: int) -> dict[str, Any]:
    """The grid of EKF noise settings on ``square-loop-4m`` (ATE RMSE anchored, best first)."""
    from fgslam.backend.ekf import run_ekf
    from fgslam.config import Config
    from fgslam.eval.metrics import trajectory_metrics
    from fgslam.frontend.vo2016 import visual_poses
    from fgslam.io.logformat import LogReader

    reader = LogReader(simulate_log("square-loop-4m", out, seed))
    gt = reader.ground_truth()
    base = Config()
    poses = visual_poses(reader, base.vo)
    rows = []
    for vn, vis, brw, yawn in itertools.product((0.02, 0.05, 0.1), (0.01, 0.02, 0.05), (0.001, 0.003, 0.01),
                                                (0.002, 0.01)):
        ekf = dataclasses.replace(base.ekf, velocity_noise_mps=vn, visual_sigma_xy_m=vis,
                                  velocity_bias_rw_mps_per_sqrt_s=brw, yaw_rate_noise_radps=yawn)
        m = trajectory_metrics(run_ekf(reader, dataclasses.replace(base, ekf=ekf), poses).trajectory, gt)  # type: ignore[arg-type]
        rows.append({"velocity_noise_mps": vn, "visual_sigma_xy_m": vis, "velocity_bias_rw_mps_per_sqrt_s": brw,
                     "yaw_rate_noise_radps": yawn, "ate_rmse_m": m["ate_rmse_m"], "max_jump_m": m["max_jump_m"]})
    rows.sort(key=lambda r: r["ate_rmse_m"])
    return {"log": "square-loop-4m", "seed": seed, "grid": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results/compare"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--logs", nargs="*", default=[*SCENARIOS, OWN], help=f"scenario names and/or {OWN}")
    ap.add_argument("--tune-ekf", action="store_true", help="run the EKF noise grid instead")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    result = tune_ekf(args.out, args.seed) if args.tune_ekf else run(args.out, args.logs, args.seed)
    text = json.dumps(result, indent=2)
    (args.out / ("tune_ekf.json" if args.tune_ekf else "compare.json")).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
