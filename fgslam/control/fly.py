"""``fgslam fly``: the estimate in the loop. The online pipeline estimates, a controller thread flies the mission.

:func:`fly` opens the AR.Drone driver, runs :class:`~fgslam.online.pipeline.Pipeline` with the chosen fusion
(``isam2``, ``fixed-lag``: the smoother; ``replace``, ``ekf``, ``navdata``: :mod:`fgslam.control.fusions`) and a
:class:`ControlSink` that keeps the newest published pose, and a :class:`FlightLoop` thread that every AT period
(30 ms) hands the :class:`~fgslam.control.controller.MissionRunner` the newest pose and sends its command with the
driver's :meth:`~fgslam.drivers.ardrone.driver.ArdroneDriver.move` (the driver's AT thread sends it every 30 ms).

Take-off and landing are the driver's flight-safety commands (AT*REF re-sent until navdata confirms them;
``takeoff()`` / ``land()``); the loop lands the drone on any failure: the estimate stale (no pose for
``pose_timeout_s``; from ``hover_after_s`` on the drone hovers by itself meanwhile), not finite or far from the
setpoint, a goto's timeout, the estimator's error (the pipeline stopping), the driver's failsafe (navdata lost: the
driver lands by itself), the mission's ``--max-time``, an exception in the loop, Ctrl-C / SIGTERM. The driver's own
close lands a drone it took off as a last resort.

``RUN/`` holds the pipeline's folder (``log/``, ``trajectory.tum``: the estimate, ``metrics.json``, ...) plus
``commands.csv`` (every control tick: time, phase, step, the PCMD, the setpoint, the estimate used and the
latencies, :data:`~fgslam.control.figures.COMMAND_COLUMNS`), ``mission.json`` (the mission and the runner's
events), ``truth.tum`` (a copy of the fake's ``--truth-out`` when given) and ``control.json``
(:func:`~fgslam.control.figures.control_figures`, the run's figures).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import shutil
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from fgslam.control.controller import ControllerConfig, MissionRunner, PoseSample, PositionController, RunnerConfig
from fgslam.control.figures import COMMAND_COLUMNS, control_figures
from fgslam.control.mission import Mission
from fgslam.errors import FgslamError
from fgslam.types import PoseEstimate

log = logging.getLogger(__name__)
# the driver's merge buffer in the loop: fgslam run's 0.15 s would delay every navdata sample (and so every pose
# and command) by 150 ms; the buffer orders each stream on its own, so a short one only costs late frames
FLY_REORDER_S = 0.02
FLY_METHODS = ("isam2", "fixed-lag", "replace", "ekf", "navdata")


class ControlSink:
    """A pose sink that keeps the newest pose and when it was published (``time.perf_counter``)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.latest: tuple[PoseEstimate, float] | None = None
        self.count = 0

    def write(self, pose: PoseEstimate) -> None:
        with self._lock:
            self.latest = (pose, time.perf_counter())
            self.count += 1

    def get(self) -> tuple[PoseEstimate, float] | None:
        with self._lock:
            return self.latest

    def close(self) -> None:
        return None


def pose_sample(pose: PoseEstimate) -> PoseSample:
    T = np.asarray(pose.T_world_body, dtype=float)
    return PoseSample(pose.t_ns / 1e9, float(T[0, 3]), float(T[1, 3]), float(T[2, 3]),
                      math.atan2(float(T[1, 0]), float(T[0, 0])))


class FlightLoop:
    """The controller thread (see the module docstring)."""

    def __init__(self, driver: Any, pipeline: Any, sink: ControlSink, runner: MissionRunner,
                 period_s: float = 0.03, max_time_s: float | None = None, status: Any = None) -> None:
        self.driver = driver
        self.pipeline = pipeline
        self.sink = sink
        self.runner = runner
        self.period_s = period_s
        self.max_time_s = max_time_s
        self.status = status or (lambda line: None)
        self.rows: list[list[Any]] = []
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fly-control", daemon=True)
        self._t_start = 0.0
        self._landing_since: float | None = None

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def abort(self, reason: str) -> None:
        self.runner.abort(self._now(), reason)

    def _now(self) -> float:
        return self.driver.host_ns() / 1e9

    def _run(self) -> None:
        self._t_start = time.perf_counter()
        next_t = time.perf_counter()
        try:
            while not self._stop.is_set():
                self._tick()
                if self.runner.phase == "done":
                    break
                next_t += self.period_s
                delay = next_t - time.perf_counter()
                if delay < -self.period_s:
                    next_t = time.perf_counter()
                elif delay > 0:
                    self._stop.wait(delay)
        except BaseException as exc:  # noqa: BLE001 - land, then hand the error to fly()
            self.error = exc
            log.error("fly: control loop failed: %s: %s", type(exc).__name__, exc)
            self.runner.abort(self._now(), f"control loop error: {type(exc).__name__}: {exc}")
            self._land_now()
        finally:
            self.status(f"fly: mission {self.runner.phase}" + (f" ({self.runner.abort_reason})"
                                                                 if self.runner.abort_reason else ""))
            self.pipeline.stop("mission done" if self.runner.abort_reason is None else "mission aborted")

    def _land_now(self) -> None:
        try:
            self.driver.land(wait=False)
        except FgslamError as exc:
            log.error("fly: %s", exc)

    def _failures(self, now: float) -> None:
        r = self.runner
        if r.phase in ("land", "done"):
            return
        if self.pipeline._errors:  # the estimator or the driver thread failed
            r.abort(now, f"estimator failed: {self.pipeline._errors[0]}")
        elif self.pipeline._stop.is_set():
            r.abort(now, f"pipeline stopped ({self.pipeline._stop_reason})")
        events = getattr(getattr(self.driver, "stats", None), "failsafe_events", None)
        if events:
            r.abort(now, f"driver failsafe: {events[-1]}")
        if self.max_time_s is not None and time.perf_counter() - self._t_start > self.max_time_s:
            r.abort(now, f"mission took longer than --max-time {self.max_time_s:g} s")

    def _tick(self) -> None:
        now = self._now()
        self._failures(now)
        latest = self.sink.get()
        pose = ps = None
        age = None
        published = math.nan
        if latest is not None:
            pose, published = latest
            ps = pose_sample(pose)
            age = now - ps.t_s
        r = self.runner
        d = r.update(now, ps, age)
        if d.action == "takeoff":
            self.status("fly: taking off")
            try:
                self.driver.takeoff()
            except FgslamError as exc:
                r.abort(self._now(), f"take-off failed: {exc}")
            else:
                r.takeoff_confirmed(self._now())
                self.status(f"fly: take-off confirmed, climbing to {r.mission.takeoff_height_m:g} m")
            return
        if d.action == "land":
            self.status("fly: landing" + (f" ({r.abort_reason})" if r.abort_reason else ""))
            self._land_now()
            self._landing_since = time.perf_counter()
            return
        if d.action == "hover":
            self.driver.hover()
            return
        if r.phase == "land":
            flying = self.driver.flying()
            if not flying or (self._landing_since is not None and time.perf_counter() - self._landing_since > 15):
                r.landed(self._now())
            return
        if d.command is not None:
            self.driver.move(*d.command)
            t_cmd = time.perf_counter()
            sp = d.setpoint or (math.nan,) * 4
            assert ps is not None
            self.rows.append([now, d.phase, d.step, *d.command, *sp, ps.x_m, ps.y_m, ps.z_m, ps.yaw_rad,
                              1e3 * (t_cmd - published), 1e3 * (self._now() - ps.t_s)])


def _write_commands(path: Path, rows: list[list[Any]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COMMAND_COLUMNS)
        for r in rows:
            w.writerow([r[0] if i == 0 else v for i, v in enumerate(r)])


def commands_columns(rows: list[list[Any]]) -> dict[str, np.ndarray]:
    cols: dict[str, np.ndarray] = {}
    for i, k in enumerate(COMMAND_COLUMNS):
        vals = [r[i] for r in rows]
        cols[k] = np.asarray(vals, dtype=object if k == "phase" else float)
    return cols


def fly(options: dict[str, Any], mission: Mission, method: str, out: Path, *, config: Any = None,
        truth: Path | None = None, max_time_s: float | None = None, overwrite: bool = False,
        status: Any = None, controller: ControllerConfig | None = None, sim_camera: bool = False
        ) -> dict[str, Any]:
    """Fly ``mission`` on the AR.Drone driver (``options``) with ``method``'s estimate; write ``out``; the figures.

    ``sim_camera``: the frames are fake-drone's simulated bottom camera (its intrinsics, not the AR.Drone's
    calibration the pipeline assumes for a real drone)."""
    import dataclasses

    from fgslam.backend.run import method_backend
    from fgslam.config import Config
    from fgslam.drivers import open_driver
    from fgslam.online import Pipeline

    if method not in FLY_METHODS:
        raise FgslamError(f"unknown method {method!r} (known: {', '.join(FLY_METHODS)})")
    cfg = config or Config()
    factory = None
    if method in ("isam2", "fixed-lag"):
        cfg = dataclasses.replace(cfg, backend=method_backend(cfg.backend, method))
    else:
        from fgslam.control.fusions import baseline_factory

        factory = baseline_factory(method, cfg)
        if method == "navdata":
            options = {**options, "video": False}  # dead reckoning: no camera to decode
    ctrl_cfg = controller or ControllerConfig()
    if mission.max_speed_mps is not None:
        ctrl_cfg = dataclasses.replace(ctrl_cfg, max_speed_mps=mission.max_speed_mps)
    if mission.max_tilt_deg is not None:
        ctrl_cfg = dataclasses.replace(ctrl_cfg, max_tilt_rad=math.radians(mission.max_tilt_deg))
    say = status or (lambda line: None)
    options = {"reorder_s": FLY_REORDER_S, **options}
    drv = open_driver("ardrone", **options)
    sink = ControlSink()
    camera = T_body_cam = None
    if sim_camera:
        from fgslam.sim.simulate import camera_for

        camera, T_body_cam = camera_for("bottom", False, 30.0)
    pipeline = Pipeline(drv, cfg, out, sinks=[sink], status=say, overwrite=overwrite, max_idle_s=10.0,
                        fusion_factory=factory, method=method, camera=camera, T_body_cam=T_body_cam)
    runner = MissionRunner(mission, PositionController(ctrl_cfg), RunnerConfig())
    loop = FlightLoop(drv, pipeline, sink, runner, max_time_s=max_time_s, status=say)
    loop.start()
    import signal

    def on_signal(signum: int, frame: object) -> None:
        loop.abort(signal.Signals(signum).name)

    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        metrics = pipeline.run(duration_s=None)
    except BaseException:
        loop.abort("pipeline failed")
        loop.stop()
        loop.join(5.0)
        raise
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    loop.stop()
    loop.join(5.0)
    run = Path(out)
    _write_commands(run / "commands.csv", loop.rows)
    (run / "mission.json").write_text(json.dumps({"mission": mission.to_json(), "method": method,
                                                  "events": runner.events, "abort_reason": runner.abort_reason,
                                                  "controller": _jsonable(dataclasses.asdict(ctrl_cfg))},
                                                 indent=2))
    truth_t = truth_p = None
    if truth is not None and Path(truth).exists():
        shutil.copyfile(truth, run / "truth.tum")
        truth_t, truth_p = read_truth(run / "truth.tum")
    figures = control_figures(commands_columns(loop.rows), runner.events, mission, truth_t, truth_p)
    figures.update({"method": method, "mission": mission.name, "completed": runner.abort_reason is None,
                    "stale_hover_ticks": runner.stale_ticks,
                    "abort_reason": runner.abort_reason, "end_phase": runner.phase,
                    "estimator_outputs": metrics.get("outputs"), "frames_processed": metrics.get("frames_processed"),
                    "frames_dropped": metrics.get("frames_dropped"),
                    "cpu_per_core_utilisation": metrics.get("cpu_per_core_utilisation"),
                    "loadavg_1min": _loadavg()})
    if truth_t is not None:
        figures.update(estimate_error(run / "trajectory.tum", truth_t, truth_p))
    (run / "control.json").write_text(json.dumps(_jsonable(figures), indent=2))
    if loop.error is not None:
        raise FgslamError(f"fly: the control loop failed (the drone was landed): {loop.error}")
    return figures


def read_truth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    a = np.loadtxt(path, comments="#", ndmin=2)
    return a[:, 0], a[:, 1:4]


def estimate_error(traj_path: Path, truth_t: np.ndarray, truth_p: np.ndarray) -> dict[str, Any]:
    """The estimate's error against the truth at the estimate's stamps while the truth covers them (no alignment:
    both are in the take-off frame)."""
    from fgslam.io.tum import read_tum

    if not traj_path.exists():
        return {}
    tr = read_tum(traj_path)
    t = tr.t_ns / 1e9
    keep = (t >= truth_t[0]) & (t <= truth_t[-1])
    if keep.sum() < 2:
        return {}
    from fgslam.control.figures import truth_at

    e = tr.positions_m[keep] - truth_at(truth_t, truth_p, t[keep])
    return {"estimate_error_rms_m": float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))),
            "estimate_error_xy_rms_m": float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1)))),
            "estimate_error_max_m": float(np.max(np.linalg.norm(e, axis=1)))}


def _loadavg() -> float | None:
    try:
        import os

        return float(os.getloadavg()[0])
    except OSError:
        return None


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


__all__ = ["FLY_METHODS", "ControlSink", "FlightLoop", "fly"]
