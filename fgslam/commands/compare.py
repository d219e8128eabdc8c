"""CLI command of the compare part (registered by fgslam.cli): ``fgslam compare``."""

from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path
from typing import Annotated

import typer

from fgslam.commands.choices import Method, ReaderFormat, listed
from fgslam.commands.common import QUIET_HELP, echo_json
from fgslam.commands.replay import FORMAT_HELP, LOG_HELP, enter_log
from fgslam.viz import RerunMode


def register(app: typer.Typer) -> None:
    """Add ``compare`` to the fgslam app."""
    from fgslam.cli import known_errors

    @app.command()
    @known_errors
    def compare(
        log: Annotated[Path, typer.Argument(help=LOG_HELP)],
        out: Annotated[Path | None, typer.Option("--out", "-o", help="Folder to write (one sub-folder per method; "
                                                                     "required unless LOG is a fgslam fly RUN).")
                       ] = None,
        runs: Annotated[list[Path] | None, typer.Option(
            "--run", metavar="RUN", help="With a fgslam fly RUN folder as LOG: more fly RUN folders to tabulate "
                                         "beside it (repeat the option).")] = None,
        method: Annotated[
            list[Method] | None,
            typer.Option("--method", "-m", metavar="METHOD", help=f"A method to run (repeat the option): "
                                                                  f"{listed(Method)}. Default: isam2, replace-fe, "
                                                                  "ekf-fe, replace, ekf, vo, navdata."),
        ] = None,
        config: Annotated[
            Path | None, typer.Option("--config", "-c", help="YAML config (see 'fgslam config dump').")
        ] = None,
        fmt: Annotated[ReaderFormat | None, typer.Option("--format", "-f", metavar="READER", help=FORMAT_HELP)
                       ] = None,
        lenient: Annotated[bool, typer.Option("--lenient", help="Skip unreadable parts of a recording.")] = False,
        plots: Annotated[bool, typer.Option("--plots/--no-plots", help="Draw the PNG plots.")] = True,
        as_json: Annotated[bool, typer.Option("--json", help="Print compare.json (stdout) instead of a table.")
                           ] = False,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help=QUIET_HELP)] = False,
        rerun: Annotated[RerunMode | None, typer.Option(
            "--rerun", help="Every method's trajectory and the ground truth in one rerun recording: save "
                            "(DIR/recording.rrd), spawn (a viewer), serve (gRPC + web viewer).")] = None,
    ) -> None:
        """Run several fusion methods on the same log and print a table of their errors.

        Writes OUT/<method>/trajectory.tum + metrics.json, OUT/compare.json and PNG plots. The 2016 visual poses
        are computed once and shared by vo, replace and ekf; the new front-end's poses (run alone, navdata
        prediction, its own map) once and shared by replace-fe and ekf-fe.

        The "rows" column tells the two kinds apart: "2016" rows are the thesis's system (the 2016 odometry,
        its poses 0.3 s late: replace.visual_delay_s, ekf.visual_delay_s); "like-for-like" rows (isam2,
        fixed-lag, replace-fe, ekf-fe, ...) all use the new front-end, each visual input usable only from its
        capture time plus compare.like_for_like_latency (default 0.3 s; none, measured or seconds), so
        replace-fe / ekf-fe against isam2 differ in the fusion only. compare.json records each method's
        visual_latency.

        Examples:

          fgslam compare runs/bf --out runs/bf-compare

          fgslam compare runs/bf -m isam2 -m replace -m ekf --out runs/bf-compare --json

          fgslam compare runs/bf --out runs/bf-compare --rerun save

          fgslam compare ../shared/datasets/ardrone2_tud_optitrack/getExpData10_29_25.mat --out runs/tud-compare

          fgslam compare runs/fly-isam2 --run runs/fly-replace --run runs/fly-navdata

        Given fgslam fly RUN folders (each with control.json), it tabulates their control figures instead (hold RMS
        error, waypoint overshoot and settling time, path error, command jerk, latencies; see
        fgslam/control/figures.py) and with --out writes OUT/compare-control.json.

        A log with a reference.tum (the recording's own estimate, such as the AR.Drone driver's
        /ardrone/odometry, kept by convert) gets it as an extra row, "reference".
        """
        from rich.console import Console
        from rich.table import Table

        if (log / "control.json").is_file() or runs:
            # the control sub-mode: fly RUN folders' control figures, nothing is re-run
            from fgslam.control.compare import compare_flights

            compare_flights([log, *(runs or [])], out, as_json=as_json, quiet=quiet)
            return
        if out is None:
            from fgslam.errors import FgslamError

            raise FgslamError("--out is needed to compare methods on a log")

        from fgslam.config import load_config
        from fgslam.eval.compare import (
            DEFAULT_METHODS,
            FE_METHODS,
            TABLE_COLUMNS,
            TABLE_HEADERS,
            VISUAL_METHODS,
            row_kind,
            table_rows,
        )
        from fgslam.eval.compare import compare as run_compare
        from fgslam.progress import progress_bar

        console = Console(stderr=True, quiet=quiet)
        cfg = load_config(config)
        names = list(dict.fromkeys(m.value for m in method)) if method else list(DEFAULT_METHODS)
        with ExitStack() as stack:
            log_dir = enter_log(stack, log, fmt, lenient, quiet, console.print)
            # compare announces each stage as it starts (the shared 2016 visual poses, each method, the plots),
            # nothing finer: the bar counts stages, named as they start
            total = (len(names) + int(plots) + int(any(n in VISUAL_METHODS for n in names))
                     + int(any(n in FE_METHODS for n in names)))
            started = [0]
            with progress_bar("compare", "", quiet, unit="stages") as bar:
                def stage(msg: str) -> None:
                    if bar is not None:
                        bar(min(started[0], total), total, description=msg)
                    started[0] += 1

                res = run_compare(log_dir, names, out, cfg, plots=plots, progress=stage, source=log)
        if rerun is not None:
            from fgslam.viz.rerun_view import log_compare, open_view, serve_until_interrupted

            view = open_view(rerun.value, out)
            try:
                log_compare(view, res.trajectories, res.ground_truth)
            finally:
                view.close()
            console.print(f"rerun: {view.path or view.url or 'viewer'} ({rerun.value})")
            serve_until_interrupted(view, console.print)
        if as_json:
            echo_json(res.to_json())
            return
        if quiet:
            return
        table = Table(title=f"fusion methods on {log}", caption=(
            "rows: 2016 = the thesis's 2016 odometry and its delay; like-for-like = the new front-end, every "
            "visual input usable from capture + that latency. " + ", ".join(
                f"{TABLE_HEADERS[c]} = {c}" for c in TABLE_COLUMNS)))
        table.add_column("method", no_wrap=True)
        table.add_column("rows", no_wrap=True)
        for c in TABLE_COLUMNS:
            table.add_column(TABLE_HEADERS[c], justify="right", no_wrap=True)
        for row, m in zip(table_rows(res.metrics), res.metrics.values(), strict=True):
            table.add_row(row[0], row_kind(m), *row[1:])
        out_console = Console()
        if out_console.width < 170:  # the table needs about 170 columns: let it overflow rather than truncate
            out_console = Console(width=180)
        out_console.print(table)
        typer.echo(f"wrote {res.path}/compare.json, <method>/trajectory.tum + metrics.json"
                   + (f", {len(res.plots)} plots (*.png)" if res.plots else ""))
