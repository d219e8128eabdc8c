"""ROS 2 bags (rosbag2, sqlite3 or MCAP storage) of fgslam's estimate, written with rosbags: no ROS install needed.

Message definitions come from rosbags' ROS 2 Humble typestore (these messages are unchanged in Iron, Jazzy and
Kilted); the bag is rosbag2 format version 8, the oldest rosbags writes (its QoS profiles are a YAML string, as
Humble's are). Checked here with rosbags' own reader only: no ROS install to play it in. :class:`Rosbag2Sink`
is usable online (a pipeline pose sink: ``write(pose)``, ``close()``) and by
``fgslam export RUN --format rosbag2`` (:func:`fgslam.io.export.export_rosbag2`).

==========================  ===========================  ===========================================================
topic                       type                         content
==========================  ===========================  ===========================================================
``/fgslam/odometry``        ``nav_msgs/msg/Odometry``    fused pose ``T_world_body``, frame ``map``, child
                                                         ``base_link``; float64 (exact); covariance see below
``/tf``                     ``tf2_msgs/msg/TFMessage``   ``odom -> base_link``, the same pose, one per odometry
``/tf_static``              ``tf2_msgs/msg/TFMessage``   once: ``map -> odom`` (identity), ``base_link ->
                                                         camera_optical_frame`` (``T_body_cam``) when known
``/fgslam/path``            ``nav_msgs/msg/Path``        keyframe poses (frame ``map``)
``/fgslam/map``             ``sensor_msgs/msg/PointCloud2``  landmarks: x, y, z float32 (+ rgb, PCL packing) in ``map``
``/camera/image_raw``       ``sensor_msgs/msg/Image``    mono8 / bgr8, frame ``camera_optical_frame``
``/camera/camera_info``     ``sensor_msgs/msg/CameraInfo``  with each image: K, plumb_bob D, R = I, P = [K | 0]
==========================  ===========================  ===========================================================

Frames (REP 103 / REP 105): fgslam's world (z up) is ``map``; the body (FLU) is ``base_link``; the camera
(OpenCV: x right, y down, z forward) is ROS's optical frame, ``camera_optical_frame``. fgslam has one
estimate, continuous (its re-anchoring is blended over ``output_blend_s``), so ``odom`` coincides with ``map``:
``map -> odom`` is a static identity and ``odom -> base_link`` is the fused pose.

Covariance: ``PoseEstimate.covariance`` (GTSAM's 6x6 ``[rot, trans]`` in the body tangent space) is turned into
ROS's order ``(x, y, z, rot X, rot Y, rot Z)`` about the fixed ``map`` axes. Unknown, the pose covariance is all
zeros ("covariance unknown", the sensor_msgs convention); the twist is not estimated, so it is zero with
``covariance[0] = -1`` ("no estimate of this quantity"). Stamps are ``t_ns`` exactly (header and bag time).
"""

from __future__ import annotations

import shutil
import threading
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np

from fgslam.errors import FgslamError
from fgslam.geometry import quat_wxyz_from_rot
from fgslam.types import NS_PER_S, CameraIntrinsics, PoseEstimate, Trajectory

STORAGES = ("sqlite3", "mcap")
BAG_VERSION: Final[Literal[8]] = 8
ODOMETRY_TOPIC = "/fgslam/odometry"
PATH_TOPIC = "/fgslam/path"
MAP_TOPIC = "/fgslam/map"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
IMAGE_TOPIC = "/camera/image_raw"
CAMERA_INFO_TOPIC = "/camera/camera_info"
MAP_FRAME = "map"
ODOM_FRAME = "odom"
BASE_FRAME = "base_link"
CAMERA_FRAME = "camera_optical_frame"
# builtin_interfaces/Time.sec is an int32
MAX_SEC = 2**31 - 1

_TYPES = {
    ODOMETRY_TOPIC: "nav_msgs/msg/Odometry", PATH_TOPIC: "nav_msgs/msg/Path",
    MAP_TOPIC: "sensor_msgs/msg/PointCloud2", TF_TOPIC: "tf2_msgs/msg/TFMessage",
    TF_STATIC_TOPIC: "tf2_msgs/msg/TFMessage", IMAGE_TOPIC: "sensor_msgs/msg/Image",
    CAMERA_INFO_TOPIC: "sensor_msgs/msg/CameraInfo",
}
# latched topics (transient local, as tf2's static broadcaster and map servers offer them), so that
# 'ros2 bag play' re-offers them to late subscribers; the others are offered reliable, volatile, depth 10
_LATCHED = (TF_STATIC_TOPIC, PATH_TOPIC, MAP_TOPIC)
DEFAULT_DEPTH = 10


def ros_pose_covariance(T_world_body: np.ndarray, cov_rot_trans: np.ndarray | None) -> np.ndarray:
    """The 36 row-major values of ROS's pose covariance from GTSAM's ``[rot, trans]`` body-tangent 6x6.

    A body perturbation ``(w, v)`` moves the pose by ``R v`` (world translation) and ``R w`` (rotation about the
    fixed world axes), so ``C_ros = J C J^T`` with ``J = [[0, R], [R, 0]]``. ``None``: all zeros (unknown).
    """
    if cov_rot_trans is None:
        return np.zeros(36)
    C = np.asarray(cov_rot_trans, dtype=float).reshape(6, 6)
    R = np.asarray(T_world_body, dtype=float)[:3, :3]
    J = np.zeros((6, 6))
    J[:3, 3:], J[3:, :3] = R, R
    out = J @ C @ J.T
    return (0.5 * (out + out.T)).reshape(36)


def _storage_plugin(storage: str) -> Any:
    from rosbags.rosbag2 import StoragePlugin

    s = str(storage).lower()
    if s not in STORAGES:
        raise FgslamError(f"unknown rosbag2 storage {storage!r} (known: {', '.join(STORAGES)})")
    return StoragePlugin.MCAP if s == "mcap" else StoragePlugin.SQLITE3


def _offered_qos(latched: bool) -> list[Any]:
    """The one QoS profile a topic is offered with (written for every topic, as 'ros2 bag record' does)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(0, 0)  # unspecified: the middleware's default (infinite)
    durability = QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE
    return [Qos(QosHistory.KEEP_LAST, 1 if latched else DEFAULT_DEPTH, QosReliability.RELIABLE, durability, zero,
                zero, QosLiveliness.AUTOMATIC, zero, False)]


def _prepare_path(path: Path, overwrite: bool) -> None:
    """Refuse an existing path unless ``overwrite``; then remove it only if it is a rosbag2 folder or empty."""
    if not path.exists():
        return
    if not overwrite:
        raise FgslamError(f"{path}: exists (pass --overwrite to replace it)")
    if path.is_dir() and ((path / "metadata.yaml").is_file() or not any(path.iterdir())):
        shutil.rmtree(path)
        return
    raise FgslamError(f"{path}: exists and is not a rosbag2 folder; not replacing it")


class Rosbag2Sink:
    """A rosbag2 writer of fgslam's estimate (topics and frames: the module docstring).

    ``storage``: ``sqlite3`` or ``mcap``. ``T_body_cam`` (4x4) adds ``base_link -> camera_optical_frame`` to
    ``/tf_static``; ``camera`` is the intrinsics sent as ``camera_info`` with each image. Thread-safe; messages
    are written in the order of the calls (call in time order). An existing ``path`` raises
    :class:`FgslamError` unless ``overwrite``.
    """

    def __init__(self, path: str | Path, storage: str = "sqlite3", *, overwrite: bool = False,
                 T_body_cam: np.ndarray | None = None, camera: CameraIntrinsics | None = None) -> None:
        from rosbags.rosbag2 import Writer, WriterError

        from fgslam.io.rosbag import make_typestore

        self.path = Path(path)
        plugin = _storage_plugin(storage)
        self.storage = plugin.name.lower()
        _prepare_path(self.path, overwrite)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise FgslamError(f"{self.path}: cannot create the folder ({exc.strerror or exc})") from exc
        self.T_body_cam = None if T_body_cam is None else np.asarray(T_body_cam, dtype=float).reshape(4, 4)
        self.camera = camera
        self.store = make_typestore()
        self.counts: dict[str, int] = {}
        self._conns: dict[str, Any] = {}
        self._static_done = False
        self._lock = threading.Lock()
        self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=plugin)
        try:
            self._writer.open()
        except (WriterError, OSError) as exc:
            raise FgslamError(f"{self.path}: cannot write the bag ({exc})") from exc
        self._open = True

    # -- message pieces --------------------------------------------------------------------------------
    def _t(self, name: str) -> Any:
        return self.store.types[name]

    def _stamp(self, t_ns: int) -> Any:
        sec, nsec = divmod(int(t_ns), NS_PER_S)
        if not 0 <= sec <= MAX_SEC:
            raise FgslamError(f"time stamp {int(t_ns)} ns is outside ROS time (0 to 2^31 s)")
        return self._t("builtin_interfaces/msg/Time")(sec=sec, nanosec=nsec)

    def _header(self, t_ns: int, frame_id: str) -> Any:
        return self._t("std_msgs/msg/Header")(stamp=self._stamp(t_ns), frame_id=frame_id)

    def _pose(self, p: np.ndarray, q_wxyz: np.ndarray) -> Any:
        T = self._t
        return T("geometry_msgs/msg/Pose")(
            position=T("geometry_msgs/msg/Point")(x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=T("geometry_msgs/msg/Quaternion")(x=float(q_wxyz[1]), y=float(q_wxyz[2]),
                                                          z=float(q_wxyz[3]), w=float(q_wxyz[0])))

    def _transform(self, t_ns: int, parent: str, child: str, p: np.ndarray, q_wxyz: np.ndarray) -> Any:
        T = self._t
        tr = T("geometry_msgs/msg/Transform")(
            translation=T("geometry_msgs/msg/Vector3")(x=float(p[0]), y=float(p[1]), z=float(p[2])),
            rotation=T("geometry_msgs/msg/Quaternion")(x=float(q_wxyz[1]), y=float(q_wxyz[2]),
                                                       z=float(q_wxyz[3]), w=float(q_wxyz[0])))
        return T("geometry_msgs/msg/TransformStamped")(header=self._header(t_ns, parent), child_frame_id=child,
                                                       transform=tr)

    # -- writing ------------------------------------------------------------------------------------------
    def _emit(self, topic: str, t_ns: int, msg: Any) -> None:
        """Serialize and write one message (bag time = stamp); connections are added on first use."""
        from rosbags.rosbag2 import WriterError

        if not self._open:
            raise FgslamError(f"{self.path}: the bag is closed")
        msgtype = _TYPES[topic]
        try:
            conn = self._conns.get(topic)
            if conn is None:
                conn = self._conns[topic] = self._writer.add_connection(
                    topic, msgtype, typestore=self.store, offered_qos_profiles=_offered_qos(topic in _LATCHED))
            self._writer.write(conn, int(t_ns), self.store.serialize_cdr(msg, msgtype))
        except (WriterError, OSError) as exc:
            raise FgslamError(f"{self.path}: cannot write {topic} ({exc})") from exc
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _static(self, t_ns: int) -> None:
        """``/tf_static`` once, stamped with the first message's time."""
        if self._static_done:
            return
        self._static_done = True
        tfs = [self._transform(t_ns, MAP_FRAME, ODOM_FRAME, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))]
        if self.T_body_cam is not None:
            tfs.append(self._transform(t_ns, BASE_FRAME, CAMERA_FRAME, self.T_body_cam[:3, 3],
                                       quat_wxyz_from_rot(self.T_body_cam[:3, :3])))
        self._emit(TF_STATIC_TOPIC, t_ns, self._t("tf2_msgs/msg/TFMessage")(transforms=tfs))

    def write_pose(self, t_ns: int, position_m: np.ndarray, quat_wxyz: np.ndarray,
                   covariance: np.ndarray | None = None) -> None:
        """One fused pose as ``/fgslam/odometry`` and ``/tf`` (``covariance``: GTSAM ``[rot, trans]`` 6x6)."""
        T = self._t
        p = np.asarray(position_m, dtype=float).reshape(3)
        q = np.asarray(quat_wxyz, dtype=float).reshape(4)
        Tm = np.eye(4)
        if covariance is not None:
            from fgslam.geometry import rot_from_quat_wxyz

            Tm[:3, :3] = rot_from_quat_wxyz(q)
        twist_cov = np.zeros(36)
        twist_cov[0] = -1.0
        zero3 = T("geometry_msgs/msg/Vector3")(x=0.0, y=0.0, z=0.0)
        odom = T("nav_msgs/msg/Odometry")(
            header=self._header(t_ns, MAP_FRAME), child_frame_id=BASE_FRAME,
            pose=T("geometry_msgs/msg/PoseWithCovariance")(pose=self._pose(p, q),
                                                           covariance=ros_pose_covariance(Tm, covariance)),
            twist=T("geometry_msgs/msg/TwistWithCovariance")(
                twist=T("geometry_msgs/msg/Twist")(linear=zero3, angular=zero3), covariance=twist_cov))
        tf = T("tf2_msgs/msg/TFMessage")(transforms=[self._transform(t_ns, ODOM_FRAME, BASE_FRAME, p, q)])
        with self._lock:
            self._static(t_ns)
            self._emit(ODOMETRY_TOPIC, t_ns, odom)
            self._emit(TF_TOPIC, t_ns, tf)

    def write(self, pose: PoseEstimate) -> None:
        """One fused pose (the pipeline's PoseSink protocol)."""
        T = np.asarray(pose.T_world_body, dtype=float).reshape(4, 4)
        if not np.all(np.isfinite(T)):
            raise FgslamError(f"pose at t_ns={pose.t_ns} has non-finite values")
        self.write_pose(pose.t_ns, T[:3, 3], quat_wxyz_from_rot(T[:3, :3]), pose.covariance)

    def write_path(self, t_ns: int, keyframes: Trajectory) -> None:
        """The keyframe poses as one ``nav_msgs/Path`` stamped ``t_ns`` (each pose with its own stamp)."""
        T = self._t
        poses = [T("geometry_msgs/msg/PoseStamped")(header=self._header(int(t), MAP_FRAME), pose=self._pose(p, q))
                 for t, p, q in zip(keyframes.t_ns.tolist(), keyframes.positions_m, keyframes.quats_wxyz,
                                    strict=True)]
        msg = T("nav_msgs/msg/Path")(header=self._header(t_ns, MAP_FRAME), poses=poses)
        with self._lock:
            self._static(t_ns)
            self._emit(PATH_TOPIC, t_ns, msg)

    def write_cloud(self, t_ns: int, points: np.ndarray, colours: np.ndarray | None = None) -> None:
        """Landmarks (N, 3) in ``map`` as a PointCloud2: x, y, z float32, plus ``rgb`` from ``colours`` (N, 3)
        uint8 RGB, packed as PCL does (a float32 field whose bytes are 0x00RRGGBB)."""
        T = self._t
        xyz = np.asarray(points, dtype=float).reshape(-1, 3)
        PF = T("sensor_msgs/msg/PointField")
        names = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
        if colours is not None:
            names.append(("rgb", "<u4"))
        arr = np.zeros(len(xyz), dtype=np.dtype(names))
        arr["x"], arr["y"], arr["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        if colours is not None:
            c = np.asarray(colours, dtype=np.uint32).reshape(-1, 3)
            if len(c) != len(xyz):
                raise FgslamError(f"write_cloud: {len(c)} colours for {len(xyz)} points")
            arr["rgb"] = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
        fields = [PF(name=n, offset=4 * i, datatype=PF.FLOAT32, count=1) for i, (n, _) in enumerate(names)]
        step = arr.dtype.itemsize
        msg = T("sensor_msgs/msg/PointCloud2")(
            header=self._header(t_ns, MAP_FRAME), height=1, width=len(xyz), fields=fields, is_bigendian=False,
            point_step=step, row_step=step * len(xyz), data=np.frombuffer(arr.tobytes(), dtype=np.uint8),
            is_dense=bool(np.all(np.isfinite(xyz))))
        with self._lock:
            self._static(t_ns)
            self._emit(MAP_TOPIC, t_ns, msg)

    def write_image(self, t_ns: int, image: np.ndarray) -> None:
        """An 8-bit gray (mono8) or BGR (bgr8) image on ``/camera/image_raw``, with ``camera_info`` if known."""
        T = self._t
        img = np.ascontiguousarray(image)
        if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
            raise FgslamError(f"image at t_ns={t_ns}: expected 8-bit gray or BGR, got {img.dtype} {img.shape}")
        h, w = img.shape[:2]
        enc, ch = ("mono8", 1) if img.ndim == 2 else ("bgr8", 3)
        msg = T("sensor_msgs/msg/Image")(header=self._header(t_ns, CAMERA_FRAME), height=h, width=w, encoding=enc,
                                         is_bigendian=0, step=w * ch, data=img.reshape(-1))
        info = self._camera_info(t_ns) if self.camera is not None else None
        with self._lock:
            self._static(t_ns)
            self._emit(IMAGE_TOPIC, t_ns, msg)
            if info is not None:
                self._emit(CAMERA_INFO_TOPIC, t_ns, info)

    def _camera_info(self, t_ns: int) -> Any:
        T = self._t
        c = self.camera
        assert c is not None
        K = c.K
        P = np.hstack([K, np.zeros((3, 1))])
        roi = T("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return T("sensor_msgs/msg/CameraInfo")(
            header=self._header(t_ns, CAMERA_FRAME), height=c.height, width=c.width, distortion_model="plumb_bob",
            d=np.asarray(c.distortion, dtype=float), k=K.reshape(9), r=np.eye(3).reshape(9), p=P.reshape(12),
            binning_x=0, binning_y=0, roi=roi)

    # -- end ----------------------------------------------------------------------------------------------
    def close(self) -> None:
        """Write the bag's index and ``metadata.yaml`` (idempotent)."""
        from rosbags.rosbag2 import WriterError

        with self._lock:
            if not self._open:
                return
            self._open = False
            try:
                self._writer.close()
            except (WriterError, OSError) as exc:
                raise FgslamError(f"{self.path}: cannot finish the bag ({exc})") from exc

    def abort(self) -> None:
        """Stop without finishing the bag and remove what was written (after an error)."""
        with self._lock:
            if self._open:
                self._open = False
                try:
                    self._writer.abort()
                except Exception:  # noqa: BLE001 - the folder is removed anyway
                    pass
            shutil.rmtree(self.path, ignore_errors=True)

    def __enter__(self) -> Rosbag2Sink:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


__all__ = ["BAG_VERSION", "BASE_FRAME", "CAMERA_FRAME", "CAMERA_INFO_TOPIC", "IMAGE_TOPIC", "MAP_FRAME", "MAP_TOPIC",
           "ODOMETRY_TOPIC", "ODOM_FRAME", "PATH_TOPIC", "STORAGES", "TF_STATIC_TOPIC", "TF_TOPIC", "Rosbag2Sink",
           "ros_pose_covariance"]
