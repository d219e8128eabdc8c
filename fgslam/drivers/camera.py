"""Camera sources for MAVLink setups, where the autopilot link carries no images.

:class:`CameraSource` is a small :class:`~fgslam.drivers.base.Driver` yielding ``CAMERA`` measurements with
strictly increasing ``t_ns`` from one of:

* a V4L2 device: an index (``0``, ``"0"``) or a path (``/dev/video0``) — stamped with ``clock_ns()`` at grab
  (the same clock as :class:`~fgslam.drivers.mavlink.MavlinkDriver`, ``time.monotonic_ns`` by default);
* a network stream (``rtsp://``, ``http://``, ``https://``, ``udp://``) — stamped at grab, like a device;
* a video file — stamped with the file's own presentation time (``CAP_PROP_POS_MSEC``), or ``k / fps``
  where the container does not give one;
* an fgslam log folder — its ``cam0`` stream with the log's stamps.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np

from fgslam.errors import CameraSourceError
from fgslam.types import CameraFrame, Measurement, Sensor, Trajectory

_STREAM_PREFIXES = ("rtsp://", "rtsps://", "http://", "https://", "udp://", "tcp://")


def source_kind(source: int | str | Path) -> str:
    """``device``, ``stream``, ``log`` or ``file`` for a camera source specification."""
    if isinstance(source, int) or (isinstance(source, str) and source.isdigit()):
        return "device"
    text = str(source)
    if text.startswith("/dev/video"):
        return "device"
    if text.lower().startswith(_STREAM_PREFIXES):
        return "stream"
    if (Path(text) / "meta.yaml").is_file():
        return "log"
    return "file"


class CameraSource:
    """Frames of a device, network stream, video file or fgslam log as ``CAMERA`` measurements.

    ``gray=True`` converts to 8-bit gray; ``max_frames`` stops after that many frames; a live source ends after
    ``read_timeout_s`` without a frame. Timestamps are strictly increasing (a repeated or backwards stamp is
    moved 1 µs after the previous one, counted in :attr:`adjusted_stamps`).
    """

    name = "camera"

    def __init__(self, source: int | str | Path, *, camera_id: str = "cam0", gray: bool = False,
                 max_frames: int | None = None, read_timeout_s: float = 5.0,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.source = source
        self.kind = source_kind(source)
        self.camera_id = camera_id
        self.gray = gray
        self.max_frames = max_frames
        self.read_timeout_s = read_timeout_s
        self.clock_ns = clock_ns
        self.frames_read = 0
        self.adjusted_stamps = 0
        self._cap: cv2.VideoCapture | None = None

    def open(self) -> None:
        """Open the device, stream or file (a log is opened when streamed). Idempotent."""
        if self._cap is not None or self.kind == "log":
            return
        if self.kind == "file" and not Path(str(self.source)).is_file():
            raise CameraSourceError(f"{self.source}: no such video file")
        target: int | str = int(self.source) if self.kind == "device" and str(self.source).isdigit() else str(
            self.source)
        cap = cv2.VideoCapture(target)
        if not cap.isOpened():
            cap.release()
            raise CameraSourceError(f"cannot open camera source {self.source!r} ({self.kind})")
        self._cap = cap

    def close(self) -> None:
        """Release the capture. Idempotent."""
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def __enter__(self) -> CameraSource:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _frame(self, image: np.ndarray) -> np.ndarray:
        if self.gray and image.ndim == 3:
            return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        return image

    def stream(self) -> Iterator[Measurement]:
        """``CAMERA`` measurements in time order."""
        self.open()
        last: int | None = None
        for t_ns, image, path in self._raw():
            if self.max_frames is not None and self.frames_read >= self.max_frames:
                return
            if last is not None and t_ns <= last:
                t_ns = last + 1000
                self.adjusted_stamps += 1
            last = t_ns
            self.frames_read += 1
            yield Measurement(t_ns, Sensor.CAMERA, CameraFrame(self._frame(image), self.camera_id, path))

    def _raw(self) -> Iterator[tuple[int, np.ndarray, str | None]]:
        if self.kind == "log":
            from fgslam.io.logformat import LogReader

            with LogReader(str(self.source)) as reader:
                for m in reader.stream():
                    if m.sensor is Sensor.CAMERA:
                        assert isinstance(m.data, CameraFrame)
                        yield m.t_ns, m.data.image, m.data.path
            return
        cap = self._cap
        assert cap is not None
        fps = cap.get(cv2.CAP_PROP_FPS)
        live = self.kind in ("device", "stream")
        k = 0
        last_ok = time.monotonic()
        while self._cap is not None:
            ok, image = cap.read()
            if not ok or image is None:
                if not live or time.monotonic() - last_ok > self.read_timeout_s:
                    return
                time.sleep(0.005)
                continue
            last_ok = time.monotonic()
            if live:
                t_ns = self.clock_ns()
            else:
                # the container's presentation time; k / fps where it gives none
                pos_ms = cap.get(cv2.CAP_PROP_POS_MSEC)
                if pos_ms > 0 or k == 0:
                    t_ns = int(round(pos_ms * 1e6))
                else:
                    t_ns = int(round(k * 1e9 / fps)) if fps > 0 else k
            k += 1
            yield t_ns, image, None

    def ground_truth(self) -> Trajectory | None:
        """A camera has no ground truth."""
        return None

    def send_pose(self, *args: object, **kwargs: object) -> None:
        """A camera takes no poses; does nothing."""
        return None
