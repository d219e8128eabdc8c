"""Readers of public datasets as :class:`~fgslam.drivers.base.Driver` objects.

Image-only readers (the front-end's):

* :class:`EurocCameraReader`: an EuRoC/ASL ``mav0/cam0`` folder (``data.csv`` + ``data/*.png``), camera and
  ``T_body_cam`` from its ``sensor.yaml``; ground truth from an optional TUM file.
* :class:`KittiOdometryReader`: a KITTI odometry sequence folder (``image_0/`` or ``image_l/`` PNGs,
  ``calib.txt``, optional ``times.txt`` and ``poses.txt``); frames without ``times.txt`` are at 10 Hz.

Full readers (every stream, our frames: world z up, body FLU), all :class:`RecordingReader` subclasses:

* :class:`EurocReader`: cam0 + imu0 + ground truth (``state_groundtruth_estimate0``, ``vicon0`` or a TUM file);
  the ADIS16448 frame (x up, y right, z forward) is turned into FLU by a fixed axis permutation.
* :class:`TumReader`: a TUM RGB-D/mono folder (``rgb.txt``, ``groundtruth.txt``) or a bare trajectory file
  (TUM / KITTI / EuRoC); the optical camera frame is turned into FLU.
* :class:`KittiReader`: a KITTI odometry sequence with the camera poses turned into a FLU body in a z-up world.

ROS bags, PX4 ULogs and the TU Delft AR.Drone ``.mat`` live in :mod:`fgslam.io.rosbag`, :mod:`fgslam.io.ulog`,
:mod:`fgslam.io.tud` and share :class:`RecordingReader`.
"""

from __future__ import annotations

import csv
import re
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fgslam.drivers.base import FileReplay
from fgslam.errors import DatasetError, FgslamError, LogFormatError, TrajectoryError
from fgslam.frontend.camera import CameraModel
from fgslam.geometry import R_BODY_CAM_FRONT, make_T, quat_wxyz_from_rot, rot_from_quat_wxyz
from fgslam.types import (
    CameraFrame,
    CameraIntrinsics,
    GroundTruthPose,
    Imu,
    Measurement,
    Payload,
    Sensor,
    Trajectory,
    s_to_ns,
)


def read_image_file(path: Path) -> np.ndarray:
    """An 8-bit gray or BGR image; :class:`LogFormatError` if missing or corrupt."""
    if not path.is_file():
        raise LogFormatError(path, "missing image")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise LogFormatError(path, "corrupt or unreadable image")
    if img.dtype != np.uint8 or img.ndim not in (2, 3):
        raise LogFormatError(path, f"image must be 8-bit gray or BGR, got {img.dtype} {img.shape}")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return img


class _ImageDriver:
    """Shared Driver plumbing: ``_frames`` is a list of (t_ns, path)."""

    name = "images"
    camera: CameraModel
    T_body_cam: np.ndarray
    _frames: list[tuple[int, Path]]

    def __init__(self, strict: bool = True) -> None:
        self.strict = strict
        self.problems: list[LogFormatError] = []

    def open(self) -> None:
        """Nothing to open: the index was read when the reader was made."""

    def close(self) -> None:
        """Nothing to release."""

    def __enter__(self) -> _ImageDriver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self._frames)

    def times(self) -> np.ndarray:
        """Image timestamps (int64 ns)."""
        return np.array([t for t, _ in self._frames], dtype=np.int64)

    def stream(self) -> Iterator[Measurement]:
        """One :class:`~fgslam.types.CameraFrame` measurement per image, in time order."""
        for t_ns, path in self._frames:
            try:
                img = read_image_file(path)
            except LogFormatError as exc:
                if self.strict:
                    raise
                self.problems.append(exc)
                continue
            yield Measurement(t_ns, Sensor.CAMERA, CameraFrame(img, "cam0", str(path)))

    def send_pose(self, *args: object, **kwargs: object) -> None:
        """A dataset has nobody to send a pose to."""
        return None


class EurocCameraReader(_ImageDriver):
    """EuRoC/ASL ``mav0/cam0`` images. ``path`` is the sequence folder (holding ``mav0/``) or ``mav0/cam0``."""

    name = "euroc"

    def __init__(self, path: str | Path, groundtruth_tum: str | Path | None = None, strict: bool = True) -> None:
        super().__init__(strict)
        p = Path(path)
        cam_dir = p if (p / "sensor.yaml").is_file() and (p / "data.csv").is_file() else p / "mav0" / "cam0"
        if not (cam_dir / "data.csv").is_file():
            raise LogFormatError(cam_dir / "data.csv", "missing file (is this an EuRoC sequence?)")
        self.path = cam_dir
        self.camera, self.T_body_cam = CameraModel.from_euroc_yaml(cam_dir / "sensor.yaml")
        self._frames = []
        with (cam_dir / "data.csv").open(newline="") as f:
            for line, row in enumerate(csv.reader(f), start=1):
                if not row or row[0].lstrip().startswith("#"):
                    continue
                try:
                    self._frames.append((int(row[0]), cam_dir / "data" / row[1].strip()))
                except (ValueError, IndexError):
                    err = LogFormatError(cam_dir / "data.csv", f"bad row {row}", line)
                    if strict:
                        raise err from None
                    self.problems.append(err)
        self._gt_path = Path(groundtruth_tum) if groundtruth_tum is not None else None

    def ground_truth(self) -> Trajectory | None:
        """The TUM ground truth given at construction (``t x y z qx qy qz qw``, seconds), or None."""
        if self._gt_path is None:
            return None
        rows = np.loadtxt(self._gt_path, comments="#")
        return Trajectory((rows[:, 0] * 1e9).round().astype(np.int64), rows[:, 1:4], rows[:, [7, 4, 5, 6]],
                          name="groundtruth")


class KittiOdometryReader(_ImageDriver):
    """KITTI odometry sequence: left gray images (``image_0/`` or ``image_l/``), ``calib.txt`` P0."""

    name = "kitti"

    def __init__(self, path: str | Path, rate_hz: float = 10.0, strict: bool = True) -> None:
        super().__init__(strict)
        p = Path(path)
        img_dir = next((p / d for d in ("image_0", "image_l") if (p / d).is_dir()), None)
        if img_dir is None:
            raise LogFormatError(p, "no image_0/ or image_l/ folder (is this a KITTI odometry sequence?)")
        files = sorted(img_dir.glob("*.png"))
        if not files:
            raise LogFormatError(img_dir, "no PNG images")
        self.path = p
        first = read_image_file(files[0])
        times_file = p / "times.txt"
        if times_file.is_file():
            t_s = np.loadtxt(times_file).reshape(-1)
            if len(t_s) != len(files):
                raise LogFormatError(times_file, f"{len(t_s)} times for {len(files)} images")
        else:
            t_s = np.arange(len(files)) / rate_hz
        self._frames = [(s_to_ns(float(t)), f) for t, f in zip(t_s, files, strict=True)]
        self.camera = CameraModel.from_kitti_calib(p / "calib.txt", first.shape[1], first.shape[0], 0, rate_hz)
        self.T_body_cam = np.eye(4)

    def ground_truth(self) -> Trajectory | None:
        """``poses.txt`` (3x4 camera-to-first-camera per line) as a trajectory of the camera (= body), or None."""
        f = self.path / "poses.txt"
        if not f.is_file():
            return None
        P = np.loadtxt(f).reshape(-1, 3, 4)
        n = min(len(P), len(self._frames))
        return Trajectory(self.times()[:n], P[:n, :, 3], quat_wxyz_from_rot(P[:n, :, :3]), name="groundtruth")


# -- full readers -----------------------------------------------------------------------------------------

ImageLoader = Callable[[], np.ndarray]
"""Loads one image on demand (8-bit gray or BGR); raises a :class:`~fgslam.errors.FgslamError` if it cannot."""


# Fixed re-labellings of sensor axes into body FLU (columns: the sensor axes expressed in FLU).
# Optical camera (x right, y down, z forward) -> FLU, the camera itself being the body (KITTI, TUM).
R_FLU_OPTICAL = R_BODY_CAM_FRONT.copy()
# EuRoC's ADIS16448 / body frame: x up, y right, z forward (from cam0's T_BS and gravity on +x at rest).
R_FLU_EUROC_IMU = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])


def rebody_trajectory(traj: Trajectory, R_body_sensor: np.ndarray, R_world_oldworld: np.ndarray | None = None,
                      name: str | None = None) -> Trajectory:
    """``T_world_body = R_world_oldworld @ T_oldworld_sensor @ R_sensor_body`` for every pose (rotations only).

    ``R_body_sensor`` maps sensor-frame coordinates to the new body frame (a fixed axis relabelling).
    """
    Rw = np.eye(3) if R_world_oldworld is None else np.asarray(R_world_oldworld, dtype=float)
    R = rot_from_quat_wxyz(traj.quats_wxyz).reshape(-1, 3, 3)
    R_new = Rw @ R @ np.asarray(R_body_sensor, dtype=float).T
    p_new = traj.positions_m @ Rw.T
    q = quat_wxyz_from_rot(R_new) if len(traj) else np.zeros((0, 4))
    return Trajectory(traj.t_ns, p_new, q, name=name if name is not None else traj.name)


def trajectory_poses(traj: Trajectory) -> list[GroundTruthPose]:
    """One :class:`GroundTruthPose` per trajectory sample."""
    return [GroundTruthPose(*p, *q) for p, q in zip(traj.positions_m.tolist(), traj.quats_wxyz.tolist(), strict=True)]


def _stats(t_ns: np.ndarray) -> dict[str, Any]:
    n = len(t_ns)
    span = float((t_ns[-1] - t_ns[0]) / 1e9) if n > 1 else 0.0
    return {"count": n, "t_start_s": float(t_ns[0] / 1e9) if n else None, "duration_s": span,
            "rate_hz": (n - 1) / span if span > 0 else None}


class RecordingReader(FileReplay):
    """Base of the dataset readers: per-stream time-sorted samples held in memory, replayed as a Driver.

    Subclasses fill streams with :meth:`_set_stream` (camera samples are ``(loader, path)`` pairs so that images
    are decoded only while streaming) and raw message time stamps with :meth:`_count_messages`. A problem found
    while reading goes through :meth:`_problem`: raised when ``strict``, else kept in :attr:`problems` so that
    whatever could be read stays usable.
    """

    name = "recording"

    def __init__(self, path: str | Path, strict: bool = True) -> None:
        self.path = Path(path)
        self.strict = strict
        self.problems: list[FgslamError] = []
        self.camera: CameraIntrinsics | None = None
        self.T_body_cam: np.ndarray = np.eye(4)
        self.source = ""
        self.extra: dict[str, Any] = {}
        self._data: dict[Sensor, tuple[np.ndarray, list[Any]]] = {}
        self._messages: dict[str, np.ndarray] = {}
        self._reference: Trajectory | None = None
        self.dropped_duplicates: dict[str, int] = {}

    # -- filling ---------------------------------------------------------------------------------------------
    def _problem(self, err: FgslamError) -> None:
        if self.strict:
            raise err
        self.problems.append(err)

    def _set_stream(self, sensor: Sensor, t_ns: Sequence[int] | np.ndarray, samples: Sequence[Any]) -> None:
        """Store one stream, sorted by time; samples at a time already seen are dropped (counted)."""
        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        if len(t) != len(samples):
            raise ValueError(f"{sensor}: {len(t)} times for {len(samples)} samples")
        if len(t) == 0:
            return
        order = np.argsort(t, kind="stable")
        t = t[order]
        keep = np.concatenate([[True], np.diff(t) > 0])
        if not keep.all():
            self.dropped_duplicates[sensor.value] = int((~keep).sum())
        idx = order[keep]
        self._data[sensor] = (t[keep], [samples[i] for i in idx.tolist()])

    def _count_messages(self, topic: str, t_ns: Sequence[int] | np.ndarray) -> None:
        self._messages[topic] = np.sort(np.asarray(t_ns, dtype=np.int64).reshape(-1))

    # -- Driver protocol (open/close/stream: FileReplay) ------------------------------------------------
    def ground_truth(self) -> Trajectory | None:
        """Ground truth ``T_world_body`` if the recording has it."""
        if Sensor.GROUND_TRUTH not in self._data:
            return None
        t, poses = self._data[Sensor.GROUND_TRUTH]
        v = np.asarray(poses, dtype=float).reshape(-1, 7)
        return Trajectory(t, v[:, :3], v[:, 3:7], name="groundtruth")

    def reference(self) -> Trajectory | None:
        """A trajectory estimated on board (a driver's odometry, an autopilot's estimate), if the data has one."""
        return self._reference

    # -- access ------------------------------------------------------------------------------------------------
    @property
    def streams(self) -> tuple[Sensor, ...]:
        """The streams present, in :class:`Sensor` order."""
        return tuple(s for s in Sensor if s in self._data)

    def times(self, sensor: Sensor) -> np.ndarray:
        """Timestamps (int64 ns) of one stream (empty if absent)."""
        if sensor not in self._data:
            return np.zeros(0, dtype=np.int64)
        return self._data[sensor][0]

    def values(self, sensor: Sensor) -> np.ndarray:
        """The (N, fields) float array of a numeric stream."""
        if sensor is Sensor.CAMERA:
            raise ValueError("the camera stream holds images, not values")
        if sensor not in self._data:
            return np.zeros((0, 0))
        return np.asarray([tuple(s) for s in self._data[sensor][1]], dtype=float)

    def rates_hz(self) -> dict[str, float]:
        """Mean measured rate of every stream."""
        out = {}
        for s in self.streams:
            r = _stats(self.times(s))["rate_hz"]
            if r:
                out[s.value] = round(float(r), 3)
        return out

    def summary(self) -> dict[str, Any]:
        """Per stream (and per raw message type/topic): count, start, time span and mean rate; problems."""
        out: dict[str, Any] = {"path": str(self.path), "format": self.name, "source": self.source}
        out["streams"] = {s.value: _stats(self.times(s)) for s in self.streams}
        out["messages"] = {k: _stats(v) for k, v in sorted(self._messages.items())}
        if self.camera is not None:
            c = self.camera
            out["camera"] = {"width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
                             "distortion": list(c.distortion), "rate_hz": c.rate_hz}
        gt = self.ground_truth()
        if gt is not None:
            out["groundtruth_path_length_m"] = gt.path_length_m()
        ref = self.reference()
        if ref is not None:
            out["reference"] = {"name": ref.name, **_stats(ref.t_ns), "path_length_m": ref.path_length_m()}
        if self.dropped_duplicates:
            out["dropped_duplicate_stamps"] = dict(self.dropped_duplicates)
        out["problems"] = [str(p) for p in self.problems]
        return out

    # -- internals ---------------------------------------------------------------------------------------------
    def _iter_stream(self, sensor: Sensor) -> Iterator[Measurement]:
        t, samples = self._data[sensor]
        if sensor is Sensor.CAMERA:
            for t_ns, (loader, where) in zip(t.tolist(), samples, strict=True):
                try:
                    img = loader()
                except FgslamError as exc:
                    self._problem(exc)
                    continue
                yield Measurement(t_ns, sensor, CameraFrame(img, "cam0", where))
            return
        for t_ns, data in zip(t.tolist(), samples, strict=True):
            yield Measurement(t_ns, sensor, data)


def _absorb(reader: RecordingReader, problems: list[TrajectoryError], stream: str) -> None:
    """Trajectory-file problems: duplicate stamps (common in real data) are counted, others are problems."""
    for err in problems:
        if "duplicate timestamp" in str(err):
            reader.dropped_duplicates[stream] = reader.dropped_duplicates.get(stream, 0) + 1
        else:
            reader._problem(DatasetError(err.path, str(err).split(": ", 1)[-1]))
    problems.clear()


def _read_trajectory_lenient(reader: RecordingReader, path: Path, kind: str, stream: str) -> Trajectory:
    """Read a TUM/KITTI/EuRoC trajectory file, skipping bad rows into the reader's problems (typed errors)."""
    from fgslam.io.tum import guess_format, read_kitti, read_trajectory

    problems: list[TrajectoryError] = []
    try:
        fmt = guess_format(path) if kind == "guess" else kind
        times = next((f for f in (path.with_name(f"{path.stem}_times.txt"), path.with_name("times.txt"))
                      if f.is_file()), None)
        if fmt == "kitti" and times is not None:
            traj = read_kitti(path, times=times, strict=False, problems=problems)
        else:
            traj = read_trajectory(path, fmt, strict=False, problems=problems)
    except TrajectoryError as exc:
        raise DatasetError(path, str(exc).split(": ", 1)[-1]) from exc
    _absorb(reader, problems, stream)
    if len(traj) == 0:
        raise DatasetError(path, "no poses in file")
    return traj


def _file_loader(path: Path) -> ImageLoader:
    return lambda: read_image_file(path)


def _imu_rows_flu(values: np.ndarray, R_flu_sensor: np.ndarray) -> list[Imu]:
    w = values[:, 0:3] @ R_flu_sensor.T
    a = values[:, 3:6] @ R_flu_sensor.T
    return [Imu(*row) for row in np.hstack([w, a]).tolist()]


def _read_numeric_csv(path: Path, n_cols: int, reader: RecordingReader) -> tuple[np.ndarray, np.ndarray]:
    """Rows of an EuRoC-style CSV (``#`` header, int ns first): (t_ns, values (N, n_cols - 1)); bad rows -> problems."""
    t_list: list[int] = []
    rows: list[list[float]] = []
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(path, f"cannot read ({exc})") from exc
    for line_no, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        cols = line.split(",")
        try:
            if len(cols) < n_cols:
                raise ValueError(f"expected {n_cols} columns, got {len(cols)}")
            t = int(cols[0])
            v = [float(c) for c in cols[1:n_cols]]
            if not np.all(np.isfinite(v)):
                raise ValueError("non-finite value")
        except ValueError as exc:
            reader._problem(DatasetError(path, f"line {line_no}: {exc}"))
            continue
        t_list.append(t)
        rows.append(v)
    return np.asarray(t_list, dtype=np.int64), np.asarray(rows, dtype=float).reshape(-1, n_cols - 1)


class EurocReader(RecordingReader):
    """An EuRoC/ASL sequence (the folder holding ``mav0/``, ``mav0/`` itself, or a cut of one laid out as ``mav0/``'s
    contents: ``cam0/``, ``imu0/``, ``groundtruth/`` side by side, as ``euroc_v101_moving_90``).

    Streams: ``cam0`` (images, camera and ``T_body_cam`` from ``sensor.yaml``), ``imu0`` and ground truth from
    ``state_groundtruth_estimate0/data.csv``, else a TUM file of the body (``groundtruth_tum`` or one
    ``groundtruth/*.txt`` beside or inside ``mav0/``), else ``vicon0/data.csv`` (the Vicon marker frame, not the
    body's). ``leica0`` has positions only and is not used as ground truth.
    With ``flu=True`` (default) the body frame is the IMU frame relabelled to FLU (``R_FLU_EUROC_IMU``), so the
    IMU reads +9.81 m/s^2 on z when level; ``flu=False`` keeps EuRoC's own body frame.
    """

    name = "euroc"

    def __init__(self, path: str | Path, groundtruth_tum: str | Path | None = None, strict: bool = True,
                 flu: bool = True) -> None:
        p = Path(path)
        mav0 = p if p.name == "mav0" or is_euroc_flat(p) else p / "mav0"
        if not mav0.is_dir():
            raise DatasetError(p, "no mav0/ folder and no cam0/ or imu0/ with data.csv "
                                  "(is this an EuRoC/ASL sequence?)")
        root = mav0 if mav0 == p and p.name != "mav0" else mav0.parent  # the sequence's folder
        super().__init__(root, strict)
        R_fb = R_FLU_EUROC_IMU if flu else np.eye(3)
        self.source = f"EuRoC/ASL {root.name}"
        if (mav0 / "cam0" / "data.csv").is_file():
            cam = EurocCameraReader(mav0 / "cam0", strict=strict)
            self.problems.extend(cam.problems)
            self.camera = cam.camera.intrinsics
            T = cam.T_body_cam.copy()
            T[:3, :] = R_fb @ T[:3, :]
            self.T_body_cam = T
            self._set_stream(Sensor.CAMERA, [t for t, _ in cam._frames],
                             [(_file_loader(f), str(f)) for _, f in cam._frames])
            self._count_messages("cam0", [t for t, _ in cam._frames])
        imu_csv = mav0 / "imu0" / "data.csv"
        if imu_csv.is_file():
            t, v = _read_numeric_csv(imu_csv, 7, self)
            self._set_stream(Sensor.IMU, t, _imu_rows_flu(v, R_fb))
            self._count_messages("imu0", t)
        gt = self._read_ground_truth(mav0, groundtruth_tum)
        if gt is not None:
            gt = rebody_trajectory(gt, R_fb)
            self._set_stream(Sensor.GROUND_TRUTH, gt.t_ns, trajectory_poses(gt))
        if not self._data:
            raise DatasetError(mav0, "no cam0, imu0 or ground truth found")

    def _read_ground_truth(self, mav0: Path, groundtruth_tum: str | Path | None) -> Trajectory | None:
        def euroc_csv(sub: str) -> Trajectory | None:
            f = mav0 / sub / "data.csv"
            if not f.is_file():
                return None
            traj = _read_trajectory_lenient(self, f, "euroc", Sensor.GROUND_TRUTH.value)
            self._count_messages(sub, traj.t_ns)
            return traj

        traj = euroc_csv("state_groundtruth_estimate0")
        if traj is not None:
            return traj
        # a body-frame TUM file before vicon0, whose poses are the Vicon marker's
        candidates = [Path(groundtruth_tum)] if groundtruth_tum is not None else sorted(
            f for d in dict.fromkeys((mav0.parent / "groundtruth", mav0 / "groundtruth")) for f in d.glob("*.txt"))
        if candidates:
            traj = _read_trajectory_lenient(self, candidates[0], "tum", Sensor.GROUND_TRUTH.value)
            self._count_messages(f"groundtruth/{candidates[0].name}", traj.t_ns)
            return traj
        return euroc_csv("vicon0")


def is_euroc_flat(path: Path) -> bool:
    """A folder laid out as an EuRoC ``mav0/`` without being named so: ``cam0/`` or ``imu0/`` with ``data.csv`` and
    ``sensor.yaml``."""
    return path.is_dir() and any((path / s / "data.csv").is_file() and (path / s / "sensor.yaml").is_file()
                                 for s in ("cam0", "imu0"))


# TUM RGB-D color cameras (from the benchmark's page), by the sequence name's "freiburgN".
TUM_RGBD_CAMERAS: dict[str, CameraIntrinsics] = {
    "freiburg1": CameraIntrinsics(640, 480, 517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": CameraIntrinsics(640, 480, 520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": CameraIntrinsics(640, 480, 535.4, 539.2, 320.1, 247.6),
}


class TumReader(RecordingReader):
    """A TUM RGB-D / mono folder (``rgb.txt`` listing ``t filename``, ``groundtruth.txt``), or one trajectory file.

    In a folder, ground truth is the color camera's pose, re-expressed with the camera relabelled to a FLU body
    (``T_body_cam`` is then a pure axis relabelling); the world is the mocap world as in the file. The camera is
    the one of the sequence's ``freiburgN`` when the folder name tells it (``camera`` overrides). A single file
    (TUM, KITTI or EuRoC format, as :func:`fgslam.io.tum.read_trajectory` guesses) gives a ground-truth stream in
    the file's own frames.
    """

    name = "tum"

    def __init__(self, path: str | Path, strict: bool = True, camera: CameraIntrinsics | None = None) -> None:
        super().__init__(path, strict)
        p = self.path
        if p.is_file():
            gt = _read_trajectory_lenient(self, p, "guess", Sensor.GROUND_TRUTH.value)
            self.source = f"trajectory file {p.name}"
            self._set_stream(Sensor.GROUND_TRUTH, gt.t_ns, trajectory_poses(gt))
            self._count_messages(p.name, gt.t_ns)
            return
        if not (p / "rgb.txt").is_file() and not (p / "groundtruth.txt").is_file():
            raise DatasetError(p, "neither rgb.txt nor groundtruth.txt (is this a TUM RGB-D/mono sequence?)")
        self.source = f"TUM {p.name}"
        match = re.search(r"freiburg[123]", p.name)
        self.camera = camera or (TUM_RGBD_CAMERAS[match.group(0)] if match else None)
        self.T_body_cam = make_T(R_FLU_OPTICAL, [0.0, 0.0, 0.0])
        if (p / "rgb.txt").is_file():
            t_list, frames = self._read_list(p / "rgb.txt")
            self._set_stream(Sensor.CAMERA, t_list, frames)
            self._count_messages("rgb.txt", t_list)
            if self.camera is None and frames:
                img = frames[0][0]()
                self.camera = CameraIntrinsics(img.shape[1], img.shape[0], 525.0, 525.0, img.shape[1] / 2 - 0.5,
                                               img.shape[0] / 2 - 0.5)
                self.extra["camera_note"] = "unknown TUM camera: default 525 px focal length"
        if (p / "groundtruth.txt").is_file():
            gt = _read_trajectory_lenient(self, p / "groundtruth.txt", "tum", Sensor.GROUND_TRUTH.value)
            gt = rebody_trajectory(gt, R_FLU_OPTICAL)
            self._set_stream(Sensor.GROUND_TRUTH, gt.t_ns, trajectory_poses(gt))
            self._count_messages("groundtruth.txt", gt.t_ns)

    def _read_list(self, path: Path) -> tuple[list[int], list[tuple[ImageLoader, str]]]:
        from fgslam.io.tum import seconds_text_to_ns

        t_list: list[int] = []
        frames: list[tuple[ImageLoader, str]] = []
        for line_no, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            cols = line.split()
            try:
                t_ns = seconds_text_to_ns(cols[0])
                f = path.parent / cols[1]
            except (ValueError, IndexError, ArithmeticError):
                self._problem(DatasetError(path, f"line {line_no}: expected 'timestamp filename', got {line[:60]!r}"))
                continue
            t_list.append(t_ns)
            frames.append((_file_loader(f), str(f)))
        return t_list, frames


class KittiReader(RecordingReader):
    """A KITTI odometry sequence: left images, ``calib.txt``, ``poses.txt`` (optional ``times.txt``).

    KITTI poses are of the left camera (optical axes) relative to the first camera. Here the body is that
    camera relabelled to FLU (``T_body_cam`` a pure relabelling) and the world is the first body frame
    (x forward, y left, z up), so the ground truth is ``T_world_body = R_flu_cam T_cam0_cam R_cam_flu``.
    """

    name = "kitti"

    def __init__(self, path: str | Path, rate_hz: float = 10.0, strict: bool = True) -> None:
        super().__init__(path, strict)
        try:
            images = KittiOdometryReader(path, rate_hz=rate_hz, strict=strict)
        except LogFormatError as exc:
            raise DatasetError(exc.path, exc.reason) from exc
        self.source = f"KITTI odometry {self.path.name}"
        self.camera = images.camera.intrinsics
        self.T_body_cam = make_T(R_FLU_OPTICAL, [0.0, 0.0, 0.0])
        self._set_stream(Sensor.CAMERA, images.times(), [(_file_loader(f), str(f)) for _, f in images._frames])
        self._count_messages("image", images.times())
        try:
            gt = images.ground_truth()
        except ValueError as exc:
            self._problem(DatasetError(self.path / "poses.txt", f"not 12 numbers per line ({exc})"))
            gt = None
        if gt is not None:
            gt = rebody_trajectory(gt, R_FLU_OPTICAL, R_FLU_OPTICAL, name="groundtruth")
            self._set_stream(Sensor.GROUND_TRUTH, gt.t_ns, trajectory_poses(gt))
            self._count_messages("poses.txt", gt.t_ns)


__all__ = [
    "R_FLU_EUROC_IMU", "R_FLU_OPTICAL", "TUM_RGBD_CAMERAS", "EurocCameraReader", "EurocReader", "ImageLoader",
    "KittiOdometryReader", "KittiReader", "Payload", "RecordingReader", "TumReader", "read_image_file",
    "is_euroc_flat", "rebody_trajectory", "trajectory_poses",
]
