from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from fgslam.drivers import DRIVERS, Driver, guess_driver, open_driver
from fgslam.errors import FgslamError, LogFormatError
from fgslam.io.logformat import LogMeta, LogReader, LogWriter
from fgslam.types import Measurement, Navdata, Sensor

from .conftest import make_measurements, write_log


def _equal(a: Measurement, b: Measurement) -> bool:
    if a.t_ns != b.t_ns or a.sensor != b.sensor:
        return False
    if a.sensor is Sensor.CAMERA:
        return np.array_equal(a.data.image, b.data.image)
    return tuple(a.data) == tuple(b.data)


def test_round_trip_write_read_equal(tmp_path: Path):
    ms = make_measurements(seed=1)
    log = write_log(tmp_path / "log", ms)
    reader = LogReader(log)
    back = list(reader.stream(sensors=tuple(Sensor)))
    expected = sorted(ms, key=lambda m: m.t_ns)
    assert len(back) == len(expected)
    assert all(_equal(a, b) for a, b in zip(back, expected, strict=True))
    assert reader.meta.camera is not None and reader.meta.camera.fx == 529.1
    assert reader.meta.scenario == "unit"
    gt = reader.ground_truth()
    assert gt is not None and len(gt) == 100


def test_stream_is_time_ordered_and_excludes_ground_truth_by_default(small_log: Path):
    with open_driver("log", small_log) as drv:
        assert isinstance(drv, Driver)
        ts = [m.t_ns for m in drv.stream()]
        sensors = {m.sensor for m in drv.stream()}
    assert ts == sorted(ts)
    assert Sensor.GROUND_TRUTH not in sensors and Sensor.CAMERA in sensors
    assert guess_driver(small_log) == "log" and "log" in DRIVERS


def test_files_are_plain_and_documented_headers(small_log: Path):
    meta = yaml.safe_load((small_log / "meta.yaml").read_text())
    assert meta["format"] == "fgslam-log" and meta["version"] == 1
    assert set(meta["camera"]) == {"width", "height", "fx", "fy", "cx", "cy", "distortion", "rate_hz"}
    assert np.asarray(meta["T_body_cam"]).shape == (4, 4)
    heads = {
        "cam0/data.csv": "t_ns,filename",
        "navdata.csv": "t_ns,vx_mps,vy_mps,vz_mps,roll_rad,pitch_rad,yaw_rad,altitude_m",
        "altitude.csv": "t_ns,altitude_m",
        "attitude.csv": "t_ns,roll_rad,pitch_rad,yaw_rad",
        "imu0/data.csv": "t_ns,wx_radps,wy_radps,wz_radps,ax_mps2,ay_mps2,az_mps2",
        "groundtruth.csv": "t_ns,px_m,py_m,pz_m,qw,qx,qy,qz",
    }
    for name, head in heads.items():
        assert (small_log / name).read_text().splitlines()[0] == head
    first = (small_log / "cam0/data.csv").read_text().splitlines()[1].split(",")[1]
    assert (small_log / "cam0" / "data" / first).is_file()


def test_log_without_optional_files_works(tmp_path: Path):
    ms = [m for m in make_measurements(imu=False) if m.sensor is not Sensor.GROUND_TRUTH]
    log = write_log(tmp_path / "log", ms)
    r = LogReader(log)
    assert r.ground_truth() is None and Sensor.IMU not in r.streams
    assert len(list(r.stream())) == len(ms)


def _corrupt(log: Path, rel: str, line_no: int, text: str) -> None:
    p = log / rel
    lines = p.read_text().splitlines()
    lines[line_no - 1] = text.format(t=lines[line_no - 1].split(",")[0])
    p.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    ("rel", "line_no", "text", "match"),
    [
        ("navdata.csv", 5, "{t},abc,0,0,0,0,0,0", "non-numeric"),
        ("navdata.csv", 6, "{t},2,3", "expected 8 columns"),
        ("navdata.csv", 7, "{t},nan,0,0,0,0,0,0", "non-finite"),
        ("navdata.csv", 8, "1000,0,0,0,0,0,0,0", "out-of-order"),
        ("altitude.csv", 1, "t,alt", "header"),
        ("attitude.csv", 4, "x,0,0,0", "t_ns must be an integer"),
    ],
)
def test_malformed_rows_raise_typed_error_naming_file_and_line(small_log: Path, rel, line_no, text, match):
    _corrupt(small_log, rel, line_no, text)
    with pytest.raises(LogFormatError, match=match) as info:
        LogReader(small_log)
    assert info.value.path.name == Path(rel).name
    assert info.value.line == line_no
    assert f"{Path(rel).name}:{line_no}" in str(info.value)


def test_duplicate_and_out_of_order_timestamps(small_log: Path):
    lines = (small_log / "navdata.csv").read_text().splitlines()
    lines.insert(4, lines[3])  # duplicate of line 4 becomes line 5
    (small_log / "navdata.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(LogFormatError, match="duplicate timestamp") as info:
        LogReader(small_log)
    assert info.value.line == 5


def test_lenient_reader_skips_bad_rows_and_keeps_the_good(small_log: Path):
    n_before = len(LogReader(small_log).times(Sensor.NAVDATA))
    _corrupt(small_log, "navdata.csv", 5, "{t},abc,0,0,0,0,0,0")
    _corrupt(small_log, "navdata.csv", 9, "{t},nan,0,0,0,0,0,0")
    r = LogReader(small_log, strict=False)
    assert len(r.times(Sensor.NAVDATA)) == n_before - 2
    assert len(r.problems) == 2 and all(isinstance(p, LogFormatError) for p in r.problems)


def test_missing_files(small_log: Path, tmp_path: Path):
    (small_log / "altitude.csv").unlink()
    with pytest.raises(LogFormatError, match="altitude.csv: missing file"):
        LogReader(small_log)
    with pytest.raises(LogFormatError, match="not a log folder"):
        LogReader(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(LogFormatError, match="meta.yaml"):
        LogReader(empty)
    with pytest.raises(FgslamError):
        guess_driver(empty)


def test_bad_meta(small_log: Path):
    meta_path = small_log / "meta.yaml"
    meta = yaml.safe_load(meta_path.read_text())
    for key, value, match in [("format", "other", "format"), ("version", 7, "version"),
                              ("T_body_cam", [[1, 2], [3, 4]], "4x4"), ("streams", ["cam0", "sonar"], "streams")]:
        bad = dict(meta, **{key: value})
        meta_path.write_text(yaml.safe_dump(bad))
        with pytest.raises(LogFormatError, match=match):
            LogReader(small_log)
    meta_path.write_text("format: [unclosed")
    with pytest.raises(LogFormatError, match="YAML"):
        LogReader(small_log)


def test_corrupt_and_missing_image(small_log: Path):
    files = LogReader(small_log).image_files()
    files[1].write_bytes(b"\x89PNG garbage")
    files[2].unlink()
    with pytest.raises(LogFormatError, match="corrupt"):
        list(LogReader(small_log).stream())
    r = LogReader(small_log, strict=False)
    frames = [m for m in r.stream() if m.sensor is Sensor.CAMERA]
    assert len(frames) == len(files) - 2
    assert len(r.problems) == 2


def test_writer_refuses_non_increasing_time_and_existing_log(tmp_path: Path, small_log: Path):
    with LogWriter(tmp_path / "w", LogMeta()) as w:
        w.write(Measurement(10, Sensor.NAVDATA, Navdata(0, 0, 0, 0, 0, 0, 1)))
        with pytest.raises(LogFormatError, match="increase"):
            w.write(Measurement(10, Sensor.NAVDATA, Navdata(0, 0, 0, 0, 0, 0, 1)))
    with pytest.raises(LogFormatError, match="already exists"):
        LogWriter(small_log, LogMeta())
    shutil.rmtree(tmp_path / "w")


def test_guess_driver_knows_tlog(datasets_dir: Path):
    tlogs = sorted((datasets_dir / "mavlink_tlog_sitl_vtol").glob("*.tlog"))
    assert tlogs and guess_driver(tlogs[0]) == "mavlink"


def _target_log(tmp_path: Path, scenario: str = "unit", image: np.ndarray | None = None) -> Path:
    meta = LogMeta(scenario=scenario, streams=(Sensor.NAVDATA,))
    with LogWriter(tmp_path / "log", meta) as w:
        w.write(Measurement(0, Sensor.NAVDATA, Navdata(0, 0, 0, 0, 0, 0, 1.0)))
        if image is not None:
            w.write_target_image(image)
    return tmp_path / "log"


def test_target_image_named_in_meta_round_trips(tmp_path: Path):
    img = np.random.default_rng(0).integers(0, 256, size=(40, 30), dtype=np.uint8)
    log = _target_log(tmp_path, image=img)
    assert yaml.safe_load((log / "meta.yaml").read_text())["target_image"] == "target.png"
    reader = LogReader(log)
    assert reader.meta.target_image == "target.png" and "target_image" not in reader.meta.extra
    assert np.array_equal(reader.target_image(), img)
    assert LogReader(write_log(tmp_path / "plain", make_measurements())).target_image() is None


@pytest.mark.parametrize("damage", ["missing", "corrupt"])
def test_target_image_missing_or_corrupt_is_a_typed_error(tmp_path: Path, damage: str):
    log = _target_log(tmp_path, image=np.zeros((8, 8), np.uint8))
    if damage == "missing":
        (log / "target.png").unlink()
    else:
        (log / "target.png").write_bytes(b"not a png")
    with pytest.raises(LogFormatError, match="target image") as exc:
        LogReader(log).target_image()
    assert exc.value.path == log / "target.png"
    lenient = LogReader(log, strict=False)
    assert lenient.target_image() is None and lenient.problems[0].path == log / "target.png"


def test_target_image_key_must_stay_inside_the_log(tmp_path: Path):
    log = _target_log(tmp_path)
    meta = yaml.safe_load((log / "meta.yaml").read_text())
    meta["target_image"] = "../elsewhere.png"
    (log / "meta.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(LogFormatError, match="target_image"):
        LogReader(log)


def test_old_moving_target_log_warns_and_has_no_target(tmp_path: Path, caplog: pytest.LogCaptureFixture):
    import subprocess
    import sys

    log = _target_log(tmp_path, scenario="moving-target")
    with caplog.at_level("WARNING", logger="fgslam.io.logformat"):
        assert LogReader(log).target_image() is None
    assert "without 'target_image'" in caplog.text
    # the front-end's source of the target no longer renders it from the simulator
    code = ("import sys; from fgslam.frontend.track_log import target_image_for; from fgslam.io.logformat import "
            f"LogReader; assert target_image_for(LogReader({str(log)!r})) is None; "
            "print([m for m in sys.modules if m.startswith('fgslam.sim')])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
