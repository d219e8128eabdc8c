"""Issue 27's figures: missions flown in closed loop on each estimator against ``fgslam fake-drone --dynamics``.

    python benchmarks/fly.py --out runs/fly-bench --mission hover60 --seeds 0 1 2
    python benchmarks/fly.py --out runs/fly-bench --mission square4 --seeds 0
    python benchmarks/fly.py --out runs/fly-bench --table            # the table of what is there

Per (mission, method, seed): ``fgslam fake-drone --dynamics --seed SEED --truth-out`` and ``fgslam fly --method
METHOD --sim-camera --truth`` as two processes on a free port base; the fake is stopped (SIGTERM) after the flight
and its report gives the PCMD period as the drone received them. Each run is ``OUT/MISSION/METHOD-sSEED/`` (the fly
RUN folder); the table reads their ``control.json``. The machine's load average is recorded before and after each
run (``bench.json`` in the RUN folder): the fake (renderer, H.264 encoder) and fgslam fly (decoder, front-end,
smoother process) share the machine's cores with whatever else runs.

Missions: ``hover60`` (take off to 1 m, hold (0, 0, 1) for 60 s, land: the thesis's 5.3 hover, in closed loop),
``square4`` (a 4 m square of goto waypoints, 3 s holds at the corners, tolerance 0.15 m), ``square4-slow`` (the same at
0.4 m/s instead of the controller's 0.8 m/s), ``issue`` (the issue's mission form: hold 30 s, then a 1 m goto).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from online import free_port_base  # noqa: E402 - the benchmarks' one

FGSLAM = [sys.executable, "-m", "fgslam.cli"]
METHODS = ("isam2", "fixed-lag", "replace", "ekf", "navdata")
MISSIONS = {
    "issue": "takeoff_height_m: 1.0\nname: issue\nsteps:\n"
             "  - hold: {x_m: 0.0, y_m: 0.0, z_m: 1.0, yaw_deg: 0.0, duration_s: 30}\n"
             "  - goto: {x_m: 1.0, y_m: 0.0, z_m: 1.0, tolerance_m: 0.1, timeout_s: 20}\nland: true\n",
    "hover60": "takeoff_height_m: 1.0\nname: hover60\nsteps:\n"
               "  - hold: {x_m: 0.0, y_m: 0.0, z_m: 1.0, yaw_deg: 0.0, duration_s: 60}\nland: true\n",
    "square4": "takeoff_height_m: 1.0\nname: square4\nsteps:\n"
               "  - hold: {x_m: 0.0, y_m: 0.0, z_m: 1.0, duration_s: 3}\n"
               + "".join(f"  - goto: {{x_m: {x}, y_m: {y}, z_m: 1.0, tolerance_m: 0.15, timeout_s: 30}}\n"
                         f"  - hold: {{x_m: {x}, y_m: {y}, z_m: 1.0, duration_s: 3}}\n"
                         for x, y in ((4.0, 0.0), (4.0, 4.0), (0.0, 4.0), (0.0, 0.0)))
               + "land: true\n",
}
MISSIONS["square4-slow"] = MISSIONS["square4"].replace("name: square4\n", "name: square4-slow\nmax_speed_mps: 0.4\n")
COLUMNS = ("completed", "hold_rms_m", "hold_rms_xy_m", "estimate_error_rms_m", "path_error_rms_m", "overshoot_max_m",
           "settling_time_s_max", "goto_time_s_total", "command_jerk_mps3_rms", "command_jerk_mps3_p95",
           "publish_to_command_ms_p50", "publish_to_command_ms_p95", "measurement_to_command_ms_p50",
           "measurement_to_command_ms_p95", "command_period_ms_p50", "command_period_ms_p95",
           "drone_pcmd_period_ms_p50", "drone_pcmd_period_ms_p95", "frames_processed", "frames_dropped",
           "load_before", "load_after")


def pcmd_period(report_path: Path) -> dict[str, float]:
    """The period of the PCMDs the fake obeyed while flying (its own clock), p50/p95 (ms)."""
    try:
        rep = json.loads(report_path.read_text())
    except (OSError, ValueError):
        return {}
    t = np.array([c["drone_time_s"] for c in rep["received"]["commands"] if c["name"] == "PCMD" and c["obeyed"]])
    if len(t) < 3:
        return {}
    d = np.diff(t) * 1e3
    return {"drone_pcmd_period_ms_p50": float(np.percentile(d, 50)),
            "drone_pcmd_period_ms_p95": float(np.percentile(d, 95)), "drone_pcmds": int(len(t))}


def fly_once(out: Path, mission: str, method: str, seed: int, max_time_s: float) -> dict[str, Any]:
    run = out / mission / f"{method}-s{seed}"
    work = out / mission / "work"
    work.mkdir(parents=True, exist_ok=True)
    mfile = work / f"{mission}.yaml"
    mfile.write_text(MISSIONS[mission])
    truth = work / f"truth-{method}-s{seed}.tum"
    report = work / f"fake-{method}-s{seed}.json"
    base = free_port_base()
    load_before = os.getloadavg()[0]
    err = (work / f"fake-{method}-s{seed}.err").open("w")
    fake = subprocess.Popen([*FGSLAM, "fake-drone", "--dynamics", "--seed", str(seed), "--truth-out", str(truth),
                             "--port-base", str(base), "--report", str(report)], stdout=subprocess.DEVNULL,
                            stderr=err, text=True)
    try:
        # the fake builds its world first (seconds): wait for its "serving" line
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60:
            if "serving" in (work / f"fake-{method}-s{seed}.err").read_text():
                break
            if fake.poll() is not None:
                raise RuntimeError(f"fake-drone exited: {(work / f'fake-{method}-s{seed}.err').read_text()}")
            time.sleep(0.2)
        t_fly = time.monotonic()
        res = subprocess.run([*FGSLAM, "fly", "--host", "127.0.0.1", "--port-base", str(base), "--mission",
                              str(mfile), "--method", method, "--sim-camera", "--truth", str(truth), "--out",
                              str(run), "--overwrite", "--max-time", str(max_time_s), "--quiet"],
                             capture_output=True, text=True)
        fly_s = time.monotonic() - t_fly
    finally:
        fake.send_signal(signal.SIGTERM)
        try:
            fake.wait(20)
        except subprocess.TimeoutExpired:
            fake.kill()
        err.close()
    bench = {"mission": mission, "method": method, "seed": seed, "returncode": res.returncode,
             "stderr_tail": res.stderr[-2000:], "fly_wall_s": fly_s, "load_before": load_before,
             "load_after": os.getloadavg()[0], "cpu_count": os.cpu_count(), **pcmd_period(report)}
    run.mkdir(parents=True, exist_ok=True)
    (run / "bench.json").write_text(json.dumps(bench, indent=2))
    return bench


def read_runs(out: Path) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for ctrl in sorted(out.glob("*/*-s*/control.json")):
        c = json.loads(ctrl.read_text())
        b_path = ctrl.parent / "bench.json"
        b = json.loads(b_path.read_text()) if b_path.exists() else {}
        rows.append({"mission": ctrl.parent.parent.name, "run": ctrl.parent.name, **c, **b})
    return rows


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def table(out: Path) -> dict[str, Any]:
    rows = read_runs(out)
    summary: dict[str, Any] = {}
    for mission in sorted({r["mission"] for r in rows}):
        mr = [r for r in rows if r["mission"] == mission]
        cols = [c for c in COLUMNS if any(r.get(c) is not None for r in mr)]
        print(f"\n## {mission}\n")
        print("| run | " + " | ".join(cols) + " |")
        print("|---" * (len(cols) + 1) + "|")
        for r in sorted(mr, key=lambda r: (METHODS.index(r["method"]) if r.get("method") in METHODS else 9,
                                           r["run"])):
            print(f"| {r['run']} | " + " | ".join(_fmt(r.get(c)) for c in cols) + " |")
        per: dict[str, Any] = {}
        for m in METHODS:
            rs = [r for r in mr if r.get("method") == m]
            if not rs:
                continue
            agg: dict[str, Any] = {"runs": len(rs), "completed": sum(bool(r.get("completed")) for r in rs)}
            for c in ("hold_rms_m", "estimate_error_rms_m", "path_error_rms_m", "overshoot_max_m",
                      "goto_time_s_total", "command_jerk_mps3_rms", "publish_to_command_ms_p95",
                      "measurement_to_command_ms_p95", "drone_pcmd_period_ms_p95"):
                v = [r[c] for r in rs if r.get(c) is not None]
                if v:
                    agg[c] = float(np.mean(v))
            per[m] = agg
        print("\nmean over seeds:\n")
        keys = sorted({k for a in per.values() for k in a})
        print("| method | " + " | ".join(keys) + " |")
        print("|---" * (len(keys) + 1) + "|")
        for m, a in per.items():
            print(f"| {m} | " + " | ".join(_fmt(a.get(k)) for k in keys) + " |")
        if "isam2" in per:
            for other in ("replace", "navdata", "ekf", "fixed-lag"):
                for c in ("hold_rms_m", "path_error_rms_m", "command_jerk_mps3_rms"):
                    a, b = per["isam2"].get(c), per.get(other, {}).get(c)
                    if a is not None and b:
                        print(f"- {c}: isam2 / {other} = {a / b:.2f}")
        summary[mission] = per
    (out / "fly-bench.json").write_text(json.dumps({"rows": rows, "summary": summary}, indent=2, default=str))
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/fly-bench"))
    ap.add_argument("--mission", choices=sorted(MISSIONS), default="hover60")
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--max-time", type=float, default=150.0)
    ap.add_argument("--table", action="store_true", help="Only print the table of the runs already in --out.")
    a = ap.parse_args()
    if not a.table:
        for seed in a.seeds:
            for method in a.methods:
                b = fly_once(a.out, a.mission, method, seed, a.max_time)
                print(f"{a.mission} {method} seed {seed}: rc {b['returncode']}, {b['fly_wall_s']:.0f} s, load "
                      f"{b['load_before']:.1f} -> {b['load_after']:.1f}", flush=True)
    table(a.out)


if __name__ == "__main__":
    main()
