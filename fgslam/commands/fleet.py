"""CLI command of several drones at once (registered by fgslam.cli): ``fgslam fleet``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from fgslam.commands.common import JSON_HELP, QUIET_HELP, echo_json


def parse_source(text: str) -> tuple[str, dict[str, Any]]:
    """``ardrone:HOST:PORT_BASE`` (a live or fake AR.Drone) or a log folder: (driver name, its options)."""
    from fgslam.errors import FgslamError

    if text.startswith("ardrone:"):
        parts = text.split(":")
        if len(parts) != 3 or not parts[2].isdigit():
            raise FgslamError(f"a drone source must be ardrone:HOST:PORT_BASE or a log folder, got {text!r}")
        return "ardrone", {"host": parts[1], "port_base": int(parts[2])}
    p = Path(text)
    if not (p / "meta.yaml").is_file():
        raise FgslamError(f"{p}: not an fgslam log folder (nor ardrone:HOST:PORT_BASE)")
    return "log", {"path": str(p)}


def register(app: typer.Typer) -> None:
    """Add ``fleet`` to the fgslam app."""
    from fgslam.cli import known_errors

    @app.command()
    @known_errors
    def fleet(
        sources: Annotated[list[str], typer.Argument(help="Two or more drones: log folders, or ardrone:HOST:PORT_BASE "
                                                          "(a live or fake AR.Drone).")],
        out: Annotated[Path, typer.Option("--out", "-o", help="Folder of the run: one sub-folder per drone.")],
        camera_from: Annotated[Path | None, typer.Option(
            "--camera-from", help="ardrone sources: the camera intrinsics of this log (default: the AR.Drone "
                                  "bottom camera's).")] = None,
        merge_every_s: Annotated[float, typer.Option("--merge-every", help="Try to merge an unmerged drone's map "
                                                                           "every this many seconds.")] = 1.0,
        duration: Annotated[float | None, typer.Option("--duration", help="ardrone sources: stop after this many "
                                                                          "seconds of stream.")] = None,
        as_json: Annotated[bool, typer.Option("--json", help=JSON_HELP)] = False,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help=QUIET_HELP)] = False,
    ) -> None:
        """Several drones at once: one estimator each, their maps merged into a shared frame as they overlap.

        Each drone's stream (a log, or a live/fake AR.Drone) runs through its own estimator; all streams are stepped
        in time order by one loop (reproducible on logs; live drones: fgslam run --drone SOURCE --drone SOURCE runs
        one pipeline process per drone instead). The shared frame is the first drone's; every --merge-every seconds
        an unmerged drone's current map is verified against the merged drones' (as fgslam merge does), and once it
        verifies the drone's poses are published in the shared frame too. Writes OUT/<drone>/trajectory.tum (its own
        frame), OUT/<drone>/shared.tum (the poses published in the shared frame, from its merge on), OUT/map (the
        drones' final maps merged) and OUT/fleet.json (merge times, output rates, step latencies, and against ground
        truth when the logs have it).

        Examples:

          fgslam fleet runs/f1 runs/f2 --out runs/fleet

          fgslam fleet ardrone:127.0.0.1:47554 ardrone:127.0.0.1:47564 --camera-from runs/f1 --duration 10
          --out runs/fleet-live
        """
        from fgslam.maps.fleet_run import fleet_command

        report = fleet_command([parse_source(s) for s in sources], sources, out, camera_from=camera_from,
                               merge_every_s=merge_every_s, duration_s=duration,
                               say=None if quiet or as_json else typer.echo)
        if as_json:
            echo_json(report)
        elif not quiet:
            for name, d in report["drones"].items():
                placed = ("shared frame" if d["merged_at_s"] == 0.0 else f"placed at {d['merged_at_s']:.1f} s") \
                    if d["merged_at_s"] is not None else "never placed"
                typer.echo(f"{name}: {d['poses']} poses, {d['output_rate_hz']:.0f} Hz, step p95 "
                           f"{d['step_ms_p95']:.1f} ms, {placed}")
            typer.echo(f"wrote {out}")
