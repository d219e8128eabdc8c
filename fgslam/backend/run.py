"""The replay runner: read a log, run one method on it, write the RUN folder.

``RUN/trajectory.tum`` (the method's poses, TUM, so ``evo_ape tum gt.tum RUN/trajectory.tum`` works),
``RUN/metrics.json`` (the method's own stats plus, when the log has ground truth,
:func:`~fgslam.eval.metrics.trajectory_metrics`) and ``RUN/config.yaml`` (the resolved configuration).

Methods are plain functions ``(reader, config) -> MethodOutput`` in :data:`METHODS`; a part adds its own
method by adding an entry.

``replace-fe`` and ``ekf-fe`` are ``replace`` and ``ekf`` fed the new front-end's per-frame PnP poses instead of the
2016 odometry's (the front-end run alone over the log: :mod:`fgslam.frontend.standalone`), so that against
``isam2`` only the fusion differs. Their poses, and ``isam2``'s / ``fixed-lag``'s images, are usable from capture
time plus ``backend.replay_latency`` (:mod:`fgslam.backend.latency`; default ``none``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fgslam.backend.config import Isam2Config
from fgslam.backend.method import MethodOutput
from fgslam.config import Config
from fgslam.errors import FgslamError
from fgslam.io.logformat import LogReader
from fgslam.types import Trajectory
from fgslam.viz.viewer import NULL_VIEWER, Viewer

logger = logging.getLogger(__name__)


@dataclass
class RunResult:
    """A finished replay: where it was written, the trajectory and every figure of ``metrics.json``."""

    path: Path
    trajectory: Trajectory
    metrics: dict[str, Any]


def _run_vo(reader: LogReader, config: Config) -> MethodOutput:
    from fgslam.frontend.vo2016 import run_vo2016
    from fgslam.io.tum import trajectory_from_poses

    run = run_vo2016(reader, config.vo)
    traj = trajectory_from_poses([p.t_ns for p in run.poses], [p.T_world_body for p in run.poses], name="vo")
    stats = dict(run.stats)
    span_s = (run.frames[-1].t_ns - run.frames[0].t_ns) / 1e9 if len(run.frames) > 1 else 0.0
    stats["visual_rate_hz"] = len(run.poses) / span_s if span_s > 0 else None
    stats["method_wall_s"] = run.wall_s
    return MethodOutput(traj, stats)


def _run_isam2(reader: LogReader, config: Config, fixed_lag: bool = False, viewer: Viewer = NULL_VIEWER,
               prior_map: Any = None) -> MethodOutput:
    from fgslam.backend.estimator import run_estimator

    backend = method_backend(config.backend, "fixed-lag" if fixed_lag else "isam2")
    est, wall_s = run_estimator(reader, backend, config.frontend, viewer=viewer, prior_map=prior_map)
    stats = est.stats()
    stats["method_wall_s"] = wall_s
    traj = est.trajectory()
    if len(traj) > 1:
        stats["output_rate_hz"] = (len(traj) - 1) / ((traj.t_ns[-1] - traj.t_ns[0]) / 1e9)
        stats["wall_us_per_output"] = 1e6 * wall_s / len(traj)  # whole replay (front-end included) per output
    extra = {"keyframes": est.keyframes()}
    map_data = None
    if not fixed_lag:
        ba_traj, ba_points, ba_stats = est.batch_optimize()
        stats.update(ba_stats)
        extra["keyframes_ba"] = ba_traj
        map_data = est.map_data(ba_traj, ba_points, source=str(reader.path))  # the image size: RunFolder.write
    return MethodOutput(traj, stats, extra, map_data)


# the window of the fixed-lag method when the config leaves backend.window_s at 0: 6 s halves the update p99 at the
# same ATE on the tuning set (docs/decisions.md, "Fixed-lag window 6 s")
FIXED_LAG_DEFAULT_WINDOW_S = 6.0
# the smoothers of fgslam run (and of replay's estimator methods); fgslam run's default is the first
ONLINE_METHODS = ("fixed-lag", "isam2")


def method_backend(backend: Isam2Config, method: str) -> Isam2Config:
    """The back-end settings of ``method``: ``isam2`` is the full smoother (``window_s`` 0); ``fixed-lag`` keeps the
    config's ``window_s``, or :data:`FIXED_LAG_DEFAULT_WINDOW_S` when it is 0."""
    import dataclasses

    if method not in ONLINE_METHODS:
        raise FgslamError(f"unknown smoother {method!r} (known: {', '.join(ONLINE_METHODS)})")
    if method == "fixed-lag" and backend.window_s <= 0:
        return dataclasses.replace(backend, window_s=FIXED_LAG_DEFAULT_WINDOW_S)
    if method == "isam2" and backend.window_s > 0:
        return dataclasses.replace(backend, window_s=0.0)
    return backend


def online_config(config: Config, method: str | None, user_backend: dict[str, Any]) -> Config:
    """The configuration ``fgslam run`` uses: ``method`` when one is given; else the config's own
    ``backend.window_s`` when the user's file sets it (an explicit 0 keeps the full smoother); else fixed-lag.

    ``user_backend`` is the ``backend`` section of the user's YAML as written (what it sets explicitly)."""
    import dataclasses

    if method is None:
        if "window_s" in user_backend:
            return config
        method = ONLINE_METHODS[0]
    return dataclasses.replace(config, backend=method_backend(config.backend, method))


def _run_fixed_lag(reader: LogReader, config: Config) -> MethodOutput:
    return _run_isam2(reader, config, fixed_lag=True)


def _run_navdata(reader: LogReader, config: Config) -> MethodOutput:
    from fgslam.backend.dead_reckoning import integrate_navdata
    from fgslam.geometry import rot_from_euler
    from fgslam.io.tum import trajectory_from_poses
    from fgslam.types import Sensor

    t = reader.times(Sensor.NAVDATA)
    nav = reader.values(Sensor.NAVDATA)
    if len(t) == 0:
        raise FgslamError(f"{reader.path}: the navdata method needs a navdata stream")
    p = integrate_navdata(t, nav)
    R = rot_from_euler(nav[:, 3], nav[:, 4], nav[:, 5])
    T = np.repeat(np.eye(4)[None], len(t), axis=0)
    T[:, :3, :3] = R
    T[:, :3, 3] = p
    return MethodOutput(trajectory_from_poses(t.tolist(), list(T), name="navdata"), {"frames": 0})


def _run_replace(reader: LogReader, config: Config) -> MethodOutput:
    from fgslam.backend.replace import run_replace

    return run_replace(reader, config)


def _run_ekf(reader: LogReader, config: Config) -> MethodOutput:
    from fgslam.backend.ekf import run_ekf

    return run_ekf(reader, config)


def frontend_arrivals(fe_run: Any, latency: Any) -> list[int]:
    """When each of the standalone front-end's poses is usable (:func:`fgslam.backend.latency.arrival_times`: the
    measured model queues every frame the front-end tracked, with or without a pose)."""
    from fgslam.backend.latency import arrival_times

    arrive = dict(zip(fe_run.frame_t_ns, arrival_times(fe_run.frame_t_ns, latency, fe_run.frame_s), strict=True))
    return [arrive[int(p.t_ns)] for p in fe_run.poses]


def run_fusion_fe(reader: LogReader, config: Config, fusion: str, fe_run: Any = None) -> MethodOutput:
    """``replace-fe`` / ``ekf-fe`` (``fusion`` = ``replace`` / ``ekf``): that fusion fed the new front-end's PnP poses
    (:func:`fgslam.frontend.standalone.run_frontend_poses`, run here unless ``fe_run`` is given), each usable from
    its capture time plus ``backend.replay_latency``. Without a camera: the fusion on its other sensors alone."""
    from fgslam.backend.latency import parse_latency
    from fgslam.types import Sensor

    latency = parse_latency(config.backend.replay_latency, "backend.replay_latency")
    t0 = time.perf_counter()
    if fe_run is None and reader.meta.camera is not None and Sensor.CAMERA in reader.streams:
        from fgslam.frontend.standalone import run_frontend_poses

        fe_run = run_frontend_poses(reader, config.frontend)
    fe_s = time.perf_counter() - t0
    poses = fe_run.poses if fe_run is not None else []
    arrivals = frontend_arrivals(fe_run, latency) if fe_run is not None else []
    if fusion == "replace":
        from fgslam.backend.replace import run_replace

        out = run_replace(reader, config, poses, arrivals, name="replace-fe")
    elif fusion == "ekf":
        from fgslam.backend.ekf import run_ekf

        out = run_ekf(reader, config, poses, arrivals, name="ekf-fe")
    else:
        raise FgslamError(f"unknown fusion {fusion!r} (replace or ekf)")
    out.stats["frontend_wall_s"] = fe_s
    out.stats["visual_latency"] = latency.describe()
    if fe_run is not None:
        out.stats["frontend"] = dict(fe_run.stats)
        delays = sorted((a - int(p.t_ns)) / 1e9 for a, p in zip(arrivals, poses, strict=True))
        if delays:
            out.stats["visual_latency_s_p50"] = delays[len(delays) // 2]
            out.stats["visual_latency_s_max"] = delays[-1]
    return out


def _run_variant(reader: LogReader, config: Config, kind: str) -> MethodOutput:
    """``isam2-imu`` (fgslam/backend/imu_fusion.py) and ``isam2-smart`` (fgslam/backend/smart.py)."""
    import dataclasses

    from fgslam.backend.smart import run_estimator_with
    from fgslam.types import Sensor

    backend = dataclasses.replace(config.backend, window_s=0.0)
    if kind == "imu":
        from fgslam.backend.imu_fusion import ImuIsam2Fusion

        if Sensor.IMU not in reader.streams:
            raise FgslamError(f"{reader.path}: the isam2-imu method needs an IMU stream (imu0)")
        if Sensor.ALTITUDE not in reader.streams:
            # no sonar: nothing says the landmarks lie on a floor at z = 0 (EuRoC, MAVLink without rangefinder)
            backend = dataclasses.replace(backend, landmark_floor_sigma_m=0.0)
        factory: Any = ImuIsam2Fusion
    else:
        from fgslam.backend.smart import SmartIsam2Fusion

        factory = SmartIsam2Fusion
    est, wall_s = run_estimator_with(reader, factory, backend, config.frontend)
    stats = est.stats()
    stats["method_wall_s"] = wall_s
    return MethodOutput(est.trajectory(), stats, {"keyframes": est.keyframes()})


METHODS: dict[str, Callable[[LogReader, Config], MethodOutput]] = {
    "vo": _run_vo,
    "isam2": _run_isam2,
    "fixed-lag": _run_fixed_lag,
    "navdata": _run_navdata,
    "replace": _run_replace,
    "ekf": _run_ekf,
    "replace-fe": lambda reader, config: run_fusion_fe(reader, config, "replace"),
    "ekf-fe": lambda reader, config: run_fusion_fe(reader, config, "ekf"),
    "isam2-imu": lambda reader, config: _run_variant(reader, config, "imu"),
    "isam2-smart": lambda reader, config: _run_variant(reader, config, "smart"),
    "vi-window": lambda reader, config: _run_vi_window(reader, config),
}


def _run_vi_window(reader: LogReader, config: Config) -> MethodOutput:
    from fgslam.backend.vi_window import run_vi_window

    return run_vi_window(reader, config)


def replay(log: str | Path, method: str, out: str | Path, config: Config | None = None,
           overwrite: bool = True, viewer: Viewer = NULL_VIEWER, prior_map: str | Path | None = None,
           source: str | Path | None = None, update_map: bool = False) -> RunResult:
    """Run ``method`` on the log at ``log`` and write the RUN folder ``out``; returns what was written.

    ``viewer`` (:class:`~fgslam.viz.viewer.Viewer`, e.g. the rerun view) sees every measurement of the isam2 /
    fixed-lag methods; the caller closes it.
    ``prior_map``: a map folder (``RUN/map``) to relocalise in first (isam2 and fixed-lag only). ``source``: the
    recording the log was converted from, named in ``metrics.json`` instead of the log. ``update_map`` (with
    ``prior_map``): ``RUN/map`` is the prior map grown by this flight (:func:`~fgslam.maps.merge.grow_map`), the
    flight's own map going to ``RUN/flight-map``; a flight that did not relocalise leaves the map as it was."""
    if update_map and prior_map is None:
        raise FgslamError("--update-map grows the map given with --map: give --map too")
    if method not in METHODS:
        raise FgslamError(f"unknown method {method!r} (known: {', '.join(sorted(METHODS))})")
    map_data = None
    if prior_map is not None:
        if method not in ("isam2", "fixed-lag"):
            raise FgslamError(f"--map works with the isam2 and fixed-lag methods, not {method}")
        from fgslam.io.mapformat import read_map

        map_data = read_map(prior_map)
    from fgslam.io.run_folder import RunFolder

    config = config or Config()
    run = RunFolder(out, overwrite)
    reader = LogReader(log)
    t0 = time.perf_counter()
    if method in ("isam2", "fixed-lag"):  # the methods that a viewer follows and that take a prior map
        result = _run_isam2(reader, config, fixed_lag=method == "fixed-lag", viewer=viewer, prior_map=map_data)
    else:
        result = METHODS[method](reader, config)
    wall_s = time.perf_counter() - t0
    metrics: dict[str, Any] = {"log": str(Path(source if source is not None else log)), "method": method,
                               "wall_s": wall_s, **result.stats}
    gt = reader.ground_truth()
    if gt is not None and len(result.trajectory) > 0:
        from fgslam.eval.metrics import trajectory_metrics

        metrics.update(trajectory_metrics(result.trajectory, gt))
        if map_data is not None:  # in the map's frame: scored as it is, no anchoring, no alignment
            from fgslam.eval.metrics import ape_statistics, associate

            metrics["ate_rmse_unaligned_m"] = ape_statistics(*associate(result.trajectory, gt), "none")["rmse"]
        for name, traj in result.extra.items():
            if len(traj) > 1:
                metrics[name] = trajectory_metrics(traj, gt)
    run.write(result.trajectory, result.extra, result.map_data, metrics, config, camera=reader.meta.camera)
    if update_map and map_data is not None:
        grow_run_map(run, map_data, metrics)
    return RunResult(run.path, result.trajectory, metrics)


def grow_run_map(run: Any, prior: Any, metrics: dict[str, Any]) -> None:
    """``--update-map``: ``RUN/map`` becomes the map ``prior`` grown by the run's flight (relocalised in it), the
    flight's own map moves to ``RUN/flight-map``; ``metrics.json`` gets ``map_updated`` (false, with a warning,
    when the flight did not relocalise or made no map) and the grown map's figures."""
    from fgslam.io.mapformat import read_map, write_map
    from fgslam.maps.merge import grow_map

    flight = read_map(run.path / "map") if (run.path / "map" / "meta.yaml").is_file() else None
    if flight is None or not metrics.get("relocalised"):
        metrics["map_updated"] = False
        logger.warning("--update-map: the flight did not relocalise in the map: the map is not grown")
        run.write_metrics(metrics)
        return
    write_map(run.path / "flight-map", flight)
    grown, shared, ba = grow_map(prior, flight)
    write_map(run.path / "map", grown)
    metrics.update(map_updated=True, map_keyframes=int(len(grown.keyframe_index)),
                   map_landmarks=int(len(grown.landmark_ids)), map_shared_landmarks=shared, map_flights=grown.flights(),
                   map_reprojection_rms_px=ba["reprojection_rms_px_after"])
    run.write_metrics(metrics)


__all__ = ["FIXED_LAG_DEFAULT_WINDOW_S", "METHODS", "ONLINE_METHODS", "MethodOutput", "RunResult", "frontend_arrivals",
           "grow_run_map", "method_backend", "online_config", "replay", "run_fusion_fe"]
