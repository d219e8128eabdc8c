"""Issue 24's figures: flight commands through a lossy link, the land on Ctrl-C, fgslam run through link faults.

    python benchmarks/flight_safety.py commands --tries 50 --loss 0.3   # take-off / land confirmations
    python benchmarks/flight_safety.py sigint --work runs/safety         # fgslam run --takeoff, Ctrl-C, fake's state
    python benchmarks/flight_safety.py faults --work runs/safety         # clean vs faulty: ardrone and mavlink
    python benchmarks/flight_safety.py mavlink --work runs/safety --repeats 3   # mavlink clean vs faulty, 3 seeds
    python benchmarks/flight_safety.py mavlink --variants loss reorder jitter jump   # one fault at a time

``commands``: a fake drone (real 1 s take-off / landing transitions) with ``--loss`` on every datagram (navdata and
the AT commands it receives); per try, the time from ``takeoff()`` to the navdata's FLY bit and from ``land()`` to
the control state LANDING, then the wait for the FLY bit to clear.
``sigint``: ``fgslam fake-drone --wait-takeoff --loss 0.3`` and ``fgslam run --takeoff`` as two processes; SIGINT to
the run 4 s in; the fake's last line says the state it ended in.
``faults``: ``fgslam run`` (ardrone: the fake's bottom camera, ``--camera-from`` a simulated log of the scenario)
against a clean fake and one with 5 % loss, 5 % reorder, 1 % duplicates, 20 ms jitter and one 2 s clock jump; the
ATE of the online trajectory against the simulation (through the fake's report, the jump taken out of its drone
times); the log's rows against the driver's accepted counts. Mavlink: the same faults on the fake autopilot, the
error of the ODOMETRY it received against its simulated truth.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from online import FGSLAM, _cli, _port_taken_udp, _run_cli, _score, free_port_base, host_clock_ground_truth  # noqa: E402

FAULT_ARGS = ["--loss", "0.05", "--reorder", "0.05", "--duplicate", "0.01", "--jitter-ms", "20", "--clock-jump-s",
              "2", "--clock-jump-at-s", "5"]


def bench_commands(tries: int, loss: float) -> dict[str, Any]:
    from fgslam.drivers.ardrone.driver import ArdroneDriver
    from fgslam.drivers.ardrone.fake import FakeDrone, FakeDroneConfig, flight_from_scenario
    from fgslam.drivers.faults import FaultConfig

    base = free_port_base()
    fake = FakeDrone(flight_from_scenario("translate-y-2m"),
                     FakeDroneConfig.with_port_base(base, airborne=False, faults=FaultConfig(loss=loss, seed=11)))
    up, down, landed = [], [], []
    with fake:
        d = ArdroneDriver(host="127.0.0.1", port_base=base, video=False)
        with d:
            # a reader, as fgslam run has (the measurements are not looked at)
            threading.Thread(target=lambda: [None for _ in d.stream()], daemon=True).start()
            for _ in range(tries):
                t = time.monotonic()
                d.takeoff()
                up.append(time.monotonic() - t)
                time.sleep(1.1)  # the take-off transition
                t = time.monotonic()
                d.land()
                down.append(time.monotonic() - t)
                landed.append(d.wait_landed(5.0) and fake.vehicle_state() == "landed")
        summary = fake.summary()
    return {"tries": tries, "loss": loss, "takeoff_confirmed": len(up), "land_confirmed": len(down),
            "landed": int(sum(landed)), "takeoff_confirm_s_max": max(up), "takeoff_confirm_s_p50": float(np.median(up)),
            "land_confirm_s_max": max(down), "land_confirm_s_p50": float(np.median(down)),
            "within_1s": int(sum(a < 1.0 and b < 1.0 for a, b in zip(up, down, strict=True))),
            "driver_commands": d.stats.commands, "ref_sent": d.stats.ref_sent, "fake": summary["links"]}


def bench_sigint(work: Path) -> dict[str, Any]:
    work.mkdir(parents=True, exist_ok=True)
    base = free_port_base()
    fake = _cli(["fake-drone", "--scenario", "translate-y-2m", "--port-base", str(base), "--wait-takeoff",
                 "--duration", "60", "--loss", "0.3"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert fake.stderr is not None
    fake.stderr.readline()
    run = _cli(["run", "--driver", "ardrone", "--host", "127.0.0.1", "--port-base", str(base), "--takeoff",
                "--no-video", "--out", str(work / "sigint-run"), "--overwrite"], stdout=subprocess.PIPE,
               stderr=subprocess.PIPE)
    time.sleep(6.0)
    run.send_signal(signal.SIGINT)
    out, err = run.communicate(timeout=60)
    fake.send_signal(signal.SIGTERM)
    fout, _ = fake.communicate(timeout=30)
    last = json.loads(fout.strip().splitlines()[-1])
    metrics = json.loads((work / "sigint-run" / "metrics.json").read_text())
    return {"run_exit": run.returncode, "end_reason": metrics["end_reason"], "takeoff": metrics.get("takeoff"),
            "failsafe_events": metrics["driver_stats"]["failsafe_events"], "fake_last_line_state": last["state"],
            "fake_injected": last["injected"], "run_stderr_tail": [x for x in err.splitlines() if "run:" in x][-3:]}


def _unjumped(report: dict[str, Any]) -> dict[str, Any]:
    """The fake's report with its clock jump taken out of the served drone times (for scoring only)."""
    rows = np.asarray(report["served"]["navdata"], dtype=float)
    t = rows[:, 1]
    dt = np.diff(t)
    step = np.median(dt)
    jump = np.where(np.abs(dt - step) > 0.5, dt - step, 0.0)
    rows[1:, 1] = t[1:] - np.cumsum(jump)
    out = dict(report)
    out["served"] = {**report["served"], "navdata": rows.tolist()}
    return out


def _ardrone_run(work: Path, name: str, sim: Path, fault_args: list[str]) -> dict[str, Any]:
    base = free_port_base()
    report = work / f"{name}-fake.json"
    fake = _cli(["fake-drone", "--scenario", "translate-y-2m", "--port-base", str(base), "--report", str(report),
                 *fault_args], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert fake.stderr is not None
    fake.stderr.readline()
    run = work / name
    res = subprocess.run([*FGSLAM, "run", "--driver", "ardrone", "--host", "127.0.0.1", "--port-base", str(base),
                          "--camera-from", str(sim), "--max-idle", "3", "--out", str(run), "--overwrite"],
                         capture_output=True, text=True)
    fout, _ = fake.communicate(timeout=120)
    if res.returncode != 0:
        raise RuntimeError(f"fgslam run failed: {res.stderr[-2000:]}")
    metrics = json.loads((run / "metrics.json").read_text())
    gt, match = host_clock_ground_truth(run / "log", _unjumped(json.loads(report.read_text())), sim)
    return {"online_vs_truth": _score(run / "trajectory.tum", gt), "outputs": metrics["outputs"],
            "output_rate_hz": metrics["output_rate_hz"], "log_rows": metrics["log_rows"],
            "driver_accepted": metrics["driver_accepted"], "log_frames_dropped": metrics["log_frames_dropped"],
            "log_rows_equal_accepted": metrics["log_rows"] == metrics["driver_accepted"],
            "log_buffer_peak_mb": metrics.get("log_buffer_peak_mb"),
            "log_writer_cpu_s": metrics.get("log_writer_cpu_s"),
            "navdata_packets": metrics["driver_stats"]["navdata_packets"],
            "dropped_sequence": metrics["driver_stats"]["navdata_dropped_sequence"],
            "navdata_late": metrics["driver_stats"].get("navdata_late"),
            "late_dropped": metrics["driver_stats"].get("late_dropped"),
            "clock_jumps_seen": metrics["driver_stats"]["clock_jumps"], "clock_match": match,
            "fake_last_line": json.loads(fout.strip().splitlines()[-1])}


def _mavlink_run(work: Path, name: str, fault_args: list[str]) -> dict[str, Any]:
    port = free_port_base(1)
    odom = work / f"{name}-odometry.json"
    run = work / name
    runner = _cli(["run", "--driver", "mavlink", "--connection", f"udpin:127.0.0.1:{port}", "--max-idle", "3",
                   "--heartbeat-timeout-s", "60", "--out", str(run), "--overwrite"], stdout=subprocess.PIPE,
                  stderr=subprocess.PIPE)
    while not _port_taken_udp(port):
        time.sleep(0.05)
    fake = subprocess.run([*FGSLAM, "fake-autopilot", "--connection", f"udpout:127.0.0.1:{port}", "--scenario",
                           "translate-y-2m", "--record-odometry", str(odom), *fault_args], capture_output=True,
                          text=True)
    runner.communicate(timeout=120)
    metrics = json.loads((run / "metrics.json").read_text())
    last = json.loads(fake.stdout.strip().splitlines()[-1])
    return {"odometry_received": last["odometry_count"], "odometry_error_rms_m": last.get("position_error_rms_m"),
            "reference_ate_rmse_m": metrics.get("reference_ate_rmse_m"), "outputs": metrics["outputs"],
            "log_rows": metrics["log_rows"], "driver_accepted": metrics["driver_accepted"],
            "log_rows_equal_accepted": metrics["log_rows"] == metrics["driver_accepted"],
            "reset_counter_changes": last["reset_counter_changes"], "fake_state": last["state"],
            "injected": last["injected"], "clock_jumps": last["clock_jumps"],
            "driver_skipped": metrics["driver_stats"]["skipped"],
            "late_reordered": metrics["driver_stats"].get("late_reordered"),
            "clock_resets": metrics["driver_stats"].get("clock_resets"),
            "log_frames_dropped": metrics.get("log_frames_dropped")}


# one fault at a time (the FAULT_ARGS value of each), to find which one costs the accuracy
FAULT_VARIANTS: dict[str, list[str]] = {
    "clean": [], "faults": FAULT_ARGS, "loss": ["--loss", "0.05"], "reorder": ["--reorder", "0.05"],
    "duplicate": ["--duplicate", "0.01"], "jitter": ["--jitter-ms", "20"],
    "jump": ["--clock-jump-s", "2", "--clock-jump-at-s", "5"],
}


def bench_mavlink(work: Path, variants: list[str], repeats: int) -> dict[str, Any]:
    """``reference_ate_rmse_m`` of each fault variant over ``repeats`` runs (fault seeds 0..repeats-1)."""
    work.mkdir(parents=True, exist_ok=True)
    out: dict[str, Any] = {}
    for name in variants:
        runs = [_mavlink_run(work, f"mavlink-{name}-{k}", [*FAULT_VARIANTS[name], "--fault-seed", str(k)])
                for k in range(repeats)]
        ate = [r["reference_ate_rmse_m"] for r in runs]
        out[name] = {"reference_ate_rmse_m": ate, "mean": float(np.mean(ate)), "min": min(ate), "max": max(ate),
                     "outputs": [r["outputs"] for r in runs], "late_reordered": [r["late_reordered"] for r in runs],
                     "clock_resets": [r["clock_resets"] for r in runs],
                     "log_rows_equal_accepted": [r["log_rows_equal_accepted"] for r in runs]}
    if "clean" in out:
        out["ratio_to_clean"] = {k: v["mean"] / out["clean"]["mean"] for k, v in out.items() if k != "clean"}
    return out


def bench_faults(work: Path, drivers: tuple[str, ...] = ("ardrone", "mavlink")) -> dict[str, Any]:
    work.mkdir(parents=True, exist_ok=True)
    sim = work / "sim-translate-y-2m"
    if not (sim / "meta.yaml").is_file():
        _run_cli(["simulate", "--scenario", "translate-y-2m", "--out", str(sim)])
    out: dict[str, Any] = {}
    out["ratio"] = {}
    if "ardrone" in drivers:
        out["ardrone_clean"] = _ardrone_run(work, "ardrone-clean", sim, [])
        out["ardrone_faults"] = _ardrone_run(work, "ardrone-faults", sim, FAULT_ARGS)
        a0, a1 = (out[k]["online_vs_truth"]["ate_rmse_m"] for k in ("ardrone_clean", "ardrone_faults"))
        out["ratio"]["ardrone_ate"] = a1 / a0
    if "mavlink" in drivers:
        out["mavlink_clean"] = _mavlink_run(work, "mavlink-clean", [])
        out["mavlink_faults"] = _mavlink_run(work, "mavlink-faults", FAULT_ARGS)
        m0, m1 = (out[k]["odometry_error_rms_m"] for k in ("mavlink_clean", "mavlink_faults"))
        r0, r1 = (out[k]["reference_ate_rmse_m"] for k in ("mavlink_clean", "mavlink_faults"))
        out["ratio"].update({"mavlink_odometry_error": m1 / m0, "mavlink_reference_ate": r1 / r0})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=["commands", "sigint", "faults", "mavlink"])
    ap.add_argument("--variants", nargs="+", default=["clean", "faults"], choices=sorted(FAULT_VARIANTS))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--drivers", nargs="+", default=["ardrone", "mavlink"], choices=["ardrone", "mavlink"])
    ap.add_argument("--tries", type=int, default=50)
    ap.add_argument("--loss", type=float, default=0.3)
    ap.add_argument("--work", type=Path, default=Path("runs/safety"))
    a = ap.parse_args()
    if a.mode == "commands":
        res = bench_commands(a.tries, a.loss)
    elif a.mode == "sigint":
        res = bench_sigint(a.work)
    elif a.mode == "mavlink":
        res = bench_mavlink(a.work, a.variants, a.repeats)
    else:
        res = bench_faults(a.work, tuple(a.drivers))
    print(json.dumps(res, indent=1, default=str))


if __name__ == "__main__":
    main()
