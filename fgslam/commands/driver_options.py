"""The driver options of ``fgslam run`` and ``fgslam record``: typed, with units and defaults, one --help panel
per driver.

The defaults shown are the drivers' own (tests/test_cli.py checks them against ArdroneConfig and MavlinkDriver);
only the options given on the command line reach the driver (:func:`driver_kwargs`), so a driver's own default
applies otherwise and an option of another driver is an error. Options not declared here (``--reorder-s``,
``--queue-size`` ...) still go to the driver as keywords (:func:`parse_driver_options`).
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer

from fgslam.commands.choices import DriverName, LocalFrame, PoseMessage, VideoChannel

ARDRONE_PANEL = "AR.Drone driver (--driver ardrone)"
MAVLINK_PANEL = "MAVLink driver (--driver mavlink)"
RECORDING_PANEL = "Recorded data (--driver log, euroc, tum, kitti, rosbag, ulog, tud)"

# the recording readers among the drivers: they read a path
RECORDING_DRIVERS: tuple[str, ...] = ("log", "euroc", "tum", "kitti", "rosbag", "ulog", "tud", "cityu")

Driver = Annotated[DriverName, typer.Option(
    "--driver", "-d", metavar="DRIVER", help="A live vehicle (ardrone, mavlink) or a recording read as if live "
                                             f"({', '.join(RECORDING_DRIVERS)}).")]

Host = Annotated[str, typer.Option("--host", help="The drone's IP address (its own Wi-Fi access point).",
                                   rich_help_panel=ARDRONE_PANEL)]
PortBase = Annotated[int | None, typer.Option(
    "--port-base", help="Set the three ports at once: navdata BASE (UDP), video BASE+1 (TCP), AT BASE+2 (UDP); "
                        "e.g. 47554 for a fake-drone.", rich_help_panel=ARDRONE_PANEL)]
NavdataPort = Annotated[int, typer.Option("--navdata-port", help="Navdata UDP port.", rich_help_panel=ARDRONE_PANEL)]
VideoPort = Annotated[int, typer.Option("--video-port", help="Video (PaVE/H.264) TCP port.",
                                        rich_help_panel=ARDRONE_PANEL)]
AtPort = Annotated[int, typer.Option("--at-port", help="AT command UDP port.", rich_help_panel=ARDRONE_PANEL)]
Video = Annotated[bool, typer.Option("--video/--no-video", help="Receive the video stream (--no-video: navdata "
                                     "only).", rich_help_panel=ARDRONE_PANEL)]
VideoColor = Annotated[bool, typer.Option("--video-color/--no-video-color", help="Decode the camera to BGR "
                                          "pictures instead of its gray luma plane (what the front-end uses; "
                                          "color doubles the log's image cost).", rich_help_panel=ARDRONE_PANEL)]
NavdataDemo = Annotated[bool, typer.Option("--navdata-demo/--no-navdata-demo", help="The drone's reduced "
                                           "navdata_demo mode (15 Hz) instead of the full navdata at 200 Hz.",
                                           rich_help_panel=ARDRONE_PANEL)]
Channel = Annotated[VideoChannel | None, typer.Option("--video-channel", help="Switch the drone to this camera "
                                                      "(default: leave it as it is).", rich_help_panel=ARDRONE_PANEL)]
ConnectTimeout = Annotated[float, typer.Option("--connect-timeout-s", help="Fail when no navdata has come this "
                                               "many seconds after connecting.", rich_help_panel=ARDRONE_PANEL)]
NavdataTimeout = Annotated[float, typer.Option("--navdata-timeout-s", help="Reconnect after this many seconds of "
                                               "navdata silence.", rich_help_panel=ARDRONE_PANEL)]

Connection = Annotated[str, typer.Option(
    "--connection", help="pymavlink connection string: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, a serial "
                         "device (with --baud), or a .tlog file to replay.", rich_help_panel=MAVLINK_PANEL)]
Baud = Annotated[int, typer.Option("--baud", help="Serial baud rate (serial connections only).",
                                   rich_help_panel=MAVLINK_PANEL)]
SourceSystem = Annotated[int, typer.Option("--source-system", help="fgslam's MAVLink system id.",
                                           rich_help_panel=MAVLINK_PANEL)]
SourceComponent = Annotated[int, typer.Option("--source-component", help="fgslam's MAVLink component id (197: "
                                              "MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY).", rich_help_panel=MAVLINK_PANEL)]
PoseMsg = Annotated[PoseMessage, typer.Option("--pose-message", help="How the fused pose is sent back to the "
                                              "autopilot.", rich_help_panel=MAVLINK_PANEL)]
Frame = Annotated[LocalFrame, typer.Option("--frame", help="The local frame of the pose sent back.",
                                           rich_help_panel=MAVLINK_PANEL)]
HeartbeatTimeout = Annotated[float, typer.Option("--heartbeat-timeout-s", help="Fail when no autopilot heartbeat "
                                                 "has come this many seconds after connecting.",
                                                 rich_help_panel=MAVLINK_PANEL)]
IdleTimeout = Annotated[float, typer.Option("--idle-timeout-s", help="End the stream after this many seconds "
                                            "without a message.", rich_help_panel=MAVLINK_PANEL)]

RecordingPath = Annotated[Path | None, typer.Option("--path", help="The recording to read: a log folder, or what "
                                                    "the reader takes (see convert).", rich_help_panel=RECORDING_PANEL)]
Lenient = Annotated[bool, typer.Option("--lenient", help="Skip unreadable parts of the recording instead of failing.",
                                       rich_help_panel=RECORDING_PANEL)]

# option name -> the drivers that take it, and the driver keyword it becomes (None: the option's own name)
_OWNERS: dict[str, tuple[tuple[str, ...], str | None]] = {
    **{k: (("ardrone",), None) for k in ("host", "port_base", "navdata_port", "video_port", "at_port", "video",
                                         "video_color", "navdata_demo", "video_channel", "connect_timeout_s",
                                         "navdata_timeout_s")},
    **{k: (("mavlink",), None) for k in ("connection", "baud", "source_system", "source_component", "pose_message",
                                         "frame", "heartbeat_timeout_s", "idle_timeout_s")},
    "path": (RECORDING_DRIVERS, None),
    "lenient": (RECORDING_DRIVERS, "strict"),
}

# the defaults shown in --help: the drivers' own (checked by tests/test_cli.py)
ARDRONE_DEFAULTS: dict[str, Any] = {"host": "192.168.1.1", "navdata_port": 5554, "video_port": 5555, "at_port": 5556,
                                    "video": True, "video_color": False, "navdata_demo": False,
                                    "connect_timeout_s": 5.0, "navdata_timeout_s": 0.5}
MAVLINK_DEFAULTS: dict[str, Any] = {"connection": "udpin:0.0.0.0:14550", "baud": 115200, "source_system": 1,
                                    "source_component": 197, "pose_message": PoseMessage.odometry,
                                    "frame": LocalFrame.local_frd, "heartbeat_timeout_s": 10.0,
                                    "idle_timeout_s": 5.0}


def driver_kwargs(ctx: typer.Context, driver: str, extra: list[str]) -> dict[str, Any]:
    """The keywords to open ``driver`` with: the declared driver options given on the command line (read from
    ``ctx.params``), then the undeclared ``extra`` ones. Raises FgslamError for an option of another driver, or a
    recording driver without --path."""
    from fgslam.errors import FgslamError

    out: dict[str, Any] = {}
    for name in _OWNERS:
        value = ctx.params.get(name)
        source = ctx.get_parameter_source(name)
        if source is None or source.name not in ("COMMANDLINE", "ENVIRONMENT"):
            continue  # not given: the driver's own default
        owners, keyword = _OWNERS[name]
        if driver not in owners:
            flag = "--" + name.replace("_", "-")
            raise FgslamError(f"{flag} is an option of --driver {' / '.join(owners)}, not of --driver {driver}")
        if name == "lenient":
            value = not value
        out[keyword or name] = value.value if isinstance(value, Enum) else value
    for key, value in parse_driver_options(extra).items():
        out.setdefault(key, value)
    if driver in RECORDING_DRIVERS:
        path = out.pop("path", None)
        if path is None:
            raise FgslamError(f"--driver {driver} reads a recording: give it with --path")
        out = {"path": str(path), **out}
    return out


__all__ = ["ARDRONE_DEFAULTS", "ARDRONE_PANEL", "MAVLINK_DEFAULTS", "MAVLINK_PANEL", "RECORDING_DRIVERS",
           "RECORDING_PANEL", "driver_kwargs"]


def parse_driver_options(args: list[str]) -> dict[str, Any]:
    """``--key value``, ``--key=value``, ``--flag`` and ``--no-flag`` to driver kwargs (dashes -> underscores).

    Values read as int, then float, then ``true``/``false``, else stay strings (``udpin:0.0.0.0:14550``).
    """
    from fgslam.errors import FgslamError

    out: dict[str, Any] = {}
    i = 0
    while i < len(args):
        tok = args[i]
        if not tok.startswith("--") or len(tok) < 3:
            raise FgslamError(f"unexpected argument {tok!r} (driver options are --name value)")
        key, eq, val = tok[2:].partition("=")
        value: Any
        if eq:
            value = val
        elif i + 1 < len(args) and not args[i + 1].startswith("--"):
            value = args[i + 1]
            i += 1
        elif key.startswith("no-"):
            key, value = key[3:], False
        else:
            value = True
        if isinstance(value, str):
            value = _coerce(value)
        out[key.replace("-", "_")] = value
        i += 1
    return out


def _coerce(text: str) -> Any:
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    return text
