"""The online pipeline's orchestration: a driver thread, an estimator thread, the sinks, the RUN folder at the end.

``Pipeline(driver, config, out).run(duration_s)`` reads ``driver.stream()`` in a driver thread that hands every
raw measurement to the recorder (``RUN/log/``, :mod:`fgslam.online.recorder`) and on to the estimator through
two bounded queues with an explicit policy (:mod:`fgslam.online.queues`):

- navdata, IMU, altitude and attitude go to a large queue and are never dropped (the reader blocks when it
  is full);
- camera frames go to a small queue (:data:`~fgslam.online.queues.FRAME_QUEUE_SIZE`) that drops the *oldest*
  frame when the estimator is behind; drops are counted. An unpaced recording (a log read as fast as it is read,
  no ``replay_speed``) has no real time to keep up with: there the reader waits for room instead, so every frame
  is fused and the run is the same on a fast or a loaded machine.

The estimator thread merges both in timestamp order (the sensor samples up to a frame's time first) and calls
:meth:`~fgslam.backend.estimator.Estimator.step`; the step's fused pose goes to the pose sinks (e.g.
:class:`~fgslam.online.sinks.DriverPoseSink`: ``send_pose`` to the autopilot), then the measurement and its
:class:`~fgslam.backend.step.StepResult` go to the viewer (:class:`~fgslam.viz.viewer.NullViewer` unless one is
given, e.g. the rerun view); the status line reads ``step.status``. The run ends at ``duration_s``, when the
driver's stream ends, or on :meth:`Pipeline.stop` (the CLI calls it on Ctrl-C / SIGTERM). The end is always the
same: flush the log, final bundle adjustment, write the RUN folder (:class:`~fgslam.io.run_folder.RunFolder`:
``trajectory.tum``, ``keyframes.tum``, ``keyframes_ba.tum``, ``map/``, ``config.yaml``, ``metrics.json``).

Faults (each reported in the status line and ``metrics.json``, none ends the run by itself;
:mod:`fgslam.online.faults`, and the recorder for the disk):

- the vehicle goes silent (killed, out of Wi-Fi range): the driver keeps re-sending its wake-up and the
  estimator carries on across the gap when data resumes; after ``max_idle_s`` without any data the run stops
  cleanly (log and map written);
- the video stalls while navdata continues: poses keep coming at the navdata rate, the status line says
  ``VIDEO STALLED`` and ``metrics["video_stalls"]`` lists each stall with when tracking re-attached;
- the log cannot be written (full disk, file-size limit) or its writer process dies: recording stops, a
  :class:`~fgslam.errors.LogWriteError` is logged and shown, estimation continues, ``metrics["log_error"]`` says
  what and when.

The sinks are closed last: after the RUN folder is written, a :class:`~fgslam.online.sinks.MapSink` (a ROS 2
bag, ``fgslam run --rosbag2``) also gets the bundle-adjusted keyframe path and the map's landmark cloud.

``camera_source`` (a :class:`~fgslam.drivers.camera.CameraSource`) replaces the driver's video with another
camera (a V4L2 device, a stream, a video file or an image log); its frames are stamped on the driver's clock when
they are grabbed (a file or log is played at its own frame times) and merged like the driver's frames.

What the run costs (``metrics.json``, :mod:`fgslam.online.usage`): the process CPU over the run (``cpu_process_s``,
children included once ended), as a fraction of the wall time (``cpu_utilisation``), each core's busy fraction
(``cpu_per_core_utilisation``, the whole machine's, Linux), the estimator and driver threads' own CPU
(``cpu_estimator_thread_s``, ``cpu_driver_thread_s``) and the resident memory (``rss_mb_end``, ``rss_mb_peak``).
The objects alive at start-up are frozen out of the garbage collector's full collections for the run
(``heap_frozen_objects``, :mod:`fgslam.heap`).
``per_minute`` holds one record per minute of the run (``minute_s``; the last one is shorter, see its
``span_s``): that minute's latency p50/p95/max, frames received/dropped/processed, outputs, CPU and the resident
memory at its end, so that a long flight shows whether latency or memory drift.

Memory: the queues are bounded, latencies go to fixed-size histograms and the estimator keeps no front-end
results (``keep_frame_results=False``: each step carries its own); what still grows with the flight is the
estimator's own (the front-end's keyframes and landmarks, the fusion's pose per navdata sample and its graph;
``benchmarks/run_memory.py`` measures it).

The GIL (``benchmarks/online.py gil``): the front-end in a thread beside a 200 Hz driver loop costs 0-13 % more per
frame and delays that loop by ~1-2 ms (p50), ~10 ms (p95); but gtsam holds the GIL through a whole graph update,
so the smoother runs in a child process by default (``backend.process``,
:class:`~fgslam.backend.smoother.process.SmootherProcess`): tracking and publishing never wait for an update.
``metrics["fused_latency_ms_*"]``: frame arrival to the first output whose anchor had fused (or, in the parent,
refined) that frame.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fgslam.backend.estimator import Estimator
from fgslam.backend.isam2 import Isam2Fusion
from fgslam.backend.step import EstimatorStatus, StepResult
from fgslam.config import Config
from fgslam.errors import FgslamError
from fgslam.heap import freeze_startup_heap, unfreeze_heap
from fgslam.io.run_folder import RunFolder
from fgslam.online.faults import FaultWatch
from fgslam.online.queues import FRAME_QUEUE_SIZE, SENSOR_QUEUE_SIZE, FrameQueue, LatencyHistogram, percentile
from fgslam.online.recorder import Recorder
from fgslam.online.sinks import DriverPoseSink, MapSink, PoseSink
from fgslam.online.usage import CpuSnapshot, peak_rss_mb, rss_mb
from fgslam.types import CameraFrame, CameraIntrinsics, Measurement, PoseEstimate, Sensor, Trajectory
from fgslam.viz.viewer import NULL_VIEWER, Viewer

log = logging.getLogger(__name__)

# this many estimator errors in a row (not one bad sample: a broken state) stop the run with the error
MAX_CONSECUTIVE_ERRORS = 200
# a frame of a separate camera source waits up to this long for the navdata up to its time
CAMERA_SOURCE_HOLD_S = 0.3
# the span of one metrics["per_minute"] record
MINUTE_S = 60.0


class Pipeline:
    """Run an :class:`~fgslam.backend.estimator.Estimator` online on a driver and write the RUN folder ``out``.

    ``camera`` (and ``T_body_cam``, default the bottom mount) override the intrinsics; by default they come from
    the driver's ``meta`` (a log), else for the AR.Drone the ardrone_autonomy bottom calibration (as
    ``fgslam record`` assumes), else there is no camera.
    ``sinks`` take every fused pose (default: :class:`~fgslam.online.sinks.DriverPoseSink`); ``viewer`` sees
    every measurement with its step result (default: none, :class:`~fgslam.viz.viewer.NullViewer`); both are
    closed at the end of the run.
    ``status`` receives a one-line status every second (the default ignores it). ``replay_speed`` paces a
    recorded stream (1.0 = real time); ``None`` reads as fast as the driver gives (a recording then waits for
    the estimator: no frame is dropped). A run also ends after
    ``max_idle_s`` without any measurement (a live vehicle that went silent).
    ``camera_source`` (a :class:`~fgslam.drivers.camera.CameraSource`) replaces the driver's own video; give its
    intrinsics with ``camera``. ``fusion_factory`` replaces the smoother (``fgslam fly``'s baselines,
    :mod:`fgslam.control.fusions`; ``method`` names it in ``metrics.json``). ``minute_s`` is the span of one
    ``metrics["per_minute"]`` record (tests shorten it).
    """

    def __init__(self, driver: Any, config: Config | None, out: str | Path, sinks: Sequence[PoseSink] | None = None,
                 camera: CameraIntrinsics | None = None, T_body_cam: np.ndarray | None = None,
                 status: Callable[[str], None] | None = None, replay_speed: float | None = None,
                 overwrite: bool = False, max_idle_s: float | None = 10.0, camera_source: Any = None,
                 prior_map: Any = None, viewer: Viewer = NULL_VIEWER, minute_s: float = MINUTE_S,
                 takeoff: bool = False, fusion_factory: Any = None, method: str | None = None) -> None:
        if takeoff and not callable(getattr(driver, "takeoff", None)):
            raise FgslamError(f"--takeoff: the {getattr(driver, 'name', type(driver).__name__)} driver cannot "
                              "command a flight (only ardrone can)")
        self.driver = driver
        # another fusion than the smoother (fgslam fly's baselines, fgslam.control.fusions), and its name
        self.fusion_factory = fusion_factory
        self.method = method
        # command the take-off once the links are up; the driver lands the drone when it is closed (end of run,
        # Ctrl-C, a failure): without it fgslam never commands flight
        self.takeoff = takeoff
        self.takeoff_error: str | None = None
        self.config = config or Config()
        self.run_folder = RunFolder(out, overwrite, hint=" (use --overwrite)")
        self.out = self.run_folder.path
        self.sinks: list[PoseSink] = list(sinks) if sinks is not None else [DriverPoseSink(driver)]
        self.viewer = viewer
        self.status = status or (lambda line: None)
        self.replay_speed = replay_speed
        self.overwrite = overwrite
        self.max_idle_s = max_idle_s
        self._last_arrival = time.perf_counter()
        self.camera, self.T_body_cam = self._camera_setup(camera, T_body_cam)
        self.estimator: Estimator | None = None
        self.recorder: Recorder | None = None  # RUN/log, opened by run()
        self.faults = FaultWatch(self.status)
        self._stop = threading.Event()
        self._stop_reason: str | None = None
        self._driver_done = threading.Event()
        self._camera_done = threading.Event()
        self._wake = threading.Event()
        self._sensor_q: queue.Queue[tuple[Measurement, float]] = queue.Queue(SENSOR_QUEUE_SIZE)
        self._frame_q = FrameQueue(FRAME_QUEUE_SIZE)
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
        # frame arrival -> the first pose output whose anchor had fused it (the smoother in its own process fuses
        # a frame after the front-end has tracked it; in one process the same as latency_ms)
        self.fused_latency_ms = LatencyHistogram()
        self._minute_fused_latency_ms = LatencyHistogram()
        self._frame_arrival: collections.deque[tuple[int, float]] = collections.deque(maxlen=4096)
        self._fused_waiting: list[float] = []
        self.nav_latency_ms = LatencyHistogram()  # navdata arrival -> its pose output
        # the current minute's frame latencies (swapped by the main thread: a sample added during the swap may be
        # counted in either minute)
        self._minute_latency_ms = LatencyHistogram()
        self.minute_s = float(minute_s)
        self.per_minute: list[dict[str, Any]] = []
        self._minute_start: tuple[CpuSnapshot, dict[str, int]] | None = None
        self._thread_cpu_s: dict[str, float] = {}  # each pipeline thread's own CPU time, when it ends
        self._cpu_run: dict[str, Any] = {}  # the run's CPU figures (CpuSnapshot.since), set when it ends
        self._heap_frozen_objects = 0  # objects frozen out of the garbage collection for the run (fgslam/heap.py)
        self._first_output_wall: float | None = None
        self._last_output_wall: float | None = None
        self._estimator_status: EstimatorStatus | None = None  # of the last step, for the status line
        self.camera_source = camera_source
        self.prior_map = prior_map  # a MapData to relocalise in first (fgslam run --map)
        if camera_source is not None and replay_speed is None and hasattr(driver, "meta"):
            raise FgslamError("a separate camera needs a live driver or a paced recording (--speed)")
        self.driver_frames_ignored = 0
        self.camera_source_error: str | None = None
        self._replay_t0: tuple[float, int] | None = None  # (wall, t_ns) of a paced recording's first sample
        self._last_sensor_t_ns: int | None = None
        # what each published pose carries: the newest state's covariance (after each graph update, only when a
        # sink sends it on) and the estimate's discontinuities so far
        self._pose_cov: np.ndarray | None = None
        self._discontinuities = 0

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
        from fgslam.io.logformat import LogMeta

        model = CameraModel.from_intrinsics(self.camera) if self.camera is not None else None
        # no frame results kept: each step carries its own (a flight's worth would grow without bound)
        # backend.process "online" (the default) or true: the smoother in its own process, so that tracking and
        # publishing never wait for a graph update (fgslam/backend/smoother/process.py); an unpaced recording has
        # no real time to keep up with: "online" fuses it here, true in lock-step (the same result either way)
        factory: Any = Isam2Fusion
        unpaced = hasattr(self.driver, "meta") and self.replay_speed is None
        process = self.config.backend.process
        if self.fusion_factory is not None:
            factory = self.fusion_factory
        elif model is not None and (process is True or (process == "online" and not unpaced)):
            import functools

            from fgslam.backend.smoother.process import SmootherProcess

            factory = functools.partial(SmootherProcess, lockstep=unpaced)
        self.estimator = Estimator(model, self.T_body_cam, self.config.backend, self.config.frontend,
                                   prior_map=self.prior_map, keep_frame_results=False, fusion_factory=factory)
        name = getattr(self.driver, "name", type(self.driver).__name__)
        meta = LogMeta(camera=self.camera, source=f"fgslam run {__version__} --driver {name}", streams=(),
                       extra={"driver": name})
        if self.T_body_cam is not None:
            meta.T_body_cam = self.T_body_cam
        if self.camera_source is not None:
            meta.extra["camera_source"] = str(self.camera_source.source)
        self.recorder = recorder = Recorder(self.run_folder.log_dir, meta, self.overwrite,
                                            live=not hasattr(self.driver, "meta"), status=self.status,
                                            aborted=lambda: bool(self._errors))
        try:
            self.driver.open()
        except BaseException:
            recorder.discard()
            raise
        if self.camera_source is not None:
            try:
                self.camera_source.open()
            except BaseException:
                self.driver.close()
                recorder.discard()
                raise
        # the start-up heap out of the full collections, which stall every thread of the run (fgslam/heap.py)
        frozen = freeze_startup_heap()
        t_start = self.faults.t_start = time.perf_counter()
        cpu_start = CpuSnapshot.now()
        self._minute_start = (cpu_start, self._minute_counts())
        driver_thread = threading.Thread(target=self._driver_loop, name="pipeline-driver", daemon=True)
        est_thread = threading.Thread(target=self._estimator_loop, name="pipeline-estimator", daemon=True)
        cam_thread = (threading.Thread(target=self._camera_loop, name="pipeline-camera", daemon=True)
                      if self.camera_source is not None else None)
        failed = True
        try:
            recorder.start(t_start)
            driver_thread.start()
            est_thread.start()
            if cam_thread is not None:
                cam_thread.start()
            if self.takeoff:
                self._take_off()
            next_status = t_start + 1.0
            next_minute = t_start + self.minute_s
            while est_thread.is_alive():
                est_thread.join(timeout=0.05)
                now = time.perf_counter()
                if duration_s is not None and now - t_start >= duration_s:
                    self.stop("duration")
                idle_s = now - max(self._last_arrival, t_start)
                if self.max_idle_s is not None and idle_s > self.max_idle_s:
                    self.stop(f"no data for {self.max_idle_s:g} s")
                self.faults.watch(now, self.outputs)
                if self._stop.is_set():
                    # ends a live stream that is waiting for data; the estimator drains what was queued
                    self.driver.close()
                if now >= next_status:
                    self.status(self._status_line(now - t_start))
                    next_status += 1.0
                if now >= next_minute:
                    self._close_minute(t_start)
                    next_minute += self.minute_s
            failed = False
        finally:
            self.stop("stream ended")
            self.driver.close()
            driver_thread.join()
            if cam_thread is not None:
                cam_thread.join()
            est_thread.join()
            self.faults.watch(time.perf_counter(), self.outputs, final=True)
            if not failed:  # the run's last record ends here; the log's writer may still be catching up
                self._close_minute(t_start, last=True)
            recorder.stop()  # after everything the driver (and camera) handed over: waits for the writer
            recorder.close(self._rates(), time.perf_counter() - t_start)
            if failed:  # no end of the run to hand over: the sinks close now
                self._close_sinks()
                if self.estimator is not None:
                    self.estimator.close()
                    close_fusion = getattr(self.estimator.fusion, "close", None)
                    if close_fusion is not None:
                        close_fusion()
            self.viewer.close()
            unfreeze_heap()
        self._heap_frozen_objects = frozen
        wall_s = time.perf_counter() - t_start
        self._cpu_run = CpuSnapshot.now().since(cpu_start)
        try:
            metrics = self._finish(wall_s, self._stop_reason or "stream ended")
        except BaseException:
            self._close_sinks()
            raise
        error = self._close_sinks()
        if error is not None and not self._errors:
            if isinstance(error, FgslamError):
                raise error
            raise FgslamError(f"closing a pose sink failed: {type(error).__name__}: {error}") from error
        if self._errors:
            first = self._errors[0]
            if isinstance(first, FgslamError):
                raise first
            raise FgslamError(f"pipeline failed: {type(first).__name__}: {first}") from first
        return metrics

    def _take_off(self) -> None:
        """``driver.takeoff()`` (confirmed by the vehicle); a failure stops the run with its error."""
        self.status("run: taking off")
        try:
            self.driver.takeoff()
        except FgslamError as exc:
            self.takeoff_error = str(exc)
            self._errors.append(exc)
            self.stop(f"take-off failed: {exc}")
            return
        self.status("run: flying (take-off confirmed)")

    def _driver_loop(self) -> None:
        """Read the stream, record every measurement, hand it on (frames: drop-oldest; the rest: blocking)."""
        recorder = self.recorder
        assert recorder is not None
        t0_wall: float | None = None
        t0_ns = 0
        # a recording stops where it is; a live driver, closed by run(), ends its stream after handing over
        # what it already received, which is recorded and fused (the log keeps everything the vehicle sent)
        recording = hasattr(self.driver, "meta")
        lossless = recording and self.replay_speed is None  # nothing to keep up with: every frame is fused
        cpu0_s = time.thread_time()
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
                recorder.record(m)
                self._first_t.setdefault(key, m.t_ns)
                self._last_t[key] = m.t_ns
                self.counts[key] = self.counts.get(key, 0) + 1
                if m.sensor is Sensor.GROUND_TRUTH:
                    continue  # recorded (a reference to score the run against), never fused
                if m.sensor is Sensor.CAMERA:
                    self.faults.frame_arrived(arrival)
                    if not lossless:
                        self._frame_q.put((m, arrival))
                    else:
                        self._wake.set()  # the estimator makes the room
                        while not self._frame_q.put_wait((m, arrival), 0.1):
                            if self._errors or self._stop.is_set():
                                break
                else:
                    self.faults.sensor_arrived(arrival)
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
            self._thread_cpu_s["driver"] = time.thread_time() - cpu0_s
            self._driver_done.set()
            self._wake.set()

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

    def _camera_loop(self) -> None:
        """Frames of the separate camera, stamped on the driver's clock when grabbed (a file or log: played at
        its own frame times), recorded and queued like the driver's frames."""
        from fgslam.drivers.camera import CameraSource

        src: CameraSource = self.camera_source
        recorder = self.recorder
        assert recorder is not None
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
                recorder.record(m)
                self._first_t.setdefault("cam0", t_ns)
                self._last_t["cam0"] = t_ns
                self.counts["cam0"] = self.counts.get("cam0", 0) + 1
                self.faults.frame_arrived(arrival)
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

    def _estimator_loop(self) -> None:
        """Merge the queues in time order and feed the estimator until the driver is done and both are empty."""
        est = self.estimator
        assert est is not None
        held: tuple[Measurement, float] | None = None
        waiting_latency: list[float] = []
        # (t_ns, arrival) of the frames stepped: with frontend.process a step's frame is an earlier image's
        frame_arrivals: collections.deque[tuple[int, float]] = collections.deque()
        cpu0_s = time.thread_time()
        try:
            while True:
                self._wake.clear()
                # the frame first: every sensor sample before it in the stream is already queued
                frame = self._frame_q.peek()
                if frame is None:
                    # not behind: the frame the front-end's child has tracked is fused now, not with the next one
                    ready = est.step_ready_frame()
                    if ready is not None:
                        self._frame_stepped(ready, frame_arrivals, waiting_latency)
                        continue
                if held is None:
                    try:
                        held = self._sensor_q.get_nowait()
                    except queue.Empty:
                        held = None
                if held is not None and (frame is None or held[0].t_ns <= frame[0].t_ns):
                    (m, arrival), held = held, None
                    step = self._step(m)
                    if step is not None:
                        if step.pose is not None:
                            if m.sensor is Sensor.NAVDATA:
                                self.nav_latency_ms.add(1e3 * (time.perf_counter() - arrival))
                            self._output(step.pose, waiting_latency)
                        self.viewer.step(m, step, est)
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
                    frame_arrivals.append((int(m.t_ns), arrival))
                    self._frame_arrival.append((int(m.t_ns), arrival))
                    step = self._step(m)
                    if step is not None:
                        self._frame_stepped(step, frame_arrivals, waiting_latency, m, arrival)
                    continue
                if self._driver_done.is_set() and (self.camera_source is None or self._camera_done.is_set()):
                    if not (self._sensor_q.empty() and len(self._frame_q) == 0):
                        continue
                    if not est.frame_in_flight:
                        break  # (the frames still in the front-end's child were stepped first, as they came)
                # the last keyframe's map work, once its pose is out (no frame waits for an output) and nothing queued
                if not waiting_latency and est.idle_work():
                    continue
                # nothing wakes the loop when the child finishes a frame: poll for it while one is in flight
                self._wake.wait(0.002 if est.frame_in_flight else 0.1)
        except BaseException as exc:
            self._errors.append(exc)
            self.stop(f"estimator error: {exc}")
        finally:
            self._thread_cpu_s["estimator"] = time.thread_time() - cpu0_s

    def _frame_stepped(self, step: StepResult, frame_arrivals: collections.deque[tuple[int, float]],
                       waiting_latency: list[float], m: Measurement | None = None,
                       arrival: float | None = None) -> None:
        """Bookkeeping of a step that fused a frame (``step.frame``: with ``frontend.process`` an earlier one)."""
        if step.frame is not None:  # the front-end tracked it (not rejected, not before navdata)
            self.frames_processed += 1
            while frame_arrivals and frame_arrivals[0][0] < step.frame.t_ns:
                frame_arrivals.popleft()
            if frame_arrivals and frame_arrivals[0][0] == step.frame.t_ns:
                arrival = frame_arrivals.popleft()[1]
            if arrival is not None:
                waiting_latency.append(arrival)
            self.faults.on_frame(step.frame)
        if m is None:
            m = Measurement(step.t_ns, Sensor.CAMERA, CameraFrame(image=step.frame_image))
        self.viewer.step(m, step, self.estimator)

    def _step(self, m: Measurement) -> StepResult | None:
        """One measurement through the estimator; an error on it is logged and the measurement skipped (None).

        The estimator already skips bad samples itself; this is the last line, so that one unexpected failure
        (a bug, a degenerate image) costs one measurement, not the flight. ``MAX_CONSECUTIVE_ERRORS`` in a row
        on one stream (e.g. every navdata sample, while sonar and attitude still pass) stop the run with the error.
        """
        assert self.estimator is not None
        try:
            step = self.estimator.step(m)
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
        self._estimator_status = step.status
        if step.updated or step.keyframe:
            self._discontinuities = self.estimator.discontinuities()
            if any(getattr(s, "wants_covariance", False) for s in self.sinks):
                self._pose_cov = self.estimator.marginal_covariance()
        return step

    def _output(self, pose: PoseEstimate, waiting_latency: list[float]) -> None:
        now = time.perf_counter()
        in_process = not hasattr(self.estimator.fusion, "fused_frames") if self.estimator is not None else True
        for arrival in waiting_latency:
            ms = 1e3 * (now - arrival)
            self.latency_ms.add(ms)
            self._minute_latency_ms.add(ms)
            if in_process:
                self.fused_latency_ms.add(ms)
                self._minute_fused_latency_ms.add(ms)
        waiting_latency.clear()
        self._collect_fused()
        for arrival in self._fused_waiting:
            ms = 1e3 * (now - arrival)
            self.fused_latency_ms.add(ms)
            self._minute_fused_latency_ms.add(ms)
        self._fused_waiting.clear()
        self.outputs += 1
        if self._first_output_wall is None:
            self._first_output_wall = now
        self._last_output_wall = now
        if pose.covariance is None and self._pose_cov is not None:
            pose = pose._replace(covariance=self._pose_cov)
        pose = pose._replace(discontinuities=self._discontinuities)
        for sink in self.sinks:
            sink.write(pose)

    def _collect_fused(self) -> None:
        """The frames the smoother's process has fused since the last output (their arrivals wait for it)."""
        fused = getattr(self.estimator.fusion, "fused_frames", None) if self.estimator is not None else None
        if not fused:
            return
        while fused:
            t_fused, _ = fused.popleft()
            while self._frame_arrival and self._frame_arrival[0][0] <= t_fused:
                self._fused_waiting.append(self._frame_arrival.popleft()[1])

    def _close_sinks(self) -> BaseException | None:
        """Close every sink, even when one fails; the first failure (logged) is returned."""
        first: BaseException | None = None
        for sink in self.sinks:
            try:
                sink.close()
            except Exception as exc:  # noqa: BLE001 - the other sinks still close; the caller decides
                log.error("closing pose sink %s failed: %s", type(sink).__name__, exc)
                first = first or exc
        return first

    def _map_to_sinks(self, traj: Trajectory, keyframes: Trajectory, with_map: bool) -> None:
        """The keyframe path and the map's landmarks (as ``RUN/map`` holds them, coloured from the recorded log's
        images when it can be read, as ``fgslam export --format rosbag2`` does) to the sinks that take them,
        stamped with the run's last time."""
        targets = [s for s in self.sinks if isinstance(s, MapSink)]
        ends = [int(t.t_ns[-1]) for t in (traj, keyframes) if len(t)]
        if not targets or not ends:
            return
        t_end = max(ends)
        points: np.ndarray | None = None
        colours: np.ndarray | None = None
        if with_map:  # RUN/map was written by this run
            from fgslam.io.export import landmark_colours, load_run_map

            m = load_run_map(self.out)
            if len(m.landmark_ids):
                points = m.landmark_xyz_m
                try:
                    rgb, source = landmark_colours(m)
                    colours = rgb if source == "image" else None
                except (FgslamError, OSError, ValueError) as exc:  # colours are a nicety, the cloud is not
                    log.warning("map colours for the pose sinks: %s", exc)
        for sink in targets:
            if len(keyframes):
                sink.write_path(t_end, keyframes)
            if points is not None:
                sink.write_cloud(t_end, points, colours)

    # -- figures -----------------------------------------------------------------------------------------
    def _minute_counts(self) -> dict[str, int]:
        return {"frames_received": self.counts.get("cam0", 0), "frames_dropped": self._frame_q.dropped,
                "frames_processed": self.frames_processed, "outputs": self.outputs}

    def _close_minute(self, t_start: float, last: bool = False) -> None:
        """Append the ``per_minute`` record of the span since the previous one (the last, shorter one unless nothing
        happened in it) and start the next."""
        assert self._minute_start is not None
        cpu0, counts0 = self._minute_start
        cpu1, counts1 = CpuSnapshot.now(), self._minute_counts()
        hist, self._minute_latency_ms = self._minute_latency_ms, LatencyHistogram()
        fused, self._minute_fused_latency_ms = self._minute_fused_latency_ms, LatencyHistogram()
        self._minute_start = (cpu1, counts1)
        span_s = cpu1.wall_s - cpu0.wall_s
        if last and counts1 == counts0 and not len(hist):
            return
        cpu = cpu1.since(cpu0)
        self.per_minute.append({
            "minute": len(self.per_minute) + 1, "t_s": cpu1.wall_s - t_start, "span_s": span_s,
            "latency_ms_p50": percentile(hist, 50), "latency_ms_p95": percentile(hist, 95),
            "latency_ms_max": hist.max_ms if len(hist) else None, "latency_samples": len(hist),
            "fused_latency_ms_p95": percentile(fused, 95),
            **{k: counts1[k] - counts0[k] for k in counts1},
            "cpu_utilisation": cpu["cpu_utilisation"], "rss_mb": rss_mb(),
        })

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
        st = self._estimator_status
        state = st.tracking if st is not None else "no frames"
        if st is not None and st.relocalising:
            state = f"relocalising in the map ({st.relocalise_attempts} frames tried)"
        kf = st.keyframes if st is not None else 0
        rate = self._output_rate_hz()
        c = self.counts
        line = (f"run {elapsed_s:5.0f} s | navdata {c.get('navdata', 0)} frames {c.get('cam0', 0)} "
                f"(processed {self.frames_processed}, dropped {self._frame_q.dropped}) | out "
                f"{self.outputs} ({rate or 0.0:.0f} Hz) | queues sensors {self._sensor_q.qsize()} frames "
                f"{len(self._frame_q)} | tracking {state}, keyframes {kf}")
        line += self.faults.status_suffix(time.perf_counter())
        if self.recorder is not None:
            line += self.recorder.status_suffix()
        return line

    def _finish(self, wall_s: float, end_reason: str) -> dict[str, Any]:
        """Final bundle adjustment and every file of the RUN folder; returns the metrics."""
        est, recorder = self.estimator, self.recorder
        assert est is not None and recorder is not None
        cpu_finish0 = CpuSnapshot.now()
        try:
            est.finish()
        finally:
            est.close()  # the front-end's child process, if any; its final map stays readable for map_data
        traj = est.trajectory()
        keyframes = est.keyframes()
        window_s = self.config.backend.window_s
        metrics: dict[str, Any] = {"driver": getattr(self.driver, "name", ""), "end_reason": end_reason,
                                   "method": self.method or ("fixed-lag" if window_s > 0 else "isam2"),
                                   "window_s": window_s,
                                   "wall_s": wall_s, **est.stats()}
        metrics.update({
            "counts": dict(self.counts), "outputs": self.outputs, "frames_received": self.counts.get("cam0", 0),
            "frames_processed": self.frames_processed, "frames_dropped": self._frame_q.dropped,
            "skipped_non_increasing": self.skipped_non_increasing,
            "estimator_errors": self.estimator_errors, "output_rate_hz": self._output_rate_hz(),
            "latency_ms_p50": percentile(self.latency_ms, 50), "latency_ms_p95": percentile(self.latency_ms, 95),
            "latency_ms_max": self.latency_ms.max_ms if len(self.latency_ms) else None,
            "latency_samples": len(self.latency_ms),
            "fused_latency_ms_p50": percentile(self.fused_latency_ms, 50),
            "fused_latency_ms_p95": percentile(self.fused_latency_ms, 95),
            "fused_latency_ms_max": self.fused_latency_ms.max_ms if len(self.fused_latency_ms) else None,
            "smoother_process": hasattr(est.fusion, "fused_frames"),
            "navdata_latency_ms_p50": percentile(self.nav_latency_ms, 50),
            "navdata_latency_ms_p95": percentile(self.nav_latency_ms, 95),
            "navdata_latency_ms_max": self.nav_latency_ms.max_ms if len(self.nav_latency_ms) else None,
            **recorder.metrics(), **self.faults.metrics(),
            **self._cpu_run, "cpu_estimator_thread_s": self._thread_cpu_s.get("estimator"),
            "cpu_driver_thread_s": self._thread_cpu_s.get("driver"), "per_minute": self.per_minute,
        })
        if self.takeoff:
            metrics["takeoff"] = {"commanded": True, "error": self.takeoff_error,
                                  "flying_at_end": bool(self.driver.flying()) if hasattr(self.driver, "flying")
                                  else None}
        drv_stats = getattr(self.driver, "stats", None)
        if drv_stats is not None:
            try:
                metrics["driver_stats"] = drv_stats() if callable(drv_stats) else drv_stats.to_json()
                # frames the driver itself dropped because this process read them too slowly (AR.Drone)
                metrics["frames_dropped_in_driver"] = metrics["driver_stats"].get("video_dropped_behind", 0)
                # what the driver handed over, per stream: the log's rows (+ frames left out) must equal it
                metrics["driver_accepted"] = dict(metrics["driver_stats"].get("accepted", {}))
            except Exception as exc:  # noqa: BLE001 - a figure, not worth failing the run's end
                metrics["driver_stats"] = {"error": str(exc)}
        if self.camera_source is not None:
            metrics.update({"camera_source": str(self.camera_source.source),
                            "driver_frames_ignored": self.driver_frames_ignored,
                            "camera_source_error": self.camera_source_error})
        extra: dict[str, Trajectory] = {}
        map_data = None
        if len(keyframes) > 0:
            try:
                ba_traj, ba_points, ba_stats = est.batch_optimize()
            except RuntimeError as exc:
                log.warning("final bundle adjustment failed: %s", exc)
                ba_traj, ba_points, ba_stats = keyframes, est.landmarks(), {"ba_error": str(exc)}
            metrics.update(ba_stats)
            extra["keyframes_ba"] = ba_traj
            map_data = est.map_data(ba_traj, ba_points, source=str(self.run_folder.log_dir))
        extra["keyframes"] = keyframes
        ref_fn = getattr(self.driver, "reference", None)
        ref = ref_fn() if callable(ref_fn) else None
        if ref is not None and len(ref) > 0:
            # the vehicle's own estimate (an autopilot's LOCAL_POSITION_NED): beside the log, never ground truth;
            # the agreement with it is reported as reference_* figures
            from fgslam.io.logformat import REFERENCE_FILE
            from fgslam.io.tum import write_tum

            write_tum(self.run_folder.log_dir / REFERENCE_FILE, ref)
            metrics["reference_poses"] = len(ref)
            if len(traj) > 1 and len(ref) > 1:
                from fgslam.eval.metrics import trajectory_metrics

                try:
                    metrics.update({f"reference_{k}": v for k, v in trajectory_metrics(traj, ref).items()
                                    if k.startswith("ate")})
                except FgslamError as exc:
                    metrics["reference_error"] = str(exc)
        gt = self.driver.ground_truth()
        if gt is not None and len(gt) > 1 and len(traj) > 1:
            from fgslam.eval.metrics import trajectory_metrics

            try:
                metrics.update(trajectory_metrics(traj, gt))
            except FgslamError as exc:
                metrics["ate_error"] = str(exc)
        metrics.update({"cpu_finish_s": CpuSnapshot.now().cpu_s - cpu_finish0.cpu_s,  # final BA, map
                        "rss_mb_end": rss_mb(), "rss_mb_peak": peak_rss_mb(),
                        "heap_frozen_objects": self._heap_frozen_objects})
        close_fusion = getattr(est.fusion, "close", None)
        if close_fusion is not None:
            close_fusion()  # the smoother's process, if any (everything was read from it)
        self.run_folder.write(traj, extra, map_data, metrics, self.config, camera=self.camera)
        self._map_to_sinks(traj, extra.get("keyframes_ba", keyframes), with_map=map_data is not None)
        return metrics


__all__ = ["DriverPoseSink", "MapSink", "Pipeline", "PoseSink"]
