"""The recorder's writer process: every row handed over is in the log, a failure or a dead writer is reported,
the process is gone after close, and a parent whose GIL is held (as gtsam holds it) still records every frame."""

from __future__ import annotations

import os
import re
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from fgslam.io.logformat import LogMeta, LogReader
from fgslam.online.recorder import Recorder
from fgslam.types import CameraFrame, CameraIntrinsics, Imu, Measurement, Navdata, Sensor
from tests.procs import gone as _gone

FRAME_SHAPE = (360, 640, 3)  # the AR.Drone's video
CAMERA = CameraIntrinsics(width=640, height=360, fx=560.0, fy=560.0, cx=320.0, cy=180.0)


def _recorder(path: Path, live: bool = True, buffer_mb: float = 64.0, lines: list[str] | None = None) -> Recorder:
    return Recorder(path, LogMeta(camera=CAMERA, streams=()), overwrite=False, live=live,
                    status=(lines.append if lines is not None else lambda _line: None), aborted=lambda: False,
                    buffer_mb=buffer_mb)


def _frame(k: int) -> Measurement:
    img = np.full(FRAME_SHAPE, k % 256, np.uint8)
    img[k % 300, :, 0] = 255 - k % 256
    return Measurement(1_000_000_000 + k * 33_333_333, Sensor.CAMERA, CameraFrame(img, "cam0"))


def _nav(k: int) -> Measurement:
    return Measurement(1_000_000_000 + k * 5_000_000, Sensor.NAVDATA, Navdata(0.1 * k, 0, 0, 0, 0, 0.01, 0.8))


def _imu(k: int) -> Measurement:
    return Measurement(1_000_000_000 + k * 5_000_000, Sensor.IMU, Imu(0, 0, 0.1, 0, 0, 9.81))


def _hold_the_gil(stop: threading.Event) -> None:
    """A regex that backtracks for a long time holds the GIL the whole while, as a gtsam update does."""
    while not stop.is_set():
        re.match(r"(a+)+b", "a" * 21)  # ~0.3 s


def test_every_row_handed_over_is_in_the_log_and_the_writer_is_gone_after_close(tmp_path: Path) -> None:
    rec = _recorder(tmp_path / "log")
    pid = rec.pid
    assert pid is not None and rec.child_alive()
    rec.start(time.perf_counter())
    stop = threading.Event()
    hog = threading.Thread(target=_hold_the_gil, args=(stop,), daemon=True)
    hog.start()
    try:
        for k in range(60):
            rec.record(_frame(k))
            for j in range(7):
                rec.record(_nav(7 * k + j))
                rec.record(_imu(7 * k + j))
            if k % 10 == 9:
                time.sleep(1 / 3)  # the driver hands over bursts: its thread waits for the GIL too
    finally:
        stop.set()
        hog.join()
    rec.stop()
    rec.close({"navdata": 200.0}, 2.0)
    m = rec.metrics()
    assert m["log_ok"] and m["log_frames_dropped"] == 0 and m["log_rows_lost"] == 0
    assert m["log_rows"] == {"cam0": 60, "navdata": 420, "imu0": 420}
    reader = LogReader(tmp_path / "log")
    assert {s.value: len(reader.times(s)) for s in reader.streams} == m["log_rows"]
    assert reader.meta.rates_hz == {"navdata": 200.0} and reader.meta.extra["recorded_s"] == 2.0
    img = next(x for x in reader.stream() if x.sensor is Sensor.CAMERA).data.image
    assert np.array_equal(img, _frame(0).data.image)
    assert _gone(pid)


def test_a_recording_waits_for_room_and_a_live_run_drops_only_when_the_buffer_is_full(tmp_path: Path) -> None:
    frame_mb = np.prod(FRAME_SHAPE) / 1e6
    rec = _recorder(tmp_path / "rec", live=False, buffer_mb=2.5 * frame_mb)
    rec.start(time.perf_counter())
    for k in range(40):
        rec.record(_frame(k))
    rec.stop()
    rec.close({}, 1.0)
    assert rec.metrics()["log_rows"] == {"cam0": 40} and rec.log_frames_dropped == 0
    # behind (the buffer more than half full), frames were stored without deflate: the same pixels
    assert rec.metrics()["log_frames_uncompressed"] > 0
    reader = LogReader(tmp_path / "rec")
    frames = [x.data.image for x in reader.stream() if x.sensor is Sensor.CAMERA]
    assert all(np.array_equal(img, _frame(k).data.image) for k, img in enumerate(frames))

    live = _recorder(tmp_path / "live", live=True, buffer_mb=1.5 * frame_mb)
    live.start(time.perf_counter())
    for k in range(40):  # faster than the child writes PNGs
        live.record(_frame(k))
    live.stop()
    live.close({}, 1.0)
    m = live.metrics()
    assert m["log_ok"] and m["log_frames_dropped"] > 0
    assert m["log_rows"]["cam0"] + m["log_frames_dropped"] == 40


def test_a_write_failure_stops_the_recording_and_is_reported(tmp_path: Path) -> None:
    (tmp_path / "log").mkdir()
    (tmp_path / "log" / "cam0").write_text("a file where the image folder goes")  # every image write fails
    lines: list[str] = []
    rec = Recorder(tmp_path / "log", LogMeta(camera=CAMERA, streams=()), overwrite=True, live=True, status=lines.append,
                   aborted=lambda: False)
    pid = rec.pid
    assert pid is not None
    rec.start(time.perf_counter())
    for k in range(5):
        rec.record(_nav(k))
    rec.record(_frame(0))
    deadline = time.monotonic() + 30
    while rec.log_error is None and time.monotonic() < deadline:
        time.sleep(0.02)
    for k in range(5, 10):
        rec.record(_nav(k))
    rec.stop()
    rec.close({}, 1.0)
    m = rec.metrics()
    assert m["log_ok"] is False and "recording stopped (cam0" in m["log_error"]
    assert m["log_rows"] == {"navdata": 5} and m["log_rows_lost"] == 6
    assert any("LOG WRITE FAILED" in line for line in lines)
    assert (tmp_path / "log" / "meta.yaml").is_file()  # the log up to the failure stays readable
    assert _gone(pid)


def test_a_writer_that_dies_is_a_log_failure_not_a_hang(tmp_path: Path) -> None:
    lines: list[str] = []
    rec = _recorder(tmp_path / "log", lines=lines)
    pid = rec.pid
    assert pid is not None
    rec.start(time.perf_counter())
    for k in range(10):
        rec.record(_nav(k))
    time.sleep(1.5)  # started and written
    os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 10
    while rec.log_error is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert rec.log_error is not None and "killed by SIGKILL" in rec.log_error
    t0 = time.monotonic()
    for k in range(10, 20):
        rec.record(_nav(k))
    rec.stop()
    rec.close({}, 1.0)
    assert time.monotonic() - t0 < 5.0
    m = rec.metrics()
    assert m["log_ok"] is False and m["log_rows_lost"] >= 10
    assert any("LOG WRITE FAILED" in line for line in lines)
    assert _gone(pid)


def test_the_folder_is_checked_at_once(tmp_path: Path) -> None:
    (tmp_path / "log").mkdir()
    (tmp_path / "log" / "meta.yaml").write_text("x")
    from fgslam.errors import LogFormatError

    with pytest.raises(LogFormatError, match="already exists"):
        _recorder(tmp_path / "log")


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads the process tree from /proc")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_fgslam_run_ends_cleanly_on_a_signal_and_leaves_no_process(tmp_path: Path, sig: signal.Signals) -> None:
    import json
    import subprocess
    import sys

    from tests.ports import free_ardrone_ports

    base, _, _ = free_ardrone_ports()
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    fake = subprocess.Popen([sys.executable, "-m", "fgslam.cli", "fake-drone", "--scenario", "translate-y-2m",
                             "--port-base", str(base), "--duration", "60"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=env, text=True)
    run = None
    try:
        assert fake.stderr is not None and "serving" in fake.stderr.readline()
        run = subprocess.Popen([sys.executable, "-m", "fgslam.cli", "run", "--driver", "ardrone", "--host",
                                "127.0.0.1", "--port-base", str(base), "--out", str(tmp_path / "run")],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
        deadline = time.monotonic() + 60
        while not (tmp_path / "run" / "log" / "navdata.csv").is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(2.0)  # recording
        children = _children(run.pid)
        assert children  # the log writer (and the resource tracker)
        run.send_signal(sig)
        _, err = run.communicate(timeout=120)
        assert run.returncode == 0, err[-2000:]
    finally:
        if run is not None and run.poll() is None:
            run.kill()
        fake.send_signal(signal.SIGTERM)
        fake.communicate(timeout=30)
    deadline = time.monotonic() + 10.0  # the resource tracker exits on its own once its pipe closes
    while not all(_gone(p) for p in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert all(_gone(p) for p in children), children
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["end_reason"] == sig.name and metrics["log_ok"] and metrics["log_frames_dropped"] == 0
    assert metrics["log_rows"] == metrics["driver_accepted"] and metrics["log_rows"]["cam0"] > 0
    reader = LogReader(tmp_path / "run" / "log", load_images=False)
    assert {s.value: len(reader.times(s)) for s in reader.streams} == metrics["driver_accepted"]


def test_a_run_that_did_not_start_leaves_an_empty_folder(tmp_path: Path) -> None:
    rec = _recorder(tmp_path / "log")
    pid = rec.pid
    assert pid is not None
    rec.discard()
    assert _gone(pid) and not any((tmp_path / "log").iterdir())
    _recorder(tmp_path / "log").discard()  # the same folder again, without overwrite


def test_without_shared_memory_frames_go_through_the_pipe(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A file-size limit below the buffer (shared memory is a file): the frames travel in the pipe, all recorded."""
    import fgslam.online.recorder as recorder_module

    monkeypatch.setattr(recorder_module.resource, "getrlimit", lambda _which: (10_000, -1))
    rec = _recorder(tmp_path / "log", live=False, buffer_mb=3.0)
    assert rec._ring is None
    rec.start(time.perf_counter())
    for k in range(12):
        rec.record(_frame(k))
        rec.record(_nav(k))
    rec.stop()
    rec.close({}, 1.0)
    assert rec.metrics()["log_rows"] == {"cam0": 12, "navdata": 12} and rec.log_frames_dropped == 0
    frames = [x.data.image for x in LogReader(tmp_path / "log").stream() if x.sensor is Sensor.CAMERA]
    assert all(np.array_equal(img, _frame(k).data.image) for k, img in enumerate(frames))


def test_a_frame_read_from_a_png_is_stored_as_that_file_and_any_other_is_encoded(tmp_path: Path) -> None:
    import cv2

    from fgslam.online.recorder import png_source

    src = tmp_path / "src"
    src.mkdir()
    colour, gray = _frame(1).data.image, _frame(2).data.image[:, :, 0].copy()
    assert cv2.imwrite(str(src / "c.png"), colour) and cv2.imwrite(str(src / "g.png"), gray)
    assert cv2.imwrite(str(src / "c.jpg"), colour)
    t0 = 2_000_000_000
    frames = [
        CameraFrame(colour, "cam0", str(src / "c.png")),  # as read: copied
        CameraFrame(gray, "cam0", str(src / "g.png")),  # as read: copied
        CameraFrame(cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY), "cam0", str(src / "c.png")),  # converted: encoded
        CameraFrame(colour[:100], "cam0", str(src / "c.png")),  # another size than its file: encoded
        CameraFrame(colour, "cam0", str(src / "c.jpg")),  # not a PNG: encoded
        CameraFrame(colour, "cam0", str(src / "gone.png")),  # no such file: encoded
    ]
    assert [png_source(f) is not None for f in frames] == [True, True, False, False, False, False]
    rec = _recorder(tmp_path / "log")
    rec.start(time.perf_counter())
    for k, f in enumerate(frames):
        rec.record(Measurement(t0 + k * 33_333_333, Sensor.CAMERA, f))
    rec.stop()
    rec.close({}, 1.0)
    m = rec.metrics()
    assert m["log_ok"] and m["log_rows"] == {"cam0": 6} and m["log_frames_copied"] == 2
    reader = LogReader(tmp_path / "log")
    files = reader.image_files()
    assert files[0].read_bytes() == (src / "c.png").read_bytes()  # the same bytes, not re-encoded
    assert files[1].read_bytes() == (src / "g.png").read_bytes()
    stored = [x.data.image for x in reader.stream() if x.sensor is Sensor.CAMERA]
    assert all(np.array_equal(img, f.image) for img, f in zip(stored, frames, strict=True))
