"""The real-time pipeline: a driver thread, an estimator thread, sinks, and the RUN folder at the end.

``Pipeline(driver, config, out).run(duration_s)`` reads ``driver.stream()`` in a driver thread that hands every
raw measurement to a log writer thread (``RUN/log/``; of a live run, a frame is not recorded when
:data:`LOG_FRAMES_PENDING_MAX` already wait for PNG encoding; sensor rows always are) and on to the estimator
through two bounded queues with an explicit policy:

- navdata, IMU, altitude and attitude go to a large queue and are never dropped (the reader blocks when it
  is full);
- camera frames go to a small queue (:data:`FRAME_QUEUE_SIZE`) that drops the *oldest* frame when the
  estimator is behind; drops are counted. An unpaced recording (a log read as fast as it is read, no
  ``replay_speed``) has no real time to keep up with: there the reader waits for room instead, so every frame is
  fused and the run is the same on a fast or a loaded machine.

The estimator thread merges both in timestamp order (the sensor samples up to a frame's time first) and calls
:meth:`~fgslam.backend.estimator.Estimator.process`; every fused pose goes to the sinks. The run ends at
``duration_s``, when the driver's stream ends, or on :meth:`Pipeline.stop` (the CLI calls it on Ctrl-C /
SIGTERM). The end is always the same: flush the log, final bundle adjustment, write ``trajectory.tum``,
``keyframes.tum``, ``map/``, ``config.yaml`` and ``metrics.json``.

Faults (each reported in the status line and ``metrics.json``, none ends the run by itself):

- the vehicle goes silent (killed, out of Wi-Fi range): the driver keeps re-sending its wake-up and the
  estimator carries on across the gap when data resumes; after ``max_idle_s`` without any data the run stops
  cleanly (log and map written);
- the video stalls while navdata continues: poses keep coming at the navdata rate, the status line says
  ``VIDEO STALLED`` and ``metrics["video_stalls"]`` lists each stall with when tracking re-attached;
- the log cannot be written (full disk, file-size limit): recording stops, a :class:`~fgslam.errors.LogWriteError`
  is logged and shown, estimation continues, ``metrics["log_error"]`` says what and when.

``camera_source`` (a :class:`~fgslam.drivers.camera.CameraSource`) replaces the driver's video with another
camera (a V4L2 device, a stream, a video file or an image log); its frames are stamped on the driver's clock when
they are grabbed (a file or log is played at its own frame times) and merged like the driver's frames.

Memory: the queues are bounded, latencies go to fixed-size histograms and only the last
:data:`FRAME_RESULTS_KEPT` front-end results stay in the estimator; what still grows with the flight is the
estimator's own (the front-end's keyframes and landmarks, the fusion's pose per navdata sample and its graph;
``benchmarks/run_memory.py`` measures it).

The GIL (``benchmarks/online.py gil``): the front-end + iSAM2 in a thread beside a 200 Hz driver loop cost 0-13 %
more per frame (within the noise of a shared machine) and delay that loop by ~1-2 ms (p50), ~10 ms (p95) and up to
~25 ms (max); timestamps come from the vehicle's clock, so that costs latency, not accuracy: threads, not processes.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from fgslam.backend.estimator import Estimator
from fgslam.config import Config, dump_config
from fgslam.errors import FgslamError, LogFormatError, LogWriteError
from fgslam.types import CameraIntrinsics, Measurement, PoseEstimate, Sensor

log = logging.getLogger(__name__)

# frames waiting for the estimator; the oldest is dropped when a new one arrives and the queue is full
FRAME_QUEUE_SIZE = 2
# navdata / IMU / altitude / attitude waiting for the estimator; the driver thread blocks when it is full
SENSOR_QUEUE_SIZE = 100_000
# this many estimator errors in a row (not one bad sample: a broken state) stop the run with the error
MAX_CONSECUTIVE_ERRORS = 200
# no frame for this long while navdata keeps coming: the video is reported stalled
VIDEO_STALL_S = 1.0
# no sensor sample for this long: the vehicle is reported silent (the driver is reconnecting)
SENSORS_SILENT_S = 0.5
# front-end results kept in the estimator (the status line reads the last; older ones are not needed online)
FRAME_RESULTS_KEPT = 100
# a frame of a separate camera source waits up to this long for the navdata up to its time
CAMERA_SOURCE_HOLD_S = 0.3
# stalls listed in the metrics (the count keeps going)
MAX_STALLS_LISTED = 100
# measurements waiting for the log writer thread (sensor rows are never dropped: the driver thread waits)
LOG_QUEUE_SIZE = 100_000
# frames waiting for the log writer (PNG encoding) of a live run; a frame beyond this is not recorded (counted)
LOG_FRAMES_PENDING_MAX = 30


class PoseSink(Protocol):
    """Where fused poses go, one call per navdata sample."""

    def write(self, pose: PoseEstimate) -> None:
        """Take one fused pose."""
        ...

    def close(self) -> None:
        """Flush and release."""
        ...


class DriverPoseSink:
    """Sends every fused pose back through ``driver.send_pose`` (to the autopilot for MAVLink; a no-op for
    drivers without a vehicle to send to)."""

    def __init__(self, driver: Any) -> None:
        self.driver = driver

    def write(self, pose: PoseEstimate) -> None:
        self.driver.send_pose(pose.t_ns, pose.T_world_body)

    def close(self) -> None:
        """Nothing to release (the driver is closed by the pipeline)."""


class _FrameQueue:
    """A bounded queue of ``(frame, arrival_s)`` that drops the oldest entry when full, counting drops."""

    def __init__(self, size: int) -> None:
        self._items: collections.deque[tuple[Measurement, float]] = collections.deque()
        self._size = size
        self._lock = threading.Lock()
        self._room = threading.Condition(self._lock)
        self.dropped = 0

    def put(self, item: tuple[Measurement, float]) -> None:
        with self._lock:
            if len(self._items) >= self._size:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)

    def put_wait(self, item: tuple[Measurement, float], timeout_s: float) -> bool:
        """Append without dropping: wait up to ``timeout_s`` for room; False (nothing appended) if none came."""
        with self._room:
            if len(self._items) >= self._size and \
                    not self._room.wait_for(lambda: len(self._items) < self._size, timeout_s):
                return False
            self._items.append(item)
            return True

    def peek(self) -> tuple[Measurement, float] | None:
        with self._lock:
            return self._items[0] if self._items else None

    def pop(self) -> tuple[Measurement, float]:
        with self._room:
            item = self._items.popleft()
            self._room.notify()
            return item

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)


class LatencyHistogram:
    """Latencies (ms) counted in log-spaced bins 1 % wide from 0.01 ms to 1000 s: constant memory over any flight.

    Percentiles are read to the bin's geometric centre (within 0.5 %); ``max_ms`` is exact.
    """

    LO_MS = 1e-2
    RATIO = 1.01
    N_BINS = int(math.ceil(math.log(1e8) / math.log(1.01)))

    def __init__(self) -> None:
        self.counts = np.zeros(self.N_BINS + 2, dtype=np.int64)
        self.n = 0
        self.max_ms = 0.0

    def add(self, ms: float) -> None:
        if ms <= self.LO_MS:
            i = 0
        else:
            i = min(int(math.log(ms / self.LO_MS) / math.log(self.RATIO)) + 1, self.N_BINS + 1)
        self.counts[i] += 1
        self.n += 1
        self.max_ms = max(self.max_ms, ms)

    def __len__(self) -> int:
        return self.n

    def percentile(self, q: float) -> float | None:
        """The ``q``-th percentile (0-100), or None without samples."""
        if self.n == 0:
            return None
        k = max(1, int(math.ceil(q / 100.0 * self.n)))
        i = int(np.searchsorted(np.cumsum(self.counts), k))
        if i == 0:
            return self.LO_MS
        return min(self.LO_MS * self.RATIO ** (i - 0.5), self.max_ms)


def _percentile(values: Sequence[float] | LatencyHistogram, q: float) -> float | None:
    if isinstance(values, LatencyHistogram):
        return values.percentile(q)
    return float(np.percentile(values, q)) if len(values) else None


class Pipeline:
    """Run an :class:`~fgslam.backend.estimator.Estimator` online on a driver and write the RUN folder ``out``.

    ``camera`` (and ``T_body_cam``, default the bottom mount) override the intrinsics; by default they come from
    the driver's ``meta`` (a log), else for the AR.Drone the ardrone_autonomy bottom calibration (as
    ``fgslam record`` assumes), else there is no camera.
    ``status`` receives a one-line status every second (the default ignores it). ``replay_speed`` paces a
    recorded stream (1.0 = real time); ``None`` reads as fast as the driver gives (a recording then waits for
    the estimator: no frame is dropped). A run also ends after
    ``max_idle_s`` without any measurement (a live vehicle that went silent).
    ``camera_source`` (a :class:`~fgslam.drivers.camera.CameraSource`) replaces the driver's own video; give its
    intrinsics with ``camera``.
    """

    def __init__(self, driver: Any, config: Config | None, out: str | Path, sinks: Sequence[PoseSink] | None = None,
                 camera: CameraIntrinsics | None = None, T_body_cam: np.ndarray | None = None,
                 status: Callable[[str], None] | None = None, replay_speed: float | None = None,
                 overwrite: bool = False, max_idle_s: float | None = 10.0, camera_source: Any = None,
                 prior_map: Any = None) -> None:
        self.driver = driver
        self.config = config or Config()
        self.out = Path(out)
        if self.out.exists() and not self.out.is_dir():
            raise FgslamError(f"{self.out}: exists and is not a folder")
        if not overwrite and (self.out / "trajectory.tum").exists():
            raise FgslamError(f"{self.out}: a run already exists here (use --overwrite)")
        self.sinks: list[PoseSink] = list(sinks) if sinks is not None else [DriverPoseSink(driver)]
        self.status = status or (lambda line: None)
        self.replay_speed = replay_speed
        self.overwrite = overwrite
        self.max_idle_s = max_idle_s
        self._last_arrival = time.perf_counter()
        self.camera, self.T_body_cam = self._camera_setup(camera, T_body_cam)
        self.estimator: Estimator | None = None
        self._stop = threading.Event()
        self._stop_reason: str | None = None
        self._driver_done = threading.Event()
        self._camera_done = threading.Event()
        self._log_q: queue.Queue[Measurement | None] = queue.Queue(LOG_QUEUE_SIZE)
        self._log_frames_lock = threading.Lock()
        self._log_frames_pending = 0
        self.log_frames_dropped = 0
        self._wake = threading.Event()
        self._sensor_q: queue.Queue[tuple[Measurement, float]] = queue.Queue(SENSOR_QUEUE_SIZE)
        self._frame_q = _FrameQueue(FRAME_QUEUE_SIZE)
        self._errors: list[BaseException] = []
        self.counts: dict[str, int] = {}
        self._first_t: dict[str, int] = {}
        self._last_t: dict[str, int] = {}
        self.skipped_non_increasing = 0
        self.estimator_errors = 0
        self._consecutive_errors: dict[Sensor, int] = {}  # per stream: a stream failing on every sample
        self.outputs = 0
        self.frames_processed = 0
        self.latency_ms = LatencyHistogram()  # frame arrival -> the first pose output after it was processed
        self.nav_latency_ms = LatencyHistogram()  # navdata arrival -> its pose output
        self._first_output_wall: float | None = None
        self._last_output_wall: float | None = None
        self.camera_source = camera_source
        self.prior_map = prior_map  # a MapData to relocalise in first (fgslam run --map)
        if camera_source is not None and replay_speed is None and hasattr(driver, "meta"):
            raise FgslamError("a separate camera needs a live driver or a paced recording (--speed)")
        self.driver_frames_ignored = 0
        self.camera_source_error: str | None = None
        self._replay_t0: tuple[float, int] | None = None  # (wall, t_ns) of a paced recording's first sample
        self._last_frame: Any = None  # the last front-end result seen (frames processed)
        # faults
        self.log_error: str | None = None
        self.log_error_at_s: float | None = None
        self.log_rows_lost = 0
        self._last_frame_arrival: float | None = None
        self._last_sensor_arrival: float | None = None
        self._last_sensor_t_ns: int | None = None
        self._stall: dict[str, Any] | None = None
        self._await_reattach: dict[str, Any] | None = None
        self.video_stalls: list[dict[str, Any]] = []
        self.video_stall_count = 0
        self.sensor_gaps: list[dict[str, Any]] = []
        self.sensor_gap_count = 0
        self._sensor_gap: dict[str, Any] | None = None
        self._t_start = time.perf_counter()

    def _camera_setup(self, camera: CameraIntrinsics | None, T_body_cam: np.ndarray | None
                      ) -> tuple[CameraIntrinsics | None, np.ndarray | None]:
        from fgslam.geometry import T_BODY_CAM_BOTTOM
        from fgslam.types import ARDRONE_BOTTOM_CALIB

        meta = getattr(self.driver, "meta", None)
        if camera is not None:
            T = T_body_cam if T_body_cam is not None else T_BODY_CAM_BOTTOM
            return camera, np.asarray(T, dtype=float)
        if meta is not None and meta.camera is not None:
            return meta.camera, np.asarray(meta.T_body_cam, dtype=float)
        if getattr(self.driver, "name", "") == "ardrone":
            return ARDRONE_BOTTOM_CALIB, T_BODY_CAM_BOTTOM.copy()
        return None, None

    def stop(self, reason: str = "stopped") -> None:
        """Ask the run to end cleanly, for ``reason`` (the first one given is kept; safe from a signal handler)."""
        if self._stop_reason is None:
            self._stop_reason = reason
        self._stop.set()
        self._wake.set()

    # -- the run -----------------------------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        """Run until ``duration_s``, the end of the stream or :meth:`stop`; write the RUN folder; the metrics."""
        from fgslam import __version__
        from fgslam.frontend.camera import CameraModel
        from fgslam.io.logformat import LogMeta, LogWriter

        model = CameraModel.from_intrinsics(self.camera) if self.camera is not None else None
        self.estimator = Estimator(model, self.T_body_cam, self.config.backend, self.config.frontend,
                                   prior_map=self.prior_map)
        name = getattr(self.driver, "name", type(self.driver).__name__)
        meta = LogMeta(camera=self.camera, source=f"fgslam run {__version__} --driver {name}", streams=(),
                       extra={"driver": name})
        if self.T_body_cam is not None:
            meta.T_body_cam = self.T_body_cam
        if self.camera_source is not None:
            meta.extra["camera_source"] = str(self.camera_source.source)
        try:
            writer = LogWriter(self.out / "log", meta, overwrite=self.overwrite)
        except OSError as exc:
            raise LogWriteError(f"{self.out / 'log'}: cannot start the log: {exc}") from exc
        self.driver.open()
        if self.camera_source is not None:
            try:
                self.camera_source.open()
            except BaseException:
                self.driver.close()
                raise
        t_start = self._t_start = time.perf_counter()
        driver_thread = threading.Thread(target=self._driver_loop, args=(writer,), name="pipeline-driver",
                                         daemon=True)
        est_thread = threading.Thread(target=self._estimator_loop, name="pipeline-estimator", daemon=True)
        cam_thread = (threading.Thread(target=self._camera_loop, args=(writer,), name="pipeline-camera", daemon=True)
                      if self.camera_source is not None else None)
        log_thread = threading.Thread(target=self._log_loop, args=(writer,), name="pipeline-log", daemon=True)
        try:
            log_thread.start()
            driver_thread.start()
            est_thread.start()
            if cam_thread is not None:
                cam_thread.start()
            next_status = t_start + 1.0
            while est_thread.is_alive():
                est_thread.join(timeout=0.05)
                now = time.perf_counter()
                if duration_s is not None and now - t_start >= duration_s:
                    self.stop("duration")
                idle_s = now - max(self._last_arrival, t_start)
                if self.max_idle_s is not None and idle_s > self.max_idle_s:
                    self.stop(f"no data for {self.max_idle_s:g} s")
                self._watch_faults(now)
                if self._stop.is_set():
                    # ends a live stream that is waiting for data; the estimator drains what was queued
                    self.driver.close()
                if now >= next_status:
                    self.status(self._status_line(now - t_start))
                    next_status += 1.0
        finally:
            self.stop("stream ended")
            self.driver.close()
            driver_thread.join()
            if cam_thread is not None:
                cam_thread.join()
            self._log_q.put(None)  # after everything the driver (and camera) handed over
            if log_thread.is_alive():
                log_thread.join()
            est_thread.join()
            self._watch_faults(time.perf_counter(), final=True)
            rates = self._rates()
            meta.rates_hz = rates
            meta.extra["recorded_s"] = time.perf_counter() - t_start
            if self.log_error is not None:
                meta.extra["log_error"] = self.log_error
            try:
                writer.close()
            except (OSError, LogFormatError) as exc:
                self._log_failed(exc, "closing the log")
            for sink in self.sinks:
                sink.close()
        wall_s = time.perf_counter() - t_start
        metrics = self._finish(wall_s, self._stop_reason or "stream ended")
        if self._errors:
            first = self._errors[0]
            if isinstance(first, FgslamError):
                raise first
            raise FgslamError(f"pipeline failed: {type(first).__name__}: {first}") from first
        return metrics

    def _driver_loop(self, writer: Any) -> None:
        """Read the stream, record every measurement, hand it on (frames: drop-oldest; the rest: blocking)."""
        t0_wall: float | None = None
        t0_ns = 0
        # a recording stops where it is; a live driver, closed by run(), ends its stream after handing over
        # what it already received, which is recorded and fused (the log keeps everything the vehicle sent)
        recording = hasattr(self.driver, "meta")
        lossless = recording and self.replay_speed is None  # nothing to keep up with: every frame is fused
        try:
            for m in self.driver.stream():
                if self._stop.is_set() and recording:
                    break
                if m.sensor is Sensor.CAMERA and self.camera_source is not None:
                    self.driver_frames_ignored += 1  # the separate camera replaces the driver's video
                    continue
                if self.replay_speed is not None:
                    if t0_wall is None:
                        t0_wall, t0_ns = time.perf_counter(), m.t_ns
                        self._replay_t0 = (t0_wall, t0_ns)
                    delay = t0_wall + (m.t_ns - t0_ns) / 1e9 / self.replay_speed - time.perf_counter()
                    if delay > 0 and self._stop.wait(delay):
                        break
                arrival = self._last_arrival = time.perf_counter()
                key = m.sensor.value
                if key in self._last_t and m.t_ns <= self._last_t[key]:
                    self.skipped_non_increasing += 1
                    continue
                self._record(writer, m)
                self._first_t.setdefault(key, m.t_ns)
                self._last_t[key] = m.t_ns
                self.counts[key] = self.counts.get(key, 0) + 1
                if m.sensor is Sensor.GROUND_TRUTH:
                    continue  # recorded (a reference to score the run against), never fused
                if m.sensor is Sensor.CAMERA:
                    self._last_frame_arrival = arrival
                    if not lossless:
                        self._frame_q.put((m, arrival))
                    else:
                        self._wake.set()  # the estimator makes the room
                        while not self._frame_q.put_wait((m, arrival), 0.1):
                            if self._errors or self._stop.is_set():
                                break
                else:
                    self._last_sensor_arrival = arrival
                    self._last_sensor_t_ns = m.t_ns
                    while True:
                        try:
                            self._sensor_q.put((m, arrival), timeout=0.1)
                            break
                        except queue.Full:
                            if self._errors or (recording and self._stop.is_set()):
                                break
                self._wake.set()
        except BaseException as exc:  # handed to run(), which raises it after the clean stop
            self._errors.append(exc)
            self.stop(f"driver error: {exc}")
        finally:
            self._driver_done.set()
            self._wake.set()

    def _record(self, writer: Any, m: Measurement) -> None:
        """Hand ``m`` to the log writer thread (PNG encoding and disk writes off the driver thread).

        Sensor rows always go (the caller waits if the queue is full); a frame of a live run is not recorded when
        :data:`LOG_FRAMES_PENDING_MAX` are already waiting (counted in ``log_frames_dropped``); a recording waits.
        """
        if self.log_error is not None:
            self.log_rows_lost += 1
            return
        if m.sensor is Sensor.CAMERA:
            with self._log_frames_lock:
                if self._log_frames_pending >= LOG_FRAMES_PENDING_MAX and not hasattr(self.driver, "meta"):
                    self.log_frames_dropped += 1
                    return
                self._log_frames_pending += 1
        while True:
            try:
                self._log_q.put(m, timeout=0.1)
                return
            except queue.Full:
                if self.log_error is not None or self._errors:
                    return

    def _log_loop(self, writer: Any) -> None:
        """Write what :meth:`_record` queued; a write failure stops the recording (reported), never the run."""
        while True:
            m = self._log_q.get()
            if m is None:
                return
            if m.sensor is Sensor.CAMERA:
                with self._log_frames_lock:
                    self._log_frames_pending -= 1
            if self.log_error is not None:
                self.log_rows_lost += 1
                continue
            try:
                writer.write(m)
            except (OSError, LogFormatError) as exc:
                self.log_rows_lost += 1
                self._log_failed(exc, f"{m.sensor.value} at t_ns={m.t_ns}")
            except Exception as exc:  # noqa: BLE001 - a bad record must not stop the recording of the rest
                self.log_rows_lost += 1
                log.warning("log: %s at t_ns=%d not recorded: %s", m.sensor.value, m.t_ns, exc)

    def _log_failed(self, exc: BaseException, what: str) -> None:
        if self.log_error is not None:
            return
        err = LogWriteError(f"{self.out / 'log'}: recording stopped ({what}): {type(exc).__name__}: {exc}")
        self.log_error = str(err)
        self.log_error_at_s = time.perf_counter() - self._t_start
        log.error("%s; estimation continues", err)
        self.status(f"run: LOG WRITE FAILED - {err}; estimation continues")

    def _camera_clock_ns(self) -> int | None:
        """Now on the driver's clock: its ``host_ns``/``clock_ns``; a paced recording's replayed time."""
        if self._replay_t0 is not None and self.replay_speed is not None:
            wall0, t0_ns = self._replay_t0
            return t0_ns + int((time.perf_counter() - wall0) * self.replay_speed * 1e9)
        for name in ("host_ns", "clock_ns"):
            fn = getattr(self.driver, name, None)
            if callable(fn):
                return int(fn())
        if hasattr(self.driver, "meta"):
            return None  # a recording not yet started
        return time.monotonic_ns()

    def _camera_loop(self, writer: Any) -> None:
        """Frames of the separate camera, stamped on the driver's clock when grabbed (a file or log: played at
        its own frame times), recorded and queued like the driver's frames."""
        from fgslam.drivers.camera import CameraSource

        src: CameraSource = self.camera_source
        live = src.kind in ("device", "stream")
        if live:
            src.clock_ns = lambda: self._camera_clock_ns() or time.monotonic_ns()
        last_t: int | None = None
        t0: tuple[float, int] | None = None
        try:
            for m in src.stream():
                if self._stop.is_set() or self._driver_done.is_set():
                    break
                if live:
                    t_ns = m.t_ns
                else:
                    if t0 is None:
                        t0 = (time.perf_counter(), m.t_ns)
                    speed = self.replay_speed or 1.0
                    delay = t0[0] + (m.t_ns - t0[1]) / 1e9 / speed - time.perf_counter()
                    if delay > 0 and self._stop.wait(delay):
                        break
                    now_ns = self._camera_clock_ns()
                    while now_ns is None and not self._stop.wait(0.01):
                        now_ns = self._camera_clock_ns()
                    if now_ns is None:
                        break
                    t_ns = now_ns
                if last_t is not None and t_ns <= last_t:
                    t_ns = last_t + 1000
                last_t = t_ns
                m = m._replace(t_ns=t_ns)
                arrival = self._last_arrival = time.perf_counter()
                self._record(writer, m)
                self._first_t.setdefault("cam0", t_ns)
                self._last_t["cam0"] = t_ns
                self.counts["cam0"] = self.counts.get("cam0", 0) + 1
                self._last_frame_arrival = arrival
                self._frame_q.put((m, arrival))
                self._wake.set()
        except Exception as exc:  # noqa: BLE001 - a camera failure ends the camera, not the run
            self.camera_source_error = f"{type(exc).__name__}: {exc}"
            log.error("camera source %s failed: %s; the run continues without it", src.source, exc)
            self.status(f"run: CAMERA FAILED - {self.camera_source_error}")
        finally:
            src.close()
            self._camera_done.set()
            self._wake.set()

    def _on_frame_result(self, fr: Any) -> None:
        """Bookkeeping of one front-end result: whether tracking re-attached after a video stall."""
        rec = self._await_reattach
        if rec is None:
            return
        rec["frames_until_reattached"] = rec.get("frames_until_reattached", 0) + 1
        if fr.state.value in ("ok", "relocalised", "reinitialised"):
            rec["reattached_after_s"] = time.perf_counter() - rec["_resumed_wall"]
            rec["reattached_state"] = fr.state.value
            self._await_reattach = None

    def _watch_faults(self, now: float, final: bool = False) -> None:
        """Video stalls (no frame for VIDEO_STALL_S while sensors come) and sensor gaps (SENSORS_SILENT_S)."""
        # sensors silent: the vehicle went away (the driver is reconnecting) or the stream ended
        last_s = self._last_sensor_arrival
        if self._sensor_gap is None and last_s is not None and now - last_s > SENSORS_SILENT_S and not final:
            self._sensor_gap = {"start_s": last_s - self._t_start, "_last": last_s}
            self.sensor_gap_count += 1
            self.status(f"run: NAVDATA SILENT since {self._sensor_gap['start_s']:.1f} s (waiting for the vehicle)")
        elif self._sensor_gap is not None and last_s is not None and last_s > self._sensor_gap["_last"]:
            gap = self._sensor_gap
            gap["duration_s"] = last_s - gap.pop("_last")
            if len(self.sensor_gaps) < MAX_STALLS_LISTED:
                self.sensor_gaps.append(gap)
            self._sensor_gap = None
            self.status(f"run: navdata back after {gap['duration_s']:.1f} s")
        # video stalled while the sensors keep coming
        last_f = self._last_frame_arrival
        sensors_on = last_s is not None and now - last_s <= SENSORS_SILENT_S
        if self._stall is None and last_f is not None and now - last_f > VIDEO_STALL_S and sensors_on and not final:
            self._stall = {"start_s": last_f - self._t_start, "_last": last_f,
                           "outputs_at_start": self.outputs}
            self.video_stall_count += 1
            self.status(f"run: VIDEO STALLED since {self._stall['start_s']:.1f} s (navdata continues)")
        elif self._stall is not None and last_f is not None and last_f > self._stall["_last"]:
            st = self._stall
            st["duration_s"] = last_f - st.pop("_last")
            st["outputs_during"] = self.outputs - st.pop("outputs_at_start")
            st["_resumed_wall"] = last_f
            if len(self.video_stalls) < MAX_STALLS_LISTED:
                self.video_stalls.append(st)
            self._await_reattach = st
            self._stall = None
            self.status(f"run: video back after {st['duration_s']:.1f} s")
        if final and self._sensor_gap is not None:
            gap = self._sensor_gap
            gap["duration_s"] = now - gap.pop("_last")
            gap["ended_silent"] = True
            if len(self.sensor_gaps) < MAX_STALLS_LISTED:
                self.sensor_gaps.append(gap)
            self._sensor_gap = None
        if final and self._stall is not None:
            st = self._stall
            st["duration_s"] = now - st.pop("_last")
            st["outputs_during"] = self.outputs - st.pop("outputs_at_start")
            st["ended_stalled"] = True
            if len(self.video_stalls) < MAX_STALLS_LISTED:
                self.video_stalls.append(st)
            self._stall = None

    def _estimator_loop(self) -> None:
        """Merge the queues in time order and feed the estimator until the driver is done and both are empty."""
        est = self.estimator
        assert est is not None
        held: tuple[Measurement, float] | None = None
        waiting_latency: list[float] = []
        try:
            while True:
                self._wake.clear()
                # the frame first: every sensor sample before it in the stream is already queued
                frame = self._frame_q.peek()
                if held is None:
                    try:
                        held = self._sensor_q.get_nowait()
                    except queue.Empty:
                        held = None
                if held is not None and (frame is None or held[0].t_ns <= frame[0].t_ns):
                    (m, arrival), held = held, None
                    pose = self._process(m)
                    if pose is not None:
                        if m.sensor is Sensor.NAVDATA:
                            self.nav_latency_ms.add(1e3 * (time.perf_counter() - arrival))
                        self._output(pose, waiting_latency)
                    continue
                if frame is not None and self.camera_source is not None and not self._driver_done.is_set():
                    # a separate camera's frame is stamped when grabbed: wait (a little) for the navdata up to it
                    last_t = self._last_sensor_t_ns
                    if (last_t is None or last_t < frame[0].t_ns) and \
                            time.perf_counter() - frame[1] < CAMERA_SOURCE_HOLD_S:
                        self._wake.wait(0.005)
                        continue
                if frame is not None:
                    m, arrival = self._frame_q.pop()
                    self._process(m)
                    last = est.frame_results[-1] if est.frame_results else None
                    if last is not None and last is not self._last_frame:
                        self._last_frame = last
                        self.frames_processed += 1
                        waiting_latency.append(arrival)
                        self._on_frame_result(last)
                        if len(est.frame_results) > FRAME_RESULTS_KEPT:
                            del est.frame_results[:-FRAME_RESULTS_KEPT // 2]
                    continue
                if self._driver_done.is_set() and (self.camera_source is None or self._camera_done.is_set()):
                    if self._sensor_q.empty() and len(self._frame_q) == 0:
                        break
                    continue
                self._wake.wait(0.1)
        except BaseException as exc:
            self._errors.append(exc)
            self.stop(f"estimator error: {exc}")

    def _process(self, m: Measurement) -> PoseEstimate | None:
        """One measurement through the estimator; an error on it is logged and the measurement skipped.

        The estimator already skips bad samples itself; this is the last line, so that one unexpected failure
        (a bug, a degenerate image) costs one measurement, not the flight. ``MAX_CONSECUTIVE_ERRORS`` in a row
        on one stream (e.g. every navdata sample, while sonar and attitude still pass) stop the run with the error.
        """
        assert self.estimator is not None
        try:
            pose = self.estimator.process(m)
        except Exception as exc:  # noqa: BLE001 - logged, counted, skipped; re-raised when it persists
            self.estimator_errors += 1
            n = self._consecutive_errors[m.sensor] = self._consecutive_errors.get(m.sensor, 0) + 1
            if self.estimator_errors <= 5:
                log.warning("%s measurement at t_ns=%d skipped: %s: %s", m.sensor.value, m.t_ns,
                            type(exc).__name__, exc)
            if n >= MAX_CONSECUTIVE_ERRORS:
                raise
            return None
        self._consecutive_errors[m.sensor] = 0
        for sink in self.sinks:  # optional hook of sinks that show more than poses (fgslam.viz.rerun_view)
            hook = getattr(sink, "on_measurement", None)
            if hook is not None:
                hook(m, pose, self.estimator)
        return pose

    def _output(self, pose: PoseEstimate, waiting_latency: list[float]) -> None:
        now = time.perf_counter()
        for arrival in waiting_latency:
            self.latency_ms.add(1e3 * (now - arrival))
        waiting_latency.clear()
        self.outputs += 1
        if self._first_output_wall is None:
            self._first_output_wall = now
        self._last_output_wall = now
        for sink in self.sinks:
            sink.write(pose)

    # -- figures -----------------------------------------------------------------------------------------
    def _output_rate_hz(self) -> float | None:
        if self.outputs < 2 or self._first_output_wall is None or self._last_output_wall is None:
            return None
        span = self._last_output_wall - self._first_output_wall
        return (self.outputs - 1) / span if span > 0 else None

    def _rates(self) -> dict[str, float]:
        """Measured rate of each recorded stream (Hz, on the stream's clock)."""
        return {k: (self.counts[k] - 1) * 1e9 / (self._last_t[k] - self._first_t[k])
                for k in self.counts if self._last_t[k] > self._first_t[k]}

    def _status_line(self, elapsed_s: float) -> str:
        est = self.estimator
        state = est.frame_results[-1].state.value if est is not None and est.frame_results else "no frames"
        if est is not None and est.relocalising:
            state = f"relocalising in the map ({est.relocalise_attempts} frames tried)"
        kf = len(est.fusion.states) if est is not None else 0
        rate = self._output_rate_hz()
        c = self.counts
        line = (f"run {elapsed_s:5.0f} s | navdata {c.get('navdata', 0)} frames {c.get('cam0', 0)} "
                f"(processed {self.frames_processed}, dropped {self._frame_q.dropped}) | out "
                f"{self.outputs} ({rate or 0.0:.0f} Hz) | queues sensors {self._sensor_q.qsize()} frames "
                f"{len(self._frame_q)} | tracking {state}, keyframes {kf}")
        now = time.perf_counter()
        if self._sensor_gap is not None:
            line += f" | NAVDATA SILENT {now - self._sensor_gap['_last']:.1f} s"
        if self._stall is not None:
            line += f" | VIDEO STALLED {now - self._stall['_last']:.1f} s"
        if self.log_error is not None:
            line += f" | LOG FAILED ({self.log_rows_lost} rows lost)"
        elif self.log_frames_dropped:
            line += f" | log behind: {self.log_frames_dropped} frames not recorded"
        return line

    def _finish(self, wall_s: float, end_reason: str) -> dict[str, Any]:
        """Final bundle adjustment and every file of the RUN folder; returns the metrics."""
        from fgslam.io.mapformat import write_map
        from fgslam.io.tum import write_tum

        est = self.estimator
        assert est is not None
        est.finish()
        traj = est.fusion.trajectory()
        keyframes = est.fusion.keyframes()
        metrics: dict[str, Any] = {"driver": getattr(self.driver, "name", ""), "end_reason": end_reason,
                                   "wall_s": wall_s, **est.stats()}
        metrics.update({
            "counts": dict(self.counts), "outputs": self.outputs, "frames_received": self.counts.get("cam0", 0),
            "frames_processed": self.frames_processed, "frames_dropped": self._frame_q.dropped,
            "skipped_non_increasing": self.skipped_non_increasing,
            "estimator_errors": self.estimator_errors, "output_rate_hz": self._output_rate_hz(),
            "latency_ms_p50": _percentile(self.latency_ms, 50), "latency_ms_p95": _percentile(self.latency_ms, 95),
            "latency_ms_max": self.latency_ms.max_ms if len(self.latency_ms) else None,
            "latency_samples": len(self.latency_ms),
            "navdata_latency_ms_p50": _percentile(self.nav_latency_ms, 50),
            "navdata_latency_ms_p95": _percentile(self.nav_latency_ms, 95),
            "navdata_latency_ms_max": self.nav_latency_ms.max_ms if len(self.nav_latency_ms) else None,
            "log_ok": self.log_error is None, "log_error": self.log_error, "log_error_at_s": self.log_error_at_s,
            "log_rows_lost": self.log_rows_lost, "log_frames_dropped": self.log_frames_dropped,
            "video_stall_count": self.video_stall_count,
            "video_stalls": [{k: v for k, v in st.items() if not k.startswith("_")} for st in self.video_stalls],
            "navdata_gap_count": self.sensor_gap_count, "navdata_gaps": self.sensor_gaps,
        })
        drv_stats = getattr(self.driver, "stats", None)
        if drv_stats is not None:
            try:
                metrics["driver_stats"] = drv_stats() if callable(drv_stats) else drv_stats.to_json()
                # frames the driver itself dropped because this process read them too slowly (AR.Drone)
                metrics["frames_dropped_in_driver"] = metrics["driver_stats"].get("video_dropped_behind", 0)
            except Exception as exc:  # noqa: BLE001 - a figure, not worth failing the run's end
                metrics["driver_stats"] = {"error": str(exc)}
        if self.camera_source is not None:
            metrics.update({"camera_source": str(self.camera_source.source),
                            "driver_frames_ignored": self.driver_frames_ignored,
                            "camera_source_error": self.camera_source_error})
        self.out.mkdir(parents=True, exist_ok=True)
        if len(keyframes) > 0:
            try:
                ba_traj, ba_points, ba_stats = est.fusion.batch_optimize()
            except RuntimeError as exc:
                log.warning("final bundle adjustment failed: %s", exc)
                ba_traj, ba_points, ba_stats = keyframes, est.fusion.landmarks(), {"ba_error": str(exc)}
            metrics.update(ba_stats)
            write_tum(self.out / "keyframes_ba.tum", ba_traj)
            map_data = est.map_data(ba_traj, ba_points, source=str(self.out / "log"))
            if self.camera is not None:
                map_data.camera.update({"width": self.camera.width, "height": self.camera.height})
            write_map(self.out / "map", map_data)
            metrics["map_landmarks"] = int(len(map_data.landmark_ids))
        write_tum(self.out / "trajectory.tum", traj)
        write_tum(self.out / "keyframes.tum", keyframes)
        gt = self.driver.ground_truth()
        if gt is not None and len(gt) > 1 and len(traj) > 1:
            from fgslam.eval.metrics import trajectory_metrics

            try:
                metrics.update(trajectory_metrics(traj, gt))
            except FgslamError as exc:
                metrics["ate_error"] = str(exc)
        (self.out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=str) + "\n")
        dump_config(self.config, self.out / "config.yaml")
        return metrics


__all__ = ["FRAME_QUEUE_SIZE", "SENSOR_QUEUE_SIZE", "DriverPoseSink", "Pipeline", "PoseSink"]
