"""``fgslam convert``: any recording a reader knows (dataset, bag, ULog, tlog, .mat, log) -> an fgslam log.

:func:`open_recording` picks the reader (``fmt`` or :func:`fgslam.drivers.guess_driver`), :func:`convert` writes
every stream (ground truth and images included) with :class:`~fgslam.io.logformat.LogWriter`, ``meta.yaml``
carrying ``streams``, measured ``rates_hz``, ``source``, the camera and ``T_body_cam`` where known. An on-board
reference trajectory (a driver's odometry, an autopilot's estimate) goes beside it as ``reference.tum``.
"""

from __future__ import annotations

import logging
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fgslam import __version__
from fgslam.drivers import Driver, guess_driver, open_driver
from fgslam.errors import FgslamError
from fgslam.io.logformat import REFERENCE_FILE, LogMeta, LogWriter
from fgslam.types import Measurement, Sensor

log = logging.getLogger(__name__)
ProgressFn = Callable[[int], None]
# readers whose recording has no calibration: the camera can be given as a ROS camera_info YAML
CAMERA_INFO_READERS = ("cityu",)


@dataclass
class ConvertResult:
    """What :func:`convert` wrote."""

    path: Path
    driver: str
    counts: dict[str, int]
    dropped: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    reference: bool = False


def open_recording(path: str | Path, fmt: str | None = None, strict: bool = True,
                   camera_info: str | Path | None = None) -> tuple[str, Driver]:
    """The reader of ``path`` (``fmt`` a :data:`~fgslam.drivers.DRIVERS` name, or guessed) and its name;
    ``camera_info`` (a ROS camera_info YAML) replaces the default camera of readers without a calibration."""
    name = fmt or guess_driver(path)
    if camera_info is not None:
        if name not in CAMERA_INFO_READERS:
            raise FgslamError(f"--camera-info: the {name!r} reader has its own camera (only for "
                              f"{', '.join(CAMERA_INFO_READERS)})")
        return name, open_driver(name, path, strict=strict, camera_info=camera_info)
    if name in ("ardrone",):
        raise FgslamError(f"{name!r} is a live driver, not a recording reader")
    if name == "mavlink":
        from fgslam.drivers.mavlink import MavlinkLogReader

        return name, MavlinkLogReader(path, strict=strict)  # type: ignore[return-value]
    return name, open_driver(name, path, strict=strict)


def recording_summary(path: str | Path, fmt: str | None = None, strict: bool = True) -> dict[str, Any]:
    """Per stream and per raw message type: counts, rates, time span (the reader's ``summary()``)."""
    name, reader = open_recording(path, fmt, strict)
    with reader:
        summary: dict[str, Any] = reader.summary()  # type: ignore[attr-defined]
    summary.setdefault("format", name)
    return summary


def _measurements(reader: Driver) -> Any:
    """Every stream of the reader, ground truth included."""
    streams = getattr(reader, "streams", None)
    if streams is not None:
        return reader.stream(tuple(streams))  # type: ignore[call-arg]
    return reader.stream()


def _meta(name: str, reader: Driver, counts_rates: dict[str, float]) -> LogMeta:
    camera = getattr(reader, "camera", None)
    from fgslam.types import CameraIntrinsics

    if camera is not None and not isinstance(camera, CameraIntrinsics):
        camera = getattr(camera, "intrinsics", None)
    T = np.asarray(getattr(reader, "T_body_cam", np.eye(4)), dtype=float)
    source = getattr(reader, "source", "") or f"{name} {getattr(reader, 'path', '')}"
    extra = {"converted_by": f"fgslam convert {__version__}", "original": str(getattr(reader, "path", "")),
             "reader": name}
    extra.update({k: v for k, v in getattr(reader, "extra", {}).items() if isinstance(v, str | int | float)})
    return LogMeta(camera=camera, T_body_cam=T, rates_hz=counts_rates, streams=(), source=source, extra=extra)


def convert(path: str | Path, out: str | Path, fmt: str | None = None, *, strict: bool = True,
            overwrite: bool = False, png_compression: int = 1, progress: ProgressFn | None = None,
            camera_info: str | Path | None = None) -> ConvertResult:
    """Write the recording at ``path`` as an fgslam log in ``out``; returns counts and what was dropped.

    Samples whose time stamp does not increase within a stream (duplicates in the source) are dropped and
    counted in ``dropped``; with ``strict=False`` the reader skips what it cannot read (``problems``).
    """
    from fgslam.io.tum import write_tum

    name, reader = open_recording(path, fmt, strict, camera_info=camera_info)
    with reader:
        rates: dict[str, float] = {}
        rates_fn = getattr(reader, "rates_hz", None)
        if callable(rates_fn):
            rates = rates_fn()
        meta = _meta(name, reader, rates)
        first: dict[Sensor, int] = {}
        last: dict[Sensor, int] = {}
        dropped: dict[str, int] = {}
        n = 0
        with LogWriter(out, meta, png_compression=png_compression, overwrite=overwrite) as w:
            for m in _measurements(reader):
                m = Measurement(int(m.t_ns), m.sensor, m.data)
                if m.sensor is Sensor.CAMERA and meta.camera is None:
                    raise FgslamError(f"{path}: images without a known camera; cannot write cam0")
                prev = last.get(m.sensor)
                if prev is not None and m.t_ns <= prev:
                    dropped[m.sensor.value] = dropped.get(m.sensor.value, 0) + 1
                    continue
                w.write(m)
                first.setdefault(m.sensor, m.t_ns)
                last[m.sensor] = m.t_ns
                n += 1
                if progress is not None and n % 1000 == 0:
                    progress(n)
            counts = {s.value: c for s, c in w.counts.items()}
            if not rates:  # readers without rates_hz(): the mean rate of what was written
                meta.rates_hz = {s.value: round((c - 1) / ((last[s] - first[s]) / 1e9), 3)
                                 for s, c in w.counts.items() if c > 1 and last[s] > first[s]}
        reference_fn = getattr(reader, "reference", None)
        ref = reference_fn() if callable(reference_fn) else None
        if ref is not None and len(ref):
            write_tum(Path(out) / REFERENCE_FILE, ref)
        problems = [str(p) for p in getattr(reader, "problems", [])]
    return ConvertResult(path=Path(out), driver=name, counts=counts, dropped=dropped, problems=problems,
                         reference=ref is not None and len(ref) > 0)


@contextmanager
def log_of(path: str | Path, fmt: str | None = None, *, strict: bool = True,
           progress: ProgressFn | None = None, announce: Callable[[str], None] | None = None) -> Iterator[Path]:
    """The log folder of any recording: ``path`` itself when it is one, else ``path`` converted (:func:`convert`)
    into a temporary folder that is removed when the block ends. What ``fgslam replay/compare PATH --format F``
    run on; a bad path or format raises :class:`~fgslam.errors.FgslamError` naming it. ``announce`` is told
    when a conversion starts and ends (one line each)."""
    p = Path(path)
    name = fmt or guess_driver(p)
    if name == "log":
        if not (p / "meta.yaml").is_file():
            raise FgslamError(f"{p}: not a log folder (no meta.yaml)")
        yield p
        return
    with tempfile.TemporaryDirectory(prefix="fgslam-log-") as tmp:
        if announce is not None:
            announce(f"reading {p} ({name}) into a temporary log")
        t0 = time.perf_counter()
        res = convert(p, Path(tmp) / "log", name, strict=strict, png_compression=0, progress=progress)
        if announce is not None:
            counts = ", ".join(f"{k} {v}" for k, v in res.counts.items())
            announce(f"read {p}: {counts} ({time.perf_counter() - t0:.1f} s)")
        for problem in res.problems:
            log.warning("%s: skipped %s", p, problem)
        yield res.path


__all__ = ["REFERENCE_FILE", "ConvertResult", "convert", "log_of", "open_recording", "recording_summary"]
