"""CLI commands of the dataset part (registered by fgslam.cli): ``convert`` and ``dataset-info``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from fgslam.commands.choices import ReaderFormat, listed
from fgslam.commands.common import JSON_HELP, QUIET_HELP, echo_json

FORMAT_HELP = f"Reader: {listed(ReaderFormat)}; guessed from the path by default."


def register(app: typer.Typer) -> None:
    """Add this part's commands to the fgslam app."""
    from fgslam.cli import known_errors

    @app.command("convert")
    @known_errors
    def convert_cmd(
        path: Annotated[Path, typer.Argument(help="A recording: EuRoC/TUM/KITTI folder, ROS bag, .ulg, .tlog, .mat.")],
        out: Annotated[Path, typer.Option("--out", "-o", help="Output log folder.")],
        fmt: Annotated[
            ReaderFormat | None, typer.Option("--format", "-f", metavar="READER", help=FORMAT_HELP)
        ] = None,
        lenient: Annotated[bool, typer.Option("--lenient", help="Skip unreadable parts instead of failing.")] = False,
        overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing log in --out.")] = False,
        camera_info: Annotated[Path | None, typer.Option(
            "--camera-info", metavar="FILE", help="ROS camera_info YAML (plumb_bob) replacing the default camera of "
                                                  "a reader without calibration (cityu).")] = None,
        as_json: Annotated[bool, typer.Option("--json", help=JSON_HELP)] = False,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help=QUIET_HELP)] = False,
    ) -> None:
        """Write a recording in the fgslam log format (images, ground truth and meta.yaml included).

        Readers: EuRoC, TUM RGB-D, KITTI, ROS 1/2 bags, PX4 ULog, MAVLink .tlog, the TU Delft AR.Drone flight
        (.mat) and the CityU downward camera with mocap (cityu); a recording's own estimate (an on-board
        odometry) is kept as reference.tum.

        Examples:

          fgslam convert ../shared/datasets/ardrone2_tud_optitrack/getExpData10_29_25.mat --out runs/tud

          fgslam convert ../shared/datasets/euroc_v101_micro --out runs/euroc && fgslam info runs/euroc

          fgslam convert ../shared/datasets/cityu_downward_mocap --format cityu --out runs/cityu
        """
        from fgslam.io.convert import convert
        from fgslam.progress import progress_counter

        # the readers do not know their total: a counter of the measurements written
        with progress_counter("convert", path.name or str(path), quiet, unit="measurements") as progress:
            res = convert(path, out, fmt.value if fmt else None, strict=not lenient, overwrite=overwrite,
                          progress=progress, camera_info=camera_info)
        if as_json:
            echo_json({"path": str(res.path), "reader": res.driver, "counts": res.counts, "dropped": res.dropped,
                       "reference": res.reference, "problems": res.problems})
        elif not quiet:
            counts = ", ".join(f"{k} {v}" for k, v in res.counts.items())
            typer.echo(f"wrote {res.path} ({res.driver}): {counts}" + (" + reference.tum" if res.reference else ""))
        if quiet:
            return
        for k, v in res.dropped.items():
            typer.echo(f"dropped {v} {k} samples with a repeated time stamp", err=True)
        for p in res.problems:
            typer.echo(f"skipped: {p}", err=True)

    @app.command("dataset-info")
    @known_errors
    def dataset_info(
        path: Annotated[Path, typer.Argument(help="A recording (any format convert reads).")],
        fmt: Annotated[
            ReaderFormat | None, typer.Option("--format", "-f", metavar="READER", help=FORMAT_HELP)
        ] = None,
        as_json: Annotated[bool, typer.Option("--json", help=JSON_HELP)] = False,
        lenient: Annotated[bool, typer.Option("--lenient", help="Skip unreadable parts instead of failing.")] = False,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help=QUIET_HELP)] = False,
    ) -> None:
        """Print message counts, rates and time span per stream and per raw message type of a recording.

        Example: fgslam dataset-info ../shared/datasets/evo_test_data/ROS_example.bag --json
        """
        from fgslam.io.convert import recording_summary

        summary = recording_summary(path, fmt.value if fmt else None, strict=not lenient)
        if as_json:
            echo_json(summary)
            return
        if quiet:
            return
        typer.echo(f"{summary.get('path')}  format: {summary.get('format')}  source: {summary.get('source', '')}")
        for section in ("streams", "messages", "measurements"):
            rows = summary.get(section) or {}
            if not rows:
                continue
            typer.echo(f"{section}:")
            for name, s in rows.items():
                rate = s.get("rate_hz")
                span = s.get("duration_s")
                typer.echo(f"  {name:<40} {s.get('count', 0):>8}  {rate or 0.0:9.2f} Hz"
                           + (f"  {span:9.3f} s" if span is not None else ""))
        for p in summary.get("problems", []):
            typer.echo(f"skipped: {p}", err=True)
