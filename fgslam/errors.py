"""Typed errors. Every error a user can cause by bad input derives from :class:`FgslamError`.

The CLI turns any ``FgslamError`` into one line on stderr and exit code 1, never a traceback.
"""

from __future__ import annotations

from pathlib import Path


class FgslamError(Exception):
    """Base class of every error caused by bad input, configuration or environment."""


class LogFormatError(FgslamError):
    """A log folder or one of its files is missing or malformed.

    ``path`` names the file, ``line`` the 1-based line number when the problem is in a row.
    """

    def __init__(self, path: str | Path, message: str, line: int | None = None) -> None:
        self.path = Path(path)
        self.line = line
        self.reason = message
        where = f"{self.path}:{line}" if line is not None else f"{self.path}"
        super().__init__(f"{where}: {message}")


class ConfigError(FgslamError):
    """A configuration file or value is invalid; the message names the bad key."""


class TrajectoryError(FgslamError):
    """A trajectory file (TUM/KITTI/...) is missing or malformed."""

    def __init__(self, path: str | Path, message: str, line: int | None = None) -> None:
        self.path = Path(path)
        self.line = line
        where = f"{self.path}:{line}" if line is not None else f"{self.path}"
        super().__init__(f"{where}: {message}")


class ScenarioError(FgslamError):
    """An unknown scenario name or an invalid scenario/trajectory request."""


class FrontendError(FgslamError):
    """Bad input to the visual front-end: an image of the wrong size or type, a bad calibration file."""


class SmootherProcessError(FgslamError):
    """The smoother's child process (``backend.process``) could not be started, died, or stopped answering."""


class FrontendProcessError(FgslamError):
    """The front-end's child process (``frontend.process``) could not be started, died, or stopped answering.

    Not a :class:`FrontendError`: it is no bad frame to skip, the front-end is gone.
    """


class DriverError(FgslamError):
    """A vehicle driver cannot connect, lost its link, or was given bad options."""


class DriverCommandError(DriverError):
    """A flight command (take-off, land, emergency) was not confirmed by the vehicle's state in time."""


class NavdataError(DriverError):
    """An AR.Drone navdata datagram is malformed (base of the specific navdata errors)."""


class NavdataHeaderError(NavdataError):
    """A navdata datagram does not start with the 0x55667788/0x55667789 magic."""


class NavdataTruncatedError(NavdataError):
    """A navdata datagram or one of its options ends before its declared size."""


class NavdataOptionError(NavdataError):
    """A navdata option has an impossible size, or the datagram has no checksum option."""


class NavdataChecksumError(NavdataError):
    """The checksum option does not match the sum of the bytes before it."""


class PaveError(DriverError):
    """A PaVE video frame header is malformed or its H.264 payload cannot be decoded."""


class MavlinkError(FgslamError):
    """A MAVLink link, byte stream or message is unusable (base of the specific MAVLink errors)."""


class MavlinkFrameError(MavlinkError):
    """Bytes that are not a valid MAVLink frame: bad start marker, length, CRC, signature or incompat flags."""


class MavlinkMessageError(MavlinkError):
    """A well-framed MAVLink message whose content cannot be used (non-finite values, zero quaternion, ...)."""


class MavlinkConnectionError(MavlinkError):
    """A MAVLink connection cannot be opened, or no autopilot heartbeat arrived in time."""


class CameraSourceError(FgslamError):
    """A camera source (device, video file, RTSP stream, log) cannot be opened or read."""


class LogWriteError(FgslamError):
    """A log (or run folder) cannot be written: a full disk, a file-size limit, a read-only folder."""


class DatasetError(FgslamError):
    """A dataset file (EuRoC/TUM/KITTI folder, ROS bag, ULog, .mat) is missing, truncated or malformed.

    ``path`` names the file, ``reason`` says what is wrong with it.
    """

    def __init__(self, path: str | Path, message: str) -> None:
        self.path = Path(path)
        self.reason = message
        super().__init__(f"{self.path}: {message}")


class SuiteError(ConfigError):
    """A ``fgslam bench`` suite file is invalid; the message names the file and the bad key."""


class SplitError(SuiteError):
    """Tuning and evaluation mixed: a tuning run asked for an evaluation set, or the two sets share a flight."""


class CalibrationError(FgslamError):
    """``fgslam calibrate`` cannot calibrate: no images, a bad --board, no board found, too few good views."""


class MapMergeError(FgslamError):
    """Maps that cannot be merged at all: another camera or descriptor type, no descriptors, fewer than two."""


class MissionError(ConfigError):
    """A mission file (``fgslam fly --mission``) is missing or malformed; the message names the bad key."""


class FlightAbort(FgslamError):
    """A flight under fgslam's control was ended early (and landed): the estimate failed, a step timed out, ..."""
