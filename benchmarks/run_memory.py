"""Memory of the online pipeline over a long simulated flight (default 10 minutes, in real time).

    python benchmarks/run_memory.py --minutes 10 --method fixed-lag --json results/run_memory_fixed_lag.json

A 600 s TUM trajectory (circles of 1.5 m radius at 1 m, 0.24 m/s, height breathing +-10 cm, after a 5 s
hover) is flown by the fake AR.Drone in its own process (simulated navdata 200 Hz, sonar, IMU, the bottom camera
rendered and H.264-encoded at 30 Hz, over the real protocol); this process runs
:class:`~fgslam.online.Pipeline` on the real :class:`~fgslam.drivers.ardrone.driver.ArdroneDriver` against it
(``--method fixed-lag``: ``backend.window_s`` = the fixed-lag default; ``isam2``: the full smoother) and samples
every ``--every-s`` seconds its resident memory (VmRSS) and the sizes of what the pipeline and the estimator hold.
The recorded RUN/log (PNG frames: about 2.7 GB for 10 minutes) is deleted at the end unless ``--keep``.
The result: the samples, RSS at 0 / 2 / 5 / 10 min, the growth rate over the last half, the run's metrics and ATE
against the simulated trajectory (put on the run's clock from the fake's report).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import multiprocessing as mp
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from online import free_port_base  # noqa: E402


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def write_long_trajectory(path: Path, duration_s: float, hover_s: float = 5.0, radius_m: float = 1.5,
                          period_s: float = 40.0) -> Path:
    """Circles after a hover, one TUM row every 0.25 s; the phase eases in over 5 s (no velocity step)."""
    t = np.arange(0.0, duration_s + 1e-9, 0.25)
    tau = np.clip(t - hover_s, 0.0, None)
    ease = 5.0
    # phase with a smooth start: angular rate ramps from 0 to 2 pi / period over `ease` seconds
    w = 2 * np.pi / period_s
    phase = np.where(tau < ease, w * tau**2 / (2 * ease), w * (tau - ease / 2))
    x = radius_m * np.sin(phase)
    y = radius_m * (1 - np.cos(phase))
    z = 1.0 + 0.1 * np.sin(2 * np.pi * tau / 60.0)
    lines = ["# t x y z qx qy qz qw"] + [f"{a:.3f} {b:.6f} {c:.6f} {d:.6f} 0 0 0 1" for a, b, c, d in
                                       zip(t, x, y, z, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    return path


def _serve(tum: str, port_base: int, seed: int, report: str, ready: Any) -> None:
    from fgslam.drivers.ardrone.fake import FakeDrone, FakeDroneConfig, flight_from_scenario
    from fgslam.sim.scenarios import scenario_from_trajectory_file

    flight = flight_from_scenario(scenario_from_trajectory_file(tum), seed)
    fake = FakeDrone(flight, FakeDroneConfig.with_port_base(port_base))
    with fake:
        ready.set()
        # the flight plays from the client's first contact: serve until it is over (a guard of twice its length)
        deadline = time.monotonic() + 2 * flight.duration_s + 120.0
        while fake.state.flight_t_s < flight.duration_s and time.monotonic() < deadline:
            time.sleep(0.5)
        time.sleep(1.0)
    rep = fake.report()
    rep["served"]["frame_list"] = []  # only the navdata rows are needed (the clock match)
    Path(report).write_text(json.dumps(rep))


def _sizes(pipe: Any) -> dict[str, Any]:
    est = pipe.estimator
    out: dict[str, Any] = {"outputs": pipe.outputs, "frames_processed": pipe.frames_processed,
                           "frames_dropped": pipe._frame_q.dropped, "sensor_queue": pipe._sensor_q.qsize()}
    if est is not None:  # through the estimator's queries only (its internals are the back-end's own)
        s = est.stats()
        out.update({"states": s.get("keyframes"), "landmarks": s.get("landmarks"),
                    "fusion_outputs": len(est.trajectory())})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--method", choices=("fixed-lag", "isam2"), default="fixed-lag")
    ap.add_argument("--every-s", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=None, help="Folder for the run (default: a temporary one).")
    ap.add_argument("--keep", action="store_true", help="Keep the RUN folder (its log is large).")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    from fgslam.backend.run import FIXED_LAG_DEFAULT_WINDOW_S
    from fgslam.config import Config
    from fgslam.drivers.ardrone.driver import ArdroneDriver
    from fgslam.online import Pipeline
    from fgslam.sim.simulate import camera_for

    work = args.work or Path(tempfile.mkdtemp(prefix="run_memory_"))
    work.mkdir(parents=True, exist_ok=True)
    duration_s = args.minutes * 60.0
    tum = write_long_trajectory(work / "long.tum", duration_s)
    base = free_port_base()
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    report = work / "fake.json"
    server = ctx.Process(target=_serve, args=(str(tum), base, args.seed, str(report), ready), daemon=True)
    server.start()
    if not ready.wait(600):
        raise RuntimeError("the fake drone did not start")

    cfg = Config()
    if args.method == "fixed-lag":
        cfg = dataclasses.replace(cfg, backend=dataclasses.replace(cfg.backend, window_s=FIXED_LAG_DEFAULT_WINDOW_S))
    camera, T_body_cam = camera_for("bottom", False, 30.0)
    driver = ArdroneDriver(host="127.0.0.1", port_base=base, connect_timeout_s=30.0)
    run = work / "run"
    lines: list[str] = []
    pipe = Pipeline(driver, cfg, run, camera=camera, T_body_cam=T_body_cam, status=lines.append, overwrite=True,
                    max_idle_s=5.0)
    samples: list[dict[str, Any]] = []
    done = threading.Event()
    t0 = time.perf_counter()

    def sample() -> None:
        while True:
            samples.append({"t_s": time.perf_counter() - t0, "rss_mb": rss_mb(), "gc_objects": len(gc.get_objects()),
                            **_sizes(pipe)})
            if done.wait(args.every_s):
                return

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    run_error = None
    try:
        metrics = pipe.run()
    except Exception as exc:  # noqa: BLE001 - reported with the curve; the RUN folder was written before
        run_error = f"{type(exc).__name__}: {exc}"
        metrics = json.loads((run / "metrics.json").read_text()) if (run / "metrics.json").is_file() else {}
    done.set()
    sampler.join()
    samples.append({"t_s": time.perf_counter() - t0, "rss_mb": rss_mb(), "after": "final bundle adjustment",
                    **_sizes(pipe)})
    server.join(60)

    def at(minute: float) -> float | None:
        cands = [s for s in samples if "after" not in s and s["t_s"] <= minute * 60.0 + args.every_s / 2]
        return cands[-1]["rss_mb"] if cands else None

    live = [s for s in samples if "after" not in s]
    half = [s for s in live if s["t_s"] >= live[-1]["t_s"] / 2]
    slope = float(np.polyfit([s["t_s"] for s in half], [s["rss_mb"] for s in half], 1)[0] * 60.0) if len(half) > 2 \
        else None
    result: dict[str, Any] = {
        "method": args.method, "minutes": args.minutes, "window_s": cfg.backend.window_s,
        "rss_mb_at_min": {str(m): at(m) for m in (0, 2, 5, 10) if m <= args.minutes},
        "rss_mb_peak": max(s["rss_mb"] for s in samples), "rss_growth_mb_per_min_last_half": slope,
        "metrics": {k: metrics.get(k) for k in (
            "end_reason", "wall_s", "outputs", "output_rate_hz", "counts", "frames_received", "frames_processed",
            "frames_dropped", "latency_ms_p50", "latency_ms_p95", "navdata_latency_ms_p50",
            "navdata_latency_ms_p95", "frontend_ms_p50", "update_ms_p50", "update_ms_p99", "keyframes",
            "landmarks", "estimator_errors", "ba_error", "driver_stats")},
        "run_error": run_error, "samples": samples, "status_last": lines[-3:],
    }
    try:
        from online import _score

        if report.is_file():
            gt, _ = host_clock_ground_truth_from_tum(run / "log", json.loads(report.read_text()), tum)
            result["online_vs_truth"] = _score(run / "trajectory.tum", gt)
    except Exception as exc:  # noqa: BLE001 - a figure; the memory curve is the point
        result["ate_error"] = f"{type(exc).__name__}: {exc}"
    if not args.keep:
        shutil.rmtree(run / "log", ignore_errors=True)
    text = json.dumps(result, indent=1, default=str)
    print(text)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    return 0


def host_clock_ground_truth_from_tum(log_dir: Path, report: dict[str, Any], tum: Path) -> Any:
    """As :func:`online.host_clock_ground_truth`, with the flown TUM file as the trajectory in flight time."""
    from fgslam.drivers.ardrone.fake import compare_recording
    from fgslam.sim.trajectory import SimTrajectory
    from fgslam.types import Trajectory

    match = compare_recording(log_dir, report)
    served = np.asarray(report["served"]["navdata"], dtype=float)
    traj = SimTrajectory.from_tum(tum)
    flight_t = np.clip(served[:, 2], 0.0, traj.duration_s)
    pos = np.asarray(traj.position(flight_t)).reshape(-1, 3)
    host_ns = np.round((served[:, 1] + match["time_offset_s"]) * 1e9).astype(np.int64)
    keep = np.concatenate([[True], np.diff(host_ns) > 0])
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (len(host_ns), 1))
    return Trajectory(host_ns[keep], pos[keep], quats[keep], name="flown, on the run clock"), match


if __name__ == "__main__":
    raise SystemExit(main())
