"""The online pipeline end to end, as a user runs it, and what the GIL costs it.

    python benchmarks/online.py ardrone --work runs/online-bench      # fgslam run --driver ardrone vs fake-drone
    python benchmarks/online.py mavlink --work runs/online-bench      # fgslam run --driver mavlink vs fake-autopilot
    python benchmarks/online.py gil --work runs/online-bench          # front-end in a thread vs alone
    python benchmarks/online.py tud --work runs/online-bench --seeds 0 1  # the real TU Delft flight, online vs replay
    python benchmarks/online.py soak --minutes 10 --work runs/online-bench  # a 10-minute flight: memory, latency
    python benchmarks/online.py all --work runs/online-bench --json results/online.json

``ardrone``: ``fgslam fake-drone --scenario S`` and ``fgslam run --driver ardrone --host 127.0.0.1`` as two
processes for the whole scenario (the fake flies from the run's first contact until the end plus 1 s; the run stops
``--max-idle`` s later), ``--camera-from`` a simulated log of the same scenario and seed (the fake renders the
ucl_drone bottom camera, not the AR.Drone calibration the driver assumes). The ground truth is the simulated
trajectory put on the run's clock through the fake's report (drone time and flight time of every navdata packet it
served, matched to the recorded ones). Then ``fgslam replay RUN/log --method isam2`` replays what the run recorded,
offline, and both are scored against the same ground truth; the offline replay of the simulated log is given too.

``mavlink``: ``fgslam run --driver mavlink --connection udpin:127.0.0.1:P`` then ``fgslam fake-autopilot
--connection udpout:127.0.0.1:P`` (no camera: optical-flow velocities, sonar, attitude, IMU). The ground truth is
the autopilot's LOCAL_POSITION_NED (the fake sends the true position), recorded in RUN/log/reference.tum and
scored by the run itself and by the replay; the fake also scores the ODOMETRY it received.

``tud``: the real AR.Drone 2 flight of the TU Delft OptiTrack set (``getExpData10_29_25.mat``, 73 s): ``fgslam
convert`` to a log, ``fgslam simulate --augment`` renders a camera along its ground truth (per seed; both cached in
the work folder), then ``fgslam run --driver log --speed 1`` (real time, the online defaults) and ``fgslam replay
--method fixed-lag`` (offline, every frame). One JSON line per seed and run: the online run's frames dropped (count, %),
latency p50/p95/max, output rate and CPU; the online and the replay ATE (``ate_rmse_posyaw_m``) and their ratio;
the replay's wall time over the flight's duration and its ``update_ms_p99``. ``--runs N``: N online runs per seed
(their ATE and timings spread by about 10 % from run to run), one line each, then their min / median / max (one
replay: it is deterministic). ``--config`` (e.g.
``datasets/tud_ardrone2.yaml``, the flight's own settings) goes to both; the default is none, the online defaults.

``soak``: ``fgslam simulate --scenario back-and-forth-y-2m --repeat N`` (N laps of 15 s, at least ``--minutes``)
through ``fgslam run --driver log --speed 1 --duration`` for ``--minutes``, the resident memory of it and its
child processes (the smoother's, the log writer's) sampled from ``/proc/PID/status`` every few seconds; one JSON
line per minute from the run's own ``metrics["per_minute"]`` (the run process's resident memory, latency
p50/p95, frames dropped) and the largest sampled memory of the tree in that minute, then one line: the memory
growth after the first minute and whether latency p95 is steady (max/min over the full minutes after the first).

Both report the online run in the shape of ``ardrone``'s ``summary`` (:func:`online_summary`).

``gil``: the front-end + iSAM2 on a simulated log alone in the main thread, then the same in a thread while the
main thread does the driver thread's work at 200 Hz (decode a real navdata datagram, convert it, write its CSV
row); front-end ms per frame and the lateness of the 200 Hz loop, each alone and together.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

FGSLAM = [sys.executable, "-m", "fgslam.cli"]
DATASETS = Path(os.environ.get("FGSLAM_DATASETS", Path(__file__).resolve().parents[2] / "shared" / "datasets"))
TUD_FLIGHT = DATASETS / "ardrone2_tud_optitrack" / "getExpData10_29_25.mat"
SOAK_SCENARIO, SOAK_LAP_S = "back-and-forth-y-2m", 15.0
# a p95 that varies less than this (max/min over the minutes after the first) is called steady
STEADY_P95_RATIO = 1.5
KEYS = ("end_reason", "wall_s", "outputs", "output_rate_hz", "counts", "frames_received", "frames_processed",
        "frames_dropped", "latency_ms_p50", "latency_ms_p95", "latency_ms_max", "navdata_latency_ms_p50",
        "navdata_latency_ms_p95", "navdata_latency_ms_max", "frontend_ms_p50", "frontend_ms_p95", "update_ms_p50",
        "update_ms_p99", "keyframes", "landmarks", "estimator_errors", "ate_rmse_m", "ate_rmse_se3_m")
# against the autopilot's own estimate (MAVLink: LOCAL_POSITION_NED, reference.tum)
REFERENCE_KEYS = ("reference_ate_rmse_m", "reference_ate_rmse_se3_m")


def online_summary(metrics: dict[str, Any]) -> dict[str, Any]:
    """An online run's figures, the same for every mode: frames dropped (count, % of those received), latency
    p50/p95/max, output rate, CPU (process, utilisation, per core, estimator thread), the smoother."""
    received = metrics.get("frames_received") or 0
    dropped = metrics.get("frames_dropped") or 0
    out = {"method": metrics.get("method"), "frames_received": received, "frames_dropped": dropped,
           "frames_dropped_pct": 100.0 * dropped / received if received else None}
    if metrics.get("frames_dropped_in_driver") is not None:  # a live driver's own drops (AR.Drone video)
        out["frames_dropped_in_driver"] = metrics["frames_dropped_in_driver"]
    out.update({k: metrics.get(k) for k in (
        "latency_ms_p50", "latency_ms_p95", "latency_ms_max", "fused_latency_ms_p50", "fused_latency_ms_p95",
        "fused_latency_ms_max", "smoother_process", "output_rate_hz", "cpu_process_s", "cpu_utilisation",
        "cpu_per_core_utilisation", "cpu_estimator_thread_s", "rss_mb_peak")})
    return out


def free_port_base(n: int = 3) -> int:
    """A port p with p .. p+n-1 free for UDP and TCP on 127.0.0.1."""
    for _ in range(200):
        base = random.randint(20000, 60000)
        socks: list[socket.socket] = []
        try:
            for i in range(n):
                for kind in (socket.SOCK_DGRAM, socket.SOCK_STREAM):
                    s = socket.socket(socket.AF_INET, kind)
                    socks.append(s)
                    s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free ports")


def _cli(args: list[str], **kwargs: Any) -> subprocess.Popen[str]:
    return subprocess.Popen([*FGSLAM, *args], text=True, **kwargs)


def _run_cli(args: list[str]) -> None:
    res = subprocess.run([*FGSLAM, *args], capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"fgslam {' '.join(args)} failed: {res.stderr[-2000:]}")


def host_clock_ground_truth(log_dir: Path, report: dict[str, Any], sim_log: Path) -> Any:
    """The simulated trajectory on the run's clock: every navdata packet the fake served gives (drone time ->
    flight time); the recorded navdata give (drone time -> run clock) as a constant offset."""
    from fgslam.drivers.ardrone.fake import compare_recording
    from fgslam.io.logformat import LogReader
    from fgslam.types import Trajectory

    match = compare_recording(log_dir, report)
    offset_s = match["time_offset_s"]
    gt = LogReader(sim_log, load_images=False).ground_truth()
    assert gt is not None
    served = np.asarray(report["served"]["navdata"], dtype=float)
    drone_t, flight_t = served[:, 1], served[:, 2]
    gt_t = gt.t_ns / 1e9
    pos = np.column_stack([np.interp(flight_t, gt_t, gt.positions_m[:, j]) for j in range(3)])
    idx = np.clip(np.searchsorted(gt_t, flight_t), 0, len(gt_t) - 1)
    host_ns = np.round((drone_t + offset_s) * 1e9).astype(np.int64)
    keep = np.concatenate([[True], np.diff(host_ns) > 0])
    traj = Trajectory(host_ns[keep], pos[keep], gt.quats_wxyz[idx][keep], name="simulated, on the run clock")
    return traj, {k: match.get(k) for k in ("matched", "recorded_navdata", "served_navdata", "time_offset_spread_ms",
                                            "frames_matched_by_timestamp", "recorded_frames")}


def _score(traj_file: Path, gt: Any) -> dict[str, Any]:
    from fgslam.eval.metrics import trajectory_metrics
    from fgslam.io.tum import read_tum

    m = trajectory_metrics(read_tum(traj_file), gt)
    return {k: m[k] for k in ("ate_rmse_m", "ate_rmse_se3_m", "final_position_error_m", "poses_compared") if k in m}


def bench_ardrone(work: Path, scenario: str, seed: int, config: Path | None = None) -> dict[str, Any]:
    work.mkdir(parents=True, exist_ok=True)
    sim = work / f"sim-{scenario}"
    if not (sim / "meta.yaml").is_file():
        _run_cli(["simulate", "--scenario", scenario, "--seed", str(seed), "--out", str(sim)])
    run, replay, sim_replay = work / "ardrone-run", work / "ardrone-replay", work / "sim-replay"
    base = free_port_base()
    report = work / "fake-drone.json"
    fake = _cli(["fake-drone", "--scenario", scenario, "--seed", str(seed), "--port-base", str(base),
                 "--report", str(report)], stderr=subprocess.DEVNULL)
    time.sleep(3.0)  # the fake simulates its flight before it binds
    t0 = time.perf_counter()
    res = subprocess.run([*FGSLAM, "run", "--driver", "ardrone", "--host", "127.0.0.1", "--port-base", str(base),
                          "--camera-from", str(sim), "--max-idle", "3", "--out", str(run), "--overwrite",
                          *(["--config", str(config)] if config is not None else [])],
                         capture_output=True, text=True)
    wall = time.perf_counter() - t0
    fake.wait(timeout=120)
    if res.returncode != 0:
        raise RuntimeError(f"fgslam run failed: {res.stderr[-2000:]}")
    metrics = json.loads((run / "metrics.json").read_text())
    gt, match = host_clock_ground_truth(run / "log", json.loads(report.read_text()), sim)
    shutil.rmtree(replay, ignore_errors=True)
    _run_cli(["replay", str(run / "log"), "--method", "isam2", "--out", str(replay)])
    if not (sim_replay / "metrics.json").is_file():
        _run_cli(["replay", str(sim), "--method", "isam2", "--out", str(sim_replay)])
    status = [line for line in res.stderr.splitlines() if line.startswith("run")]
    return {
        "scenario": scenario, "seed": seed, "command_wall_s": wall, "summary": online_summary(metrics),
        "online": {k: metrics.get(k) for k in KEYS}, "online_vs_truth": _score(run / "trajectory.tum", gt),
        "online_keyframes_ba_vs_truth": _score(run / "keyframes_ba.tum", gt),
        "replay_of_run_log_vs_truth": _score(replay / "trajectory.tum", gt),
        "replay_of_sim_log": {k: json.loads((sim_replay / "metrics.json").read_text()).get(k)
                              for k in ("ate_rmse_m", "ate_rmse_se3_m", "keyframes")},
        "clock_match": match, "driver_stats": metrics.get("driver_stats"), "status_last": status[-3:],
    }


def _port_taken_udp(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
        return False
    except OSError:
        return True
    finally:
        s.close()


def bench_mavlink(work: Path, scenario: str, seed: int) -> dict[str, Any]:
    work.mkdir(parents=True, exist_ok=True)
    run, replay = work / "mavlink-run", work / "mavlink-replay"
    port = free_port_base(1)
    odom = work / "fake-autopilot-odometry.json"
    t0 = time.perf_counter()
    runner = _cli(["run", "--driver", "mavlink", "--connection", f"udpin:127.0.0.1:{port}", "--max-idle", "3",
                   "--heartbeat-timeout-s", "60", "--out", str(run), "--overwrite"],
                  stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while not _port_taken_udp(port):
        if time.monotonic() > deadline or runner.poll() is not None:
            raise RuntimeError("fgslam run did not start listening")
        time.sleep(0.05)
    fake = subprocess.run([*FGSLAM, "fake-autopilot", "--connection", f"udpout:127.0.0.1:{port}", "--scenario",
                           scenario, "--seed", str(seed), "--record-odometry", str(odom)],
                          capture_output=True, text=True)
    out, err = runner.communicate(timeout=120)
    wall = time.perf_counter() - t0
    if runner.returncode != 0 or fake.returncode != 0:
        raise RuntimeError(f"run/fake failed: {err[-2000:]} {fake.stderr[-2000:]}")
    metrics = json.loads((run / "metrics.json").read_text())
    shutil.rmtree(replay, ignore_errors=True)
    _run_cli(["replay", str(run / "log"), "--method", "isam2", "--out", str(replay)])
    rep = json.loads((replay / "metrics.json").read_text())
    summary = json.loads(odom.read_text())["summary"]
    # LOCAL_POSITION_NED is the autopilot's estimate, recorded as RUN/log/reference.tum, not as ground truth: the
    # run scores against it itself (reference_ate_*), the replay is scored against it here
    from fgslam.eval.metrics import trajectory_metrics
    from fgslam.io.tum import read_trajectory

    ref_m = trajectory_metrics(read_trajectory(replay / "trajectory.tum"),
                               read_trajectory(run / "log" / "reference.tum"))
    return {
        "scenario": scenario, "seed": seed, "command_wall_s": wall,
        "online": {k: metrics.get(k) for k in (*KEYS, *REFERENCE_KEYS)},
        "replay_of_run_log": {"keyframes": rep.get("keyframes"),
                              **{f"reference_{k}": ref_m.get(k) for k in ("ate_rmse_m", "ate_rmse_se3_m")}},
        "autopilot_received_odometry": {k: summary.get(k) for k in (
            "odometry_count", "odometry_rate_hz", "position_error_rms_m", "position_error_max_m")},
        "driver_stats": {k: (metrics.get("driver_stats") or {}).get(k) for k in (
            "measurements", "errors", "late_reordered", "poses_sent", "end_reason")},
    }


# --- the TU Delft flight, online vs replay -----------------------------------------------------------------------

def _tud_log(work: Path, seed: int) -> Path:
    """The TU Delft flight converted (once) and augmented with a rendered camera (once per seed)."""
    log, aug = work / "tud-log", work / f"tud-aug{seed}"
    if not (log / "meta.yaml").is_file():
        if not TUD_FLIGHT.is_file():
            raise RuntimeError(f"{TUD_FLIGHT} not found (set FGSLAM_DATASETS)")
        shutil.rmtree(log, ignore_errors=True)
        _run_cli(["convert", str(TUD_FLIGHT), "--out", str(log)])
    if not (aug / "meta.yaml").is_file():
        shutil.rmtree(aug, ignore_errors=True)
        _run_cli(["simulate", "--augment", str(log), "--out", str(aug), "--seed", str(seed), "--quiet"])
    return aug


def _flight_s(log: Path) -> float:
    from fgslam.io.logformat import LogReader
    from fgslam.types import Sensor

    t = LogReader(log, load_images=False).times(Sensor.NAVDATA)
    return float(t[-1] - t[0]) / 1e9


def bench_tud(work: Path, seed: int, config: Path | None = None, runs: int = 1) -> list[dict[str, Any]]:
    """``runs`` online runs of augment ``seed`` (the online ATE and timings spread from run to run), then one replay
    (deterministic); one row per online run."""
    work.mkdir(parents=True, exist_ok=True)
    aug = _tud_log(work, seed)
    run, replay = work / f"tud-run{seed}", work / f"tud-replay{seed}"
    cfg = ["--config", str(config)] if config is not None else []  # e.g. datasets/tud_ardrone2.yaml, to both
    onlines = []
    for _ in range(runs):
        _run_cli(["run", "--driver", "log", "--path", str(aug), "--speed", "1", "--out", str(run), "--overwrite",
                  "--quiet", *cfg])
        onlines.append(json.loads((run / "metrics.json").read_text()))
    shutil.rmtree(replay, ignore_errors=True)
    _run_cli(["replay", str(aug), "--method", "fixed-lag", "--out", str(replay), "--quiet", *cfg])
    offline = json.loads((replay / "metrics.json").read_text())
    flight_s = _flight_s(aug)
    ate_off = offline.get("ate_rmse_posyaw_m")
    rows = []
    for k, online in enumerate(onlines):
        ate_on = online.get("ate_rmse_posyaw_m")
        rows.append({
            "bench": "tud", "seed": seed, "run": k, "config": str(config) if config is not None else None,
            "flight_s": flight_s, **online_summary(online),
            "online_ate_rmse_posyaw_m": ate_on, "replay_ate_rmse_posyaw_m": ate_off,
            "ate_online_over_replay": ate_on / ate_off if ate_on is not None and ate_off else None,
            "frontend_height_shift_m": online.get("frontend_height_shift_m"),
            "replay_wall_s": offline.get("wall_s"),
            "replay_wall_over_flight": offline["wall_s"] / flight_s if offline.get("wall_s") else None,
            "replay_update_ms_p99": offline.get("update_ms_p99"),
        })
    return rows


def tud_spread(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Min / median / max over the online runs of one seed, of the figures issue 20 limits."""
    out: dict[str, Any] = {"bench": "tud-spread", "seed": rows[0]["seed"], "runs": len(rows)}
    for key in ("ate_online_over_replay", "frames_dropped_pct", "latency_ms_p95"):
        vals = sorted(float(r[key]) for r in rows if r.get(key) is not None)
        out[key] = [vals[0], float(np.median(vals)), vals[-1]] if vals else None
    return out


# --- soak: a long flight through the online pipeline -----------------------------------------------------------

def _rss_mb(pid: int) -> float | None:
    """Resident memory (MB) of process ``pid`` from ``/proc/PID/status``; None when it cannot be read."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


def _tree_rss_mb(pid: int) -> float | None:
    """Resident memory (MB) of ``pid`` and all its descendants (the smoother's and the log writer's processes)."""
    total, todo, seen = 0.0, [pid], set()
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        mb = _rss_mb(p)
        if mb is None:
            if p == pid:
                return None
            continue
        total += mb
        try:
            for task in Path(f"/proc/{p}/task").iterdir():
                todo.extend(int(c) for c in (task / "children").read_text().split())
        except (OSError, ValueError):
            pass
    return total


def _tree_growth(samples: list[tuple[float, float]], full: list[dict[str, Any]]) -> float | None:
    """The process tree's sampled RSS at the end of the last full minute minus at the end of the first."""
    if len(full) < 2 or not samples:
        return None

    def at(t_s: float) -> float:
        return min(samples, key=lambda s: abs(s[0] - t_s))[1]
    return at(full[-1]["t_s"]) - at(full[0]["t_s"])


def bench_soak(work: Path, minutes: float, seed: int, sample_s: float = 5.0, keep_log: bool = False
               ) -> dict[str, Any]:
    work.mkdir(parents=True, exist_ok=True)
    laps = math.ceil(minutes * 60.0 / SOAK_LAP_S)
    sim, run = work / f"soak-{SOAK_SCENARIO}-x{laps}-seed{seed}", work / "soak-run"
    if not (sim / "meta.yaml").is_file():
        shutil.rmtree(sim, ignore_errors=True)
        _run_cli(["simulate", "--scenario", SOAK_SCENARIO, "--repeat", str(laps), "--seed", str(seed), "--out",
                  str(sim), "--quiet"])
    proc = _cli(["run", "--driver", "log", "--path", str(sim), "--speed", "1", "--duration", str(minutes * 60.0),
                 "--out", str(run), "--overwrite", "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.perf_counter()
    samples: list[tuple[float, float]] = []  # (s since start, RSS MB of the run and its child processes)
    while proc.poll() is None:
        rss = _tree_rss_mb(proc.pid)
        if rss is not None:
            samples.append((time.perf_counter() - t0, rss))
        try:
            proc.wait(timeout=sample_s)
        except subprocess.TimeoutExpired:
            pass
    err = proc.stderr.read() if proc.stderr is not None else ""
    if proc.returncode != 0:
        raise RuntimeError(f"fgslam run failed: {err[-2000:]}")
    metrics = json.loads((run / "metrics.json").read_text())
    if not keep_log:
        shutil.rmtree(run / "log", ignore_errors=True)  # what the run recorded: the simulated log again, ~270 MB/min
    rows = []
    for rec in metrics["per_minute"]:
        if rec["span_s"] < 1.0:
            continue  # the run's last moments after its last full minute (the BA's start, the final poses)
        t_hi, t_lo = rec["t_s"], rec["t_s"] - rec["span_s"]
        sampled = [mb for t, mb in samples if t_lo <= t < t_hi + 1.0]  # (the process starts ~1 s before the run)
        rows.append({"minute": rec["minute"], "t_s": t_hi, "span_s": rec["span_s"], "rss_mb": rec["rss_mb"],
                     "rss_mb_tree_sampled_max": max(sampled) if sampled else None,
                     "latency_ms_p50": rec["latency_ms_p50"], "latency_ms_p95": rec["latency_ms_p95"],
                     "frames_received": rec["frames_received"], "frames_dropped": rec["frames_dropped"],
                     "cpu_utilisation": rec["cpu_utilisation"]})
    full = [r for r in rows if r["span_s"] >= 0.9 * 60.0]  # the last, shorter record is left out of the verdict
    later = [r for r in full[1:] if r["latency_ms_p95"] is not None]
    growth = (full[-1]["rss_mb"] - full[0]["rss_mb"]
              if len(full) > 1 and full[0]["rss_mb"] is not None and full[-1]["rss_mb"] is not None else None)
    p95 = [r["latency_ms_p95"] for r in later]
    ratio = max(p95) / min(p95) if p95 and min(p95) > 0 else None
    verdict = {
        "bench": "soak", "minutes": minutes, "laps": laps, "full_minutes": len(full),
        "rss_mb_minute_1": full[0]["rss_mb"] if full else None, "rss_mb_last": full[-1]["rss_mb"] if full else None,
        "memory_growth_after_minute_1_mb": growth,
        "memory_growth_mb_per_minute": growth / (len(full) - 1) if growth is not None else None,
        "rss_mb_tree_sampled_max": max((mb for _, mb in samples), default=None),
        # the whole process tree (run + smoother + log writer): its growth from the first full minute's end
        "tree_memory_growth_after_minute_1_mb": _tree_growth(samples, full),
        "latency_ms_p95_max_over_min_after_minute_1": ratio,
        "latency_p95_steady": ratio is not None and ratio < STEADY_P95_RATIO,
        **online_summary(metrics),
    }
    return {"per_minute": rows, "summary": verdict}


# --- GIL ------------------------------------------------------------------------------------------------------

def _datagram() -> bytes:
    """One full navdata datagram (every option), as the fake drone sends it at 200 Hz."""
    from fgslam.drivers.ardrone.fake import FakeDrone, flight_from_scenario

    fake = FakeDrone(flight_from_scenario("translate-y-2m"))
    fake.state.demo_mode = False
    return fake._packet(fake.state)


def _driver_work(stop: threading.Event, period_s: float, lateness_ms: list[float], sink: Any,
                 datagram: bytes) -> None:
    """The driver thread's Python work per navdata datagram, at its rate: decode and convert it as the driver's
    navdata thread does, one CSV row per measurement as the pipeline's driver thread does."""
    import csv

    from fgslam.drivers.ardrone.navdata import decode_navdata, packet_measurements

    writer = csv.writer(sink)
    next_t = time.perf_counter()
    while not stop.is_set():
        next_t += period_s
        delay = next_t - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        lateness_ms.append(1e3 * (time.perf_counter() - next_t))
        pkt = decode_navdata(datagram)
        for m in packet_measurements(pkt, time.monotonic_ns()):
            writer.writerow((m.t_ns, *m.data[:7]))


def _estimate(sim: Path, max_frames: int) -> dict[str, Any]:
    from fgslam.backend.estimator import Estimator
    from fgslam.frontend.camera import CameraModel
    from fgslam.io.logformat import LogReader
    from fgslam.types import Sensor

    reader = LogReader(sim)
    assert reader.meta.camera is not None
    est = Estimator(CameraModel.from_intrinsics(reader.meta.camera), reader.meta.T_body_cam)
    frames = 0
    t0 = time.perf_counter()
    for m in reader.stream():
        if m.sensor is Sensor.CAMERA:
            frames += 1
            if frames > max_frames:
                break
        est.process(m)
    wall = time.perf_counter() - t0
    return {"frames": len(est.frontend_ms), "wall_s": wall,
            "frontend_ms_p50": float(np.percentile(est.frontend_ms, 50)),
            "frontend_ms_p95": float(np.percentile(est.frontend_ms, 95)),
            "update_ms_p50": est.stats()["update_ms_p50"] if est.stats()["keyframes"] else None}


def _lateness(values: list[float]) -> dict[str, float]:
    v = np.asarray(values[10:])
    return {"ticks": len(v), "lateness_ms_p50": float(np.percentile(v, 50)),
            "lateness_ms_p95": float(np.percentile(v, 95)), "lateness_ms_p99": float(np.percentile(v, 99)),
            "lateness_ms_max": float(v.max())}


def bench_gil(work: Path, scenario: str, seed: int, frames: int = 150, driver_s: float = 5.0) -> dict[str, Any]:
    import io

    sim = work / f"sim-{scenario}"
    if not (sim / "meta.yaml").is_file():
        _run_cli(["simulate", "--scenario", scenario, "--seed", str(seed), "--out", str(sim)])
    _estimate(sim, 10)  # warm-up: imports, OpenCV, GTSAM
    alone = _estimate(sim, frames)
    datagram = _datagram()
    stop = threading.Event()
    late_alone: list[float] = []
    th = threading.Thread(target=_driver_work, args=(stop, 0.005, late_alone, io.StringIO(), datagram), daemon=True)
    th.start()
    time.sleep(driver_s)
    stop.set()
    th.join()
    stop = threading.Event()
    late_with: list[float] = []
    th = threading.Thread(target=_driver_work, args=(stop, 0.005, late_with, io.StringIO(), datagram), daemon=True)
    th.start()
    together = _estimate(sim, frames)
    stop.set()
    th.join()
    return {
        "frames": frames, "estimator_alone": alone, "estimator_with_driver_thread": together,
        "frontend_slowdown": together["frontend_ms_p50"] / alone["frontend_ms_p50"],
        "driver_loop_alone": _lateness(late_alone), "driver_loop_with_estimator_thread": _lateness(late_with),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=("ardrone", "mavlink", "gil", "tud", "soak", "all"))
    ap.add_argument("--work", type=Path, default=Path("runs/online-bench"))
    ap.add_argument("--scenario", default="back-and-forth-y-2m")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="tud: the seeds of the rendered camera.")
    ap.add_argument("--config", type=Path, default=None, help="tud, ardrone: a config for the run (tud: and the "
                    "replay; e.g. datasets/tud_ardrone2.yaml; default: none, the defaults).")
    ap.add_argument("--runs", type=int, default=1, help="tud: online runs per seed (one replay); with more than one, "
                    "a min / median / max line per seed.")
    ap.add_argument("--minutes", type=float, default=10.0, help="soak: how long to fly.")
    ap.add_argument("--keep", action="store_true", help="soak: keep the run's recorded RUN/log.")
    ap.add_argument("--json", type=Path, default=None, help="Also write the results here.")
    args = ap.parse_args(argv)
    out: dict[str, Any] = {}
    if args.what in ("tud", "all"):
        out["tud"] = []
        for seed in args.seeds:
            rows = bench_tud(args.work, seed, args.config, args.runs)
            out["tud"].extend(rows)
            for row in rows:
                print(json.dumps(row, default=str), flush=True)
            if args.runs > 1:
                out.setdefault("tud_spread", []).append(tud_spread(rows))
                print(json.dumps(out["tud_spread"][-1], default=str), flush=True)
    if args.what == "soak":  # (not in all: it takes --minutes)
        out["soak"] = bench_soak(args.work, args.minutes, args.seed, keep_log=args.keep)
        for row in out["soak"]["per_minute"]:
            print(json.dumps(row, default=str), flush=True)
        print(json.dumps(out["soak"]["summary"], default=str), flush=True)
    if args.what in ("ardrone", "all"):
        out["ardrone"] = bench_ardrone(args.work, args.scenario, args.seed, args.config)
    if args.what in ("mavlink", "all"):
        out["mavlink"] = bench_mavlink(args.work, args.scenario, args.seed)
    if args.what in ("gil", "all"):
        out["gil"] = bench_gil(args.work, args.scenario, args.seed)
    text = json.dumps(out, indent=2, default=str)
    if args.what not in ("tud", "soak"):  # (those printed their lines)
        print(text)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
