"""CLI command of the compare part (registered by fgslam.cli): ``fgslam compare``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from fgslam.viz import RerunMode


def register(app: typer.Typer) -> None:
    """Add ``compare`` to the fgslam app."""
    from fgslam.cli import known_errors

    @app.command()
    @known_errors
    def compare(
        log: Annotated[Path, typer.Argument(help="A log folder (fgslam simulate output or a recording), or any "
                                                 "recording convert reads (EuRoC, TUM, KITTI, bag, .ulg, .tlog, "
                                                 ".mat).")],
        out: Annotated[Path, typer.Option("--out", "-o", help="Folder to write (one sub-folder per method).")],
        method: Annotated[
            list[str] | None,
            typer.Option("--method", "-m", help="A method to run (repeat): isam2, replace, ekf, vo, navdata, ... "
                                                "Default: isam2, replace, ekf, vo, navdata."),
        ] = None,
        config: Annotated[
            Path | None, typer.Option("--config", "-c", help="YAML config (see 'fgslam config dump').")
        ] = None,
        fmt: Annotated[str | None, typer.Option("--format", "-f", help="Reader of a recording that is not a log "
                                                                       "(see convert); guessed by default.")] = None,
        lenient: Annotated[bool, typer.Option("--lenient", help="Skip unreadable parts of a recording.")] = False,
        plots: Annotated[bool, typer.Option("--plots/--no-plots", help="Draw the PNG plots.")] = True,
        as_json: Annotated[bool, typer.Option("--json", help="Print compare.json instead of a table.")] = False,
        rerun: Annotated[RerunMode | None, typer.Option(
            "--rerun", help="Every method's trajectory and the ground truth in one rerun recording: save "
                            "(DIR/recording.rrd), spawn (a viewer), serve (gRPC + web viewer).")] = None,
    ) -> None:
        """Run several fusion methods on the same log; write OUT/<method>/trajectory.tum + metrics.json,
        OUT/compare.json and PNG plots, and print a table.

        The 2016 visual poses are computed once and shared by vo, replace and ekf.

        Examples:

          fgslam compare runs/bf --out runs/bf-compare

          fgslam compare runs/bf -m isam2 -m replace -m ekf --out runs/bf-compare --json

          fgslam compare runs/bf --out runs/bf-compare --rerun save

          fgslam compare ../shared/datasets/ardrone2_tud_optitrack/getExpData10_29_25.mat --out runs/tud-compare

        A log with a reference.tum (the recording's own estimate, such as the AR.Drone driver's
        /ardrone/odometry, kept by convert) gets it as an extra row, "reference".
        """
        from rich.console import Console
        from rich.table import Table

        from fgslam.config import load_config
        from fgslam.eval.compare import DEFAULT_METHODS, TABLE_COLUMNS, TABLE_HEADERS, table_rows
        from fgslam.eval.compare import compare as run_compare

        console = Console(stderr=True, quiet=as_json)
        cfg = load_config(config)
        from fgslam.io.convert import log_of

        with console.status("comparing") as status, log_of(log, fmt, strict=not lenient,
                                                           announce=console.print) as log_dir:
            res = run_compare(log_dir, method or list(DEFAULT_METHODS), out, cfg, plots=plots,
                              progress=lambda msg: status.update(f"running {msg}"), source=log)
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
            typer.echo(json.dumps(res.to_json(), indent=2))
            return
        table = Table(title=f"fusion methods on {log}", caption=", ".join(
            f"{TABLE_HEADERS[c]} = {c}" for c in TABLE_COLUMNS))
        table.add_column("method", no_wrap=True)
        for c in TABLE_COLUMNS:
            table.add_column(TABLE_HEADERS[c], justify="right", no_wrap=True)
        for row in table_rows(res.metrics):
            table.add_row(*row)
        out_console = Console()
        if out_console.width < 110:  # the table needs about 110 columns: let it overflow rather than truncate
            out_console = Console(width=120)
        out_console.print(table)
        typer.echo(f"wrote {res.path}/compare.json, <method>/trajectory.tum + metrics.json"
                   + (f", {len(res.plots)} plots (*.png)" if res.plots else ""))
