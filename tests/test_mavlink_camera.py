"""Camera sources for MAVLink setups: a video file written here, an fgslam log, bad sources."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from fgslam.drivers.base import Driver
from fgslam.drivers.camera import CameraSource, source_kind
from fgslam.errors import CameraSourceError
from fgslam.types import Sensor


def _write_video(path: Path, n: int = 20, fps: float = 10.0) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (64, 48))
    assert w.isOpened()
    for k in range(n):
        img = np.full((48, 64, 3), 10 * k, dtype=np.uint8)
        w.write(img)
    w.release()
    return path


def test_video_file_frames_and_monotonic_stamps(tmp_path: Path) -> None:
    video = _write_video(tmp_path / "clip.avi")
    with CameraSource(video, gray=True) as cam:
        assert isinstance(cam, Driver)
        ms = list(cam.stream())
    assert len(ms) == 20
    assert all(m.sensor is Sensor.CAMERA and m.data.image.shape == (48, 64) for m in ms)
    t = np.array([m.t_ns for m in ms])
    assert np.all(np.diff(t) > 0)
    np.testing.assert_allclose(np.diff(t) / 1e6, 100.0, atol=1.0)
    assert abs(int(ms[5].data.image.mean()) - 50) <= 3  # the frames come in order
    with CameraSource(video, max_frames=3) as cam:
        assert len(list(cam.stream())) == 3


def test_log_camera_source(small_log: Path) -> None:
    ms = list(CameraSource(small_log).stream())
    assert ms and all(m.sensor is Sensor.CAMERA for m in ms)
    assert np.all(np.diff([m.t_ns for m in ms]) > 0)


def test_source_kinds_and_bad_sources(tmp_path: Path) -> None:
    assert source_kind(0) == "device" and source_kind("/dev/video2") == "device"
    assert source_kind("rtsp://10.0.0.1/live") == "stream"
    assert source_kind(tmp_path / "x.mp4") == "file"
    with pytest.raises(CameraSourceError):
        CameraSource(tmp_path / "missing.mp4").open()
    (tmp_path / "junk.mp4").write_bytes(b"not a video")
    with pytest.raises(CameraSourceError):
        CameraSource(tmp_path / "junk.mp4").open()
