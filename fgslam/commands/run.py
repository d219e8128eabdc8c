"""CLI command ``fgslam run``: the real-time pipeline on a live (or fake, or recorded) driver.

Only typer and the standard library are imported here; the pipeline loads inside the command.
"""

from __future__ import annotations

import json
import signal
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from fgslam.cli import known_errors


def register(app: typer.Typer) -> None:
    """Add the ``run`` command to the fgslam app."""

    @app.command("run", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
    @known_errors
    def run(
        ctx: typer.Context,
        driver: Annotated[str, typer.Option("--driver", "-d", help="A registered driver: ardrone, mavlink, log.")],
        out: Annotated[Path, typer.Option("--out", "-o", help="RUN folder to write.")] = Path("runs/online"),
        duration: Annotated[float | None, typer.Option("--duration", help="Stop after this many seconds.")] = None,
        config: Annotated[Path | None, typer.Option("--config", "-c", help="YAML configuration file.")] = None,
        speed: Annotated[float | None, typer.Option("--speed", help="Pace a recorded stream (1 = real time); "
                                                    "default: as fast as it is read, every frame fused.")] = None,
        camera_from: Annotated[Path | None, typer.Option("--camera-from", help="Take the camera intrinsics and "
                                                         "T_body_cam from this log's meta.yaml.")] = None,
        camera_source: Annotated[str | None, typer.Option("--camera", help="Use this camera instead of the "
                                                          "driver's video: a V4L2 index or /dev/videoN, an "
                                                          "rtsp/http URL, a video file or a log folder; stamped "
                                                          "on the driver's clock when grabbed (intrinsics: "
                                                          "--camera-from).")] = None,
        overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing RUN folder.")] = False,
        max_idle: Annotated[float, typer.Option("--max-idle", help="Stop after this many seconds without data.")
                            ] = 10.0,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No status line, no summary.")] = False,
        rerun: Annotated[str | None, typer.Option("--rerun", help="Live rerun view: save (RUN/recording.rrd), "
                                                  "spawn (start a viewer), serve (gRPC + web viewer).")] = None,
        prior_map: Annotated[Path | None, typer.Option("--map", help="Relocalise in this saved map (a RUN/map "
                                                       "folder) first and estimate in its frame.")] = None,
    ) -> None:
        """Run the estimator online: record RUN/log, fuse, send poses back, write the RUN folder at the end.

        Any other option goes to the driver as a keyword (``--host 127.0.0.1`` -> host="127.0.0.1"); the log
        driver takes the log folder as ``--path``. Ctrl-C or SIGTERM stops cleanly (log flushed, map written).

        Examples:

          fgslam run --driver ardrone --host 192.168.1.1 --out runs/flight1

          fgslam run --driver ardrone --host 127.0.0.1 --port-base 47554 --duration 20 --out runs/fake

          fgslam run --driver ardrone --host 127.0.0.1 --port-base 47554 --camera-from runs/sim --out runs/fake

          fgslam run --driver mavlink --connection udpin:0.0.0.0:14550 --out runs/px4

          fgslam run --driver mavlink --camera /dev/video0 --camera-from runs/calib --out runs/px4-cam

          fgslam run --driver log --path runs/ty2 --speed 1 --out runs/ty2-online

          fgslam run --driver log --path runs/bf --map runs/ty2-online/map --out runs/bf-in-map
        """
        from fgslam.commands.ardrone import parse_driver_options
        from fgslam.config import Config, load_config
        from fgslam.drivers import open_driver
        from fgslam.online import Pipeline

        options: dict[str, Any] = parse_driver_options(list(ctx.args))
        cfg = load_config(config) if config is not None else Config()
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
                            overwrite=overwrite, max_idle_s=max_idle, prior_map=map_data, camera_source=source)
        view = None
        if rerun is not None:  # the live view replaces the null viewer once the RUN folder is accepted
            from fgslam.viz.rerun_view import open_view

            pipeline.viewer = view = open_view(rerun, out)

        def on_signal(signum: int, frame: object) -> None:
            name = signal.Signals(signum).name
            status(f"run: {name}, stopping")
            pipeline.stop(name)

        previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            metrics = pipeline.run(duration_s=duration)
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
        if not quiet:
            keys = ("end_reason", "wall_s", "outputs", "output_rate_hz", "frames_received", "frames_processed",
                    "frames_dropped", "latency_ms_p50", "latency_ms_p95", "keyframes", "landmarks",
                    "ate_rmse_m", "ate_rmse_se3_m", "relocalised_at_s", "navdata_latency_ms_p50",
                    "navdata_latency_ms_p95", "frames_dropped_in_driver", "video_stall_count", "navdata_gap_count",
                    "log_ok", "log_error", "log_frames_dropped")
            typer.echo(json.dumps({k: metrics[k] for k in keys if k in metrics}, indent=2))
        if view is not None:
            from fgslam.viz.rerun_view import serve_until_interrupted

            status(f"rerun: {view.path or view.url or 'viewer'} ({rerun}); view cost {view.stats()}")
            serve_until_interrupted(view, status)
