"""The fixed value sets of the CLI's options, as enums: typer lists them in ``--help`` and completes them, and a bad
value is one line naming the allowed ones (exit 1, :class:`fgslam.cli.FgslamGroup`).

Each mirrors a registry of the library (tests/test_cli.py checks that they agree); they are spelled out here so
that ``fgslam --help`` does not import the library. ``__what__`` names the value in the error message
("unknown export format 'obj'").
"""

from __future__ import annotations

from enum import StrEnum


def listed(choices: type[StrEnum]) -> str:
    """The values of a choice enum, for a help text ("a, b, c")."""
    return ", ".join(c.value for c in choices)


class Method(StrEnum):
    """fgslam.backend.run.METHODS."""

    __what__ = "method"
    vo = "vo"
    isam2 = "isam2"
    fixed_lag = "fixed-lag"
    navdata = "navdata"
    replace_ = "replace"  # not "replace": str.replace
    ekf = "ekf"
    replace_fe = "replace-fe"
    ekf_fe = "ekf-fe"
    isam2_imu = "isam2-imu"
    isam2_smart = "isam2-smart"
    vi_window = "vi-window"


class FlyMethod(StrEnum):
    """The estimators fgslam fly can put in the loop (fgslam.control.fly.FLY_METHODS)."""

    __what__ = "method"
    isam2 = "isam2"
    fixed_lag = "fixed-lag"
    replace_ = "replace"
    ekf = "ekf"
    navdata = "navdata"


class OnlineMethod(StrEnum):
    """The smoothers of fgslam run (fgslam.backend.run.ONLINE_METHODS)."""

    __what__ = "method"
    fixed_lag = "fixed-lag"
    isam2 = "isam2"


class ReaderFormat(StrEnum):
    """The recording readers of fgslam.io.convert.open_recording (fgslam.drivers.DRIVERS but the live ardrone)."""

    __what__ = "recording format"
    log = "log"
    euroc = "euroc"
    tum = "tum"
    kitti = "kitti"
    rosbag = "rosbag"
    ulog = "ulog"
    mavlink = "mavlink"
    tud = "tud"
    cityu = "cityu"


class DriverName(StrEnum):
    """fgslam.drivers.DRIVERS: the live drivers and the recording readers."""

    __what__ = "driver"
    ardrone = "ardrone"
    mavlink = "mavlink"
    log = "log"
    euroc = "euroc"
    tum = "tum"
    kitti = "kitti"
    rosbag = "rosbag"
    ulog = "ulog"
    tud = "tud"
    cityu = "cityu"


class ExportFormat(StrEnum):
    """fgslam.io.export.FORMATS."""

    __what__ = "export format"
    ply = "ply"
    pcd = "pcd"
    colmap = "colmap"
    tum = "tum"
    kitti = "kitti"
    rrd = "rrd"
    rosbag2 = "rosbag2"


class BagStorage(StrEnum):
    """fgslam.io.rosbag2_export.STORAGES."""

    __what__ = "rosbag2 storage"
    sqlite3 = "sqlite3"
    mcap = "mcap"


class VideoChannel(StrEnum):
    """The AR.Drone's two cameras (ArdroneConfig.video_channel)."""

    __what__ = "video channel"
    front = "front"
    bottom = "bottom"


class PoseMessage(StrEnum):
    """fgslam.drivers.mavlink.driver.POSE_MESSAGES."""

    __what__ = "pose message"
    odometry = "odometry"
    vision_position_estimate = "vision_position_estimate"


class LocalFrame(StrEnum):
    """fgslam.drivers.mavlink.frames.LOCAL_FRAMES."""

    __what__ = "MAVLink frame"
    local_frd = "local_frd"
    local_ned = "local_ned"


class PaveHeader(StrEnum):
    """PaVE header sizes the fake drone can send (bytes)."""

    __what__ = "PaVE header size"
    h64 = "64"
    h68 = "68"


class BenchEngine(StrEnum):
    """Where fgslam bench runs its cells (fgslam.bench.engines.make_engine)."""

    __what__ = "engine"
    local = "local"
    ray = "ray"


__all__ = ["listed", "BagStorage", "BenchEngine", "DriverName", "ExportFormat", "LocalFrame", "Method", "PaveHeader",
           "PoseMessage", "ReaderFormat", "VideoChannel"]
