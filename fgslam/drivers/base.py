"""The ``Driver`` protocol: every source of measurements (a live drone, an autopilot, a log, a dataset).

A driver is a context manager whose :meth:`Driver.stream` yields :class:`~fgslam.types.Measurement` records in
time order, with SI units and frames as in ``docs/architecture.md`` (sensor units are converted inside the
driver). ``ground_truth()`` and ``send_pose()`` may return ``None`` where a source has no such thing.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterator
from typing import Protocol, runtime_checkable

from fgslam.types import Measurement, Sensor, Trajectory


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


# Order of streams at equal timestamps: the sensors before the image that follows them in a real driver.
STREAM_ORDER: dict[Sensor, int] = {s: i for i, s in enumerate(
    (Sensor.GROUND_TRUTH, Sensor.IMU, Sensor.NAVDATA, Sensor.ATTITUDE, Sensor.ALTITUDE, Sensor.CAMERA))}


class FileReplay:
    """The Driver plumbing of a reader of recorded files: nothing to open or close, a context manager, and
    :meth:`stream` merging the per-stream iterators of ``_iter_stream`` in time order.

    Subclasses provide ``streams`` (the streams present) and ``_iter_stream(sensor)``.
    """

    streams: tuple[Sensor, ...]

    def open(self) -> None:
        """Nothing to open: the files were read (and validated) when the reader was made."""

    def close(self) -> None:
        """Nothing to release."""

    def __enter__(self) -> FileReplay:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stream(self, sensors: tuple[Sensor, ...] | None = None) -> Iterator[Measurement]:
        """Measurements of the chosen streams (default: all but ground truth), merged in time order."""
        present = self.streams
        chosen = sensors if sensors is not None else tuple(s for s in present if s is not Sensor.GROUND_TRUTH)
        iters = [self._iter_stream(s) for s in chosen if s in present]
        yield from heapq.merge(*iters, key=lambda m: (m.t_ns, STREAM_ORDER[m.sensor]))

    def send_pose(self, *args: object, **kwargs: object) -> None:
        """A recording has nobody to send a pose to."""
        return None

    def _iter_stream(self, sensor: Sensor) -> Iterator[Measurement]:
        raise NotImplementedError
