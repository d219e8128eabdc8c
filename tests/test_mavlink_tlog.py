"""The .tlog reader on the real ArduPlane SITL sample, and on damaged copies of it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fgslam.cli import app
from fgslam.drivers import DRIVERS, Driver, open_driver
from fgslam.drivers.mavlink import MavlinkLogReader
from fgslam.errors import MavlinkError
from fgslam.types import Sensor


@pytest.fixture(scope="module")
def tlog(datasets_dir: Path) -> Path:
    return datasets_dir / "mavlink_tlog_sitl_vtol" / "vtol.tlog"


@pytest.fixture(scope="module")
def summary(tlog: Path) -> dict:
    return MavlinkLogReader(tlog).summary()


def test_counts_and_time_span_match_source_md(summary: dict) -> None:
    assert summary["records"] == 23894
    assert summary["duration_s"] == pytest.approx(207.6, abs=0.1)
    assert summary["start_unix_s"] == pytest.approx(1533737161.9, abs=0.1)
    msgs = summary["messages"]
    assert msgs["ATTITUDE"]["count"] == 888
    assert msgs["LOCAL_POSITION_NED"]["count"] == 807
    assert msgs["HEARTBEAT"]["count"] == 199
    assert msgs["ATTITUDE"]["rate_hz"] == pytest.approx(4.27, abs=0.1)
    assert "DISTANCE_SENSOR" not in msgs and "OPTICAL_FLOW_RAD" not in msgs
    assert summary["errors"] == {}


def test_streams_in_time_order_with_si_values(tlog: Path, summary: dict) -> None:
    with open_driver("mavlink", str(tlog)) as reader:
        assert isinstance(reader, Driver)
        ms = list(reader.stream())
        gt = reader.ground_truth()
    t = np.array([m.t_ns for m in ms])
    assert np.all(np.diff(t) >= 0)
    counts = {s: sum(1 for m in ms if m.sensor is s) for s in Sensor}
    assert counts[Sensor.ATTITUDE] == 888 and counts[Sensor.GROUND_TRUTH] == 807
    assert counts[Sensor.IMU] == 796  # SCALED_IMU2 feeds the IMU stream
    imu = np.array([m.data for m in ms if m.sensor is Sensor.IMU])
    # a plane in level-ish flight: specific force close to +1 g on body FLU z on average
    assert 8.0 < float(np.median(imu[:, 5])) < 11.5
    assert gt is not None and len(gt) == 807
    # capture times are before the logging times (the first ones buffered about 1 s before being logged)
    assert t[0] / 1e9 >= summary["start_unix_s"] - 2.0 and t[-1] / 1e9 <= summary["end_unix_s"] + 1e-6
    assert "mavlink" in DRIVERS


def test_damaged_tlog_counts_typed_errors(tlog: Path, tmp_path: Path) -> None:
    data = bytearray(tlog.read_bytes()[:100_000])
    rng = np.random.default_rng(0)
    for i in rng.integers(0, len(data), 200):
        data[int(i)] = int(rng.integers(0, 256))
    bad = tmp_path / "bad.tlog"
    bad.write_bytes(bytes(data[:-7]))
    s = MavlinkLogReader(bad).summary()
    assert s["records"] > 1000
    assert s["errors"].get("MavlinkFrameError", 0) > 0
    with pytest.raises(MavlinkError):
        list(MavlinkLogReader(bad, strict=True).stream())


def test_inspect_tlog_cli(tlog: Path, tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["inspect-tlog", str(tlog)])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["records"] == 23894 and out["messages"]["ATTITUDE"]["count"] == 888
    res = CliRunner().invoke(app, ["inspect-tlog", str(tmp_path / "missing.tlog")])
    assert res.exit_code == 1 and "cannot read" in res.output
