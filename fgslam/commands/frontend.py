"""CLI commands of the frontend part (registered by fgslam.cli): ``fgslam track``."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from fgslam.commands.common import QUIET_HELP, echo_json


class FeatureChoice(StrEnum):
    __what__ = "feature type"
    orb = "orb"
    sift = "sift"


class PredictionChoice(StrEnum):
    __what__ = "prediction"
    groundtruth = "groundtruth"
    navdata = "navdata"
    none = "none"


def register(app: typer.Typer) -> None:
    """Add this part's commands to the fgslam app."""
    from fgslam.cli import known_errors

    @app.command()
    @known_errors
    def track(
        log: Annotated[Path, typer.Argument(help="A log folder.")],
        out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (frontend.json, config.yaml).")],
        features: Annotated[FeatureChoice, typer.Option("--features", help="Feature type.")] = FeatureChoice.orb,
        prediction: Annotated[
            PredictionChoice, typer.Option("--prediction", help="Pose prediction fed to the front-end.")
        ] = PredictionChoice.groundtruth,
        video: Annotated[bool, typer.Option("--video", help="Also write a track overlay (MP4 or PNG).")] = False,
        config: Annotated[Path | None, typer.Option("--config", "-c", help="YAML config (frontend section).")] = None,
        threads: Annotated[int, typer.Option("--threads", help="OpenCV threads (1 = one core).")] = 1,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help=QUIET_HELP)] = False,
        as_json: Annotated[bool, typer.Option("--json", help="Print frontend.json's summary as JSON on stdout "
                                                             "(progress goes to stderr).")] = False,
    ) -> None:
        """Run the visual front-end alone over a log and write per-frame statistics to OUT/frontend.json.

        The log's ground truth (or navdata dead reckoning with --prediction navdata) is used only as the
        front-end's pose prediction.

        Examples:

          fgslam track runs/ty2 --out runs/ty2-track

          fgslam track runs/gap --out runs/gap-track --features sift --prediction navdata --video
        """
        import dataclasses

        import cv2

        from fgslam.config import Config, dump_config, load_config
        from fgslam.frontend.overlay import OverlayWriter
        from fgslam.frontend.track_log import run_log
        from fgslam.progress import progress_bar

        cv2.setNumThreads(max(1, threads))
        cfg = dataclasses.replace(load_config(config).frontend, features=features.value)
        out.mkdir(parents=True, exist_ok=True)
        dump_config(Config(frontend=cfg), out / "config.yaml")
        overlay = OverlayWriter(out) if video else None
        on_frame = overlay.add if overlay is not None else None
        with progress_bar("track", log.name or str(log), quiet, unit="frames") as progress:
            run = run_log(log, cfg, prediction.value, progress=progress, on_frame=on_frame)
        run.write_json(out / "frontend.json")
        video_path = overlay.close() if overlay is not None else None
        if as_json:
            echo_json({"path": str(out / "frontend.json"), "overlay": str(video_path) if video_path else None,
                       "summary": run.summary()})
        elif not quiet:
            s = run.summary()
            typer.echo(f"wrote {out / 'frontend.json'}: {s['frames']} frames, {s['keyframes']} keyframes, "
                       f"{s['ms_p50']:.1f} ms median, {s['ms_p95']:.1f} ms p95, {s['tracks_mean']:.0f} tracks/frame"
                       + (f"; overlay {video_path}" if video_path else ""))
