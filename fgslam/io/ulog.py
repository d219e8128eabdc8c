"""PX4 ULog files (``.ulg``) through pyulog, as a Driver.

==========================  ================================================================================
``sensor_combined``         IMU: ``gyro_rad``, ``accelerometer_m_s2`` (body FRD -> FLU)
``vehicle_attitude``        ATTITUDE: quaternion ``q`` (w, x, y, z) of ``R_ned_frd`` -> ZYX Euler of ``R_enu_flu``
``distance_sensor``         ALTITUDE: ``current_distance`` [m] (downward sensors, ``orientation`` 25, or all)
``vehicle_local_position``  GROUND_TRUTH (a *reference*: the autopilot's EKF, not mocap): ``x, y, z`` NED -> ENU,
                            orientation from ``vehicle_attitude`` interpolated (slerp) at its stamps
==========================  ================================================================================

Stamps are the messages' ``timestamp`` (µs since boot) in ns. A file pyulog cannot parse raises
:class:`DatasetError`; a file pyulog marks as corrupt (garbage appended, a cut) raises in strict mode and is
listed in ``problems`` otherwise, with everything pyulog could read kept.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path
from typing import Any

import numpy as np

from fgslam.errors import DatasetError
from fgslam.geometry import euler_from_rot, quat_wxyz_from_rot
from fgslam.io.datasets import RecordingReader
from fgslam.types import Attitude, GroundTruthPose, Imu, Sensor, SonarAltitude

TOPICS = ("sensor_combined", "vehicle_attitude", "distance_sensor", "vehicle_local_position")
R_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
R_FLU_FRD = np.diag([1.0, -1.0, -1.0])
DISTANCE_SENSOR_DOWNWARD = 25  # ROTATION_DOWNWARD_FACING


ULOG_MAGIC = b"ULog\x01\x12\x35"
ULOG_MESSAGE_TYPES = frozenset(b"BFIMPQARDLCSO")


def check_ulog_framing(data: bytes) -> str | None:
    """Walk the ULog message framing (``uint16 size, uint8 type, payload``); what is wrong, or None if intact.

    pyulog stops quietly at garbage or a cut; this says where: an unknown message type (garbage from that byte on)
    or a last message longer than what is left (a truncated file).
    """
    if len(data) < 16 or not data.startswith(ULOG_MAGIC):
        return "not a ULog (bad or short 16-byte header)"
    i = 16
    while i < len(data):
        if i + 3 > len(data):
            return f"file cut short: {len(data) - i} stray bytes at byte {i}"
        size = int.from_bytes(data[i:i + 2], "little")
        kind = data[i + 2]
        if kind not in ULOG_MESSAGE_TYPES:
            return (f"unknown message type 0x{kind:02x} at byte {i}: {len(data) - i} bytes of garbage or corruption "
                    "to the end")
        if i + 3 + size > len(data):
            return f"file cut short: the message at byte {i} needs {size} bytes, {len(data) - i - 3} are left"
        i += 3 + size
    return None


def _vec(d: dict[str, np.ndarray], name: str, n: int = 3) -> np.ndarray:
    return np.stack([np.asarray(d[f"{name}[{i}]"], dtype=float) for i in range(n)], axis=1)


class UlogReader(RecordingReader):
    """A PX4 ULog (see the module docstring for topics and frames). Raw per-topic counts are in ``summary()``."""

    name = "ulog"

    def __init__(self, path: str | Path, strict: bool = True) -> None:
        super().__init__(path, strict)
        try:
            from pyulog import ULog
        except ImportError as exc:  # an optional dependency (the [ulog] extra)
            raise DatasetError(self.path, "reading PX4 ULog needs pyulog: pip install 'fgslam[ulog]'") from exc

        if not self.path.is_file():
            raise DatasetError(self.path, "missing file")
        try:
            with contextlib.redirect_stdout(io.StringIO()) as out:
                ulog = ULog(str(self.path))
        except Exception as exc:  # pyulog raises plain Exception/struct.error/IndexError on bad files
            raise DatasetError(self.path, f"not a readable ULog ({type(exc).__name__}: {exc})") from exc
        framing = check_ulog_framing(self.path.read_bytes())
        if framing is not None:
            self._problem(DatasetError(self.path, framing))
        elif ulog.file_corruption:
            note = out.getvalue().strip().splitlines()
            self._problem(DatasetError(self.path, "corrupt data found by pyulog (garbage or a cut in the file); "
                                                  f"kept what was readable ({note[0] if note else 'no details'})"))
        self.source = f"PX4 ULog {self.path.name}"
        self.extra = {"ulog_version": ulog.get_version_info_str() or "",
                      "sys_name": str(ulog.msg_info_dict.get("sys_name", "")),
                      "ver_hw": str(ulog.msg_info_dict.get("ver_hw", "")),
                      "groundtruth_source": "vehicle_local_position (PX4 EKF estimate, a reference)"}
        data: dict[str, dict[str, np.ndarray]] = {}
        for d in ulog.data_list:
            key = d.name if d.multi_id == 0 else f"{d.name}_{d.multi_id}"
            self._count_messages(key, np.asarray(d.data["timestamp"], dtype=np.int64) * 1000)
            if d.name in TOPICS and d.name not in data:
                data[d.name] = d.data
        try:
            self._build(data)
        except KeyError as exc:
            raise DatasetError(self.path, f"field {exc.args[0]!r} missing from a PX4 topic") from exc
        if not self._data:
            raise DatasetError(self.path, f"none of {', '.join(TOPICS)} in the log")

    def _build(self, data: dict[str, dict[str, np.ndarray]]) -> None:
        if "sensor_combined" in data:
            d = data["sensor_combined"]
            t = np.asarray(d["timestamp"], dtype=np.int64) * 1000
            w = _vec(d, "gyro_rad") @ R_FLU_FRD.T
            a = _vec(d, "accelerometer_m_s2") @ R_FLU_FRD.T
            self._set_stream(Sensor.IMU, t, [Imu(*r) for r in np.hstack([w, a]).tolist()])
        t_att = q_enu = None
        if "vehicle_attitude" in data:
            d = data["vehicle_attitude"]
            t_att = np.asarray(d["timestamp"], dtype=np.int64) * 1000
            q = _vec(d, "q", 4)
            good = np.linalg.norm(q, axis=1) > 0.5
            from scipy.spatial.transform import Rotation

            R_ned_frd = Rotation.from_quat(q[good], scalar_first=True).as_matrix()
            R_enu_flu = R_ENU_NED @ R_ned_frd @ R_FLU_FRD
            t_att = t_att[good]
            q_enu = quat_wxyz_from_rot(R_enu_flu)
            rpy = euler_from_rot(R_enu_flu)
            self._set_stream(Sensor.ATTITUDE, t_att, [Attitude(*r) for r in rpy.tolist()])
        if "distance_sensor" in data:
            d = data["distance_sensor"]
            t = np.asarray(d["timestamp"], dtype=np.int64) * 1000
            dist = np.asarray(d["current_distance"], dtype=float)
            keep = np.isfinite(dist)
            if "orientation" in d and np.any(d["orientation"] == DISTANCE_SENSOR_DOWNWARD):
                keep &= d["orientation"] == DISTANCE_SENSOR_DOWNWARD
            self._set_stream(Sensor.ALTITUDE, t[keep], [SonarAltitude(v) for v in dist[keep].tolist()])
        if "vehicle_local_position" in data and t_att is not None and q_enu is not None and len(t_att) > 1:
            d = data["vehicle_local_position"]
            t = np.asarray(d["timestamp"], dtype=np.int64) * 1000
            p_ned = np.stack([np.asarray(d[k], dtype=float) for k in ("x", "y", "z")], axis=1)
            keep = np.all(np.isfinite(p_ned), axis=1) & (t >= t_att[0]) & (t <= t_att[-1])
            for flag in ("xy_valid", "z_valid"):
                if flag in d:
                    self.extra[f"local_position_{flag}_fraction"] = float(np.mean(np.asarray(d[flag]) != 0))
            from scipy.spatial.transform import Rotation, Slerp

            slerp = Slerp(t_att.astype(float), Rotation.from_quat(q_enu, scalar_first=True))
            q = slerp(t[keep].astype(float)).as_quat(scalar_first=True) if keep.any() else np.zeros((0, 4))
            p_enu = p_ned[keep] @ R_ENU_NED.T
            poses: list[Any] = [GroundTruthPose(*p, *qq) for p, qq in zip(p_enu.tolist(), q.tolist(), strict=True)]
            self._set_stream(Sensor.GROUND_TRUTH, t[keep], poses)


__all__ = ["TOPICS", "UlogReader"]
