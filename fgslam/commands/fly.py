"""CLI command ``fgslam fly``: a mission flown on fgslam's estimate (position control, fgslam/control/).

Only typer and the standard library are imported here; the controller and the pipeline load inside the command.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from fgslam.cli import known_errors
from fgslam.commands import driver_options as dopt
from fgslam.commands.choices import FlyMethod


def register(app: typer.Typer) -> None:
    """Add the ``fly`` command to the fgslam app."""

    @app.command("fly")
    @known_errors
    def fly_cmd(
        mission: Annotated[Path, typer.Option("--mission", help="Mission YAML: takeoff_height_m, steps (hold / "
                                                                "goto), land (see docs/control.md).")],
        # fixed-lag, as fgslam run: its cost per frame stays bounded, the full smoother's grows with the flight
        method: Annotated[FlyMethod, typer.Option("--method", "-m", help="The estimate the controller flies on.")
                          ] = FlyMethod.fixed_lag,
        out: Annotated[Path, typer.Option("--out", "-o", help="RUN folder to write.")] = Path("runs/fly"),
        driver: Annotated[str, typer.Option("--driver", "-d", help="The vehicle: ardrone (a real AR.Drone 2.0 or "
                                                                   "fgslam fake-drone --dynamics).")] = "ardrone",
        host: dopt.Host = dopt.ARDRONE_DEFAULTS["host"],
        port_base: dopt.PortBase = None,
        truth: Annotated[Path | None, typer.Option("--truth", help="The fake's --truth-out file: copied to "
                                                   "RUN/truth.tum and scored in RUN/control.json.")] = None,
        max_time: Annotated[float | None, typer.Option("--max-time", help="Land after this many seconds whatever "
                                                       "the mission says.")] = None,
        sim_camera: Annotated[bool, typer.Option("--sim-camera", help="The video is fgslam fake-drone's simulated "
                                                 "bottom camera: use its intrinsics (default: the AR.Drone's "
                                                 "ardrone_autonomy calibration).")] = False,
        config: Annotated[Path | None, typer.Option("--config", "-c", help="YAML configuration file.")] = None,
        overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing RUN folder.")] = False,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No status lines, no summary (errors only).")
                         ] = False,
    ) -> None:
        """Take off, fly a mission of hold points and waypoints on the chosen estimate, land; write RUN/.

        A cascaded PID on x, y, z, yaw (setpoints in the estimate's frame, origin at take-off) sends AT*PCMD at
        the AT cadence; tilt and speed are limited; any failure (the estimate stale or diverged, a goto's timeout,
        navdata lost, an error, Ctrl-C) lands the drone. RUN/ holds the log, trajectory.tum (the estimate),
        commands.csv, mission.json, truth.tum (--truth) and control.json (hold RMS, overshoot, settling, path
        error, command jerk, latencies); fgslam compare RUN --run RUN2 ... tabulates them.

        Examples:

          fgslam fake-drone --dynamics --truth-out /tmp/truth.tum --port-base 47554 &

          fgslam fly --host 127.0.0.1 --port-base 47554 --mission mission.yaml --method isam2 \\
              --sim-camera --truth /tmp/truth.tum --out runs/fly-isam2
        """
        from fgslam.config import Config, load_config
        from fgslam.control.fly import fly
        from fgslam.control.mission import load_mission
        from fgslam.errors import FgslamError

        if driver != "ardrone":
            raise FgslamError(f"fly: only the ardrone driver takes flight commands, got --driver {driver}")
        m = load_mission(mission)
        cfg = load_config(config) if config is not None else Config()
        options: dict[str, object] = {"host": host}
        if port_base is not None:
            options["port_base"] = port_base

        def status(line: str) -> None:
            if not quiet:
                sys.stderr.write(line + "\n")
                sys.stderr.flush()

        figures = fly(options, m, method.value, out, config=cfg, truth=truth, max_time_s=max_time,
                      overwrite=overwrite, status=status, sim_camera=sim_camera)
        if not quiet:
            keys = ("method", "completed", "abort_reason", "hold_rms_m", "path_error_rms_m", "overshoot_max_m",
                    "settling_time_s_max", "goto_time_s_total", "command_jerk_mps3_rms", "publish_to_command_ms_p95",
                    "measurement_to_command_ms_p95", "command_period_ms_p50", "command_period_ms_p95",
                    "estimate_error_rms_m", "loadavg_1min")
            typer.echo(json.dumps({k: figures.get(k) for k in keys}, indent=2))
