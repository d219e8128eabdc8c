"""CLI command of the map-merging part (registered by fgslam.cli): ``fgslam merge``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from fgslam.commands.common import JSON_HELP, QUIET_HELP, echo_json

# exit code when some maps do not overlap the first (they are reported, not merged)
EXIT_NOT_ALL_MERGED = 3


def register(app: typer.Typer) -> None:
    """Add ``merge`` to the fgslam app."""
    from fgslam.cli import known_errors

    @app.command()
    @known_errors
    def merge(
        maps: Annotated[list[Path], typer.Argument(help="Two or more map folders (RUN/map, or a RUN folder).")],
        out: Annotated[Path, typer.Option("--out", "-o", help="The merged map folder to write.")],
        overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing map in --out.")] = False,
        as_json: Annotated[bool, typer.Option("--json", help=JSON_HELP)] = False,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help=QUIET_HELP)] = False,
    ) -> None:
        """Merge maps of flights that started at unknown places into one map, in the first map's frame.

        Finds where the maps overlap by appearance (a faiss index over the keyframes' landmark descriptors),
        verifies each candidate geometrically (PnP RANSAC, 3-D-3-D RANSAC, ICP), chains the maps into the first
        one's frame and runs one joint bundle adjustment (GTSAM) with the shared landmarks fused. The merged map
        has the format of a single one, each keyframe labelled with its flight (flights.csv); relocalise in it with
        fgslam replay LOG --method isam2 --map MERGED, export it with fgslam export MERGED.

        Maps that do not overlap the first (directly or through another) are reported, not merged: the exit code
        is then 3, and the map of those that do is still written (nothing is written when none does).
        Exit code 1: a missing or malformed map, or maps of another camera or descriptor type.

        Examples:

          fgslam merge runs/f1/map runs/f2/map runs/f3/map --out runs/merged

          fgslam merge runs/f1 runs/far --out runs/merged --json
        """
        import shutil

        from fgslam.errors import FgslamError
        from fgslam.io.export import load_run_map
        from fgslam.io.mapformat import write_map
        from fgslam.maps.merge import merge_maps

        if len(maps) < 2:
            raise FgslamError(f"merge needs at least two maps, got {len(maps)}")
        if out.exists() and not out.is_dir():
            raise FgslamError(f"{out} exists and is not a folder")
        if out.is_dir() and any(out.iterdir()):
            if not overwrite:
                raise FgslamError(f"{out} exists (use --overwrite to replace it)")
            if not (out / "meta.yaml").is_file():
                raise FgslamError(f"{out} is not an fgslam map folder: not replaced")
        loaded = [load_run_map(p) for p in maps]
        names = [str(p) for p in maps]

        def say(msg: str) -> None:
            if not quiet:
                typer.echo(msg, err=as_json)

        res = merge_maps(loaded, names, progress=say)
        written = None
        if res.merged is not None:
            if out.is_dir() and overwrite:
                shutil.rmtree(out)
            written = write_map(out, res.merged)
        report: dict[str, Any] = {
            "out": str(written) if written else None,
            "merged": [names[i] for i in res.merged_maps] if res.merged is not None else [],
            "not_merged": [names[i] for i in res.unmerged],
            "pairs": [{"first": names[p.first], "second": names[p.second], "overlap": p.verification.accepted,
                       "reason": p.verification.reason, "mutual_matches": p.verification.mutual_matches,
                       "pnp_inliers": p.verification.pnp_inliers, "shared_landmarks": p.verification.inliers,
                       "rms_m": p.verification.rms_m if p.verification.accepted else None}
                      for p in res.pairs],
            "T_merged_map": {names[i]: T.tolist() for i, T in res.T_merged_map.items()},
            "fused_landmarks": res.fused_landmarks, "bundle_adjustment": res.ba,
        }
        if res.merged is not None:
            report.update(keyframes=len(res.merged.keyframe_index), landmarks=len(res.merged.landmark_ids),
                          flights=res.merged.flights())
        if as_json:
            echo_json(report)
        elif not quiet:
            if res.merged is not None:
                typer.echo(f"wrote {written}: {len(res.merged_maps)} maps, {report['keyframes']} keyframes, "
                           f"{report['landmarks']} landmarks ({res.fused_landmarks} shared), flights "
                           f"{', '.join(report['flights'])}")
            for name in report["not_merged"]:
                typer.echo(f"not merged (no verified overlap with {names[0]}): {name}")
            if res.merged is None:
                typer.echo("nothing written: no map overlaps the first")
        if report["not_merged"]:
            raise typer.Exit(EXIT_NOT_ALL_MERGED)
