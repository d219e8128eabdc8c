"""CLI command of the map export part (registered by fgslam.cli): ``fgslam export``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    """Add ``export`` to the fgslam app."""
    from fgslam.cli import known_errors

    @app.command()
    @known_errors
    def export(
        run: Annotated[Path, typer.Argument(help="A RUN folder with a map/ (fgslam replay --method isam2).")],
        fmt: Annotated[str, typer.Option("--format", "-f", help="ply, pcd, colmap, tum, kitti or rrd.")],
        out: Annotated[Path, typer.Option("--out", "-o", help="File to write (a folder for colmap).")],
        voxel_m: Annotated[
            float | None, typer.Option("--voxel-m", help="ply/pcd: voxel size (m) of a downsampling.")
        ] = None,
        remove_outliers: Annotated[
            bool, typer.Option("--remove-outliers", help="ply/pcd: statistical outlier removal.")
        ] = False,
    ) -> None:
        """Export a run's map: landmarks (PLY/PCD), COLMAP text model, keyframe poses (TUM/KITTI), rerun .rrd.

        Examples:

          fgslam export runs/ty-map --format ply --out ty.ply --voxel-m 0.02

          fgslam export runs/ty-map --format colmap --out ty-colmap
        """
        from fgslam.io.export import export_map

        res = export_map(run, fmt, out, voxel_m=voxel_m, remove_outliers=remove_outliers)
        what = []
        if res.n_points:
            what.append(f"{res.n_points} points")
        what.append(f"{res.n_keyframes} keyframes")
        if res.colour_source:
            what.append(f"colours from {res.colour_source}")
        typer.echo(f"wrote {res.path} ({', '.join(what)})")
        for p in res.extra_files:
            if p != res.path:
                typer.echo(f"  {p}")
