"""Drivers behind one :class:`~fgslam.drivers.base.Driver` protocol, chosen by name from :data:`DRIVERS`."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from fgslam.drivers.base import Driver
from fgslam.errors import FgslamError


def _log_driver(path: str | Path, **kwargs: Any) -> Driver:
    from fgslam.io.logformat import LogReader

    return LogReader(path, **kwargs)


def _ardrone_driver(**kwargs: Any) -> Driver:
    from fgslam.drivers.ardrone.driver import ArdroneDriver

    return ArdroneDriver(**kwargs)


def _mavlink_driver(connection: str = "udpin:0.0.0.0:14550", **kwargs: Any) -> Driver:
    from fgslam.drivers.mavlink import open_mavlink

    return open_mavlink(connection, **kwargs)


# name -> factory. Readers of datasets and live drivers register here as they are added.
DRIVERS: dict[str, Callable[..., Driver]] = {
    "log": _log_driver,
    "mavlink": _mavlink_driver,
    "ardrone": _ardrone_driver,
}


def open_driver(name: str, *args: Any, **kwargs: Any) -> Driver:
    """Make the driver registered as ``name``."""
    try:
        factory = DRIVERS[name]
    except KeyError:
        raise FgslamError(f"unknown driver {name!r} (known: {', '.join(sorted(DRIVERS))})") from None
    return factory(*args, **kwargs)


def guess_driver(path: str | Path) -> str:
    """Name of the reader for a recording on disk: an fgslam log folder, or a MAVLink ``.tlog``."""
    p = Path(path)
    if (p / "meta.yaml").is_file():
        return "log"
    if p.is_file() and p.suffix.lower() == ".tlog":
        return "mavlink"
    raise FgslamError(f"{p}: cannot tell what kind of recording this is (neither a log folder with meta.yaml "
                      f"nor a .tlog; known drivers: {', '.join(sorted(DRIVERS))})")


__all__ = ["DRIVERS", "Driver", "guess_driver", "open_driver"]
