"""``fgslam run``'s pipeline session (:func:`online`), apart from the command: the fleet's drone processes
(fgslam/maps/fleet_proc.py) run it too, and importing it must not import the CLI (fgslam.commands.run imports the
fleet, which would make a cycle).

Only typer and the standard library are imported here; the pipeline loads inside the function.
"""

from __future__ import annotations

import json
import signal
import sys
from pathlib import Path
from typing import Any

import typer


def online(driver: str, options: dict[str, Any], out: Path, *, duration: float | None, config: Path | None,
           speed: float | None, method: str | None = None, camera_from: Path | None, camera_source: str | None,
           overwrite: bool, max_idle: float, quiet: bool, rerun: str | None, prior_map: Path | None,
           update_map: bool = False,
           rosbag2: Path | None, rosbag2_storage: str, takeoff: bool = False,
           extra_sinks: list[Any] | None = None, viewer: Any = None) -> dict[str, Any]:
    """What ``fgslam run`` does once its options are read: open the driver, run the pipeline, print the summary;
    returns the run's metrics.

    ``method`` (fixed-lag, isam2 or None) picks the smoother as :func:`fgslam.backend.run.online_config` does.
    ``extra_sinks`` (pose sinks beside the driver's) and ``viewer`` (instead of none) are how a fleet's drone
    process (:mod:`fgslam.maps.fleet_proc`) publishes its poses and map snapshots to the merger."""
    from fgslam.backend.run import online_config
    from fgslam.config import Config, load_config, user_section
    from fgslam.drivers import open_driver
    from fgslam.errors import FgslamError
    from fgslam.online import Pipeline

    if update_map and prior_map is None:
        raise FgslamError("--update-map grows the map given with --map: give --map too")
    cfg = load_config(config) if config is not None else Config()
    cfg = online_config(cfg, method, user_section(config, "backend") if config is not None else {})
    drv = open_driver(driver, **options)

    def status(line: str) -> None:
        if not quiet:
            sys.stderr.write(line + "\n")
            sys.stderr.flush()

    camera, T_body_cam = None, None
    if camera_from is not None:
        from fgslam.errors import FgslamError
        from fgslam.io.logformat import LogReader

        cam_meta = LogReader(camera_from, load_images=False).meta
        if cam_meta.camera is None:
            raise FgslamError(f"{camera_from}: the log has no camera")
        camera, T_body_cam = cam_meta.camera, cam_meta.T_body_cam
    source = None
    if camera_source is not None:
        from fgslam.drivers.camera import CameraSource
        from fgslam.errors import FgslamError

        if camera is None and driver != "ardrone":
            raise FgslamError("--camera needs the camera's intrinsics: --camera-from LOG")
        source = CameraSource(camera_source)
    map_data = None
    if prior_map is not None:
        from fgslam.io.mapformat import read_map

        map_data = read_map(prior_map)
    pipeline = Pipeline(drv, cfg, out, camera=camera, T_body_cam=T_body_cam, status=status, replay_speed=speed,
                        overwrite=overwrite, max_idle_s=max_idle, prior_map=map_data, camera_source=source,
                        takeoff=takeoff)
    pipeline.sinks.extend(extra_sinks or [])
    if viewer is not None:
        pipeline.viewer = viewer
    bag = None
    if rosbag2 is not None:  # one more pose sink, beside the driver's (send_pose to the autopilot)
        from fgslam.io.rosbag2_export import Rosbag2Sink
        from fgslam.online.sinks import QueuedSink

        # on a thread of its own: the sqlite3 storage is bound to the thread that opened it, and the
        # estimator thread (which writes the poses) should not wait on the disk
        bag = QueuedSink(lambda: Rosbag2Sink(rosbag2, rosbag2_storage, overwrite=overwrite,
                                             T_body_cam=pipeline.T_body_cam), name="rosbag2")
        pipeline.sinks.append(bag)

    view = None
    if rerun is not None:  # the live view replaces the null viewer once the RUN folder is accepted
        from fgslam.viz.rerun_view import open_view

        try:
            pipeline.viewer = view = open_view(rerun, out)
        except BaseException:
            if bag is not None:
                bag.abort()
            raise

    def on_signal(signum: int, frame: object) -> None:
        name = signal.Signals(signum).name
        status(f"run: {name}, stopping")
        pipeline.stop(name)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        metrics = pipeline.run(duration_s=duration)
        if update_map and map_data is not None:
            from fgslam.backend.run import grow_run_map

            grow_run_map(pipeline.run_folder, map_data, metrics)
    except BaseException:
        if bag is not None:  # the pipeline closed its sinks, unless it failed before it started: no bag then
            bag.abort()
        raise
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if bag is not None:
        b = bag.sink
        status(f"rosbag2: {b.path} ({b.storage}): " + ", ".join(f"{t} {n}" for t, n in b.counts.items()))
    if not quiet:
        keys = ("end_reason", "method", "window_s", "wall_s", "outputs", "output_rate_hz", "frames_received",
                "frames_processed", "frames_dropped", "latency_ms_p50", "latency_ms_p95", "keyframes", "landmarks",
                "ate_rmse_m", "ate_rmse_se3_m", "relocalised_at_s", "navdata_latency_ms_p50",
                "navdata_latency_ms_p95", "frames_dropped_in_driver", "video_stall_count", "navdata_gap_count",
                "log_ok", "log_error", "log_frames_dropped", "log_rows", "driver_accepted", "takeoff",
                "cpu_process_s", "cpu_utilisation",
                "cpu_per_core_utilisation", "rss_mb_peak")
        typer.echo(json.dumps({k: metrics[k] for k in keys if k in metrics}, indent=2))
    if view is not None:
        from fgslam.viz.rerun_view import serve_until_interrupted

        status(f"rerun: {view.path or view.url or 'viewer'} ({rerun}); view cost {view.stats()}")
        serve_until_interrupted(view, status)
    return metrics
