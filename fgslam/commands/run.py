"""CLI command ``fgslam run``: the real-time pipeline on a live (or fake, or recorded) driver.

Only typer and the standard library are imported here; the pipeline loads inside the command.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from fgslam.cli import known_errors
from fgslam.commands import driver_options as dopt  # the driver options, shared with fgslam record
from fgslam.commands.choices import BagStorage, DriverName, OnlineMethod
from fgslam.commands.online_session import online
from fgslam.viz import RerunMode

CAMERA_PANEL = "Camera"
OUTPUT_PANEL = "Outputs and views"
FLEET_PANEL = "Several drones (--drone, repeated)"


def register(app: typer.Typer) -> None:
    """Add the ``run`` command to the fgslam app."""

    @app.command("run", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
    @known_errors
    def run(
        ctx: typer.Context,
        driver: Annotated[DriverName | None, typer.Option(
            "--driver", "-d", metavar="DRIVER", help="A live vehicle (ardrone, mavlink) or a recording read as if "
                                                     f"live ({', '.join(dopt.RECORDING_DRIVERS)}). Several drones: "
                                                     "--drone instead.", show_default=False)] = None,
        drones: Annotated[list[str] | None, typer.Option(
            "--drone", metavar="SPEC", help="Several drones at once (give it two or more times instead of --driver): "
                                            "ardrone:HOST:PORT_BASE (a live or fake AR.Drone) or a log folder. Each "
                                            "runs this pipeline in its own process (OUT/<drone>/ its RUN folder); a "
                                            "merger places each in the first drone's frame as their maps overlap "
                                            "(OUT/<drone>/shared.tum, OUT/shared_poses.jsonl, OUT/fleet.json).",
            rich_help_panel=FLEET_PANEL)] = None,
        merge_every: Annotated[float, typer.Option(
            "--merge-every", help="--drone: try to place an unplaced drone's current map every this many seconds.",
            rich_help_panel=FLEET_PANEL)] = 1.0,
        print_poses: Annotated[bool, typer.Option(
            "--print-poses", help="--drone: print every pose in the shared frame as a JSON line on stdout.",
            rich_help_panel=FLEET_PANEL)] = False,
        out: Annotated[Path, typer.Option("--out", "-o", help="RUN folder to write.")] = Path("runs/online"),
        duration: Annotated[float | None, typer.Option("--duration", help="Stop after this many seconds (default: "
                                                       "at the end of the stream, or Ctrl-C).")] = None,
        config: Annotated[Path | None, typer.Option("--config", "-c", help="YAML configuration file.")] = None,
        method: Annotated[OnlineMethod | None, typer.Option(
            "--method", "-m", help="The smoother: fixed-lag (the config's backend.window_s, 6 s when it is 0) or "
                                   "isam2 (the full smoother, cost growing with the flight). Default: fixed-lag, "
                                   "unless the --config file sets backend.window_s (0 = isam2).",
            show_default=False)] = None,
        overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing RUN folder (and "
                                                "--rosbag2 bag).")] = False,
        max_idle: Annotated[float, typer.Option("--max-idle", help="Stop after this many seconds without data.")
                            ] = 10.0,
        prior_map: Annotated[Path | None, typer.Option("--map", help="Relocalise in this saved map (a RUN/map "
                                                       "folder) first and estimate in its frame.")] = None,
        update_map: Annotated[bool, typer.Option(
            "--update-map", help="With --map: RUN/map is that map grown by this flight, the flight's own map "
                                 "RUN/flight-map.")] = False,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No status line, no summary (errors only).")
                         ] = False,
        # accepted as on every command: the summary is JSON anyway
        as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON on stdout (the default; the "
                                              "status line goes to stderr).", show_default=False)] = True,
        # the drivers' options, one help panel each
        host: dopt.Host = dopt.ARDRONE_DEFAULTS["host"],
        port_base: dopt.PortBase = None,
        navdata_port: dopt.NavdataPort = dopt.ARDRONE_DEFAULTS["navdata_port"],
        video_port: dopt.VideoPort = dopt.ARDRONE_DEFAULTS["video_port"],
        at_port: dopt.AtPort = dopt.ARDRONE_DEFAULTS["at_port"],
        video: dopt.Video = dopt.ARDRONE_DEFAULTS["video"],
        video_color: dopt.VideoColor = dopt.ARDRONE_DEFAULTS["video_color"],
        navdata_demo: dopt.NavdataDemo = dopt.ARDRONE_DEFAULTS["navdata_demo"],
        video_channel: dopt.Channel = None,
        connect_timeout_s: dopt.ConnectTimeout = dopt.ARDRONE_DEFAULTS["connect_timeout_s"],
        navdata_timeout_s: dopt.NavdataTimeout = dopt.ARDRONE_DEFAULTS["navdata_timeout_s"],
        connection: dopt.Connection = dopt.MAVLINK_DEFAULTS["connection"],
        baud: dopt.Baud = dopt.MAVLINK_DEFAULTS["baud"],
        source_system: dopt.SourceSystem = dopt.MAVLINK_DEFAULTS["source_system"],
        source_component: dopt.SourceComponent = dopt.MAVLINK_DEFAULTS["source_component"],
        pose_message: dopt.PoseMsg = dopt.MAVLINK_DEFAULTS["pose_message"],
        frame: dopt.Frame = dopt.MAVLINK_DEFAULTS["frame"],
        heartbeat_timeout_s: dopt.HeartbeatTimeout = dopt.MAVLINK_DEFAULTS["heartbeat_timeout_s"],
        idle_timeout_s: dopt.IdleTimeout = dopt.MAVLINK_DEFAULTS["idle_timeout_s"],
        path: dopt.RecordingPath = None,
        lenient: dopt.Lenient = False,
        speed: Annotated[float | None, typer.Option(
            "--speed", help="Pace the recording (1 = real time, 2 = twice as fast); default: as fast as it is "
                            "read, every frame fused.", rich_help_panel=dopt.RECORDING_PANEL)] = None,
        camera_source: Annotated[str | None, typer.Option(
            "--camera", help="Use this camera instead of the driver's video: a V4L2 index or /dev/videoN, an "
                             "rtsp/http URL, a video file or a log folder; stamped on the driver's clock when "
                             "grabbed (intrinsics: --camera-from).", rich_help_panel=CAMERA_PANEL)] = None,
        camera_from: Annotated[Path | None, typer.Option(
            "--camera-from", help="Take the camera intrinsics and T_body_cam from this log's meta.yaml.",
            rich_help_panel=CAMERA_PANEL)] = None,
        rosbag2: Annotated[Path | None, typer.Option(
            "--rosbag2", help="Also record the fused pose live into this ROS 2 bag (/fgslam/odometry, /tf), and "
                              "at the end the keyframe path and the map cloud (as fgslam export --format rosbag2).",
            rich_help_panel=OUTPUT_PANEL)] = None,
        rosbag2_storage: Annotated[BagStorage, typer.Option(
            "--rosbag2-storage", help="Storage of the --rosbag2 bag.", rich_help_panel=OUTPUT_PANEL)
                                   ] = BagStorage.sqlite3,
        rerun: Annotated[RerunMode | None, typer.Option(
            "--rerun", help="Live rerun view: save (RUN/recording.rrd), spawn (start a viewer), serve (gRPC + web "
                            "viewer).", rich_help_panel=OUTPUT_PANEL)] = None,
        takeoff: Annotated[bool, typer.Option(
            "--takeoff", help="Take off once the links are up (confirmed by navdata) and land at the end of the run "
                              "(duration, Ctrl-C, SIGTERM, a crash; --failsafe hover to hover instead). Without it "
                              "fgslam never commands flight (ardrone).", rich_help_panel=dopt.ARDRONE_PANEL)
                     ] = False,
    ) -> None:
        """Run the estimator online: record RUN/log, fuse, send poses back, write the RUN folder at the end.

        The driver's options are below, one panel per driver; any other --name value goes to the driver as a
        keyword (--reorder-s 0.2 -> reorder_s=0.2). Ctrl-C or SIGTERM stops cleanly (log flushed, map written).
        The smoother is fixed-lag (a 6 s window: its cost per frame stays bounded over a flight) unless --method
        isam2 or the config's backend.window_s says otherwise; the final bundle adjustment refines the window,
        the states that left it keep their fixed-lag estimate.

        Examples:

          fgslam run --driver ardrone --host 192.168.1.1 --out runs/flight1

          fgslam run --driver ardrone --host 127.0.0.1 --port-base 47554 --duration 20 --out runs/fake

          fgslam run --driver ardrone --host 127.0.0.1 --port-base 47554 --takeoff --duration 20 --out runs/flown

          fgslam run --driver ardrone --host 127.0.0.1 --port-base 47554 --camera-from runs/sim --out runs/fake

          fgslam run --driver mavlink --connection udpin:0.0.0.0:14550 --out runs/px4 --rosbag2 runs/px4-bag

          fgslam run --driver mavlink --camera /dev/video0 --camera-from runs/calib --out runs/px4-cam

          fgslam run --driver log --path runs/ty2 --speed 1 --out runs/ty2-online

          fgslam run --driver log --path runs/ty2 --speed 1 --method isam2 --out runs/ty2-online-full

          fgslam run --driver log --path runs/bf --map runs/ty2-online/map --out runs/bf-in-map

          fgslam run --drone ardrone:127.0.0.1:47554 --drone ardrone:127.0.0.1:47564 --camera-from runs/f1
          --duration 20 --out runs/two
        """
        if drones:
            from fgslam.commands.fleet import parse_source
            from fgslam.errors import FgslamError
            from fgslam.maps.fleet_proc import RunSettings
            from fgslam.maps.fleet_run import fleet_processes_command

            if driver is not None:
                raise FgslamError("--drone runs several drones: give no --driver with it")
            if len(drones) < 2:
                raise FgslamError("--drone: give two or more (one drone: --driver)")
            if prior_map is not None or camera_source is not None or rosbag2 is not None or rerun is not None \
                    or takeoff:
                raise FgslamError("--drone: --map, --camera, --rosbag2, --rerun and --takeoff are for one drone")
            settings = RunSettings(duration_s=duration, config=config, method=method.value if method else None,
                                   speed=speed, camera_from=camera_from, overwrite=overwrite, max_idle_s=max_idle,
                                   snapshot_every_s=merge_every)
            say = None if quiet else (lambda line: typer.echo(line, err=True))
            sources = [parse_source(s) for s in drones]
            # the AR.Drone driver options given (e.g. --navdata-demo) go to every ardrone drone; its spec's host
            # and port base win
            shared = dopt.driver_kwargs(ctx, "ardrone", list(ctx.args)) if any(
                k == "ardrone" for k, _ in sources) else {}
            for key in ("host", "port_base", "navdata_port", "video_port", "at_port"):
                shared.pop(key, None)
            sources = [(k, {**shared, **o} if k == "ardrone" else o) for k, o in sources]
            report = fleet_processes_command(sources, drones, out, settings=settings,
                                             merge_every_s=merge_every, print_poses=print_poses, say=say)
            if not quiet and not print_poses:
                typer.echo(json.dumps({n: {k: d[k] for k in ("poses", "shared_poses", "output_rate_hz",
                                                             "frames_received", "frames_dropped", "frames_processed",
                                                             "latency_ms_p50", "latency_ms_p95", "merged_at_s",
                                                             "shared_rmse_m", "error") if k in d}
                                       for n, d in report["drones"].items()}, indent=2))
            if report["errors"]:
                raise FgslamError("; ".join(e["error"] for e in report["errors"]))
            return
        if driver is None:
            from fgslam.errors import FgslamError

            raise FgslamError("give --driver (one drone) or --drone two or more times")
        options = dopt.driver_kwargs(ctx, driver.value, list(ctx.args))
        online(driver.value, options, out, duration=duration, config=config,
               method=method.value if method is not None else None, speed=speed, camera_from=camera_from,
               camera_source=camera_source, overwrite=overwrite, max_idle=max_idle, quiet=quiet,
               rerun=rerun.value if rerun is not None else None, prior_map=prior_map, update_map=update_map,
               rosbag2=rosbag2,
               rosbag2_storage=rosbag2_storage.value, takeoff=takeoff)
