"""The CityU downward-camera flight with motion capture (ris-lab/opticflow-direct): images + mocap ground truth.

The folder holds ``images/test<id>.png`` (320 x 240 gray, nominally 60 fps, non-uniform clock) and
``mocap_data.mat``: a struct ``mocap`` of column vectors ``time`` (s, 500 Hz), ``frame`` (the camera frame id
current at that sample), ``X, Y, Z`` (m) and ``qx, qy, qz`` (``qw = +sqrt(1 - |q|^2)``); all-zero rows are no
sample. Streams:

* CAMERA: image ``k`` stamped at the mocap time of the first sample with ``frame == k`` minus ``latency_s``
  (ids that never appear in ``frame`` are skipped; images missing on disk are skipped too).
* GROUND_TRUTH: the mocap body poses, the horizontal origin moved to the first pose's position, z kept (mocap's
  z = 0 is the floor, as the world's is; yaw kept). Mocap's Z is up (0.13 m on the ground to 1.3 m) and the body
  is FLU-like (z up at rest), so no axis change is applied.

The camera: no calibration is shipped with the recording. The defaults below come from ``fgslam calibrate
--poses --fit-mounting`` on it (intrinsics, the mounting and the latency; docs/calibration.md); ``camera_info`` (a ROS
camera_info YAML, plumb_bob) replaces the intrinsics, the mounting stays. The camera axes were checked on the
images (docs/datasets.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fgslam.errors import DatasetError
from fgslam.geometry import make_T
from fgslam.io.datasets import RecordingReader, _file_loader
from fgslam.io.tud import load_mat, stamps_ns
from fgslam.types import CameraIntrinsics, GroundTruthPose, Sensor

# The default camera: `fgslam calibrate DATASET --poses DATASET --every 3 --time-offset-s -0.028 --fit-mounting
# --fix-plane` on this recording (its report says unreliable, but it beats the authors' 235.5 px guess; figures in
# the decision log, "CityU: the camera's mounting").
CITYU_WIDTH_PX = 320
CITYU_HEIGHT_PX = 240
CITYU_FX_PX = 324.97
CITYU_FY_PX = 325.34
CITYU_CX_PX = 164.65
CITYU_CY_PX = 117.56
CITYU_DISTORTION = (-0.4606, 0.2363, -0.0030, 0.0016, 0.0)  # OpenCV order k1, k2, p1, p2, k3
CITYU_RATE_HZ = 60.0  # nominal; the real clock pauses (about 30 fps in places)

# R_cam_body of the authors' script (cam_x = -body_y, cam_y = -body_x, cam_z = -body_z).
CITYU_R_CAM_BODY_SCRIPT = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# R_cam_body used: the script's turned 180 deg about the optical axis. Regressing the images' mean optical flow
# on the mocap body velocity / height gives u = -1.14 f v_body_y / Z and v = -1.0 f v_body_x / Z, i.e.
# cam_x = +body_y and cam_y = +body_x (docs/datasets.md); the optical axis is body -z either way.
CITYU_R_CAM_BODY = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# The mounting the same calibration fitted: a rotation of the camera after CITYU_R_CAM_BODY (a rotation vector in
# the camera frame, deg) and the camera's position in the body (m).
CITYU_MOUNT_ROTATION_DEG = (-0.654, -0.578, 0.926)
CITYU_LEVER_ARM_M = (0.0032, -0.0162, -0.1266)
# Camera latency (s) subtracted from the image stamps: the time offset that calibration fits best (its scan in
# docs/calibration.md), within what the optical flow prefers (docs/datasets.md).
CITYU_CAMERA_LATENCY_S = 0.028


def cityu_T_body_cam() -> np.ndarray:
    """The camera's pose in the body: CITYU_R_CAM_BODY, the fitted mounting rotation and lever arm."""
    from scipy.spatial.transform import Rotation

    R = CITYU_R_CAM_BODY.T @ Rotation.from_rotvec(CITYU_MOUNT_ROTATION_DEG, degrees=True).as_matrix()
    return make_T(R, list(CITYU_LEVER_ARM_M))


MOCAP_FIELDS = ("time", "frame", "X", "Y", "Z", "qx", "qy", "qz")


def cityu_camera(camera_info: str | Path | None = None) -> CameraIntrinsics:
    """The default CityU camera, or the plumb_bob camera of a ROS camera_info YAML."""
    if camera_info is None:
        return CameraIntrinsics(CITYU_WIDTH_PX, CITYU_HEIGHT_PX, CITYU_FX_PX, CITYU_FY_PX, CITYU_CX_PX,
                                CITYU_CY_PX, CITYU_DISTORTION, CITYU_RATE_HZ)
    from fgslam.frontend.camera import CameraModel

    p = Path(camera_info)
    if not p.is_file():
        raise DatasetError(p, "missing camera_info file")
    model = CameraModel.from_ros_yaml(p, rate_hz=CITYU_RATE_HZ)
    if model.distortion_model != "plumb_bob":
        raise DatasetError(p, f"distortion_model {model.distortion_model!r}: a log's meta.yaml holds plumb_bob "
                              "(radtan) only")
    return model.intrinsics


class CityuReader(RecordingReader):
    """Reader of the CityU downward-camera flight folder (see the module docstring for streams and frames)."""

    name = "cityu"

    def __init__(self, path: str | Path, strict: bool = True, camera_info: str | Path | None = None,
                 latency_s: float = CITYU_CAMERA_LATENCY_S) -> None:
        super().__init__(path, strict)
        p = self.path
        if not p.is_dir():
            raise DatasetError(p, "missing folder (expected images/ and mocap_data.mat)")
        if not (p / "images").is_dir():
            raise DatasetError(p / "images", "missing folder (is this the CityU downward-camera flight?)")
        mocap = self._mocap(p / "mocap_data.mat")
        self.source = f"CityU downward camera + mocap {p.name} (ris-lab/opticflow-direct)"
        self.camera = cityu_camera(camera_info)
        self.T_body_cam = cityu_T_body_cam()
        self.extra = {"groundtruth_source": "motion capture 500 Hz, x-y origin at the first pose, z from the floor",
                      "camera_latency_s": float(latency_s),
                      "camera_info": str(camera_info) if camera_info is not None else
                      "default (fgslam calibrate --poses --fit-mounting on this recording, docs/calibration.md)"}

        # samples: all-zero rows carry nothing
        xyz = np.stack([mocap["X"], mocap["Y"], mocap["Z"]], axis=1)
        # the quaternion's vector part as R_world_body's (x, y, z) = (-qy, qx, -qz): read as (qx, qy, qz) the yaw
        # turns against the images' rotation (fgslam.frontend.selfcal, docs/calibration.md); with it isam2 on
        # simulate --sensors-from seed 0 went 55 -> 26 cm and the navdata scale it estimates from 0.55 to 1.5
        qv = np.stack([-mocap["qy"], mocap["qx"], -mocap["qz"]], axis=1)
        valid = np.any(xyz != 0.0, axis=1) & np.all(np.isfinite(xyz), axis=1) & np.all(np.isfinite(qv), axis=1)
        valid &= np.isfinite(mocap["time"]) & ((qv**2).sum(axis=1) <= 1.0)
        if valid.sum() < 2:
            raise DatasetError(p / "mocap_data.mat", "fewer than 2 motion-capture samples")
        t_ns = stamps_ns(mocap["time"][valid])
        q = np.hstack([np.sqrt(1.0 - (qv[valid] ** 2).sum(axis=1))[:, None], qv[valid]])
        # the horizontal origin at the first pose; z kept: mocap's z = 0 is the floor, the world's floor (the sonar
        # of simulate --sensors-from and the estimator's floor prior measure from it)
        pos = xyz[valid] - np.array([*xyz[valid][0, :2], 0.0])
        self._set_stream(Sensor.GROUND_TRUTH, t_ns,
                         [GroundTruthPose(*a, *b) for a, b in zip(pos.tolist(), q.tolist(), strict=True)])
        self._count_messages("mocap", t_ns)

        # frames: the first mocap sample of each id is its image time
        frame = mocap["frame"].astype(np.int64)
        ids, first = np.unique(frame, return_index=True)
        keep = (ids > 0) & np.isfinite(mocap["time"][first])
        ids, first = ids[keep], first[keep]
        t_img_ns = stamps_ns(mocap["time"][first]) - round(latency_s * 1e9)
        files = [p / "images" / f"test{k}.png" for k in ids.tolist()]
        present = [f.is_file() for f in files]
        on_disk = {f.name for f in (p / "images").glob("test*.png")}
        self.extra["images_without_stamp"] = len(on_disk - {f.name for f in files})
        self.extra["ids_without_image"] = int(len(files) - sum(present))
        t_cam = [int(t) for t, ok in zip(t_img_ns.tolist(), present, strict=True) if ok]
        frames = [(_file_loader(f), str(f)) for f, ok in zip(files, present, strict=True) if ok]
        if not frames:
            raise DatasetError(p / "images", "no test<id>.png image matches a frame id of the motion capture")
        self._set_stream(Sensor.CAMERA, t_cam, frames)
        self._count_messages("images", t_cam)

    def _mocap(self, path: Path) -> dict[str, np.ndarray]:
        mat = load_mat(path)
        if "mocap" not in mat:
            raise DatasetError(path, "no 'mocap' struct (is this the CityU mocap_data.mat?)")
        s = mat["mocap"]
        out: dict[str, np.ndarray] = {}
        for name in MOCAP_FIELDS:
            if not hasattr(s, name):
                raise DatasetError(path, f"mocap.{name} is missing")
            out[name] = np.asarray(getattr(s, name), dtype=float).reshape(-1)
        n = out["time"].size
        bad = [k for k, v in out.items() if v.size != n]
        if bad:
            raise DatasetError(path, f"mocap.{bad[0]} has {out[bad[0]].size} samples, time has {n}")
        return out


def is_cityu_folder(path: str | Path) -> bool:
    """Whether ``path`` is a folder holding ``mocap_data.mat`` and ``images/`` (the CityU layout)."""
    p = Path(path)
    return p.is_dir() and (p / "mocap_data.mat").is_file() and (p / "images").is_dir()


__all__ = ["CITYU_CAMERA_LATENCY_S", "CITYU_DISTORTION", "CITYU_FX_PX", "CITYU_FY_PX", "CITYU_LEVER_ARM_M",
           "CITYU_R_CAM_BODY", "CITYU_R_CAM_BODY_SCRIPT", "CityuReader", "cityu_T_body_cam", "cityu_camera",
           "is_cityu_folder"]
