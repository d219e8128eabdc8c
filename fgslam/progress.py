"""Progress display of the long commands (rich, on stderr), or nothing.

Every display here is drawn on stderr, so stdout keeps only a command's results (``--json`` stays one document),
and only when stderr is a terminal: with ``--quiet``, or when stderr goes to a pipe or a file (a CI log), there is
none. The displays are transient: the bar disappears when the command ends.

- :func:`progress_bar`: ``progress(done, total)`` with a bar, ``done/total`` and the time remaining (and an
  optional ``description=`` naming the current step);
- :func:`progress_counter`: ``progress(done)`` when the total is unknown (a conversion): count, rate, elapsed;
- :func:`progress_status`: a spinner with a message (``update(text)``) for steps without counts;
- :class:`ProgressViewer`: a :class:`~fgslam.viz.viewer.Viewer` that feeds a ``progress(done, total)`` with the
  frames (or measurements) an estimator has processed.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    from fgslam.backend.step import StepResult
    from fgslam.types import Measurement
    from fgslam.viz.viewer import ViewerQueries

ProgressFn = Callable[[int, int], None]
CountFn = Callable[[int], None]
StatusFn = Callable[[str], None]


class BarFn(Protocol):
    """What :func:`progress_bar` yields: a :data:`ProgressFn` that can also rename the current step."""

    def __call__(self, done: int, total: int, description: str | None = None) -> None: ...


def progress_enabled(quiet: bool = False) -> bool:
    """Whether to draw progress: not with ``quiet``, and only when stderr (where it is drawn) is a terminal."""
    if quiet:
        return False
    stream = sys.stderr
    try:
        return bool(stream is not None and stream.isatty())
    except (AttributeError, ValueError):  # a closed or unusual stream
        return False


def _console() -> Any:
    from rich.console import Console

    return Console(stderr=True)


@contextmanager
def progress_bar(label: str, name: str, quiet: bool = False, unit: str = "") -> Iterator[BarFn | None]:
    """Yield a ``progress(done, total)`` callback drawing a transient bar (``label name  [bar] done/total unit
    time-left``), or ``None`` when there is no display (:func:`progress_enabled`)."""
    if not progress_enabled(quiet):
        yield None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    columns: list[Any] = [TextColumn(f"[bold]{label}[/] {{task.description}}"), BarColumn(), MofNCompleteColumn()]
    if unit:
        columns.append(TextColumn(unit))
    columns.append(TimeRemainingColumn())
    with Progress(*columns, console=_console(), transient=True) as bar:
        task = bar.add_task(name, total=None)

        def update(done: int, total: int, description: str | None = None) -> None:
            if description:
                bar.update(task, completed=done, total=total, description=description)
            else:
                bar.update(task, completed=done, total=total)

        yield update


@contextmanager
def progress_counter(label: str, name: str, quiet: bool = False, unit: str = "") -> Iterator[CountFn | None]:
    """Yield a ``progress(done)`` callback for work of unknown size: a spinner, the count, the rate and the
    elapsed time; ``None`` when there is no display."""
    if not progress_enabled(quiet):
        yield None
        return
    from rich.progress import Progress, SpinnerColumn, TaskProgressColumn, TextColumn, TimeElapsedColumn

    with Progress(SpinnerColumn(), TextColumn(f"[bold]{label}[/] {{task.description}}"),
                  TextColumn(f"{{task.completed:.0f}} {unit}".rstrip()),
                  TaskProgressColumn(show_speed=True), TimeElapsedColumn(),
                  console=_console(), transient=True) as bar:
        task = bar.add_task(name, total=None)
        yield lambda done: bar.update(task, completed=done)


@contextmanager
def progress_status(text: str, quiet: bool = False) -> Iterator[StatusFn]:
    """Yield ``update(text)`` for a spinner with a message (a step without counts); a no-op without display."""
    if not progress_enabled(quiet):
        yield lambda _text: None
        return
    with _console().status(text) as status:
        yield lambda new: status.update(new)


class ProgressViewer:
    """A viewer that counts what the estimator processed into ``progress(done, total)``: camera frames when
    ``total_frames`` > 0 (they are the cost), else every measurement (``total_measurements``). ``inner`` (another
    viewer, e.g. the rerun view) sees every step too; closing this viewer does not close ``inner``."""

    def __init__(self, progress: ProgressFn, total_frames: int, total_measurements: int, inner: Any = None) -> None:
        from fgslam.types import Sensor

        self.camera = Sensor.CAMERA
        self.progress = progress
        self.frames = total_frames > 0
        self.total = total_frames if self.frames else total_measurements
        self.done = 0
        self.inner = inner
        progress(0, self.total)

    def step(self, m: Measurement, step: StepResult, estimate: ViewerQueries) -> None:
        if not self.frames or m.sensor is self.camera:
            self.done += 1
            self.progress(min(self.done, self.total), self.total)
        if self.inner is not None:
            self.inner.step(m, step, estimate)

    def close(self) -> None:
        """Nothing to release (``inner`` is its owner's to close)."""


__all__ = ["BarFn", "CountFn", "ProgressFn", "ProgressViewer", "StatusFn", "progress_bar", "progress_counter",
           "progress_enabled", "progress_status"]
