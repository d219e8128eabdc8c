"""CLI commands of the dataset part (registered by fgslam.cli): ``convert`` and ``dataset-info``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    """Add this part's commands to the fgslam app."""
    from fgslam.cli import known_errors

    @app.command("convert")
    @known_errors
    def convert_cmd(
        path: Annotated[Path, typer.Argument(help="A recording: EuRoC/TUM/KITTI folder, ROS bag, .ulg, .tlog, .mat.")],
        out: Annotated[Path, typer.Option("--out", "-o", help="Output log folder.")],
        fmt: Annotated[
            str | None, typer.Option("--format", "-f", help="Reader (euroc, tum, kitti, rosbag, ulog, mavlink, tud, "
                                                             "log); guessed from the path by default.")
        ] = None,
        lenient: Annotated[bool, typer.Option("--lenient", help="Skip unreadable parts instead of failing.")] = False,
        overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing log in --out.")] = False,
    ) -> None:
        """Write a recording in the fgslam log format (images, ground truth and meta.yaml included).

        Examples:

          fgslam convert ../shared/datasets/ardrone2_tud_optitrack/getExpData10_29_25.mat --out runs/tud

          fgslam convert ../shared/datasets/euroc_v101_micro --out runs/euroc && fgslam info runs/euroc
        """
        from fgslam.io.convert import convert

        res = convert(path, out, fmt, strict=not lenient, overwrite=overwrite)
        counts = ", ".join(f"{k} {v}" for k, v in res.counts.items())
        typer.echo(f"wrote {res.path} ({res.driver}): {counts}" + (" + reference.tum" if res.reference else ""))
        for k, v in res.dropped.items():
            typer.echo(f"dropped {v} {k} samples with a repeated time stamp", err=True)
        for p in res.problems:
            typer.echo(f"skipped: {p}", err=True)

    @app.command("dataset-info")
    @known_errors
    def dataset_info(
        path: Annotated[Path, typer.Argument(help="A recording (any format convert reads).")],
        fmt: Annotated[str | None, typer.Option("--format", "-f", help="Reader; guessed by default.")] = None,
        as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
        lenient: Annotated[bool, typer.Option("--lenient", help="Skip unreadable parts instead of failing.")] = False,
    ) -> None:
        """Print message counts, rates and time span per stream and per raw message type of a recording.

        Example: fgslam dataset-info ../shared/datasets/evo_test_data/ROS_example.bag --json
        """
        from fgslam.io.convert import recording_summary

        summary = recording_summary(path, fmt, strict=not lenient)
        if as_json:
            typer.echo(json.dumps(summary, indent=2, default=str))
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
            typer.echo(f"skipped: {p}")
