"""``fgslam compare RUN --run RUN2 ...``: the control figures of fgslam fly RUN folders side by side."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from fgslam.errors import FgslamError

CONTROL_COLUMNS = (
    ("completed", "done"), ("hold_rms_m", "hold RMS m"), ("path_error_rms_m", "path err m"),
    ("overshoot_max_m", "overshoot m"), ("settling_time_s_max", "settle s"), ("goto_time_s_total", "goto s"),
    ("command_jerk_mps3_rms", "jerk m/s3"), ("estimate_error_rms_m", "est err m"),
    ("publish_to_command_ms_p95", "pose->cmd p95 ms"), ("command_period_ms_p95", "period p95 ms"),
)


def read_flight(run: Path) -> dict[str, Any]:
    p = Path(run) / "control.json"
    try:
        return json.loads(p.read_text())
    except OSError as exc:
        raise FgslamError(f"{run}: not a fgslam fly RUN folder (no readable control.json: {exc.strerror})") from None
    except ValueError as exc:
        raise FgslamError(f"{p}: not valid JSON ({exc})") from None


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


def compare_flights(runs: list[Path], out: Path | None, as_json: bool = False, quiet: bool = False
                    ) -> dict[str, Any]:
    """Read each RUN's control.json; print a table (or JSON); write ``out/compare-control.json`` when given."""
    rows = {str(r): read_flight(r) for r in runs}
    res = {"runs": rows}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "compare-control.json").write_text(json.dumps(res, indent=2))
    if quiet:
        return res
    if as_json:
        import typer

        typer.echo(json.dumps(res, indent=2))
        return res
    from rich.console import Console
    from rich.table import Table

    table = Table(title="fgslam fly runs: control figures (true path, RUN/control.json)")
    table.add_column("run", no_wrap=True)
    table.add_column("method", no_wrap=True)
    for _, head in CONTROL_COLUMNS:
        table.add_column(head, justify="right")
    for name, c in rows.items():
        table.add_row(name, str(c.get("method", "")), *(_fmt(c.get(k)) for k, _ in CONTROL_COLUMNS))
    Console(width=max(150, Console().width)).print(table)
    return res


__all__ = ["compare_flights", "read_flight"]
