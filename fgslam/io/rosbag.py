"""ROS 1 and ROS 2 bags (``.bag``, rosbag2 folders, ``.db3``, ``.mcap``) through rosbags, as a Driver.

Topics are mapped by message type (frames per REP-103: ROS world ENU / body FLU are ours already):

==================================================  ==============================================================
``ardrone_autonomy/msg/Navdata``                    NAVDATA (vx/vy/vz mm/s -> m/s, rotX/Y/Z deg -> rad, altd mm -> m),
(``/ardrone/navdata``)                              ATTITUDE (rotX, rotY, rotZ) and ALTITUDE (altd)
``sensor_msgs/msg/Imu`` (``/ardrone/imu``)          IMU (a ``*_ned``/``*frd`` frame_id is turned from FRD to FLU)
``sensor_msgs/msg/Image``, ``CompressedImage``      CAMERA (``camera_topic``; default ``/ardrone/bottom/image_raw``,
                                                    else the first image topic), decoded when streamed
``sensor_msgs/msg/CameraInfo``                      the camera intrinsics of that image topic
``sensor_msgs/msg/Range``                           ALTITUDE (``range`` m)
``geometry_msgs/msg/PoseStamped``,                  GROUND_TRUTH if the topic is ``groundtruth_topic`` or its name
``PoseWithCovarianceStamped``, ``TransformStamped``,  says groundtruth/mocap/vicon/optitrack/vrpn; every pose topic is
``nav_msgs/msg/Odometry``                           also in :attr:`RosbagReader.trajectories`; fgslam's own
                                                    ``/fgslam/odometry`` (``fgslam export --format rosbag2``), else
                                                    the first other one (e.g. ``/ardrone/odometry``), is
                                                    :meth:`reference` (``reference.tum`` of a converted log)
``tf2_msgs/msg/TFMessage`` on ``/tf_static``         ``T_body_cam`` when it holds ``base_link -> <the camera
                                                    image's frame_id>`` (else guessed from a bottom/front topic)
==================================================  ==============================================================

fgslam's odometry is read as the reference, not as ground truth: it is an estimate, and ``export -> convert``
then gives back the run's ``trajectory.tum`` as ``reference.tum`` (exactly: float64 poses, ns stamps), the
images, ``camera_info`` and ``T_body_cam``: the converted log can be tracked (``fgslam track``) and its
reference scored (``fgslam eval``).
Other topics are only counted. Stamps are the header stamps (the bag's receive time where a message has none).
The ardrone_autonomy message types are registered from their ``.msg`` text (ROS 1 bags also carry their own
definitions). A ROS 1 bag whose index is lost (a bag cut short) raises :class:`DatasetError`; with
``strict=False`` its chunks are scanned record by record and every complete message is kept.
"""

from __future__ import annotations

import bz2
import re
import struct
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fgslam.errors import DatasetError, FgslamError
from fgslam.io.datasets import ImageLoader, RecordingReader, trajectory_poses
from fgslam.types import Attitude, CameraIntrinsics, Imu, Navdata, Sensor, SonarAltitude, Trajectory

# The legacy /ardrone/navdata message (ardrone_autonomy msg/Navdata.msg, BSD-3, AutonomyLab), without comments.
ARDRONE_NAVDATA_MSG = """\
std_msgs/Header header
float32 batteryPercent
uint32 state
int32 magX
int32 magY
int32 magZ
int32 pressure
int32 temp
float32 wind_speed
float32 wind_angle
float32 wind_comp_angle
float32 rotX
float32 rotY
float32 rotZ
int32 altd
float32 vx
float32 vy
float32 vz
float32 ax
float32 ay
float32 az
uint8 motor1
uint8 motor2
uint8 motor3
uint8 motor4
uint32 tags_count
uint32[] tags_type
uint32[] tags_xc
uint32[] tags_yc
uint32[] tags_width
uint32[] tags_height
float32[] tags_orientation
float32[] tags_distance
float32 tm
"""
NAVDATA_TYPE = "ardrone_autonomy/msg/Navdata"
DEFAULT_CAMERA_TOPICS = ("/ardrone/bottom/image_raw", "/ardrone/image_raw", "/ardrone/front/image_raw")
GROUND_TRUTH_NAMES = re.compile(r"ground_?truth|mocap|vicon|optitrack|vrpn|leica", re.IGNORECASE)
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
              "geometry_msgs/msg/TransformStamped", "nav_msgs/msg/Odometry")
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
TF_TYPE = "tf2_msgs/msg/TFMessage"
# fgslam's own fused estimate in a bag it wrote, and the body frame of its /tf_static: the names rosbag2_export
# writes (ODOMETRY_TOPIC, BASE_FRAME), spelled here so that the reader does not import the exporter back
FGSLAM_ODOMETRY_TOPIC = "/fgslam/odometry"
BODY_FRAME = "base_link"
MM_PER_M = 1000.0
R_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def make_typestore(msg_dir: str | Path | None = None, ros1: bool = False) -> Any:
    """A rosbags type store (ROS 2 Humble, or ROS 1 Noetic types) with the ardrone_autonomy Navdata registered.

    ``msg_dir``: a folder of ``ardrone_autonomy`` ``.msg`` files to register as well (e.g. the driver's ``msg/``).
    """
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    if msg_dir is not None:
        for f in sorted(Path(msg_dir).glob("*.msg")):
            types.update(get_types_from_msg(f.read_text(), f"ardrone_autonomy/msg/{f.stem}"))
    types.update(get_types_from_msg(ARDRONE_NAVDATA_MSG, NAVDATA_TYPE))
    store.register(types)
    return store


def is_rosbag(path: str | Path) -> bool:
    """A ``.bag``, ``.db3`` or ``.mcap`` file, or a rosbag2 folder (``metadata.yaml`` beside its storage files)."""
    p = Path(path)
    if p.is_file():
        return p.suffix.lower() in (".bag", ".db3", ".mcap")
    return p.is_dir() and (p / "metadata.yaml").is_file() and (
        any(p.glob("*.db3")) or any(p.glob("*.mcap")))


def _stamp_ns(msg: Any, t_bag_ns: int) -> int:
    header = getattr(msg, "header", None)
    if header is None:
        return t_bag_ns
    s = header.stamp
    t = int(s.sec) * 1_000_000_000 + int(s.nanosec)
    return t if t > 0 else t_bag_ns


def decode_image(msg: Any, path: Path, topic: str) -> np.ndarray:
    """An 8-bit gray or BGR image from a ``sensor_msgs/Image`` or ``CompressedImage``; :class:`DatasetError` if not."""
    if hasattr(msg, "format"):
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DatasetError(path, f"{topic}: compressed image ({msg.format}) cannot be decoded")
        return img if img.ndim == 2 else img[:, :, :3]
    enc = str(msg.encoding).lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.frombuffer(bytes(msg.data), np.uint8)
    channels = {"mono8": 1, "8uc1": 1, "bgr8": 3, "rgb8": 3, "8uc3": 3, "bgra8": 4, "rgba8": 4, "mono16": 2,
                "16uc1": 2}
    if enc not in channels:
        raise DatasetError(path, f"{topic}: unsupported image encoding {msg.encoding!r}")
    if data.size < h * step or step < w * channels[enc]:
        raise DatasetError(path, f"{topic}: image data of {data.size} bytes is short for {w}x{h} {enc}")
    rows = data[: h * step].reshape(h, step)[:, : w * channels[enc]]
    if channels[enc] == 2:
        big = bool(getattr(msg, "is_bigendian", 0))
        img16 = rows.copy().view(">u2" if big else "<u2").reshape(h, w)
        return (img16 >> 8).astype(np.uint8)
    img = rows.reshape(h, w, channels[enc]) if channels[enc] > 1 else rows.reshape(h, w)
    if enc.startswith("rgb"):
        img = img[:, :, [2, 1, 0]]
    if channels[enc] == 4:
        img = img[:, :, :3]
    return np.ascontiguousarray(img)


def _pose_of(msg: Any) -> tuple[list[float], list[float]]:
    """(position, quaternion wxyz) of a pose-like message."""
    if hasattr(msg, "transform"):
        tr, q = msg.transform.translation, msg.transform.rotation
        return [tr.x, tr.y, tr.z], [q.w, q.x, q.y, q.z]
    pose = msg.pose
    if hasattr(pose, "pose"):
        pose = pose.pose
    p, q = pose.position, pose.orientation
    return [p.x, p.y, p.z], [q.w, q.x, q.y, q.z]


class RosbagReader(RecordingReader):
    """A ROS 1 or ROS 2 bag as a Driver (see the module docstring for the topic mapping).

    ``camera_topic`` / ``groundtruth_topic`` choose among several; ``msg_dir`` registers more custom ``.msg``
    types. Raw per-topic counts and rates are in ``summary()["messages"]``; :attr:`trajectories` holds every
    pose topic.
    """

    name = "rosbag"

    def __init__(self, path: str | Path, strict: bool = True, camera_topic: str | None = None,
                 groundtruth_topic: str | None = None, msg_dir: str | Path | None = None) -> None:
        p = Path(path)
        if p.is_file() and p.suffix.lower() == ".db3" and (p.parent / "metadata.yaml").is_file():
            p = p.parent
        super().__init__(p, strict)
        if not p.exists():
            raise DatasetError(p, "missing file")
        self.camera_topic = camera_topic
        self.groundtruth_topic = groundtruth_topic
        self.trajectories: dict[str, Trajectory] = {}
        self.topic_types: dict[str, str] = {}
        self._msg_dir = msg_dir
        self._typestore = make_typestore(msg_dir)
        self._acc: dict[str, list[tuple[int, Any]]] = {}
        self._camera_infos: dict[str, CameraIntrinsics] = {}
        self._static_tf: dict[str, tuple[str, np.ndarray]] = {}
        self.source = f"ROS bag {p.name}"
        self._read()
        self._finish()

    # -- reading ---------------------------------------------------------------------------------------------
    def _read(self) -> None:
        from rosbags.highlevel import AnyReader, AnyReaderError

        try:
            reader = AnyReader([self.path], default_typestore=self._typestore)
            reader.open()
        except (AnyReaderError, OSError, ValueError) as exc:
            err = DatasetError(self.path, f"cannot open the bag ({exc})")
            if self.path.is_file() and self.path.suffix.lower() == ".bag" and not self.strict:
                self.problems.append(err)
                self._salvage_ros1()
                return
            raise err from exc
        try:
            for c in reader.connections:
                self.topic_types[c.topic] = c.msgtype
            self._choose_camera_topic()
            n_ok = 0
            try:
                for conn, t_bag, raw in reader.messages():
                    self._on_raw(conn.topic, conn.msgtype, t_bag, raw, reader.deserialize)
                    n_ok += 1
            except Exception as exc:  # rosbags raises many types on damaged storage mid-file
                self._problem(DatasetError(self.path, f"bag ends or breaks after {n_ok} messages "
                                                      f"({type(exc).__name__}: {exc})"))
        finally:
            reader.close()

    def _choose_camera_topic(self) -> None:
        if self.camera_topic is None:
            images = [t for t, ty in self.topic_types.items() if ty in IMAGE_TYPES]
            preferred = [t for t in DEFAULT_CAMERA_TOPICS if t in images]
            self.camera_topic = (preferred or images or [None])[0]

    def _on_raw(self, topic: str, msgtype: str, t_bag_ns: int, raw: Any,
                deserialize: Callable[[Any, str], Any]) -> None:
        """Account one message; images of the camera topic are turned into pixels only when streamed."""
        if msgtype in IMAGE_TYPES:
            if topic == self.camera_topic:
                try:
                    msg = deserialize(raw, msgtype)
                except Exception as exc:
                    self._problem(DatasetError(self.path, f"{topic}: image message at {t_bag_ns} ns cannot be "
                                                          f"decoded ({type(exc).__name__})"))
                    return
                self._acc.setdefault(topic, []).append((_stamp_ns(msg, t_bag_ns), msg))
            else:
                self._acc.setdefault(topic, []).append((t_bag_ns, None))
            return
        try:
            msg = deserialize(raw, msgtype)
        except Exception as exc:
            self._problem(DatasetError(self.path, f"{topic}: message at {t_bag_ns} ns cannot be decoded "
                                                  f"as {msgtype} ({type(exc).__name__})"))
            return
        if msgtype == "sensor_msgs/msg/CameraInfo":
            self._on_camera_info(topic, msg)
        self._acc.setdefault(topic, []).append((_stamp_ns(msg, t_bag_ns), msg))

    def _on_camera_info(self, topic: str, msg: Any) -> None:
        ns = topic.rsplit("/", 1)[0]
        if ns in self._camera_infos:
            return
        K = np.asarray(msg.k, dtype=float).reshape(3, 3)
        d = [float(v) for v in np.asarray(msg.d, dtype=float)[:5]] + [0.0] * 5
        try:
            fx, fy, cx, cy = (float(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
            self._camera_infos[ns] = CameraIntrinsics(int(msg.width), int(msg.height), fx, fy, cx, cy,
                                                      tuple(d[:5]))  # type: ignore[arg-type]
        except ValueError as exc:
            self._problem(DatasetError(self.path, f"{topic}: unusable camera_info ({exc})"))

    def _salvage_ros1(self) -> None:
        """Scan a ROS 1 bag without its index: every complete connection and message record is kept."""
        from rosbags.typesys import get_types_from_msg

        data = self.path.read_bytes()
        conns: dict[int, tuple[str, str]] = {}
        n_ok = 0
        types: dict[str, Any] = {}
        self._typestore = make_typestore(self._msg_dir, ros1=True)

        def deserialize(raw: Any, msgtype: str) -> Any:
            return self._typestore.deserialize_ros1(raw, msgtype)

        for op, header, body in _ros1_records(data, self.path, self.problems):
            if op == 7:
                cid = struct.unpack("<I", header[b"conn"])[0]
                fields = _ros1_header(body)
                topic = header[b"topic"].decode()
                msgtype = _ros2_name(fields.get(b"type", b"").decode())
                if msgtype not in self._typestore.types:
                    try:
                        types.update(get_types_from_msg(fields.get(b"message_definition", b"").decode(), msgtype))
                        self._typestore.register(types)
                    except Exception as exc:
                        self.problems.append(DatasetError(self.path, f"{topic}: cannot parse the definition of "
                                                                     f"{msgtype} ({exc})"))
                conns[cid] = (topic, msgtype)
                self.topic_types[topic] = msgtype
            elif op == 2:
                cid = struct.unpack("<I", header[b"conn"])[0]
                sec, nsec = struct.unpack("<II", header[b"time"])
                if cid not in conns:
                    continue
                topic, msgtype = conns[cid]
                if self.camera_topic is None:
                    self._choose_camera_topic()
                self._on_raw(topic, msgtype, sec * 1_000_000_000 + nsec, body, deserialize)
                n_ok += 1
        self.extra["salvaged_messages"] = n_ok

    # -- building streams -----------------------------------------------------------------------------------------
    def _finish(self) -> None:
        for topic, items in self._acc.items():
            self._count_messages(topic, [t for t, _ in items])
        gt_topic = self.groundtruth_topic or next(
            (t for t, ty in self.topic_types.items() if ty in POSE_TYPES and GROUND_TRUTH_NAMES.search(t)), None)
        self._static_tf = self._static_transforms()
        for topic, items in self._acc.items():
            msgtype = self.topic_types[topic]
            msgs = [(t, m) for t, m in items if m is not None]
            if msgtype == NAVDATA_TYPE:
                self._navdata(msgs)
            elif msgtype == "sensor_msgs/msg/Imu" and Sensor.IMU not in self._data:
                self._imu(msgs)
            elif msgtype == "sensor_msgs/msg/Range" and Sensor.ALTITUDE not in self._data:
                ranges = [SonarAltitude(float(m.range)) for _, m in msgs]
                self._set_stream(Sensor.ALTITUDE, [t for t, _ in msgs], ranges)
            elif msgtype in IMAGE_TYPES and topic == self.camera_topic:
                self._images(topic, msgs)
            elif msgtype in POSE_TYPES and msgs:
                self._trajectory(topic, msgs, topic == gt_topic)
        if FGSLAM_ODOMETRY_TOPIC in self.trajectories and gt_topic != FGSLAM_ODOMETRY_TOPIC:
            self._reference = self.trajectories[FGSLAM_ODOMETRY_TOPIC]
            self.extra["reference_topic"] = FGSLAM_ODOMETRY_TOPIC
        if self._reference is None:
            self._reference = next((tr for tp, tr in self.trajectories.items() if tp != gt_topic), None)
        if not self._data and not self.trajectories and not self._messages:
            raise DatasetError(self.path, "no messages could be read")

    def _static_transforms(self) -> dict[str, tuple[str, np.ndarray]]:
        """child frame -> (parent frame, 4x4 ``T_parent_child``) of every transform on ``/tf_static``."""
        from fgslam.geometry import make_T, rot_from_quat_wxyz

        out: dict[str, tuple[str, np.ndarray]] = {}
        for topic, items in self._acc.items():
            if self.topic_types.get(topic) != TF_TYPE or topic.rstrip("/").rsplit("/", 1)[-1] != "tf_static":
                continue
            for _, msg in items:
                for tf in getattr(msg, "transforms", []):
                    tr, q = tf.transform.translation, tf.transform.rotation
                    qv = np.array([q.w, q.x, q.y, q.z], dtype=float)
                    if not (np.all(np.isfinite(qv)) and np.linalg.norm(qv) > 0.5):
                        continue
                    out[str(tf.child_frame_id)] = (str(tf.header.frame_id),
                                                   make_T(rot_from_quat_wxyz(qv), [tr.x, tr.y, tr.z]))
        return out

    def _navdata(self, msgs: list[tuple[int, Any]]) -> None:
        t = [tt for tt, _ in msgs]
        nav, att, alt = [], [], []
        for _, m in msgs:
            rpy = (np.radians(m.rotX), np.radians(m.rotY), np.radians(m.rotZ))
            alt_m = float(m.altd) / MM_PER_M
            nav.append(Navdata(m.vx / MM_PER_M, m.vy / MM_PER_M, m.vz / MM_PER_M, *map(float, rpy), alt_m,
                               float(m.batteryPercent), int(m.state)))
            att.append(Attitude(*map(float, rpy)))
            alt.append(SonarAltitude(alt_m))
        self._set_stream(Sensor.NAVDATA, t, nav)
        self._set_stream(Sensor.ATTITUDE, t, att)
        if Sensor.ALTITUDE not in self._data:
            self._set_stream(Sensor.ALTITUDE, t, alt)

    def _imu(self, msgs: list[tuple[int, Any]]) -> None:
        rows = []
        for _, m in msgs:
            w = np.array([m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z])
            a = np.array([m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z])
            frame = str(m.header.frame_id).lower()
            if frame.endswith("_ned") or "frd" in frame:
                w, a = R_FLU_FRD @ w, R_FLU_FRD @ a
            rows.append(Imu(*w.tolist(), *a.tolist()))
        self._set_stream(Sensor.IMU, [t for t, _ in msgs], rows)

    def _images(self, topic: str, msgs: list[tuple[int, Any]]) -> None:
        ns = topic.rsplit("/", 1)[0]
        self.camera = self._camera_infos.get(ns)
        if self.camera is None and msgs:
            try:
                first = self._decode(topic, msgs[0][1])
                h, w = first.shape[:2]
                self.camera = CameraIntrinsics(w, h, float(w), float(w), w / 2 - 0.5, h / 2 - 0.5)
                self.extra["camera_note"] = f"no camera_info for {topic}: a nominal camera (fx = width)"
            except FgslamError as exc:
                self._problem(exc)
        if "bottom" in topic:
            from fgslam.geometry import T_BODY_CAM_BOTTOM

            self.T_body_cam = T_BODY_CAM_BOTTOM.copy()
        elif "front" in topic:
            from fgslam.geometry import T_BODY_CAM_FRONT

            self.T_body_cam = T_BODY_CAM_FRONT.copy()
        frame = str(getattr(getattr(msgs[0][1], "header", None), "frame_id", "")) if msgs else ""
        static = self._static_tf.get(frame)
        if static is not None and static[0] == BODY_FRAME:
            # the bag's own calibration beats a guess from the topic name
            self.T_body_cam = static[1]
            self.extra["T_body_cam_from"] = f"/tf_static {BODY_FRAME} -> {frame}"
        loaders: list[tuple[ImageLoader, str]] = [
            (self._loader(topic, raw), f"{self.path.name}:{topic}@{t}") for t, raw in msgs]
        self._set_stream(Sensor.CAMERA, [t for t, _ in msgs], loaders)

    def _decode(self, topic: str, msg: Any) -> np.ndarray:
        return decode_image(msg, self.path, topic)

    def _loader(self, topic: str, msg: Any) -> ImageLoader:
        return lambda: self._decode(topic, msg)

    def _trajectory(self, topic: str, msgs: list[tuple[int, Any]], is_gt: bool) -> None:
        t = np.array([tt for tt, _ in msgs], dtype=np.int64)
        pq = [_pose_of(m) for _, m in msgs]
        pos = np.array([p for p, _ in pq], dtype=float)
        q = np.array([qq for _, qq in pq], dtype=float)
        norms = np.linalg.norm(q, axis=1)
        good = np.isfinite(norms) & (norms > 0.5) & np.all(np.isfinite(pos), axis=1)
        if not good.all():
            self._problem(DatasetError(self.path, f"{topic}: {int((~good).sum())} poses with a bad quaternion"))
        order = np.argsort(t[good], kind="stable")
        tg, pg, qg = t[good][order], pos[good][order], (q[good] / norms[good, None])[order]
        keep = np.concatenate([[True], np.diff(tg) > 0]) if len(tg) else np.zeros(0, bool)
        traj = Trajectory(tg[keep], pg[keep], qg[keep], name=topic.strip("/") or topic)
        self.trajectories[topic] = traj
        if is_gt:
            self._set_stream(Sensor.GROUND_TRUTH, traj.t_ns, trajectory_poses(traj))
        elif topic.endswith("odometry") and self._reference is None:
            self._reference = traj


def _ros2_name(ros1_type: str) -> str:
    pkg, _, name = ros1_type.partition("/")
    return f"{pkg}/msg/{name}" if "/msg/" not in ros1_type else ros1_type


def _ros1_header(buf: bytes) -> dict[bytes, bytes]:
    """The ``name=value`` fields of a ROS 1 record header."""
    out: dict[bytes, bytes] = {}
    i = 0
    while i + 4 <= len(buf):
        (n,) = struct.unpack_from("<I", buf, i)
        field = buf[i + 4: i + 4 + n]
        i += 4 + n
        name, _, value = field.partition(b"=")
        out[name] = value
    return out


def _ros1_records(data: bytes, path: Path, problems: list[FgslamError]) -> Iterator[tuple[int, dict[bytes, bytes],
                                                                                          bytes]]:
    """Records of a ROS 1 (v2.0) bag, descending into chunks; stops quietly at the first incomplete record."""
    magic = b"#ROSBAG V2.0\n"
    if not data.startswith(magic):
        raise DatasetError(path, "not a ROS 1 bag (no '#ROSBAG V2.0' magic)")

    def walk(buf: bytes, start: int) -> Iterator[tuple[int, dict[bytes, bytes], bytes]]:
        i = start
        while i + 4 <= len(buf):
            (hlen,) = struct.unpack_from("<I", buf, i)
            if i + 4 + hlen + 4 > len(buf):
                problems.append(DatasetError(path, f"incomplete record at byte {i} (file cut short)"))
                return
            header = _ros1_header(buf[i + 4: i + 4 + hlen])
            (dlen,) = struct.unpack_from("<I", buf, i + 4 + hlen)
            body_start = i + 8 + hlen
            if body_start + dlen > len(buf):
                problems.append(DatasetError(path, f"incomplete record at byte {i} (file cut short)"))
                if header.get(b"op") == b"\x05":
                    yield from _chunk_prefix(header, buf[body_start:], path, problems, walk)
                return
            body = buf[body_start: body_start + dlen]
            op = header.get(b"op", b"\x00")[0]
            if op == 5:
                yield from _chunk_prefix(header, body, path, problems, walk)
            else:
                yield op, header, body
            i = body_start + dlen

    yield from walk(data, len(magic))


def _chunk_prefix(header: dict[bytes, bytes], body: bytes, path: Path, problems: list[FgslamError],
                  walk: Callable[[bytes, int], Iterator[tuple[int, dict[bytes, bytes], bytes]]],
                  ) -> Iterator[tuple[int, dict[bytes, bytes], bytes]]:
    """The records of a (possibly incomplete) chunk."""
    compression = header.get(b"compression", b"none")
    if compression == b"none":
        inner = body
    elif compression == b"bz2":
        try:
            inner = bz2.BZ2Decompressor().decompress(body)
        except (OSError, ValueError) as exc:
            problems.append(DatasetError(path, f"bz2 chunk cannot be decompressed ({exc})"))
            return
    else:
        problems.append(DatasetError(path, f"chunk compression {compression.decode()!r} is not supported when "
                                           "salvaging"))
        return
    yield from walk(inner, 0)


__all__ = ["ARDRONE_NAVDATA_MSG", "FGSLAM_ODOMETRY_TOPIC", "NAVDATA_TYPE", "RosbagReader", "decode_image", "is_rosbag",
           "make_typestore"]
