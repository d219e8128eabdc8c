"""CLI command of the map export part (registered by fgslam.cli): ``fgslam export``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from fgslam.commands.choices import BagStorage, ExportFormat
from fgslam.commands.common import JSON_HELP, QUIET_HELP, echo_json


def register(app: typer.Typer) -> None:
    """Add ``export`` to the fgslam app."""
    from fgslam.cli import known_errors

    @app.command()
    @known_errors
    def export(
        run: Annotated[Path, typer.Argument(help="A RUN folder with a map/ (fgslam replay --method isam2), or a map "
                                                 "folder (fgslam merge's).")],
        fmt: Annotated[ExportFormat, typer.Option("--format", "-f", help="What to write (see above).")],
        out: Annotated[Path, typer.Option("--out", "-o", help="File to write (a folder for colmap, rosbag2, and "
                                                              "for a merged map's tum/kitti: one file per flight).")],
        voxel_m: Annotated[
            float | None, typer.Option("--voxel-m", help="ply/pcd: voxel size (m) of a downsampling.")
        ] = None,
        remove_outliers: Annotated[
            bool, typer.Option("--remove-outliers", help="ply/pcd: statistical outlier removal.")
        ] = False,
        storage: Annotated[BagStorage, typer.Option("--storage", help="rosbag2: the bag's storage.")
                           ] = BagStorage.sqlite3,
        images: Annotated[
            bool, typer.Option("--images", help="rosbag2: also the log's camera images (/camera/image_raw).")
        ] = False,
        overwrite: Annotated[bool, typer.Option("--overwrite", help="rosbag2: replace an existing bag.")] = False,
        log: Annotated[
            Path | None, typer.Option("--log", help="rosbag2: the run's log (default: the one the run names).")
        ] = None,
        as_json: Annotated[bool, typer.Option("--json", help=JSON_HELP)] = False,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help=QUIET_HELP)] = False,
    ) -> None:
        """Export a run: landmarks (PLY/PCD), COLMAP text model, keyframe poses (TUM/KITTI), rerun .rrd, ROS 2 bag.

        ply, pcd: the bundle-adjusted landmarks, coloured; colmap: a COLMAP text model; tum, kitti: the keyframe
        poses; rrd: a rerun recording; rosbag2: the whole run as a ROS 2 bag (odometry, TF, keyframe path,
        landmark cloud, optionally the images).

        Examples:

          fgslam export runs/ty-map --format ply --out ty.ply --voxel-m 0.02

          fgslam export runs/ty-map --format colmap --out ty-colmap

          fgslam export runs/merged --format tum --out merged-tum      # merged-tum/<flight>.tum

          fgslam export runs/ty-map --format rosbag2 --out ty-bag --storage mcap --images
        """
        from fgslam.io.export import export_map
        from fgslam.progress import progress_status

        # the exporters report nothing until they end: a spinner
        with progress_status(f"export {fmt.value} to {out}", quiet):
            res = export_map(run, fmt.value, out, voxel_m=voxel_m, remove_outliers=remove_outliers,
                             storage=storage.value, images=images, overwrite=overwrite, log=log)
        if as_json:
            echo_json({"path": str(res.path), "format": fmt.value, "points": res.n_points,
                       "keyframes": res.n_keyframes, "colour_source": res.colour_source or None,
                       "note": res.note or None, "messages": res.messages,
                       "files": [str(p) for p in res.extra_files]})
            return
        if quiet:
            return
        what = []
        if res.n_points:
            what.append(f"{res.n_points} points")
        what.append(f"{res.n_keyframes} keyframes")
        if res.colour_source:
            what.append(f"colours from {res.colour_source}")
        if res.note:
            what.append(res.note)
        typer.echo(f"wrote {res.path} ({', '.join(what)})")
        for topic, n in res.messages.items():
            typer.echo(f"  {topic}: {n} messages")
        for p in res.extra_files:
            if p != res.path:
                typer.echo(f"  {p}")
