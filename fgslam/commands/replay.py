"""CLI commands of the replay part (registered by fgslam.cli): ``fgslam replay`` and ``fgslam eval``."""

from __future__ import annotations

from contextlib import ExitStack
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

from fgslam.commands.choices import Method, ReaderFormat, listed
from fgslam.commands.common import JSON_HELP, QUIET_HELP, echo_json
from fgslam.viz import RerunMode

RERUN_HELP = "Rerun view: save (RUN/recording.rrd), spawn (start a viewer), serve (gRPC + web viewer)."
LOG_HELP = ("A log folder (fgslam simulate output or a recording), or any recording convert reads (EuRoC, TUM, "
            "KITTI, bag, .ulg, .tlog, .mat).")
FORMAT_HELP = f"Reader of a recording that is not a log: {listed(ReaderFormat)}; guessed from the path by default."


class Alignment(StrEnum):
    __what__ = "alignment"
    none = "none"
    se3 = "se3"
    sim3 = "sim3"


class TrajectoryFormat(StrEnum):
    __what__ = "trajectory format"
    tum = "tum"
    kitti = "kitti"
    euroc = "euroc"


def enter_log(stack: ExitStack, log: Path, fmt: ReaderFormat | None, lenient: bool, quiet: bool,
              announce: Any) -> Path:
    """The log folder of ``log`` for the life of ``stack`` (a recording converted into a temporary log, with a
    counter of the measurements read while it converts)."""
    from fgslam.io.convert import log_of
    from fgslam.progress import progress_counter

    name = fmt.value if fmt is not None else None
    if name in (None, "log") and (log / "meta.yaml").is_file():
        return stack.enter_context(log_of(log, name, strict=not lenient, announce=announce))
    with progress_counter("reading", log.name or str(log), quiet, unit="measurements") as progress:
        return stack.enter_context(log_of(log, name, strict=not lenient, progress=progress, announce=announce))


def replay_progress(stack: ExitStack, log_dir: Path, label: str, method: str, quiet: bool, inner: Any = None) -> Any:
    """The viewer to give a replay: a progress bar over the frames (or measurements) for the estimator methods
    (isam2, fixed-lag), which report every step, passing each step on to ``inner`` (the rerun view; default the
    null viewer); the other methods report nothing until they end: a spinner, and ``inner``."""
    from fgslam.progress import ProgressViewer, progress_bar, progress_enabled, progress_status
    from fgslam.viz.viewer import NULL_VIEWER

    inner = NULL_VIEWER if inner is None else inner
    if not progress_enabled(quiet):
        return inner
    if method not in ("isam2", "fixed-lag"):
        stack.enter_context(progress_status(f"replay {method} on {label}"))
        return inner
    from fgslam.io.logformat import LogReader
    from fgslam.types import Sensor

    reader = LogReader(log_dir, load_images=False)
    frames = len(reader.times(Sensor.CAMERA)) if reader.meta.camera is not None and \
        Sensor.CAMERA in reader.streams else 0
    total = sum(len(reader.times(s)) for s in reader.streams if s not in (Sensor.CAMERA, Sensor.GROUND_TRUTH))
    progress = stack.enter_context(progress_bar(f"replay {method}", label, quiet,
                                                unit="frames" if frames else "measurements"))
    assert progress is not None
    return ProgressViewer(progress, frames, total + frames, inner=inner)


def _print_metrics(title: str, metrics: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k, v in metrics.items():
        if isinstance(v, float):
            text = f"{v:.6g}"
        else:
            text = str(v)
        table.add_row(k, text)
    Console().print(table)


def _err(line: str) -> None:
    typer.echo(line, err=True)


def register(app: typer.Typer) -> None:
    """Add ``replay`` and ``eval`` to the fgslam app."""
    from fgslam.cli import known_errors

    @app.command()
    @known_errors
    def replay(
        log: Annotated[Path, typer.Argument(help=LOG_HELP)],
        out: Annotated[Path, typer.Option("--out", "-o", help="RUN folder to write.")],
        method: Annotated[Method, typer.Option("--method", "-m", metavar="METHOD",
                                               help=f"The estimation method: {listed(Method)}.")] = Method.vo,
        fmt: Annotated[ReaderFormat | None, typer.Option("--format", "-f", metavar="READER", help=FORMAT_HELP)
                       ] = None,
        lenient: Annotated[bool, typer.Option("--lenient", help="Skip unreadable parts of a recording.")] = False,
        config: Annotated[
            Path | None, typer.Option("--config", "-c", help="YAML config (see 'fgslam config dump').")
        ] = None,
        as_json: Annotated[bool, typer.Option("--json", help="Print metrics.json (stdout) instead of a table.")
                           ] = False,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help=QUIET_HELP)] = False,
        prior_map: Annotated[
            Path | None, typer.Option("--map", help="Relocalise in this saved map (a RUN/map folder) first "
                                                    "and estimate in its frame (isam2, fixed-lag).")
        ] = None,
        update_map: Annotated[bool, typer.Option(
            "--update-map", help="With --map: RUN/map is that map grown by this flight (its keyframes and new "
                                 "landmarks, one joint bundle adjustment), the flight's own map RUN/flight-map.")
        ] = False,
        rerun: Annotated[RerunMode | None, typer.Option("--rerun", help=RERUN_HELP)] = None,
    ) -> None:
        """Run a method on a log; write RUN/trajectory.tum, RUN/metrics.json and RUN/config.yaml.

        With --rerun, isam2 and fixed-lag are shown live (camera image with tracks, fused / navdata / visual
        paths, landmarks, keyframes, covariance); the other methods' trajectories are logged when they end.

        Examples:

          fgslam replay runs/ty2 --method vo --out runs/ty2-vo

          fgslam replay runs/ty2 --method vo --out runs/ty2-sift --config sift.yaml

          fgslam replay runs/bf --method isam2 --map runs/ty2-isam2/map --out runs/bf-in-map

          fgslam replay runs/f4 --method isam2 --map runs/merged --update-map --out runs/f4-grown

          fgslam replay runs/ty2 --method isam2 --out runs/ty2-isam2 --rerun save

          fgslam replay ../shared/datasets/ardrone2_tud_optitrack/getExpData10_29_25.mat -m isam2 --out runs/tud
        """
        from fgslam.backend.run import replay as run_replay
        from fgslam.config import load_config

        cfg = load_config(config)
        name = method.value
        with ExitStack() as stack:
            log_dir = enter_log(stack, log, fmt, lenient, quiet, None if quiet else _err)
            if rerun is None:
                with ExitStack() as bars:
                    viewer = replay_progress(bars, log_dir, log.name or str(log), name, quiet)
                    res = run_replay(log_dir, name, out, cfg, prior_map=prior_map, source=log, viewer=viewer,
                                     update_map=update_map)
            else:
                from fgslam.viz.rerun_view import log_replay, open_view, serve_until_interrupted

                view = open_view(rerun.value, out)
                try:
                    with ExitStack() as bars:
                        viewer = replay_progress(bars, log_dir, log.name or str(log), name, quiet, inner=view)
                        res = run_replay(log_dir, name, out, cfg, prior_map=prior_map, source=log, viewer=viewer,
                                     update_map=update_map)
                    log_replay(view, log_dir, name, res.trajectory)
                finally:
                    view.close()
                res.metrics.update({k: v for k, v in view.stats().items() if v is not None})
                if not quiet:
                    _err(f"rerun: {view.path or view.url or 'viewer'} ({rerun.value})")
                serve_until_interrupted(view, _err)
        if as_json:
            echo_json(res.metrics)
            return
        if quiet:
            return
        _print_metrics(f"{name} on {log}", res.metrics)
        typer.echo(f"wrote {res.path}/trajectory.tum, metrics.json, config.yaml")

    @app.command("eval")
    @known_errors
    def eval_(
        gt: Annotated[Path, typer.Argument(help="Ground truth: a TUM/KITTI/EuRoC file or a log folder.")],
        est: Annotated[Path, typer.Argument(help="Estimate: a TUM/KITTI/EuRoC file or a RUN folder.")],
        align: Annotated[Alignment, typer.Option("--align", help="Alignment of the APE: none, se3, sim3.")] = (
            Alignment.se3),
        fmt: Annotated[
            TrajectoryFormat | None, typer.Option("--format", "-f", help="File format (guessed when omitted).")
        ] = None,
        max_diff_s: Annotated[
            float | None,
            typer.Option("--t-max-diff", help="Associate by nearest stamp within this many s (default: "
                                              "interpolate the ground truth at the estimate's stamps)."),
        ] = None,
        lenient: Annotated[bool, typer.Option("--lenient", help="Skip bad rows instead of failing.")] = False,
        as_json: Annotated[bool, typer.Option("--json", help=JSON_HELP)] = False,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help=QUIET_HELP)] = False,
    ) -> None:
        """Compare an estimate with ground truth: evo's APE (with --align) and fgslam's anchored metrics.

        A log folder is read for its ground truth, a RUN folder for its trajectory.tum; the files' format is
        guessed from their content unless --format says it.

        Examples:

          fgslam eval KITTI_00_gt.txt KITTI_00_ORB.txt --align se3

          fgslam eval runs/ty2 runs/ty2-vo --json
        """
        from fgslam.errors import TrajectoryError
        from fgslam.eval.metrics import ape_statistics, associate, trajectory_metrics
        from fgslam.io.logformat import read_trajectory_or_log

        problems: list[TrajectoryError] = []
        f = fmt.value if fmt is not None else None
        est_path = est / "trajectory.tum" if est.is_dir() and (est / "trajectory.tum").is_file() else est
        gt_traj = read_trajectory_or_log(gt, None if gt.is_dir() else f, strict=not lenient, problems=problems)
        est_traj = read_trajectory_or_log(est_path, f, strict=not lenient, problems=problems)
        e, g = associate(est_traj, gt_traj, max_diff_s)
        result: dict[str, Any] = {"gt": str(gt), "est": str(est_path), "align": align.value}
        result.update({f"ape_{k}" if k in ("scale", "degenerate") else f"ape_{k}_m": v
                       for k, v in ape_statistics(e, g, align.value).items()})
        result.update(trajectory_metrics(est_traj, gt_traj, max_diff_s))
        result["skipped_rows"] = [str(p) for p in problems]
        if as_json:
            echo_json(result)
            return
        if quiet:
            return
        _print_metrics(f"{est_path} vs {gt}", {k: v for k, v in result.items() if k != "skipped_rows"})
        for p in problems:
            typer.echo(f"skipped: {p}", err=True)
