"""Minimal readers of public image datasets, as :class:`~fgslam.drivers.base.Driver` objects yielding camera frames.

* :class:`EurocCameraReader`: an EuRoC/ASL ``mav0/cam0`` folder (``data.csv`` + ``data/*.png``), camera and
  ``T_body_cam`` from its ``sensor.yaml``; ground truth from an optional TUM file.
* :class:`KittiOdometryReader`: a KITTI odometry sequence folder (``image_0/`` or ``image_l/`` PNGs,
  ``calib.txt``, optional ``times.txt`` and ``poses.txt``); frames without ``times.txt`` are at 10 Hz.

A fuller dataset layer (IMU, ground truth in body frames, more layouts) belongs to the dataset issue.
"""

from __future__ import annotations

import csv
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from fgslam.errors import LogFormatError
from fgslam.frontend.camera import CameraModel
from fgslam.geometry import quat_wxyz_from_rot
from fgslam.types import CameraFrame, Measurement, Sensor, Trajectory, s_to_ns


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
