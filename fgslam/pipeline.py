"""The real-time pipeline: a driver thread, an estimator thread, sinks, and the RUN folder at the end.

``Pipeline(driver, config, out).run(duration_s)`` reads ``driver.stream()`` in a driver thread that records
every raw measurement to ``RUN/log/`` and hands it on through two bounded queues with an explicit policy:

- navdata, IMU, altitude and attitude go to a large queue and are never dropped (the reader blocks when it
  is full);
- camera frames go to a small queue (:data:`FRAME_QUEUE_SIZE`) that drops the *oldest* frame when the
  estimator is behind; drops are counted.

The estimator thread merges both in timestamp order (the sensor samples up to a frame's time first) and calls
:meth:`~fgslam.backend.estimator.Estimator.process`; every fused pose goes to the sinks. The run ends at
``duration_s``, when the driver's stream ends, or on :meth:`Pipeline.stop` (the CLI calls it on Ctrl-C /
SIGTERM). The end is always the same: flush the log, final bundle adjustment, write ``trajectory.tum``,
``keyframes.tum``, ``map/``, ``config.yaml`` and ``metrics.json``.
"""

from __future__ import annotations

import collections
import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from fgslam.backend.estimator import Estimator
from fgslam.config import Config, dump_config
from fgslam.errors import FgslamError
from fgslam.types import CameraIntrinsics, Measurement, PoseEstimate, Sensor

log = logging.getLogger(__name__)

# frames waiting for the estimator; the oldest is dropped when a new one arrives and the queue is full
FRAME_QUEUE_SIZE = 2
# navdata / IMU / altitude / attitude waiting for the estimator; the driver thread blocks when it is full
SENSOR_QUEUE_SIZE = 100_000
# this many estimator errors in a row (not one bad sample: a broken state) stop the run with the error
MAX_CONSECUTIVE_ERRORS = 200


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
        self.dropped = 0

    def put(self, item: tuple[Measurement, float]) -> None:
        with self._lock:
            if len(self._items) >= self._size:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)

    def peek(self) -> tuple[Measurement, float] | None:
        with self._lock:
            return self._items[0] if self._items else None

    def pop(self) -> tuple[Measurement, float]:
        with self._lock:
            return self._items.popleft()

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)


def _percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


class Pipeline:
    """Run an :class:`~fgslam.backend.estimator.Estimator` online on a driver and write the RUN folder ``out``.

    ``camera`` (and ``T_body_cam``, default the bottom mount) override the intrinsics; by default they come from
    the driver's ``meta`` (a log), else for the AR.Drone the ardrone_autonomy bottom calibration (as
    ``fgslam record`` assumes), else there is no camera.
    ``status`` receives a one-line status every second (the default ignores it). ``replay_speed`` paces a
    recorded stream (1.0 = real time); ``None`` reads as fast as the driver gives. A run also ends after
    ``max_idle_s`` without any measurement (a live vehicle that went silent).
    """

    def __init__(self, driver: Any, config: Config | None, out: str | Path, sinks: Sequence[PoseSink] | None = None,
                 camera: CameraIntrinsics | None = None, T_body_cam: np.ndarray | None = None,
                 status: Callable[[str], None] | None = None, replay_speed: float | None = None,
                 overwrite: bool = False, max_idle_s: float | None = 10.0) -> None:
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
        self._wake = threading.Event()
        self._sensor_q: queue.Queue[Measurement] = queue.Queue(SENSOR_QUEUE_SIZE)
        self._frame_q = _FrameQueue(FRAME_QUEUE_SIZE)
        self._errors: list[BaseException] = []
        self.counts: dict[str, int] = {}
        self._first_t: dict[str, int] = {}
        self._last_t: dict[str, int] = {}
        self.skipped_non_increasing = 0
        self.estimator_errors = 0
        self._consecutive_errors = 0
        self.outputs = 0
        self.frames_processed = 0
        self.latency_ms: list[float] = []
        self._first_output_wall: float | None = None
        self._last_output_wall: float | None = None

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
        self.estimator = Estimator(model, self.T_body_cam, self.config.backend, self.config.frontend)
        name = getattr(self.driver, "name", type(self.driver).__name__)
        meta = LogMeta(camera=self.camera, source=f"fgslam run {__version__} --driver {name}", streams=(),
                       extra={"driver": name})
        if self.T_body_cam is not None:
            meta.T_body_cam = self.T_body_cam
        self.driver.open()
        writer = LogWriter(self.out / "log", meta, overwrite=self.overwrite)
        t_start = time.perf_counter()
        driver_thread = threading.Thread(target=self._driver_loop, args=(writer,), name="pipeline-driver",
                                         daemon=True)
        est_thread = threading.Thread(target=self._estimator_loop, name="pipeline-estimator", daemon=True)
        try:
            driver_thread.start()
            est_thread.start()
            next_status = t_start + 1.0
            while est_thread.is_alive():
                est_thread.join(timeout=0.05)
                now = time.perf_counter()
                if duration_s is not None and now - t_start >= duration_s:
                    self.stop("duration")
                idle_s = now - max(self._last_arrival, t_start)
                if self.max_idle_s is not None and idle_s > self.max_idle_s:
                    self.stop(f"no data for {self.max_idle_s:g} s")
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
            est_thread.join()
            rates = self._rates()
            meta.rates_hz = rates
            meta.extra["recorded_s"] = time.perf_counter() - t_start
            writer.close()
            for sink in self.sinks:
                sink.close()
        wall_s = time.perf_counter() - t_start
        metrics = self._finish(wall_s, self._stop_reason or "stream ended")
        if self._errors:
            exc = self._errors[0]
            if isinstance(exc, FgslamError):
                raise exc
            raise FgslamError(f"pipeline failed: {type(exc).__name__}: {exc}") from exc
        return metrics

    def _driver_loop(self, writer: Any) -> None:
        """Read the stream, record every measurement, hand it on (frames: drop-oldest; the rest: blocking)."""
        t0_wall: float | None = None
        t0_ns = 0
        try:
            for m in self.driver.stream():
                if self._stop.is_set():
                    break
                if m.sensor is Sensor.GROUND_TRUTH:
                    continue
                if self.replay_speed is not None:
                    if t0_wall is None:
                        t0_wall, t0_ns = time.perf_counter(), m.t_ns
                    delay = t0_wall + (m.t_ns - t0_ns) / 1e9 / self.replay_speed - time.perf_counter()
                    if delay > 0 and self._stop.wait(delay):
                        break
                arrival = self._last_arrival = time.perf_counter()
                key = m.sensor.value
                if key in self._last_t and m.t_ns <= self._last_t[key]:
                    self.skipped_non_increasing += 1
                    continue
                writer.write(m)
                self._first_t.setdefault(key, m.t_ns)
                self._last_t[key] = m.t_ns
                self.counts[key] = self.counts.get(key, 0) + 1
                if m.sensor is Sensor.CAMERA:
                    self._frame_q.put((m, arrival))
                else:
                    while not self._stop.is_set():
                        try:
                            self._sensor_q.put(m, timeout=0.1)
                            break
                        except queue.Full:
                            continue
                self._wake.set()
        except BaseException as exc:  # handed to run(), which raises it after the clean stop
            self._errors.append(exc)
            self.stop(f"driver error: {exc}")
        finally:
            self._driver_done.set()
            self._wake.set()

    def _estimator_loop(self) -> None:
        """Merge the queues in time order and feed the estimator until the driver is done and both are empty."""
        est = self.estimator
        assert est is not None
        held: Measurement | None = None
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
                if held is not None and (frame is None or held.t_ns <= frame[0].t_ns):
                    m, held = held, None
                    pose = self._process(m)
                    if pose is not None:
                        self._output(pose, waiting_latency)
                    continue
                if frame is not None:
                    m, arrival = self._frame_q.pop()
                    n_before = len(est.frame_results)
                    self._process(m)
                    if len(est.frame_results) > n_before:
                        self.frames_processed += 1
                        waiting_latency.append(arrival)
                    continue
                if self._driver_done.is_set():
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
        stop the run with the error.
        """
        assert self.estimator is not None
        try:
            pose = self.estimator.process(m)
        except Exception as exc:  # noqa: BLE001 - logged, counted, skipped; re-raised when it persists
            self.estimator_errors += 1
            self._consecutive_errors += 1
            if self.estimator_errors <= 5:
                log.warning("%s measurement at t_ns=%d skipped: %s: %s", m.sensor.value, m.t_ns,
                            type(exc).__name__, exc)
            if self._consecutive_errors >= MAX_CONSECUTIVE_ERRORS:
                raise
            return None
        self._consecutive_errors = 0
        for sink in self.sinks:  # optional hook of sinks that show more than poses (fgslam.viz.rerun_view)
            hook = getattr(sink, "on_measurement", None)
            if hook is not None:
                hook(m, pose, self.estimator)
        return pose

    def _output(self, pose: PoseEstimate, waiting_latency: list[float]) -> None:
        now = time.perf_counter()
        for arrival in waiting_latency:
            self.latency_ms.append(1e3 * (now - arrival))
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
        kf = len(est.fusion.states) if est is not None else 0
        rate = self._output_rate_hz()
        c = self.counts
        return (f"run {elapsed_s:5.0f} s | navdata {c.get('navdata', 0)} frames {c.get('cam0', 0)} "
                f"(processed {self.frames_processed}, dropped {self._frame_q.dropped}) | out "
                f"{self.outputs} ({rate or 0.0:.0f} Hz) | queues sensors {self._sensor_q.qsize()} frames "
                f"{len(self._frame_q)} | tracking {state}, keyframes {kf}")

    def _finish(self, wall_s: float, end_reason: str) -> dict[str, Any]:
        """Final bundle adjustment and every file of the RUN folder; returns the metrics."""
        from fgslam.io.mapformat import write_map
        from fgslam.io.tum import write_tum

        est = self.estimator
        assert est is not None
        est.fusion.finish()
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
            "latency_samples": len(self.latency_ms),
        })
        self.out.mkdir(parents=True, exist_ok=True)
        if len(keyframes) > 0:
            try:
                ba_traj, ba_points, ba_stats = est.fusion.batch_optimize()
            except RuntimeError as exc:
                log.warning("final bundle adjustment failed: %s", exc)
                ba_traj, ba_points, ba_stats = keyframes, est.fusion.landmarks(), {"ba_error": str(exc)}
            metrics.update(ba_stats)
            write_tum(self.out / "keyframes_ba.tum", ba_traj)
            map_data = est.fusion.map_data(ba_traj, ba_points, source=str(self.out / "log"))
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
