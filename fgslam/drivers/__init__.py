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


def _euroc_driver(path: str | Path, **kwargs: Any) -> Driver:
    from fgslam.io.datasets import EurocReader

    return EurocReader(path, **kwargs)


def _tum_driver(path: str | Path, **kwargs: Any) -> Driver:
    from fgslam.io.datasets import TumReader

    return TumReader(path, **kwargs)


def _kitti_driver(path: str | Path, **kwargs: Any) -> Driver:
    from fgslam.io.datasets import KittiReader

    return KittiReader(path, **kwargs)


def _rosbag_driver(path: str | Path, **kwargs: Any) -> Driver:
    from fgslam.io.rosbag import RosbagReader

    return RosbagReader(path, **kwargs)


def _ulog_driver(path: str | Path, **kwargs: Any) -> Driver:
    from fgslam.io.ulog import UlogReader

    return UlogReader(path, **kwargs)


def _tud_driver(path: str | Path, **kwargs: Any) -> Driver:
    from fgslam.io.tud import TudFlightReader

    return TudFlightReader(path, **kwargs)


def _cityu_driver(path: str | Path, **kwargs: Any) -> Driver:
    from fgslam.io.cityu import CityuReader

    return CityuReader(path, **kwargs)


# name -> factory. Readers of datasets and live drivers register here as they are added.
DRIVERS: dict[str, Callable[..., Driver]] = {
    "log": _log_driver,
    "mavlink": _mavlink_driver,
    "ardrone": _ardrone_driver,
    "euroc": _euroc_driver,
    "tum": _tum_driver,
    "kitti": _kitti_driver,
    "rosbag": _rosbag_driver,
    "ulog": _ulog_driver,
    "tud": _tud_driver,
    "cityu": _cityu_driver,
}


def open_driver(name: str, *args: Any, **kwargs: Any) -> Driver:
    """Make the driver registered as ``name``."""
    try:
        factory = DRIVERS[name]
    except KeyError:
        raise FgslamError(f"unknown driver {name!r} (known: {', '.join(sorted(DRIVERS))})") from None
    return factory(*args, **kwargs)


def guess_driver(path: str | Path) -> str:
    """Name of the reader for a recording on disk, from its path and layout.

    An fgslam log folder (``meta.yaml``) -> ``log``; ``.tlog`` -> ``mavlink``; a folder holding ``mav0/`` (or
    ``mav0/`` itself, or ``cam0/``/``imu0/`` with ``sensor.yaml``) -> ``euroc``; ``.bag``/``.db3``/``.mcap`` or a
    rosbag2 folder -> ``rosbag``; ``.ulg`` -> ``ulog``; ``.mat`` (the TU Delft ``topicsOut`` layout) -> ``tud``; a
    folder with ``mocap_data.mat`` and ``images/`` -> ``cityu``; ``image_0/``/``image_l/`` with ``calib.txt`` ->
    ``kitti``; ``rgb.txt``/``groundtruth.txt`` or a trajectory text file -> ``tum``.
    """
    p = Path(path)
    if (p / "meta.yaml").is_file():
        return "log"
    suffix = p.suffix.lower() if p.is_file() else ""
    if suffix == ".tlog":
        return "mavlink"
    from fgslam.io.datasets import is_euroc_flat

    if p.is_dir() and ((p / "mav0").is_dir() or (p.name == "mav0" and any(p.glob("*/data.csv"))) or is_euroc_flat(p)):
        return "euroc"
    from fgslam.io.rosbag import is_rosbag

    if is_rosbag(p):
        return "rosbag"
    if suffix == ".ulg":
        return "ulog"
    if suffix == ".mat":  # the only .mat layout known; its reader says what is wrong with any other
        return "tud"
    if p.is_dir() and (p / "mocap_data.mat").is_file() and (p / "images").is_dir():
        return "cityu"
    if p.is_dir() and (p / "calib.txt").is_file() and any((p / d).is_dir() for d in ("image_0", "image_l")):
        return "kitti"
    if p.is_dir() and ((p / "rgb.txt").is_file() or (p / "groundtruth.txt").is_file()):
        return "tum"
    if suffix in (".txt", ".tum", ".csv"):
        return "tum"
    raise FgslamError(f"{p}: cannot tell what kind of recording this is (not a log folder with meta.yaml, .tlog, "
                      f"EuRoC mav0/, ROS bag, .ulg, TU Delft .mat, CityU, KITTI or TUM layout; known drivers: "
                      f"{', '.join(sorted(DRIVERS))})")


__all__ = ["DRIVERS", "Driver", "guess_driver", "open_driver"]
