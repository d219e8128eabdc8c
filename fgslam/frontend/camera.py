"""Pinhole camera with Brown-Conrady (radial-tangential, OpenCV ``plumb_bob``) or equidistant (OpenCV fisheye,
ROS ``equidistant``) distortion.

Loaded from a log's ``meta.yaml`` camera (:class:`~fgslam.types.CameraIntrinsics`), a ROS ``camera_info``
YAML (ardrone_autonomy), an EuRoC ``sensor.yaml`` or a KITTI ``calib.txt``. Only *points* are undistorted
(never whole images): :meth:`CameraModel.undistort_points` maps raw pixels to normalized image coordinates
``(x/z, y/z)``, :meth:`CameraModel.project` maps camera-frame points to raw (distorted) pixels.

The equidistant model (``distortion_model="equidistant"``, from a ``camera_info`` written by ``fgslam calibrate
--model fisheye``) keeps its ``[k1, k2, k3, k4]`` in ``intrinsics.distortion[:4]`` (the fifth is 0); only this
class's own maths honours it: code that hands ``K`` and ``dist`` to OpenCV's pinhole functions itself (the vo2016
front-end, the simulator's renderer, the COLMAP export) assumes ``plumb_bob``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from fgslam.errors import FrontendError
from fgslam.types import CameraIntrinsics

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-10)
# the distortion_model names of a ROS camera_info that mean each model here
PLUMB_BOB_NAMES = ("plumb_bob", "rational_polynomial", "radtan")
EQUIDISTANT_NAMES = ("equidistant", "fisheye")


@dataclass(frozen=True)
class CameraModel:
    """A calibrated camera: ``intrinsics`` (size, K, distortion ``[k1, k2, p1, p2, k3]``; equidistant:
    ``[k1, k2, k3, k4, 0]``) and ``distortion_model`` (``plumb_bob`` or ``equidistant``)."""

    intrinsics: CameraIntrinsics
    distortion_model: str = "plumb_bob"

    def __post_init__(self) -> None:
        if self.distortion_model not in ("plumb_bob", "equidistant"):
            raise ValueError(f"distortion_model must be plumb_bob or equidistant, got {self.distortion_model!r}")

    @property
    def is_fisheye(self) -> bool:
        return self.distortion_model == "equidistant"

    # -- constructors ------------------------------------------------------------------------------------
    @classmethod
    def from_intrinsics(cls, intrinsics: CameraIntrinsics) -> CameraModel:
        """The camera of a log's ``meta.yaml`` (``LogMeta.camera``)."""
        return cls(intrinsics)

    @classmethod
    def from_ros_yaml(cls, path: str | Path, rate_hz: float = 30.0) -> CameraModel:
        """A ROS ``camera_info`` YAML (``image_width``, ``camera_matrix``, ``distortion_coefficients``);
        ``distortion_model`` ``plumb_bob`` (5 coefficients) or ``equidistant`` (4)."""
        d = _load_yaml(path)
        try:
            K = np.asarray(d["camera_matrix"]["data"], dtype=float).reshape(3, 3)
            dist = [float(v) for v in d.get("distortion_coefficients", {}).get("data", [])]
            model = str(d.get("distortion_model", "plumb_bob"))
            if model in EQUIDISTANT_NAMES:
                if len(dist) not in (0, 4):
                    raise FrontendError(f"{path}: equidistant distortion needs 4 coefficients, got {len(dist)}")
                coeffs, model = _five(dist, path), "equidistant"
            elif model in PLUMB_BOB_NAMES:
                coeffs, model = _five(dist[:5], path), "plumb_bob"
            else:
                raise FrontendError(f"{path}: unsupported distortion_model {model!r} (plumb_bob or equidistant)")
            # plain floats: the intrinsics go on into YAML files (a log's meta.yaml) that take no numpy scalars
            return cls(CameraIntrinsics(int(d["image_width"]), int(d["image_height"]), float(K[0, 0]),
                                        float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), coeffs, rate_hz), model)
        except (KeyError, TypeError, ValueError) as exc:
            raise FrontendError(f"{path}: not a ROS camera_info file ({exc})") from exc

    @classmethod
    def from_euroc_yaml(cls, path: str | Path) -> tuple[CameraModel, np.ndarray]:
        """An EuRoC/ASL ``sensor.yaml``; returns the camera and ``T_body_cam`` (the file's ``T_BS``)."""
        d = _load_yaml(path)
        try:
            if d.get("camera_model", "pinhole") != "pinhole":
                raise FrontendError(f"{path}: camera_model must be pinhole, got {d.get('camera_model')!r}")
            if d.get("distortion_model", "radial-tangential") != "radial-tangential":
                raise FrontendError(f"{path}: distortion_model must be radial-tangential")
            fu, fv, cu, cv = (float(v) for v in d["intrinsics"])
            w, h = (int(v) for v in d["resolution"])
            dist = [float(v) for v in d.get("distortion_coefficients", [])]
            T = np.asarray(d["T_BS"]["data"], dtype=float).reshape(4, 4)
            cam = cls(CameraIntrinsics(w, h, fu, fv, cu, cv, _five(dist, path), float(d.get("rate_hz", 20.0))))
        except (KeyError, TypeError, ValueError) as exc:
            raise FrontendError(f"{path}: not an EuRoC camera sensor.yaml ({exc})") from exc
        return cam, T

    @classmethod
    def from_kitti_calib(cls, path: str | Path, width: int, height: int, camera: int = 0,
                         rate_hz: float = 10.0) -> CameraModel:
        """KITTI odometry ``calib.txt`` (rows ``P0 ... P3`` of 12 numbers, optionally prefixed ``P0:``).

        KITTI images are rectified: no distortion. ``width``/``height`` come from the images.
        """
        p = Path(path)
        try:
            rows = [ln.split() for ln in p.read_text().splitlines() if ln.strip()]
        except OSError as exc:
            raise FrontendError(f"{p}: cannot read ({exc.strerror or exc})") from exc
        try:
            row = rows[camera]
            if row[0].endswith(":"):
                row = row[1:]
            P = np.asarray([float(v) for v in row], dtype=float).reshape(3, 4)
            return cls(CameraIntrinsics(int(width), int(height), float(P[0, 0]), float(P[1, 1]), float(P[0, 2]),
                                        float(P[1, 2]),
                                        rate_hz=rate_hz))
        except (IndexError, ValueError) as exc:
            raise FrontendError(f"{p}: not a KITTI calib.txt (camera {camera}: {exc})") from exc

    # -- properties --------------------------------------------------------------------------------------
    @property
    def width(self) -> int:
        return self.intrinsics.width

    @property
    def height(self) -> int:
        return self.intrinsics.height

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return self.intrinsics.K

    @property
    def dist(self) -> np.ndarray:
        """Distortion coefficients ``[k1, k2, p1, p2, k3]`` (equidistant: the 4 ``[k1, k2, k3, k4]``)."""
        return self.intrinsics.dist[:4] if self.is_fisheye else self.intrinsics.dist

    @property
    def focal_px(self) -> float:
        """Mean focal length (px), to turn pixel thresholds into normalized ones."""
        return 0.5 * (self.intrinsics.fx + self.intrinsics.fy)

    # -- maths -------------------------------------------------------------------------------------------
    def undistort_points(self, uv_px: np.ndarray) -> np.ndarray:
        """Raw pixels (N, 2) -> normalized image coordinates (N, 2) (iterative inverse of the distortion)."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 1, 2)
        if len(uv) == 0:
            return np.zeros((0, 2))
        if not self.intrinsics.has_distortion and not self.is_fisheye:  # equidistant bends even at k = 0
            i = self.intrinsics
            out = uv.reshape(-1, 2).copy()
            out[:, 0] = (out[:, 0] - i.cx) / i.fx
            out[:, 1] = (out[:, 1] - i.cy) / i.fy
            return out
        if self.is_fisheye:
            return cv2.fisheye.undistortPoints(uv, self.K, self.dist, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)
        return cv2.undistortPoints(uv, self.K, self.dist, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)

    def undistort_pixels(self, uv_px: np.ndarray) -> np.ndarray:
        """Raw pixels (N, 2) -> undistorted pixels (N, 2) of the same K (the pinhole image of the point)."""
        return self.normalized_to_pixels(self.undistort_points(uv_px))

    def normalized_to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Normalized coordinates (N, 2) -> pinhole pixels (N, 2) without distortion."""
        i = self.intrinsics
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        return np.column_stack([i.fx * xy[:, 0] + i.cx, i.fy * xy[:, 1] + i.cy])

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Normalized coordinates (N, 2) -> raw (distorted) pixels (N, 2)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        if self.is_fisheye:
            # equidistant: the image radius follows the angle theta off the axis, theta_d = theta (1 + k1 theta^2 ..)
            k1, k2, k3, k4 = self.intrinsics.distortion[:4]
            r = np.hypot(xy[:, 0], xy[:, 1])
            theta = np.arctan(r)
            t2 = theta * theta
            theta_d = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
            scale = np.where(r > 1e-12, theta_d / np.where(r > 1e-12, r, 1.0), 1.0)
            return self.normalized_to_pixels(xy * scale[:, None])
        k1, k2, p1, p2, k3 = self.intrinsics.distortion
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return self.normalized_to_pixels(np.column_stack([xd, yd]))

    def project(self, p_cam_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (N, 3) -> raw pixels (N, 2) and a mask of points in front (z > 1 cm)."""
        p = np.asarray(p_cam_m, dtype=float).reshape(-1, 3)
        front = p[:, 2] > 1e-2
        z = np.where(front, p[:, 2], 1.0)
        return self.distort_normalized(p[:, :2] / z[:, None]), front

    def rays(self, uv_px: np.ndarray) -> np.ndarray:
        """Raw pixels (N, 2) -> unit bearing vectors (N, 3) in the camera frame."""
        xy = self.undistort_points(uv_px)
        r = np.column_stack([xy, np.ones(len(xy))])
        return r / np.linalg.norm(r, axis=1, keepdims=True)

    def in_image(self, uv_px: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """Mask of pixels inside the image with ``margin_px`` to spare."""
        uv = np.asarray(uv_px, dtype=float).reshape(-1, 2)
        return ((uv[:, 0] >= margin_px) & (uv[:, 0] < self.width - margin_px)
                & (uv[:, 1] >= margin_px) & (uv[:, 1] < self.height - margin_px))


def _five(dist: list[float], path: str | Path) -> tuple[float, float, float, float, float]:
    if len(dist) not in (0, 4, 5):
        raise FrontendError(f"{path}: expected 4 or 5 distortion coefficients, got {len(dist)}")
    d = [*dist, *([0.0] * (5 - len(dist)))]
    return (d[0], d[1], d[2], d[3], d[4])


def _load_yaml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise FrontendError(f"{p}: cannot read ({exc.strerror or exc})") from exc
    # OpenCV-style files start with a '%YAML:1.0' directive that PyYAML rejects.
    lines = [ln for ln in text.splitlines() if not ln.startswith("%YAML")]
    try:
        d = yaml.safe_load("\n".join(lines))
    except yaml.YAMLError as exc:
        raise FrontendError(f"{p}: not valid YAML ({str(exc).splitlines()[0]})") from exc
    if not isinstance(d, dict):
        raise FrontendError(f"{p}: the top level must be a mapping")
    return d
