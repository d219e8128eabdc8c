"""The TU Delft AR.Drone 2.0 flight with OptiTrack (``getExpData10_29_25.mat``, tud-cor/ardrone2_dem_filter).

The file is a MATLAB v5 struct ``topicsOut`` of ROS topics recorded with ardrone_autonomy and mocap_optitrack;
arrays are (components x N), stamps ``stampTime`` are UNIX seconds (header stamps, one ROS clock):

================  ==========================================================================================
``ardroneNav``    ``vLin`` mm/s body, ``rot`` deg (rotX, rotY, rotZ), ``altd`` mm -> NAVDATA, ATTITUDE, ALTITUDE
``ardroneImu``    ``vAng`` rad/s, ``aLin`` m/s^2 (``ardrone_base_link``, REP-103 FLU) -> IMU
``optitrack``     ``pos`` m, ``orient`` quaternion **(x, y, z, w)**, 120 Hz, world z up -> GROUND_TRUTH
``ardroneOdom``   the driver's ``/ardrone/odometry`` (integrated navdata velocities) -> :meth:`reference`
================  ==========================================================================================

Frames, checked against OptiTrack on this flight (``benchmarks/noise_models.py``): ardrone_autonomy publishes
navdata velocities in the body FLU frame (``vx`` forward, ``vy`` left; correlation with the mocap body velocity
+0.95 / +0.98, scale 0.73 / 0.84, cross-axis correlation below 0.07), ``rotX/rotY/rotZ`` as roll / pitch / yaw
of ``R_world_body`` (ZYX, yaw counter-clockwise positive: its rate correlates positively with mocap's), and the
IMU with +9.1 m/s^2 on z in hover. So the reader only converts units (mm -> m, mm/s -> m/s, deg -> rad), and
removes the yaw re-references of the AR.Drone (``remove_yaw_steps``: a -143.5 deg step between two samples 9 ms
apart at take-off on this flight), which would otherwise turn every later navdata velocity of every method.
``altd`` is the onboard altitude estimate built from the sonar; it is both ``Navdata.altitude_m`` and the
ALTITUDE stream (the raw sonar range is not in the file).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from fgslam.backend.dead_reckoning import remove_yaw_steps
from fgslam.errors import DatasetError
from fgslam.io.datasets import RecordingReader
from fgslam.types import Attitude, GroundTruthPose, Imu, Navdata, Sensor, SonarAltitude, Trajectory

# topic -> fields the reader needs
TUD_FIELDS: dict[str, tuple[str, ...]] = {
    "ardroneNav": ("stampTime", "vLin", "rot", "altd"),
    "ardroneImu": ("stampTime", "aLin", "vAng"),
    "optitrack": ("stampTime", "pos", "orient"),
    "ardroneOdom": ("stampTime", "pos", "orient"),
}
MM_PER_M = 1000.0


def load_mat(path: str | Path) -> dict[str, Any]:
    """``scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False)``; :class:`DatasetError` if unreadable."""
    import scipy.io

    p = Path(path)
    if not p.is_file():
        raise DatasetError(p, "missing file")
    try:
        return scipy.io.loadmat(p, squeeze_me=True, struct_as_record=False)
    except Exception as exc:  # scipy raises ValueError, TypeError, OSError, zlib.error... on truncated files
        raise DatasetError(p, f"not a readable MATLAB .mat file ({type(exc).__name__}: {exc})") from exc


def stamps_ns(t_s: np.ndarray) -> np.ndarray:
    """UNIX seconds (float) to int64 ns, rounded to the microsecond the bag stored."""
    return (np.round(np.asarray(t_s, dtype=float) * 1e6).astype(np.int64)) * 1000


def is_tud_mat(path: str | Path) -> bool:
    """Whether ``path`` is a ``.mat`` holding a ``topicsOut`` struct (the TU Delft layout)."""
    p = Path(path)
    if not (p.is_file() and p.suffix.lower() == ".mat"):
        return False
    try:
        import scipy.io

        return "topicsOut" in {name for name, *_ in scipy.io.whosmat(p)}
    except Exception:
        return False


class TudFlightReader(RecordingReader):
    """Reader of the TU Delft AR.Drone 2.0 flight ``.mat`` (see the module docstring for streams and frames).

    A missing topic or field, or arrays of the wrong shape, raise :class:`DatasetError` naming the file and the
    field; with ``strict=False`` that stream is left out (listed in :attr:`problems`) and the rest is read.
    """

    name = "tud"

    def __init__(self, path: str | Path, strict: bool = True) -> None:
        super().__init__(path, strict)
        self.yaw_steps = 0  # navdata yaw re-references removed
        mat = load_mat(self.path)
        if "topicsOut" not in mat:
            raise DatasetError(self.path, "no 'topicsOut' struct (is this getExpData*.mat of ardrone2_dem_filter?)")
        topics = mat["topicsOut"]
        self.source = f"TU Delft AR.Drone 2.0 flight {self.path.name} (tud-cor/ardrone2_dem_filter)"
        self.extra = {"groundtruth_source": "OptiTrack 120 Hz (mocap_optitrack)",
                      "reference_source": "/ardrone/odometry (ardrone_autonomy)"}
        nav = self._topic(topics, "ardroneNav")
        if nav is not None:
            self._read_navdata(nav)
        imu = self._topic(topics, "ardroneImu")
        if imu is not None:
            t, w, a = imu["stampTime"], imu["vAng"], imu["aLin"]
            self._set_stream(Sensor.IMU, t, [Imu(*r) for r in np.hstack([w.T, a.T]).tolist()])
        opt = self._topic(topics, "optitrack")
        if opt is not None:
            t, pos, q = opt["stampTime"], opt["pos"].T, opt["orient"].T[:, [3, 0, 1, 2]]
            good = self._unit_quaternions(q, "optitrack.orient")
            self._set_stream(Sensor.GROUND_TRUTH, t[good],
                             [GroundTruthPose(*p, *qq) for p, qq in zip(pos[good].tolist(), q[good].tolist(),
                                                                         strict=True)])
        odom = self._topic(topics, "ardroneOdom")
        if odom is not None:
            q = odom["orient"].T[:, [3, 0, 1, 2]]
            good = self._unit_quaternions(q, "ardroneOdom.orient")
            q = q[good] / np.linalg.norm(q[good], axis=1, keepdims=True)
            self._reference = Trajectory(odom["stampTime"][good], odom["pos"].T[good], q, name="ardrone_odometry")
        if not self._data:
            raise DatasetError(self.path, "no usable topic (ardroneNav, ardroneImu, optitrack)")

    def _read_navdata(self, nav: dict[str, np.ndarray]) -> None:
        t = nav["stampTime"]
        v_mps = nav["vLin"].T / MM_PER_M
        rpy_rad = np.radians(nav["rot"].T)
        rpy_rad[:, 2], self.yaw_steps = remove_yaw_steps(t, rpy_rad[:, 2])
        alt_m = nav["altd"].astype(float) / MM_PER_M
        rows = np.hstack([v_mps, rpy_rad, alt_m[:, None]]).tolist()
        self._set_stream(Sensor.NAVDATA, t, [Navdata(*r) for r in rows])
        self._set_stream(Sensor.ATTITUDE, t, [Attitude(*r) for r in rpy_rad.tolist()])
        self._set_stream(Sensor.ALTITUDE, t, [SonarAltitude(a) for a in alt_m.tolist()])

    def _unit_quaternions(self, q: np.ndarray, what: str) -> np.ndarray:
        norms = np.linalg.norm(q, axis=1)
        good = np.isfinite(norms) & (np.abs(norms - 1.0) < 1e-3)
        if not good.all():
            self._problem(DatasetError(self.path, f"{what}: {int((~good).sum())} non-unit quaternions (skipped)"))
        return good

    def _topic(self, topics: Any, name: str) -> dict[str, np.ndarray] | None:
        """The fields of one topic as float arrays, time-stamped in int ns; None (lenient) if missing or bad."""
        try:
            if not hasattr(topics, name):
                raise DatasetError(self.path, f"topicsOut.{name} is missing")
            topic = getattr(topics, name)
            out: dict[str, np.ndarray] = {}
            for field in TUD_FIELDS[name]:
                if not hasattr(topic, field):
                    raise DatasetError(self.path, f"topicsOut.{name}.{field} is missing")
                out[field] = np.asarray(getattr(topic, field), dtype=float)
            n = out["stampTime"].size
            for field, arr in out.items():
                if arr.shape[-1] != n or arr.ndim > 2:
                    raise DatasetError(self.path, f"topicsOut.{name}.{field} has shape {arr.shape}, "
                                                  f"expected (k, {n}) like stampTime")
            finite = np.isfinite(out["stampTime"])
            for arr in out.values():
                finite &= np.all(np.isfinite(arr.reshape(-1, n)), axis=0)
            if not finite.all():
                self._problem(DatasetError(self.path, f"topicsOut.{name}: {int((~finite).sum())} samples with "
                                                      "non-finite values (skipped)"))
            out = {k: v[..., finite] for k, v in out.items()}
            out["stampTime"] = stamps_ns(out["stampTime"])
        except DatasetError as exc:
            self._problem(exc)
            return None
        self._count_messages(name, out["stampTime"])
        return out


def read_noise_tests(folder: str | Path) -> dict[str, np.ndarray]:
    """The static recordings beside the flight: OptiTrack z (``optitrackNoiseTest.mat``: ``time`` s, ``z`` m) and
    the AR.Drone gyro (``ardroneImuNoiseTest.mat``: ``time*`` s, ``x*`` rad/s); keys ``<file stem>.<variable>``."""
    out: dict[str, np.ndarray] = {}
    for name in ("optitrackNoiseTest.mat", "ardroneImuNoiseTest.mat"):
        mat = load_mat(Path(folder) / name)
        for k, v in mat.items():
            if not k.startswith("__"):
                out[f"{Path(name).stem}.{k}"] = np.asarray(v, dtype=float)
    return out


__all__ = ["MM_PER_M", "TUD_FIELDS", "TudFlightReader", "is_tud_mat", "load_mat", "read_noise_tests", "stamps_ns"]
