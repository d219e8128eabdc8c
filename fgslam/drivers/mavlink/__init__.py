"""MAVLink autopilot driver (pymavlink): live links, ``.tlog`` replay, and every NED/FRD conversion in one place.

Modules: :mod:`.frames` (NED/FRD <-> fgslam frames and units, ODOMETRY fields: every conversion, nowhere
else), :mod:`.clock` (TIMESYNC / ``time_boot`` / ``time_usec`` mapping to our clock), :mod:`.decoder` (bytes ->
measurements, the streams each message feeds), :mod:`.driver` (:class:`MavlinkDriver`, the live link),
:mod:`.tlog` (``.tlog`` framing, :class:`MavlinkLogReader`). The public names are re-exported here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fgslam.drivers.mavlink.clock import UNIX_EPOCH_THRESHOLD_US, ClockMapper, WindowedClock
from fgslam.drivers.mavlink.decoder import MavlinkDecoder
from fgslam.drivers.mavlink.driver import DEFAULT_RATES_HZ, POSE_MESSAGES, MavlinkDriver
from fgslam.drivers.mavlink.driver import _TimeOrderBuffer as _TimeOrderBuffer  # tests/test_pipeline_faults.py
from fgslam.drivers.mavlink.frames import (
    CM_TO_M,
    LOCAL_FRAMES,
    MG_TO_MPS2,
    MRAD_TO_RAD,
    R_ENU_NED,
    R_FLU_FRD,
    STANDARD_GRAVITY_MPS2,
    OdometryFields,
    body_velocity_from_flow,
    covariance_from_urt21,
    distance_cm_to_m,
    enu_to_ned,
    euler_enu_flu_from_ned_frd,
    euler_ned_frd_from_enu_flu,
    flow_from_body_velocity,
    flu_to_frd,
    frd_to_flu,
    ned_to_enu,
    odometry_fields,
    pose_from_odometry,
    quat_enu_flu_from_ned_frd,
    quat_ned_frd_from_enu_flu,
    rot_enu_flu_from_ned_frd,
    rot_ned_frd_from_enu_flu,
    urt21_from_covariance,
)
from fgslam.drivers.mavlink.tlog import MavlinkLogReader, frame_length, iter_tlog


def open_mavlink(connection: str = "udpin:0.0.0.0:14550", **kwargs: Any) -> MavlinkDriver | MavlinkLogReader:
    """A :class:`MavlinkLogReader` for an existing ``.tlog`` file, else a live :class:`MavlinkDriver`."""
    p = Path(connection)
    if p.suffix.lower() == ".tlog" and p.is_file():
        return MavlinkLogReader(p, **kwargs)
    return MavlinkDriver(connection, **kwargs)


__all__ = [
    "CM_TO_M", "DEFAULT_RATES_HZ", "LOCAL_FRAMES", "MG_TO_MPS2", "MRAD_TO_RAD", "POSE_MESSAGES", "R_ENU_NED",
    "R_FLU_FRD", "STANDARD_GRAVITY_MPS2", "UNIX_EPOCH_THRESHOLD_US", "ClockMapper", "MavlinkDecoder",
    "MavlinkDriver", "MavlinkLogReader", "OdometryFields", "WindowedClock", "body_velocity_from_flow",
    "covariance_from_urt21", "distance_cm_to_m", "enu_to_ned", "euler_enu_flu_from_ned_frd",
    "euler_ned_frd_from_enu_flu", "flow_from_body_velocity", "flu_to_frd", "frame_length", "frd_to_flu",
    "iter_tlog", "ned_to_enu", "odometry_fields", "open_mavlink", "pose_from_odometry", "quat_enu_flu_from_ned_frd",
    "quat_ned_frd_from_enu_flu", "rot_enu_flu_from_ned_frd", "rot_ned_frd_from_enu_flu", "urt21_from_covariance",
]
