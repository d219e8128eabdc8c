"""Two drones at once (issue #26, item 3): two fake AR.Drones, one ``fgslam run`` process each, merged live.

    python benchmarks/fleet.py [--work DIR] [--set tuning|report|back-and-forth] [--duration 14] [--port-base 48954]
                               [--navdata-demo] [--config C] [--json OUT]
    python benchmarks/fleet.py --set back-and-forth --duration 40   # two 30 s flights over the same floor
    python benchmarks/fleet.py --logs [--paced]   # the same flights as logs (unpaced: every frame; or real time)

Two overlapping flights over one world (``fgslam simulate --start X,Y,YAW --world-seed 0``: the first two of
``benchmarks/merge.py``'s set, 8 s each; or ``--set back-and-forth``: 30 s each over the same 2 m) are served by two
``fgslam fake-drone --log`` on this machine (port bases B and B+10); ``fgslam run --drone ardrone:127.0.0.1:B
--drone ardrone:127.0.0.1:B+10`` runs one pipeline process per drone and the merger. Reported per drone: frames
received / dropped (pipeline queue and driver) / fused, output rate (wall), pose latency p50/p95 (frame arrival to
pose, in the drone's process; navdata arrival to pose; and the hop from the drone's pipeline to the merger's shared-
frame pose), when it was placed (wall seconds since the run started) and its shared-frame position error against the
truth.

The error: a live drone's poses are stamped on the host clock, the truth on the flight's; each drone's clock offset
is found by fitting its own-frame trajectory to its truth (grid search of the offset, SE(3) alignment, the least
RMSE: a time association only; ambiguous for a poor own trajectory or a repeated path). The shared frame (the first
drone's) is placed in the world by the first drone's own fit; the second drone's shared-frame poses are then
compared with its truth with no alignment of their own. Clock-free: the placement itself (``T_shared_drone``)
against the true relative start poses (``placement_error_cm``, ``placement_yaw_error_deg``). The machine's load
(``os.getloadavg``) is printed with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from merge import FLIGHT_SETS, ground_truth  # noqa: E402


def fgslam_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "fgslam.cli", *args]


# two drones flying back and forth over the same 2 m for 30 s (their maps overlap from the start and keep growing
# over the same floor: a pipeline that fuses few frames per second still builds an overlapping map)
SETS: dict[str, list[tuple[str, str, str, int, int]]] = {
    **{k: [(*f, 1) for f in v[:2]] for k, v in FLIGHT_SETS.items()},
    "back-and-forth": [("b1", "back-and-forth-y-2m", "0,0,0", 21, 2),
                       ("b2", "back-and-forth-y-2m", "0.3,0.2,20", 22, 2)],
}


def simulate(work: Path, set_name: str) -> list[Path]:
    logs = []
    for name, scenario, start, seed, repeat in SETS[set_name]:
        log = work / name
        if not (log / "meta.yaml").is_file():
            subprocess.run(fgslam_cmd("simulate", "--scenario", scenario, "--start", start, "--seed", str(seed),
                                      "--world-seed", "0", "--repeat", str(repeat), "--out", str(log)), check=True,
                           capture_output=True)
        logs.append(log)
    return logs


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    a = np.loadtxt(path, ndmin=2)
    return (a[:, 0] * 1e9).astype(np.int64), a[:, 1:4]


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising |R src + t - dst| (no scale)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    U, _, Vt = np.linalg.svd((dst - md).T @ (src - ms))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return R, md - R @ ms


def interp_truth(gt_t: np.ndarray, gt_p: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, gt_t, gt_p[:, k]) for k in range(3)], axis=1)


def planar(text: str) -> np.ndarray:
    """``X,Y,YAW_DEG`` as a 3x3 planar pose."""
    import math

    x, y, yaw = (float(v) for v in text.split(","))
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def to_world(S: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Positions in a drone's estimate frame (its start: x, y and yaw there, z the height) to the world."""
    return np.column_stack([p[:, :2] @ S[:2, :2].T + S[:2, 2], p[:, 2]])


def fit_offset(t_ns: np.ndarray, p_world: np.ndarray, gt_t: np.ndarray, gt_p: np.ndarray) -> tuple[int, float]:
    """The clock offset (ns, estimate minus truth) whose RMSE (no alignment: the positions are in the world by the
    drone's true start) is least, and that RMSE."""
    span = gt_t[-1] - gt_t[0]
    best = (int(t_ns[0] - gt_t[0]), np.inf)
    for step, half in ((50_000_000, span), (2_000_000, 100_000_000)):
        center = best[0]
        for off in range(int(center - half), int(center + half) + 1, step):
            tt = t_ns - off
            ok = (tt >= gt_t[0]) & (tt <= gt_t[-1])
            if ok.sum() < max(20, len(tt) // 2):
                continue
            g = interp_truth(gt_t, gt_p, tt[ok])
            rmse = float(np.sqrt(np.mean(np.sum((p_world[ok] - g) ** 2, axis=1))))
            if rmse < best[1]:
                best = (off, rmse)
    return best


def shared_errors(out: Path, names: list[str], logs: list[Path], starts: list[str]) -> dict[str, dict[str, float]]:
    """Per drone: its clock offset (fitted on its own poses put in the world by its true start) with that own-frame
    RMSE, and its shared-frame poses (put in the world by the first drone's true start) RMSE / max at that offset."""
    res: dict[str, dict[str, float]] = {}
    S1 = planar(starts[0])
    for name, log, start in zip(names, logs, starts, strict=True):
        gt = ground_truth(log)
        traj = out / name / "trajectory.tum"
        if not traj.is_file():
            continue
        t, p = read_tum(traj)
        off, rmse = fit_offset(t, to_world(planar(start), p), gt.t_ns, gt.positions_m)
        res[name] = {"clock_offset_s": off / 1e9, "own_frame_rmse_m": rmse}
        shared = out / name / "shared.tum"
        if not shared.is_file():
            continue
        t, p = read_tum(shared)
        tt = t - off
        ok = (tt >= gt.t_ns[0]) & (tt <= gt.t_ns[-1])
        if not ok.any():
            continue
        err = np.linalg.norm(to_world(S1, p[ok]) - interp_truth(gt.t_ns, gt.positions_m, tt[ok]), axis=1)
        res[name].update({"shared_rmse_m": float(np.sqrt(np.mean(err ** 2))), "shared_max_m": float(err.max()),
                          "shared_poses_scored": int(ok.sum())})
    return res


def placement_errors(report: dict, starts: list[str]) -> dict[str, dict[str, float]]:
    """Each placed drone's ``T_shared_drone`` against the truth, clock-free: a drone's estimate frame is its start
    (position at take-off, yaw 0 there; the same floor height), so the true one is ``start_1^-1 start_k``."""
    import math

    S1 = planar(starts[0])
    out = {}
    for (name, d), start in zip(report["drones"].items(), starts, strict=True):
        T = d.get("T_shared_drone")
        if T is None or name == next(iter(report["drones"])):
            continue
        true = np.linalg.inv(S1) @ planar(start)
        T = np.asarray(T)
        yaw = math.degrees(math.atan2(T[1, 0], T[0, 0]) - math.atan2(true[1, 0], true[0, 0]))
        out[name] = {"placement_error_cm": 100 * float(np.linalg.norm(T[:2, 3] - true[:2, 2])),
                     "placement_yaw_error_deg": (yaw + 180.0) % 360.0 - 180.0,
                     "placement_height_cm": 100 * float(T[2, 3])}
    return out


def run_live(work: Path, logs: list[Path], starts: list[str], duration: float, port_base: int,
             merge_every: float, extra: list[str]) -> tuple[dict, float]:
    out = work / "live"
    fakes = []
    bases = [port_base + 10 * i for i in range(len(logs))]
    for log, base in zip(logs, bases, strict=True):
        fakes.append(subprocess.Popen(fgslam_cmd("fake-drone", "--log", str(log), "--port-base", str(base),
                                                 "--quiet", "--duration", str(duration + 30)),
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    time.sleep(3.0)  # the fakes' imports (a flight's clock starts at its first client only)
    args = ["run", "--out", str(out), "--overwrite", "--camera-from", str(logs[0]), "--duration", str(duration),
            "--max-idle", "3", "--merge-every", str(merge_every), "--quiet", *extra]
    for base in bases:
        args += ["--drone", f"ardrone:127.0.0.1:{base}"]
    t0 = time.perf_counter()
    proc = subprocess.run(fgslam_cmd(*args), capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    for f in fakes:
        f.terminate()
        f.wait(timeout=10)
    if not (out / "fleet.json").is_file():
        raise SystemExit(f"fgslam run failed ({proc.returncode}): {proc.stderr[-2000:]}")
    report = json.loads((out / "fleet.json").read_text())
    report["exit_code"] = proc.returncode
    report["errors_stderr"] = proc.stderr[-1000:] if proc.returncode else ""
    renamed = list(report["drones"])
    report["truth"] = shared_errors(out, renamed, logs, starts)
    return report, wall


def run_logs(work: Path, logs: list[Path], starts: list[str], merge_every: float,
             extra: list[str]) -> tuple[dict, float]:
    out = work / ("paced" if "--speed" in extra else "logs")
    args = ["run", "--out", str(out), "--overwrite", "--merge-every", str(merge_every), "--quiet", *extra]
    for log in logs:
        args += ["--drone", str(log)]
    t0 = time.perf_counter()
    proc = subprocess.run(fgslam_cmd(*args), capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if not (out / "fleet.json").is_file():
        raise SystemExit(f"fgslam run failed ({proc.returncode}): {proc.stderr[-2000:]}")
    report = json.loads((out / "fleet.json").read_text())
    report["exit_code"] = proc.returncode
    if "--speed" in extra:  # paced: the same clock-offset fit as live (the log's own clock: offset ~0)
        report["truth"] = shared_errors(out, list(report["drones"]), logs, starts)
    return report, wall


KEYS = ("snapshots", "poses", "shared_poses",
        "output_rate_hz", "frames_received", "frames_dropped", "frames_dropped_in_driver",
        "frames_processed", "latency_ms_p50", "latency_ms_p95", "navdata_latency_ms_p50", "navdata_latency_ms_p95",
        "merger_hop_ms_p50", "merger_hop_ms_p95", "first_pose_s", "merged_at_s", "merge_attempts",
        "merge_attempt_ms_max", "merge_reasons", "shared_rmse_m", "cpu_utilisation", "error")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/fgslam-fleet-bench"))
    ap.add_argument("--set", choices=sorted(SETS), default="tuning")
    ap.add_argument("--duration", type=float, default=14.0, help="live: seconds of fgslam run")
    ap.add_argument("--port-base", type=int, default=48954)
    ap.add_argument("--merge-every", type=float, default=1.0)
    ap.add_argument("--logs", action="store_true", help="the flights as logs (unpaced) instead of fake drones")
    ap.add_argument("--paced", action="store_true", help="with --logs: each log paced at real time (--speed 1)")
    ap.add_argument("--config", type=Path, help="the pipelines' fgslam config (e.g. frontend.process: true)")
    ap.add_argument("--navdata-demo", action="store_true", help="live: the drones' 15 Hz navdata_demo mode")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    ap_extra = ["--navdata-demo"] if a.navdata_demo else []
    extra = (["--config", str(a.config)] if a.config is not None else []) + ap_extra
    a.work.mkdir(parents=True, exist_ok=True)
    logs = simulate(a.work, a.set)
    names = [log.name for log in logs]
    starts = [f[2] for f in SETS[a.set]]
    load0 = os.getloadavg()
    if a.logs:
        report, wall = run_logs(a.work, logs, starts, a.merge_every, extra + (["--speed", "1"] if a.paced else []))
    else:
        report, wall = run_live(a.work, logs, starts, a.duration, a.port_base, a.merge_every, extra)
    load1 = os.getloadavg()
    for name, v in placement_errors(report, starts).items():
        report.setdefault("truth", {}).setdefault(name, {}).update(v)
    mode = ("logs paced at real time" if a.paced else "logs, unpaced") if a.logs else "live fake AR.Drones"
    summary = {"mode": mode, "config": str(a.config) if a.config else None, "navdata_demo": a.navdata_demo,
               "set": a.set, "flights": names,
               "wall_s": wall, "loadavg_before": load0, "loadavg_after": load1, "cpus": os.cpu_count(),
               "exit_code": report.get("exit_code"), "errors": report.get("errors"),
               "drones": {n: {k: d.get(k) for k in KEYS} | report.get("truth", {}).get(n, {})
                          for n, d in report["drones"].items()},
               "map": report.get("map")}
    text = json.dumps(summary, indent=2, default=str)
    print(text)
    if a.json is not None:
        a.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
