"""Dataset readers on the real samples, corrupted copies, an ardrone_autonomy bag, convert / dataset-info / augment."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fgslam.cli import app
from fgslam.drivers import DRIVERS, guess_driver, open_driver
from fgslam.errors import DatasetError
from fgslam.io.datasets import EurocReader, KittiReader, TumReader
from fgslam.io.logformat import LogMeta, LogReader, LogWriter
from fgslam.types import GroundTruthPose, Measurement, Navdata, Sensor

TUD = "ardrone2_tud_optitrack/getExpData10_29_25.mat"


def test_guess_driver_on_every_sample(datasets_dir: Path) -> None:
    expected = {
        "euroc_v101_micro": "euroc", "euroc_v101_micro/mav0": "euroc", "euroc_v101_moving_90": "euroc",
        "kitti_mono_snippets/KITTI_sequence_1": "kitti", "evo_test_data/ROS_example.bag": "rosbag",
        "evo_test_data/tf_example": "rosbag", "evo_test_data/tf_example/tf_example.db3": "rosbag",
        "evo_test_data/nav2_turtlebot.mcap": "rosbag", "px4_ulog_samples/sample.ulg": "ulog",
        "mavlink_tlog_sitl_vtol/vtol.tlog": "mavlink", TUD: "tud",
        "evo_test_data/fr2_desk_groundtruth.txt": "tum", "evo_test_data/KITTI_00_gt.txt": "tum",
    }
    for rel, name in expected.items():
        assert guess_driver(datasets_dir / rel) == name, rel
    assert {"euroc", "tum", "kitti", "rosbag", "ulog", "tud"} <= set(DRIVERS)


def test_euroc_full_reader_in_flu(datasets_dir: Path) -> None:
    r = EurocReader(datasets_dir / "euroc_v101_micro")
    s = r.summary()["streams"]
    assert (s["cam0"]["count"], s["imu0"]["count"], s["groundtruth"]["count"]) == (95, 29120, 28712)
    assert s["imu0"]["rate_hz"] == pytest.approx(200.0, rel=1e-3) and s["cam0"]["rate_hz"] == pytest.approx(20.0)
    # FLU: the specific force at rest, rotated into the world, is +g on z
    from fgslam.geometry import rot_from_quat_wxyz

    gt = r.ground_truth()
    i = int(np.searchsorted(r.times(Sensor.IMU), gt.t_ns[0]))
    f_world = rot_from_quat_wxyz(gt.quats_wxyz[0]) @ r.values(Sensor.IMU)[i:i + 100, 3:].mean(0)
    np.testing.assert_allclose(f_world, [0, 0, 9.81], atol=0.6)
    assert r.T_body_cam[0, 2] > 0.99  # camera looks forward (+x body)
    first = next(iter(r.stream((Sensor.CAMERA,))))
    assert first.data.image.shape == (480, 752)


def test_euroc_cut_laid_out_as_mav0_without_it(datasets_dir: Path) -> None:
    """euroc_v101_moving_90 holds cam0/, imu0/, vicon0/ and groundtruth/ side by side: read as it is, with the
    body-frame TUM ground truth preferred to vicon0's marker poses (which span the whole sequence)."""
    r = EurocReader(datasets_dir / "euroc_v101_moving_90")
    s = r.summary()["streams"]
    assert (s["cam0"]["count"], s["imu0"]["count"], s["groundtruth"]["count"]) == (90, 1291, 1292)
    assert r.source == "EuRoC/ASL euroc_v101_moving_90" and r.camera.fx == pytest.approx(458.654)
    gt = r.ground_truth()
    cam_t = r.times(Sensor.CAMERA)
    assert gt.t_ns[0] <= cam_t[0] and cam_t[-1] <= gt.t_ns[-1]  # the window's ground truth, not vicon0's
    i = slice(int(np.searchsorted(gt.t_ns, cam_t[0])), int(np.searchsorted(gt.t_ns, cam_t[-1])))
    assert np.linalg.norm(np.diff(gt.positions_m[i], axis=0), axis=1).sum() > 1.0  # the 1.42 m it moves


def test_kitti_and_tum_readers(datasets_dir: Path, tmp_path: Path) -> None:
    k = KittiReader(datasets_dir / "kitti_mono_snippets/KITTI_sequence_2")
    gt = k.ground_truth()
    assert len(gt) == 51 and gt.positions_m[-1, 0] > 15 and abs(gt.positions_m[-1, 2]) < 2  # forward on the ground
    t = TumReader(datasets_dir / "evo_test_data/fr2_desk_groundtruth.txt")
    assert len(t.ground_truth()) == 20956 and t.dropped_duplicates == {"groundtruth": 1}
    kt = TumReader(datasets_dir / "evo_test_data/KITTI_00_gt.txt")  # times from KITTI_00_gt_times.txt
    assert len(kt.ground_truth()) == 4541 and kt.summary()["streams"]["groundtruth"]["duration_s"] > 400
    # a TUM RGB-D folder: rgb.txt + groundtruth.txt; optical camera relabelled to FLU
    seq = tmp_path / "rgbd_dataset_freiburg1_xyz"
    (seq / "rgb").mkdir(parents=True)
    import cv2

    lines = []
    for i in range(3):
        cv2.imwrite(str(seq / "rgb" / f"{i}.png"), np.full((48, 64, 3), 40 * i, np.uint8))
        lines.append(f"{1305031102.0 + i * 0.1:.6f} rgb/{i}.png")
    (seq / "rgb.txt").write_text("# color images\n" + "\n".join(lines) + "\n")
    (seq / "groundtruth.txt").write_text("1305031102.0 1 2 3 0 0 0 1\n1305031102.2 1 2 3 0 0 0 1\n")
    r = open_driver(guess_driver(seq), seq)
    assert r.camera.fx == pytest.approx(517.3)
    assert [m.sensor for m in r.stream()] == [Sensor.CAMERA] * 3
    from fgslam.geometry import rot_from_quat_wxyz

    R = rot_from_quat_wxyz(r.ground_truth().quats_wxyz[0])
    np.testing.assert_allclose(R[:, 0], [0, 0, 1], atol=1e-9)  # body x (forward) = camera z


def test_tud_flight_units_and_frames(datasets_dir: Path) -> None:
    r = open_driver("tud", datasets_dir / TUD)
    s = r.summary()
    assert s["streams"]["navdata"]["count"] == 14532 and s["streams"]["groundtruth"]["count"] == 9600
    assert s["streams"]["groundtruth"]["rate_hz"] == pytest.approx(120.0, rel=1e-3)
    assert s["messages"]["ardroneOdom"]["count"] == 14504 and r.reference() is not None
    nav = r.values(Sensor.NAVDATA)
    assert 0.85 < nav[:, 6].max() < 0.95  # altd 915 mm
    assert np.abs(nav[:, :2]).max() < 2.0  # m/s, not mm/s
    # yaw in rad, the take-off re-reference (-143.5 deg in 9 ms) removed: the drone turns by tens of degrees at most
    assert r.yaw_steps == 1 and np.ptp(nav[:, 5]) < math.radians(30)
    assert np.abs(np.diff(nav[:, 5])).max() < math.radians(5)
    imu = r.values(Sensor.IMU)
    assert 9.0 < imu[:, 5].mean() < 9.9  # FLU: +g on z


def test_ulog_and_rosbag_samples(datasets_dir: Path) -> None:
    u = open_driver("ulog", datasets_dir / "px4_ulog_samples/sample.ulg")
    s = u.summary()["streams"]
    assert s["imu0"]["count"] == 17070 and s["attitude"]["count"] == 6461 and s["groundtruth"]["count"] > 600
    imu = u.values(Sensor.IMU)
    assert imu[:, 5].mean() > 9.0  # FRD -> FLU on the bench
    b = open_driver("rosbag", datasets_dir / "evo_test_data/nav2_turtlebot.mcap")
    assert b.summary()["messages"]["/tf"]["count"] == 5422 and b.reference() is not None
    b2 = open_driver("rosbag", datasets_dir / "evo_test_data/tf_example")
    assert b2.summary()["messages"]["/tf"]["count"] == 517


def test_bag_cut_in_half(datasets_dir: Path, tmp_path: Path) -> None:
    data = (datasets_dir / "evo_test_data/ROS_example.bag").read_bytes()
    half = tmp_path / "half.bag"
    half.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="half.bag: cannot open the bag"):
        open_driver("rosbag", half)
    lenient = open_driver("rosbag", half, strict=False)
    gt = lenient.ground_truth()
    assert gt is not None and len(gt) == 12765  # the ground-truth messages come first in this bag
    assert any("cut short" in str(p) for p in lenient.problems)
    assert lenient.summary()["messages"]["ORB-SLAM"]["count"] > 0


def test_ulog_with_garbage_and_cut(datasets_dir: Path, tmp_path: Path) -> None:
    data = (datasets_dir / "px4_ulog_samples/sample.ulg").read_bytes()
    bad = tmp_path / "garbage.ulg"
    bad.write_bytes(data + bytes(range(256)) * 8)
    with pytest.raises(DatasetError, match="garbage.ulg: unknown message type"):
        open_driver("ulog", bad)
    lenient = open_driver("ulog", bad, strict=False)
    assert len(lenient.times(Sensor.IMU)) == 17070 and len(lenient.problems) == 1
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="cut short"):
        open_driver("ulog", cut)
    assert 8000 < len(open_driver("ulog", cut, strict=False).times(Sensor.IMU)) < 17070
    with pytest.raises(DatasetError, match="not a readable ULog"):
        (tmp_path / "head.ulg").write_bytes(data[:10])
        open_driver("ulog", tmp_path / "head.ulg")


def _as_dict(obj: object) -> object:
    if hasattr(obj, "_fieldnames"):
        return {f: _as_dict(getattr(obj, f)) for f in obj._fieldnames}
    return obj


def test_mat_with_missing_field_and_truncated(datasets_dir: Path, tmp_path: Path) -> None:
    import scipy.io

    from fgslam.io.tud import load_mat

    topics = _as_dict(load_mat(datasets_dir / TUD)["topicsOut"])
    del topics["ardroneNav"]["vLin"]
    bad = tmp_path / "missing.mat"
    scipy.io.savemat(bad, {"topicsOut": topics})
    with pytest.raises(DatasetError, match=r"missing.mat: topicsOut.ardroneNav.vLin is missing"):
        open_driver(guess_driver(bad), bad)
    lenient = open_driver("tud", bad, strict=False)
    assert Sensor.NAVDATA not in lenient.streams and len(lenient.times(Sensor.IMU)) == 14532
    assert len(lenient.ground_truth()) == 9600
    trunc = tmp_path / "trunc.mat"
    trunc.write_bytes((datasets_dir / TUD).read_bytes()[:5000])
    with pytest.raises(DatasetError, match="trunc.mat: not a readable MATLAB"):
        open_driver("tud", trunc)


def _write_ardrone_bag(path: Path) -> None:
    """A small ROS 2 bag with the ardrone_autonomy topics (Navdata, Imu, bottom image, camera_info)."""
    from rosbags.rosbag2 import Writer

    from fgslam.io.rosbag import NAVDATA_TYPE, make_typestore

    store = make_typestore()
    T = store.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    Vec3, Quat = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    Nav, Imu, Image, Info = (T[NAVDATA_TYPE], T["sensor_msgs/msg/Imu"], T["sensor_msgs/msg/Image"],
                             T["sensor_msgs/msg/CameraInfo"])
    Roi = T["sensor_msgs/msg/RegionOfInterest"]
    u32, f32 = np.zeros(0, np.uint32), np.zeros(0, np.float32)
    with Writer(path, version=8) as w:
        c_nav = w.add_connection("/ardrone/navdata", NAVDATA_TYPE, typestore=store)
        c_imu = w.add_connection("/ardrone/imu", "sensor_msgs/msg/Imu", typestore=store)
        c_img = w.add_connection("/ardrone/bottom/image_raw", "sensor_msgs/msg/Image", typestore=store)
        c_info = w.add_connection("/ardrone/bottom/camera_info", "sensor_msgs/msg/CameraInfo", typestore=store)
        for k in range(20):
            t_ns = 1_000_000_000 + k * 5_000_000
            h = Header(Time(t_ns // 10**9, t_ns % 10**9), "ardrone_base_link")
            nav = Nav(h, 80.0, 3, 0, 0, 0, 0, 0, 0.0, 0.0, 0.0, 1.5, -2.0, 90.0, 750, 100.0, -250.0, 0.0, 0.0, 0.0,
                      1.0, 0, 0, 0, 0, 0, u32, u32, u32, u32, u32, f32, f32, 0.0)
            w.write(c_nav, t_ns, store.serialize_cdr(nav, NAVDATA_TYPE))
            imu = Imu(h, Quat(0.0, 0.0, 0.0, 1.0), np.zeros(9), Vec3(0.01, 0.02, 0.03), np.zeros(9),
                      Vec3(0.1, 0.2, 9.8), np.zeros(9))
            w.write(c_imu, t_ns + 1, store.serialize_cdr(imu, "sensor_msgs/msg/Imu"))
            if k % 5 == 0:
                img = np.full((36, 64, 3), k, np.uint8)
                img[:, :, 0] = 200  # red channel in rgb8
                msg = Image(h, 36, 64, "rgb8", 0, 64 * 3, img.reshape(-1))
                w.write(c_img, t_ns + 2, store.serialize_cdr(msg, "sensor_msgs/msg/Image"))
                K = np.array([70.0, 0, 32, 0, 70.0, 18, 0, 0, 1])
                info = Info(h, 36, 64, "plumb_bob", np.array([0.01, 0.02, 0, 0, 0]), K, np.eye(3).reshape(-1),
                            np.zeros(12), 0, 0, Roi(0, 0, 0, 0, False))
                w.write(c_info, t_ns + 3, store.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))


def test_ardrone_autonomy_bag_units(tmp_path: Path) -> None:
    bag = tmp_path / "ardrone_bag"
    _write_ardrone_bag(bag)
    assert guess_driver(bag) == "rosbag"
    r = open_driver("rosbag", bag)
    nav = r.values(Sensor.NAVDATA)
    np.testing.assert_allclose(nav[0, :7], [0.1, -0.25, 0.0, math.radians(1.5), math.radians(-2.0),
                                            math.radians(90.0), 0.75], rtol=1e-6)
    assert len(r.times(Sensor.ATTITUDE)) == 20 and r.values(Sensor.ALTITUDE)[0, 0] == pytest.approx(0.75)
    np.testing.assert_allclose(r.values(Sensor.IMU)[0], [0.01, 0.02, 0.03, 0.1, 0.2, 9.8], rtol=1e-6)
    assert r.camera.fx == pytest.approx(70.0) and r.camera.width == 64
    frames = [m for m in r.stream() if m.sensor is Sensor.CAMERA]
    assert len(frames) == 4 and frames[0].data.image.shape == (36, 64, 3)
    assert frames[0].data.image[0, 0, 2] == 200  # rgb8 -> BGR
    out = tmp_path / "log"
    res = CliRunner().invoke(app, ["convert", str(bag), "--out", str(out)])
    assert res.exit_code == 0, res.output
    log = LogReader(out)
    assert log.meta.camera.fx == pytest.approx(70.0) and len(log.image_files()) == 4
    assert set(log.streams) >= {Sensor.NAVDATA, Sensor.IMU, Sensor.CAMERA, Sensor.ALTITUDE, Sensor.ATTITUDE}


def test_convert_and_dataset_info_cli(datasets_dir: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "tud"
    res = runner.invoke(app, ["convert", str(datasets_dir / TUD), "--out", str(out)])
    assert res.exit_code == 0, res.output
    log = LogReader(out)
    assert log.meta.source.startswith("TU Delft") and len(log.times(Sensor.NAVDATA)) == 14532
    assert (out / "reference.tum").is_file()
    res = runner.invoke(app, ["dataset-info", str(datasets_dir / "px4_ulog_samples/sample_log_small.ulg"), "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.output)
    assert info["format"] == "ulog" and info["streams"]["imu0"]["count"] == 1298
    res = runner.invoke(app, ["dataset-info", str(datasets_dir / "mavlink_tlog_sitl_vtol/vtol.tlog")])
    assert res.exit_code == 0 and "ATTITUDE" in res.output
    res = runner.invoke(app, ["dataset-info", str(datasets_dir / "ardrone2_tud_optitrack/optitrackNoiseTest.mat")])
    assert res.exit_code == 1 and "no 'topicsOut' struct" in res.output


def test_replay_and_compare_read_a_recording_directly(datasets_dir: Path, tmp_path: Path) -> None:
    """``fgslam replay/compare PATH --format F`` on a recording: converted on the fly (a temporary log), the
    recording named in the metrics; the TU Delft driver odometry (reference.tum) is compare's extra row."""
    runner = CliRunner()
    mat = datasets_dir / TUD
    res = runner.invoke(app, ["compare", str(mat), "-m", "navdata", "--no-plots", "--json", "--out",
                              str(tmp_path / "cmp")])
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert doc["log"] == str(mat) and set(doc["methods"]) == {"navdata", "reference"}
    ref = doc["methods"]["reference"]
    assert ref["poses_compared"] > 1000 and ref["ate_rmse_se3_m"] < 0.5  # its own odometry, yaw step kept
    assert (tmp_path / "cmp" / "reference" / "trajectory.tum").is_file()
    res = runner.invoke(app, ["replay", str(mat), "--format", "tud", "-m", "navdata", "-q", "--out",
                              str(tmp_path / "run")])
    assert res.exit_code == 0, res.output
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["log"] == str(mat) and metrics["ate_rmse_m"] < 0.5
    # a reader that cannot read it, a path that is nothing: one line each, exit 1
    res = runner.invoke(app, ["replay", str(mat), "--format", "kitti", "-q", "--out", str(tmp_path / "bad")])
    assert res.exit_code == 1 and len(res.output.strip().splitlines()) == 1, res.output
    res = runner.invoke(app, ["compare", str(tmp_path / "nothing"), "--out", str(tmp_path / "bad2")])
    assert res.exit_code == 1 and "nothing" in res.output


def test_log_of_passes_a_log_through_and_converts_anything_else_into_a_temporary_log(datasets_dir: Path,
                                                                                      tmp_path: Path) -> None:
    from fgslam.errors import FgslamError
    from fgslam.io.convert import log_of

    src = tmp_path / "log"
    with LogWriter(src, LogMeta(streams=(Sensor.NAVDATA,), source="unit")) as w:
        w.write(Measurement(1, Sensor.NAVDATA, Navdata(0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)))
    with log_of(src) as p:
        assert p == src
    with pytest.raises(FgslamError, match="not a log folder"):
        with log_of(tmp_path, "log"):
            pass
    lines: list[str] = []
    with log_of(datasets_dir / "px4_ulog_samples/sample_log_small.ulg", announce=lines.append) as p:
        assert len(LogReader(p).times(Sensor.IMU)) == 1298
        converted = p
    assert not converted.exists()  # removed with the block
    assert lines[0].startswith("reading ") and "(ulog)" in lines[0] and "imu0 1298" in lines[1]


def test_simulate_augment_keeps_real_streams(tmp_path: Path) -> None:
    src = tmp_path / "real"
    meta = LogMeta(streams=(Sensor.NAVDATA, Sensor.GROUND_TRUTH), source="unit real flight")
    with LogWriter(src, meta) as w:
        for k in range(200):
            t_ns = 10**9 + k * 10_000_000
            w.write(Measurement(t_ns, Sensor.GROUND_TRUTH, GroundTruthPose(0.5 * k / 200, 0.0, 1.0, 1.0, 0, 0, 0)))
            w.write(Measurement(t_ns + 1, Sensor.NAVDATA, Navdata(0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)))
    (src / "reference.tum").write_text("1.0 0 0 1 0 0 0 1\n1.5 0.25 0 1 0 0 0 1\n")  # an on-board estimate
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("sim:\n  camera:\n    rate_hz: 10.0\n")
    out = tmp_path / "aug"
    res = CliRunner().invoke(app, ["simulate", "--augment", str(src), "--out", str(out), "--config", str(cfg),
                                   "--quiet"])
    assert res.exit_code == 0, res.output
    log = LogReader(out)
    assert len(log.image_files()) == 20 and log.meta.camera is not None
    np.testing.assert_array_equal(log.values(Sensor.NAVDATA), LogReader(src).values(Sensor.NAVDATA))
    img = next(m for m in log.stream() if m.sensor is Sensor.CAMERA).data.image
    assert img.std() > 10  # the textured floor is visible
    from fgslam.io.tum import read_trajectory

    kept = read_trajectory(out / "reference.tum")  # the on-board estimate is kept, as convert does
    np.testing.assert_allclose(kept.positions_m, [[0, 0, 1], [0.25, 0, 1]])
    res = CliRunner().invoke(app, ["simulate", "--augment", str(tmp_path / "nope"), "--out", str(tmp_path / "x")])
    assert res.exit_code == 1


def test_ulog_without_pyulog_says_which_extra(datasets_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """pyulog is an optional dependency (``fgslam[ulog]``): without it, reading a .ulg is a one-line typed error."""
    import sys

    monkeypatch.setitem(sys.modules, "pyulog", None)  # (import pyulog then raises ImportError)
    with pytest.raises(DatasetError, match=r"pip install 'fgslam\[ulog\]'"):
        open_driver("ulog", datasets_dir / "px4_ulog_samples/sample.ulg")
