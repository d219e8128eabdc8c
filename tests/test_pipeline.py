"""The real-time pipeline: on a simulated log, against the fake AR.Drone on 127.0.0.1, and through the CLI."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fgslam.cli import app
from fgslam.config import Config
from fgslam.drivers import open_driver
from fgslam.drivers.ardrone.fake import FakeDrone, FakeDroneConfig, flight_from_scenario
from fgslam.io.logformat import LogReader
from fgslam.io.tum import read_tum
from fgslam.online import Pipeline
from fgslam.sim.scenarios import scenario_from_trajectory_file
from fgslam.sim.simulate import simulate
from fgslam.types import PoseEstimate, Sensor
from tests.ports import free_ardrone_ports
from tests.synthetic import outputs_after_alignment

from .test_simulate import write_tum

RUN_FILES = ("trajectory.tum", "keyframes.tum", "metrics.json", "config.yaml", "map/meta.yaml", "log/meta.yaml")


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("pipeline")
    out = root / "sim"
    simulate(scenario_from_trajectory_file(write_tum(root / "t.tum")), out, seed=0)
    return out


class _CountingSink:
    def __init__(self) -> None:
        self.poses: list[PoseEstimate] = []
        self.closed = False

    def write(self, pose: PoseEstimate) -> None:
        self.poses.append(pose)

    def close(self) -> None:
        self.closed = True


def test_pipeline_on_log_writes_the_run(sim_log: Path, tmp_path: Path) -> None:
    sink = _CountingSink()
    reader = LogReader(sim_log)
    n_nav = len(reader.times(Sensor.NAVDATA))
    metrics = Pipeline(open_driver("log", sim_log), Config(), tmp_path / "run", sinks=[sink]).run()
    run = tmp_path / "run"
    for name in RUN_FILES:
        assert (run / name).is_file(), name
    assert metrics["outputs"] == outputs_after_alignment(n_nav, metrics) == len(sink.poses) and sink.closed
    assert len(read_tum(run / "trajectory.tum")) == metrics["outputs"]
    on_disk = json.loads((run / "metrics.json").read_text())
    for key in ("frames", "keyframes", "landmarks", "update_ms_p50", "update_ms_p99", "latency_ms_p50",
                "latency_ms_p95", "frames_dropped", "output_rate_hz", "wall_s", "ate_rmse_m"):
        assert key in on_disk, key
    assert metrics["keyframes"] >= 2 and metrics["ate_rmse_m"] < 0.1
    # the recorded log replays: same streams, same counts, the camera meta kept
    rec = LogReader(run / "log")
    assert rec.meta.camera == reader.meta.camera
    for s in (Sensor.NAVDATA, Sensor.ALTITUDE, Sensor.ATTITUDE):
        assert np.array_equal(rec.times(s), reader.times(s))
    assert sum(1 for m in rec.stream() if m.sensor is Sensor.CAMERA) == metrics["frames_received"]


class _SlowSink(_CountingSink):
    """A sink that takes 2 ms a pose: the estimator thread falls far behind a log read as fast as it is read."""

    def write(self, pose: PoseEstimate) -> None:
        time.sleep(0.002)
        super().write(pose)


def test_unpaced_recording_fuses_every_frame_however_slow_the_estimator(sim_log: Path, tmp_path: Path) -> None:
    n_frames = sum(1 for m in LogReader(sim_log).stream() if m.sensor is Sensor.CAMERA)
    metrics = Pipeline(open_driver("log", sim_log), Config(), tmp_path / "run", sinks=[_SlowSink()]).run()
    assert metrics["frames_received"] == n_frames
    assert metrics["frames_dropped"] == 0 and metrics["frames_processed"] == n_frames


class _StopAfter(_CountingSink):
    """Stops the pipeline after ``n`` poses (a stop mid-flight, whatever the start-up of the smoother's process
    cost)."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.n = n
        self.pipe: Pipeline | None = None

    def write(self, pose: PoseEstimate) -> None:
        super().write(pose)
        if len(self.poses) == self.n and self.pipe is not None:
            self.pipe.stop("SIGTERM")


def test_pipeline_stop_is_clean(sim_log: Path, tmp_path: Path) -> None:
    sink = _StopAfter(50)
    pipe = sink.pipe = Pipeline(open_driver("log", sim_log), Config(), tmp_path / "run", replay_speed=1.0,
                                sinks=[sink])
    metrics = pipe.run()
    assert metrics["end_reason"] == "SIGTERM"
    assert 0 < metrics["outputs"] < len(LogReader(sim_log).times(Sensor.NAVDATA))
    for name in RUN_FILES:
        assert (tmp_path / "run" / name).is_file(), name
    assert len(LogReader(tmp_path / "run" / "log").times(Sensor.NAVDATA)) == metrics["counts"]["navdata"]


def test_pipeline_refuses_to_overwrite(sim_log: Path, tmp_path: Path) -> None:
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "trajectory.tum").write_text("")
    from fgslam.errors import FgslamError

    with pytest.raises(FgslamError, match="already exists"):
        Pipeline(open_driver("log", sim_log), Config(), tmp_path / "run")


def test_pipeline_against_fake_drone(tmp_path: Path) -> None:
    nav, video, at = free_ardrone_ports()
    fake = FakeDrone(flight_from_scenario("translate-y-2m"),
                     FakeDroneConfig(navdata_port=nav, video_port=video, at_port=at))
    lines: list[str] = []
    with fake:
        drv = open_driver("ardrone", host="127.0.0.1", navdata_port=nav, video_port=video, at_port=at,
                          connect_timeout_s=3.0)
        metrics = Pipeline(drv, Config(), tmp_path / "run", status=lines.append).run(duration_s=3.0)
    assert metrics["end_reason"] == "duration"
    assert metrics["counts"]["navdata"] > 200 and metrics["frames_received"] > 20  # 600 and 90 nominal; load
    assert metrics["outputs"] == outputs_after_alignment(metrics["counts"]["navdata"], metrics)
    # one fused pose per navdata sample (asserted above); the wall-clock output rate depends on the machine's
    # load (the estimator catches up in bursts), so it is reported, not thresholded
    assert metrics["output_rate_hz"] is not None and metrics["output_rate_hz"] > 0
    assert metrics["latency_ms_p50"] is not None and 0 < metrics["latency_ms_p50"] <= metrics["latency_ms_p95"]
    # every frame received is accounted for: processed, dropped by the queue, or skipped by the estimator (before
    # the first navdata, which a loaded machine can deliver late, or rejected by the front-end)
    assert metrics["frames_processed"] + metrics["frames_dropped"] + metrics["frames_before_navdata"] + \
        metrics["frames_rejected"] == metrics["frames_received"]
    assert len(lines) >= 2 and "tracking" in lines[0]
    for name in RUN_FILES:
        assert (tmp_path / "run" / name).is_file(), name
    assert LogReader(tmp_path / "run" / "log").meta.camera is not None


def test_cli_run_on_log(sim_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["run", "--driver", "log", "--path", str(sim_log), "--out", str(out), "--quiet",
                                   "--camera-from", str(sim_log)])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "metrics.json").read_text())["outputs"] > 0
    bad = CliRunner().invoke(app, ["run", "--driver", "log", "--path", str(tmp_path / "nope"), "--out",
                                   str(tmp_path / "r2"), "--quiet"])
    assert bad.exit_code == 1 and "error" in bad.output
