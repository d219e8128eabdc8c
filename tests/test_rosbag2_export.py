"""fgslam export --format rosbag2 (fgslam.io.rosbag2_export): a real isam2 run written as a ROS 2 bag, read back
with rosbags' own Reader (sqlite3 and MCAP storage), the online sink, errors, and export -> convert round trip."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from fgslam.cli import app
from fgslam.errors import FgslamError
from fgslam.geometry import make_T, rot_from_euler, rot_from_quat_wxyz
from fgslam.io.export import export_map, landmark_colours, load_run_map
from fgslam.io.logformat import LogReader
from fgslam.io.rosbag import FGSLAM_ODOMETRY_TOPIC
from fgslam.io.rosbag2_export import ODOMETRY_TOPIC, Rosbag2Sink
from fgslam.io.tum import read_tum
from fgslam.types import PoseEstimate, Sensor, Trajectory
from tests.test_export import distorted_isam2_run

TOPICS = {"/fgslam/odometry", "/tf", "/tf_static", "/fgslam/path", "/fgslam/map", "/camera/image_raw",
          "/camera/camera_info"}


def _read_bag(bag: Path) -> tuple[dict[str, list[tuple[int, Any]]], dict[str, Any]]:
    """topic -> [(bag time, message)] read by rosbags' rosbag2 Reader, and the bag's connections and start."""
    from rosbags.rosbag2 import Reader

    from fgslam.io.rosbag import make_typestore

    store = make_typestore()
    out: dict[str, list[tuple[int, Any]]] = {}
    with Reader(bag) as r:
        for conn, t, raw in r.messages():
            out.setdefault(conn.topic, []).append((t, store.deserialize_cdr(raw, conn.msgtype)))
        info = {"topics": {c.topic for c in r.connections}, "start_time": r.start_time}
    return out, info


def _ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


@pytest.fixture(scope="module")
def run_and_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return distorted_isam2_run(tmp_path_factory)


@pytest.fixture(scope="module")
def bag(run_and_log: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The run exported with its images, sqlite3 storage."""
    out = tmp_path_factory.mktemp("bags") / "run-bag"
    export_map(run_and_log[0], "rosbag2", out, images=True)
    return out


def test_topics_counts_stamps_and_frames(run_and_log: tuple[Path, Path], bag: Path) -> None:
    run, log = run_and_log
    traj = read_tum(run / "trajectory.tum")
    kfs = read_tum(run / "keyframes_ba.tum")
    reader = LogReader(log, load_images=False)
    cam_t = reader.times(Sensor.CAMERA)
    msgs, r = _read_bag(bag)
    assert set(msgs) == TOPICS and r["topics"] == TOPICS
    counts = {k: len(v) for k, v in msgs.items()}
    assert counts == {"/fgslam/odometry": len(traj), "/tf": len(traj), "/tf_static": 1, "/fgslam/path": 1,
                      "/fgslam/map": 1, "/camera/image_raw": len(cam_t), "/camera/camera_info": len(cam_t)}

    # odometry: header stamp = bag time = t_ns exactly, float64 pose exactly, REP 105 frames
    odo = msgs["/fgslam/odometry"]
    np.testing.assert_array_equal([t for t, _ in odo], traj.t_ns)
    np.testing.assert_array_equal([_ns(m.header.stamp) for _, m in odo], traj.t_ns)
    assert {(m.header.frame_id, m.child_frame_id) for _, m in odo} == {("map", "base_link")}
    pos = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z] for _, m in odo])
    q = np.array([[m.pose.pose.orientation.w, m.pose.pose.orientation.x, m.pose.pose.orientation.y,
                   m.pose.pose.orientation.z] for _, m in odo])
    np.testing.assert_array_equal(pos, traj.positions_m)
    np.testing.assert_array_equal(q, traj.quats_wxyz)
    m0 = odo[0][1]
    assert not np.any(m0.pose.covariance) and m0.twist.covariance[0] == -1.0  # unknown / not estimated

    # tf: odom -> base_link per pose; tf_static: map -> odom (identity), base_link -> camera optical frame
    tf = msgs["/tf"]
    assert {(tr.header.frame_id, tr.child_frame_id) for _, m in tf for tr in m.transforms} == {("odom", "base_link")}
    np.testing.assert_array_equal([_ns(m.transforms[0].header.stamp) for _, m in tf], traj.t_ns)
    static = {tr.child_frame_id: tr for tr in msgs["/tf_static"][0][1].transforms}
    assert static["odom"].header.frame_id == "map" and static["odom"].transform.rotation.w == 1.0
    cam_tf = static["camera_optical_frame"]
    assert cam_tf.header.frame_id == "base_link"
    rq = cam_tf.transform.rotation
    T_bc = make_T(rot_from_quat_wxyz(np.array([rq.w, rq.x, rq.y, rq.z])),
                  [cam_tf.transform.translation.x, cam_tf.transform.translation.y, cam_tf.transform.translation.z])
    np.testing.assert_allclose(T_bc, reader.meta.T_body_cam, atol=1e-12)

    # path: the bundle-adjusted keyframes, stamped at the run's end
    t_path, path = msgs["/fgslam/path"][0]
    assert path.header.frame_id == "map" and t_path == _ns(path.header.stamp) == max(traj.t_ns[-1], cam_t[-1])
    np.testing.assert_array_equal([_ns(p.header.stamp) for p in path.poses], kfs.t_ns)
    np.testing.assert_array_equal([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in path.poses],
                                  kfs.positions_m)

    # map: x, y, z float32 + PCL-packed rgb from the images
    m = load_run_map(run)
    _, cloud = msgs["/fgslam/map"][0]
    assert cloud.header.frame_id == "map" and cloud.height == 1 and cloud.width == len(m.landmark_ids)
    assert [(f.name, f.offset, f.datatype) for f in cloud.fields] == [("x", 0, 7), ("y", 4, 7), ("z", 8, 7),
                                                                      ("rgb", 12, 7)]
    pts = np.frombuffer(bytes(cloud.data), dtype=np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                                           ("rgb", "<u4")]))
    np.testing.assert_array_equal(np.column_stack([pts["x"], pts["y"], pts["z"]]),
                                  m.landmark_xyz_m.astype(np.float32))
    colours, source = landmark_colours(m)
    assert source == "image"
    rgb = np.column_stack([(pts["rgb"] >> 16) & 255, (pts["rgb"] >> 8) & 255, pts["rgb"] & 255])
    np.testing.assert_array_equal(rgb, colours)

    # images: the log's frames as they are, in the camera optical frame, with camera_info
    imgs = msgs["/camera/image_raw"]
    np.testing.assert_array_equal([_ns(i.header.stamp) for _, i in imgs], cam_t)
    assert {i.header.frame_id for _, i in imgs} == {"camera_optical_frame"}
    first = imgs[0][1]
    assert first.encoding == "mono8" and (first.height, first.width) == (360, 640)
    np.testing.assert_array_equal(np.asarray(first.data).reshape(360, 640), reader.read_image(reader.image_files()[0]))
    info = msgs["/camera/camera_info"][0][1]
    np.testing.assert_array_equal(info.d, reader.meta.camera.distortion)
    np.testing.assert_array_equal(info.k.reshape(3, 3), reader.meta.camera.K)
    # every topic is in time order and the bag spans the run
    for items in msgs.values():
        assert all(a[0] <= b[0] for a, b in zip(items, items[1:], strict=False))
    assert r["start_time"] == min(traj.t_ns[0], cam_t[0])


def test_mcap_storage_reads_back(run_and_log: tuple[Path, Path], tmp_path: Path) -> None:
    out = tmp_path / "mcap-bag"
    res = export_map(run_and_log[0], "rosbag2", out, storage="mcap")
    files = sorted(p.name for p in out.iterdir())
    assert files == ["mcap-bag.mcap", "metadata.yaml"] and res.note == "mcap storage"
    assert (out / "mcap-bag.mcap").read_bytes()[:8] == b"\x89MCAP0\r\n"  # the MCAP magic
    assert "storage_identifier: mcap" in (out / "metadata.yaml").read_text()
    traj = read_tum(run_and_log[0] / "trajectory.tum")
    msgs, _ = _read_bag(out)
    assert set(msgs) == TOPICS - {"/camera/image_raw", "/camera/camera_info"}
    odo = msgs["/fgslam/odometry"]
    assert len(odo) == len(traj) == res.messages["/fgslam/odometry"]
    np.testing.assert_array_equal([_ns(m.header.stamp) for _, m in odo], traj.t_ns)
    np.testing.assert_array_equal([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z]
                                   for _, m in odo], traj.positions_m)


def test_mcap_bag_reads_with_the_mcap_reader(run_and_log: tuple[Path, Path], tmp_path: Path) -> None:
    """The MCAP file read by the ``mcap`` package's own reader (not rosbags): the topics with their ROS 2 schemas,
    one odometry message per fused pose with the log time of its stamp, and the CDR payload decoding to it."""
    reader_mod = pytest.importorskip("mcap.reader")
    from fgslam.io.rosbag import make_typestore

    out = tmp_path / "mcap-bag"
    export_map(run_and_log[0], "rosbag2", out, storage="mcap")
    traj = read_tum(run_and_log[0] / "trajectory.tum")
    counts: dict[str, int] = {}
    schemas: dict[str, str] = {}
    odo_t, odo_xyz = [], []
    store = make_typestore()
    with (out / "mcap-bag.mcap").open("rb") as f:
        for schema, channel, message in reader_mod.make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = schema.name
            if channel.topic == "/fgslam/odometry":
                msg = store.deserialize_cdr(message.data, schema.name)
                odo_t.append(message.log_time)
                odo_xyz.append([msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z])
    assert set(counts) == TOPICS - {"/camera/image_raw", "/camera/camera_info"}
    assert schemas["/fgslam/odometry"] == "nav_msgs/msg/Odometry" and schemas["/tf"] == "tf2_msgs/msg/TFMessage"
    assert schemas["/fgslam/map"] == "sensor_msgs/msg/PointCloud2" and schemas["/fgslam/path"] == "nav_msgs/msg/Path"
    assert counts["/fgslam/odometry"] == len(traj)
    np.testing.assert_array_equal(odo_t, traj.t_ns)
    np.testing.assert_array_equal(odo_xyz, traj.positions_m)


def test_export_convert_round_trip(run_and_log: tuple[Path, Path], bag: Path, tmp_path: Path) -> None:
    """convert reads fgslam's odometry as the log's reference.tum: the run's trajectory to 1 ns / 1e-9 m; the
    images, camera (with distortion) and T_body_cam come back too."""
    run, log = run_and_log
    assert ODOMETRY_TOPIC == FGSLAM_ODOMETRY_TOPIC
    out = tmp_path / "log-back"
    res = CliRunner().invoke(app, ["convert", str(bag), "--out", str(out)])
    assert res.exit_code == 0, res.output
    back = LogReader(out)
    orig = LogReader(log)
    ref = back.reference()
    traj = read_tum(run / "trajectory.tum")
    assert ref is not None and back.ground_truth() is None
    np.testing.assert_array_equal(ref.t_ns, traj.t_ns)
    assert np.abs(ref.positions_m - traj.positions_m).max() <= 1e-9
    # the reader normalises the (9-decimal) quaternions: the rotations agree to ~1e-9 rad
    dR = np.einsum("nji,njk->nik", rot_from_quat_wxyz(traj.quats_wxyz), rot_from_quat_wxyz(ref.quats_wxyz))
    assert Rotation.from_matrix(dR).magnitude().max() < 1e-8
    assert back.meta.camera == orig.meta.camera
    np.testing.assert_allclose(back.meta.T_body_cam, orig.meta.T_body_cam, atol=1e-12)
    np.testing.assert_array_equal(back.times(Sensor.CAMERA), orig.times(Sensor.CAMERA))
    np.testing.assert_array_equal(back.read_image(back.image_files()[5]), orig.read_image(orig.image_files()[5]))


def test_online_sink_covariance_cloud_and_close(tmp_path: Path) -> None:
    """Rosbag2Sink as the pipeline would use it: PoseEstimate with a GTSAM [rot, trans] covariance, a cloud
    without colour, closing twice; the covariance comes out in ROS's (x, y, z, rot X, rot Y, rot Z) order about
    the map's axes."""
    out = tmp_path / "online"
    R = rot_from_euler(0.0, 0.0, np.pi / 2)  # yawed 90 deg: body x is world y
    C = np.diag([1e-4, 2e-4, 3e-4, 0.01, 0.02, 0.03])  # rot x, y, z; trans x, y, z (body)
    with Rosbag2Sink(out, "mcap") as sink:
        sink.write(PoseEstimate(1_500_000_001, make_T(R, [1.0, 2.0, 3.0]), C))
        sink.write(PoseEstimate(1_600_000_000, make_T(R, [1.1, 2.0, 3.0])))
        sink.write_cloud(1_600_000_000, np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]))
        sink.write_path(1_600_000_000, Trajectory([1_500_000_001], [[1.0, 2.0, 3.0]], [[1.0, 0.0, 0.0, 0.0]]))
    sink.close()
    msgs, _ = _read_bag(out)
    assert {k: len(v) for k, v in msgs.items()} == {"/tf_static": 1, "/fgslam/odometry": 2, "/tf": 2,
                                                    "/fgslam/map": 1, "/fgslam/path": 1}
    t0, odo = msgs["/fgslam/odometry"][0]
    assert t0 == 1_500_000_001 and (odo.header.stamp.sec, odo.header.stamp.nanosec) == (1, 500_000_001)
    cov = np.asarray(odo.pose.covariance).reshape(6, 6)
    np.testing.assert_allclose(np.diag(cov), [0.02, 0.01, 0.03, 2e-4, 1e-4, 3e-4], atol=1e-15)
    assert not np.any(msgs["/fgslam/odometry"][1][1].pose.covariance)
    static = msgs["/tf_static"][0][1]
    assert [tr.child_frame_id for tr in static.transforms] == ["odom"]  # no T_body_cam given
    cloud = msgs["/fgslam/map"][0][1]
    assert [f.name for f in cloud.fields] == ["x", "y", "z"] and cloud.point_step == 12
    with pytest.raises(FgslamError, match="closed"):
        sink.write(PoseEstimate(1_700_000_000, np.eye(4)))
    with pytest.raises(FgslamError, match="outside ROS time"), Rosbag2Sink(tmp_path / "neg") as neg:
        neg.write(PoseEstimate(-1, np.eye(4)))
    assert not (tmp_path / "neg").exists()  # a bag cut short by an error is removed


def test_errors(run_and_log: tuple[Path, Path], bag: Path, tmp_path: Path) -> None:
    run = run_and_log[0]
    runner = CliRunner()

    def fails(args: list[str], text: str) -> None:
        r = runner.invoke(app, ["export", *args])
        assert r.exit_code == 1 and text in r.output and "Traceback" not in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1, r.output

    fails([str(tmp_path / "nothing"), "-f", "rosbag2", "--out", str(tmp_path / "b")], "no such RUN folder")
    (tmp_path / "empty-run").mkdir()
    fails([str(tmp_path / "empty-run"), "-f", "rosbag2", "--out", str(tmp_path / "b")], "trajectory.tum: missing")
    fails([str(run), "-f", "rosbag2", "--out", str(bag)], "exists (pass --overwrite")
    (tmp_path / "notabag").mkdir()
    (tmp_path / "notabag" / "keep.txt").write_text("x")
    fails([str(run), "-f", "rosbag2", "--out", str(tmp_path / "notabag"), "--overwrite"], "not a rosbag2 folder")
    assert (tmp_path / "notabag" / "keep.txt").is_file()
    fails([str(run), "-f", "rosbag2", "--out", str(tmp_path / "b"), "--storage", "zip"], "unknown rosbag2 storage")
    # a run whose log is gone: without --images it exports (no camera frame); with --images it is an error
    lone = tmp_path / "lone-run"
    lone.mkdir()
    (lone / "trajectory.tum").write_text((run / "trajectory.tum").read_text())
    fails([str(lone), "-f", "rosbag2", "--out", str(tmp_path / "b"), "--images"], "--images needs the run's log")
    r = runner.invoke(app, ["export", str(lone), "-f", "rosbag2", "--out", str(tmp_path / "b")])
    assert r.exit_code == 0 and "/fgslam/odometry: " in r.output, r.output
    r = runner.invoke(app, ["export", str(lone), "-f", "rosbag2", "--out", str(tmp_path / "b"), "--overwrite"])
    assert r.exit_code == 0, r.output
