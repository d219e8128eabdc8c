"""The ``Driver`` protocol: every source of measurements (a live drone, an autopilot, a log, a dataset).

A driver is a context manager whose :meth:`Driver.stream` yields :class:`~fgslam.types.Measurement` records in
time order, with SI units and frames as in ``docs/architecture.md`` (sensor units are converted inside the
driver). ``ground_truth()`` and ``send_pose()`` may return ``None`` where a source has no such thing.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol, runtime_checkable

from fgslam.types import Measurement, Trajectory


@runtime_checkable
class Driver(Protocol):
    """A source of time-ordered measurements."""

    name: str

    def open(self) -> None:
        """Connect / open files. Idempotent."""
        ...

    def close(self) -> None:
        """Release sockets and files. Idempotent."""
        ...

    def __enter__(self) -> Driver: ...

    def __exit__(self, *exc: object) -> None: ...

    def stream(self) -> Iterator[Measurement]:
        """Measurements in time order (merged across sensors)."""
        ...

    def ground_truth(self) -> Trajectory | None:
        """Ground truth ``T_world_body`` if the source has it."""
        ...

    def send_pose(self, *args: object, **kwargs: object) -> None:
        """Send the fused pose back to the vehicle, where the source is a vehicle; otherwise nothing."""
        ...
