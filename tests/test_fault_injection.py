"""Faults injected by the loopback peers, and fgslam run through them: it keeps publishing, and the log holds
exactly what the driver accepted."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from fgslam.drivers.ardrone.driver import ArdroneDriver
from fgslam.drivers.ardrone.fake import FakeDrone, FakeDroneConfig, flight_from_scenario
from fgslam.drivers.fake_autopilot import FakeAutopilot, FakeFlight
from fgslam.drivers.faults import FaultConfig, FaultyLink
from fgslam.drivers.mavlink import MavlinkDriver
from fgslam.errors import DriverError
from fgslam.io.logformat import REFERENCE_FILE, LogReader
from fgslam.online import Pipeline
from tests.ports import free_ardrone_ports

FAULTS = FaultConfig(loss=0.05, reorder=0.05, duplicate=0.01, jitter_ms=20.0, clock_jump_s=2.0, clock_jump_at_s=1.0,
                     seed=3)


def test_faulty_link_counts_what_it_did() -> None:
    got: list[bytes] = []
    link = FaultyLink(FaultConfig(loss=0.2, reorder=0.1, duplicate=0.1, seed=1), got.append)
    sent = [i.to_bytes(2, "big") for i in range(2000)]
    for d in sent:
        link.send(d)
    link.flush()
    c = link.report()
    assert c["offered"] == 2000 and 300 < c["lost"] < 500 and c["reordered"] > 100 and c["duplicated"] > 100
    assert len(got) == 2000 - c["lost"] + c["duplicated"]
    order = [int.from_bytes(d, "big") for d in got]
    assert sum(1 for a, b in zip(order, order[1:], strict=False) if b < a) > 100  # some arrive out of order
    again: list[bytes] = []
    same = FaultyLink(FaultConfig(loss=0.2, reorder=0.1, duplicate=0.1, seed=1), again.append)
    for d in sent:
        same.send(d)
    same.flush()
    assert again == got  # the same seed, the same faults


def test_delay_and_jitter_deliver_later_from_a_thread() -> None:
    got: list[tuple[float, bytes]] = []
    done = threading.Event()

    def recv(d: bytes) -> None:
        got.append((time.monotonic(), d))
        if len(got) == 20:
            done.set()

    link = FaultyLink(FaultConfig(delay_ms=30.0, jitter_ms=20.0, seed=2), recv)
    t0 = time.monotonic()
    for i in range(20):
        link.send(bytes([i]))
    assert not got  # nothing delivered synchronously
    assert done.wait(5.0)
    link.close()
    assert all(t >= t0 for t, _ in got) and sorted(d for _, d in got) == [bytes([i]) for i in range(20)]


def test_bad_fault_values_are_typed_errors() -> None:
    with pytest.raises(DriverError, match="--loss"):
        FaultConfig(loss=1.5)
    with pytest.raises(DriverError, match="jitter"):
        FaultConfig(jitter_ms=-1)




def _check_log_equals_accepted(out: Path, metrics: dict[str, Any]) -> None:
    reader = LogReader(out / "log", load_images=False)
    accepted = metrics["driver_accepted"]
    assert accepted and metrics["log_rows"] == accepted
    for sensor in reader.streams:
        assert len(reader.times(sensor)) == accepted[sensor.value]


def test_run_through_a_faulty_fake_drone(tmp_path: Path) -> None:
    nav, video, at = free_ardrone_ports()
    fake = FakeDrone(flight_from_scenario("translate-y-2m"),
                     FakeDroneConfig(navdata_port=nav, video_port=video, at_port=at, faults=FAULTS))
    drv = ArdroneDriver(host="127.0.0.1", navdata_port=nav, video_port=video, at_port=at, video=False,
                        connect_timeout_s=3.0)
    with fake:
        metrics = Pipeline(drv, None, tmp_path / "run", max_idle_s=5.0).run(duration_s=2.5)
        summary = fake.summary()
    inj = summary["injected"]
    assert inj["lost"] > 0 and inj["reordered"] > 0 and summary["clock_jumps"] == 1
    st = metrics["driver_stats"]
    # reordered and delayed datagrams are kept (at their drone time), duplicates dropped by sequence number
    assert st["navdata_late"] > 0
    assert st["clock_jumps"] >= 1
    assert metrics["outputs"] > 200
    _check_log_equals_accepted(tmp_path / "run", metrics)
    assert metrics["log_rows"]["navdata"] == st["navdata_packets"]  # one NAVDATA row per packet accepted
    # published across the clock jump: the poses run on without a gap of its size (half of it leaves room for the
    # fake drone's thread stalling on a loaded machine)
    traj = (tmp_path / "run" / "trajectory.tum").read_text().split("\n")
    ts = [float(line.split()[0]) for line in traj if line and not line.startswith("#")]
    assert max(b - a for a, b in zip(ts, ts[1:], strict=False)) < FAULTS.clock_jump_s / 2


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_run_through_a_faulty_fake_autopilot(tmp_path: Path) -> None:
    port = _free_udp_port()
    fake = FakeAutopilot(f"udpout:127.0.0.1:{port}", duration_s=3.0, flight=FakeFlight.simulate("translate-y-2m"),
                         faults=FAULTS)
    drv = MavlinkDriver(f"udpin:127.0.0.1:{port}", heartbeat_timeout_s=3.0, idle_timeout_s=1.0)
    res: dict[str, Any] = {}
    thread = threading.Thread(target=lambda: res.update(fake.run()), daemon=True)
    thread.start()
    try:
        metrics = Pipeline(drv, None, tmp_path / "run", max_idle_s=3.0).run(duration_s=5.0)
    finally:
        fake.stop()
        thread.join(5.0)
    assert res["injected"]["lost"] > 0 and res["clock_jumps"] == 1 and res["odometry_count"] > 50
    st = metrics["driver_stats"]
    assert st["skipped"].get("duplicate", 0) > 0 and st["clock_resets"] >= 1
    _check_log_equals_accepted(tmp_path / "run", metrics)
    # the autopilot's estimate is a reference beside the log, not ground truth
    assert (tmp_path / "run" / "log" / REFERENCE_FILE).is_file()
    assert not (tmp_path / "run" / "log" / "groundtruth.csv").exists()
    assert "ate_rmse_m" not in metrics and "reference_ate_rmse_m" in metrics


def test_fake_autopilot_cli_last_line_on_sigint() -> None:
    port = _free_udp_port()
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, "-m", "fgslam.cli", "fake-autopilot", "--connection",
                             f"udpout:127.0.0.1:{port}", "--duration", "60", "--loss", "0.1", "--clock-jump-s", "2",
                             "--clock-jump-at-s", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                            text=True)
    try:
        assert proc.stderr is not None and "fake-autopilot" in proc.stderr.readline()
        time.sleep(0.5)  # streaming
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        proc.kill()
    last = json.loads(out.strip().splitlines()[-1])
    assert last["state"] in ("landed", "flying") and last["signal"] == "SIGINT"
    assert last["injected"]["lost"] > 0 and last["clock_jumps"] == 1
