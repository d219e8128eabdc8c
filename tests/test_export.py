"""fgslam export: PLY/PCD, COLMAP text model (camera model of the raw images), TUM/KITTI keyframes, rerun
recording, CLI and errors. :func:`distorted_isam2_run` (a simulated flight with lens distortion and its isam2
run, made once per session) is shared with test_rosbag2_export."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fgslam.cli import app
from fgslam.errors import FgslamError, LogFormatError
from fgslam.geometry import (
    T_BODY_CAM_BOTTOM,
    inv_T,
    make_T,
    quat_wxyz_from_rot,
    rot_from_euler,
    rot_from_quat_wxyz,
)
from fgslam.io.export import export_map, landmark_colours, load_run_map
from fgslam.io.logformat import LogMeta, LogReader, LogWriter
from fgslam.io.mapformat import MapData, write_map
from fgslam.io.tum import read_kitti, read_tum
from fgslam.types import CameraFrame, CameraIntrinsics, Measurement, Sensor

_DISTORTED_RUN: dict[str, tuple[Path, Path]] = {}


def distorted_isam2_run(factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(RUN, LOG): ``fgslam simulate --scenario translate-y-2m --distortion`` replayed with isam2; made once."""
    if "run" not in _DISTORTED_RUN:
        root = factory.mktemp("distorted")
        log, run = root / "log", root / "run"
        runner = CliRunner()
        r = runner.invoke(app, ["simulate", "--scenario", "translate-y-2m", "--distortion", "--out", str(log),
                                "--quiet"])
        assert r.exit_code == 0, r.output
        r = runner.invoke(app, ["replay", str(log), "--method", "isam2", "--out", str(run), "--quiet"])
        assert r.exit_code == 0, r.output
        _DISTORTED_RUN["run"] = (run, log)
    return _DISTORTED_RUN["run"]

W, H, F = 160, 120, 100.0
CAMERA = {"fx": F, "fy": F, "cx": 79.5, "cy": 59.5, "width": W, "height": H}
K = np.array([[F, 0.0, 79.5], [0.0, F, 59.5], [0.0, 0.0, 1.0]])
N_KF = 4
KF_T_NS = [k * 500_000_000 for k in range(N_KF)]


def _image(k: int) -> np.ndarray:
    """A gray image whose intensity at (u, v) is (u + 2 v + 10 k) mod 256: the colour of a pixel is known."""
    v, u = np.mgrid[0:H, 0:W]
    return ((u + 2 * v + 10 * k) % 256).astype(np.uint8)


def _make_log(path: Path, distortion: tuple[float, float, float, float, float] = (0.0,) * 5) -> Path:
    cam = CameraIntrinsics(W, H, F, F, 79.5, 59.5, distortion)
    with LogWriter(path, LogMeta(camera=cam, T_body_cam=T_BODY_CAM_BOTTOM, streams=(Sensor.CAMERA,))) as w:
        for k, t in enumerate(KF_T_NS):
            w.write(Measurement(t, Sensor.CAMERA, CameraFrame(_image(k))))
    return path


def _make_run(tmp_path: Path, source: str) -> Path:
    """A RUN folder with 4 keyframes 1 m above the floor moving along y, ~50 floor landmarks seen by all."""
    rng = np.random.default_rng(0)
    poses, T_wb = [], []
    for k in range(N_KF):
        R = rot_from_euler(0.02 * k, -0.01 * k, 0.1 * k)
        t = np.array([0.02 * k, 0.1 * k, 1.0 + 0.01 * k])
        T_wb.append(make_T(R, t))
        poses.append([*t, *quat_wxyz_from_rot(R)])
    xyz = np.column_stack([rng.uniform(-0.3, 0.3, 50), rng.uniform(-0.1, 0.4, 50), rng.normal(0, 0.005, 50)])
    obs = []
    n_obs = np.zeros(50, dtype=np.int64)
    for k, T in enumerate(T_wb):
        T_cw = inv_T(T @ T_BODY_CAM_BOTTOM)
        for j, X in enumerate(xyz):
            pc = T_cw[:3, :3] @ X + T_cw[:3, 3]
            u, v = (K @ pc)[:2] / pc[2]
            if pc[2] > 0 and 0 <= u < W - 1 and 0 <= v < H - 1 and (j % 7 != 0 or k < 2):
                obs.append((j, k, u, v))
                n_obs[j] += 1
    keep = n_obs > 0
    m = MapData(np.arange(N_KF), np.asarray(KF_T_NS, dtype=np.int64), np.asarray(poses), np.arange(50)[keep],
                xyz[keep], n_obs[keep], np.asarray(obs, dtype=float), CAMERA, T_BODY_CAM_BOTTOM, source)
    run = tmp_path / "run"
    write_map(run / "map", m)
    return run


@pytest.fixture()
def run_with_log(tmp_path: Path) -> Path:
    return _make_run(tmp_path, str(_make_log(tmp_path / "log")))


def _parse_colmap(folder: Path) -> tuple[dict, dict, dict]:
    """cameras {id: (model, w, h, params)}, images {id: (q, t, cam, name, [(x, y, p3d)])}, points {id: (xyz, track)}."""
    def rows(name: str) -> list[list[str]]:
        return [ln.split() for ln in (folder / name).read_text().splitlines() if not ln.startswith("#")]

    cameras = {int(r[0]): (r[1], int(r[2]), int(r[3]), [float(x) for x in r[4:]]) for r in rows("cameras.txt")}
    images = {}
    img_rows = rows("images.txt")
    for head, pts in zip(img_rows[0::2], img_rows[1::2], strict=True):
        p2d = [(float(pts[i]), float(pts[i + 1]), int(pts[i + 2])) for i in range(0, len(pts), 3)]
        images[int(head[0])] = (np.array(head[1:5], float), np.array(head[5:8], float), int(head[8]), head[9], p2d)
    points = {}
    for r in rows("points3D.txt"):
        track = [(int(r[i]), int(r[i + 1])) for i in range(8, len(r), 2)]
        points[int(r[0])] = (np.array(r[1:4], float), [int(c) for c in r[4:7]], track)
    return cameras, images, points


def test_ply_reads_back_with_landmark_count_and_n_obs(run_with_log: Path, tmp_path: Path) -> None:
    import open3d as o3d

    m = load_run_map(run_with_log)
    res = export_map(run_with_log, "ply", tmp_path / "map.ply")
    assert res.n_points == len(m.landmark_ids) and res.colour_source == "image"
    pc = o3d.io.read_point_cloud(str(tmp_path / "map.ply"))
    assert len(pc.points) == len(m.landmark_ids)
    np.testing.assert_allclose(np.asarray(pc.points), m.landmark_xyz_m, atol=1e-9)
    t = o3d.t.io.read_point_cloud(str(tmp_path / "map.ply"))
    np.testing.assert_array_equal(t.point.n_obs.numpy().reshape(-1), m.landmark_n_obs)
    pcd = export_map(run_with_log, "pcd", tmp_path / "map.pcd", voxel_m=0.05, remove_outliers=True)
    assert 0 < pcd.n_points <= len(m.landmark_ids)
    assert len(o3d.io.read_point_cloud(str(tmp_path / "map.pcd")).points) == pcd.n_points


def test_colours_from_first_observation_image_and_fallback(run_with_log: Path, tmp_path: Path) -> None:
    m = load_run_map(run_with_log)
    colours, source = landmark_colours(m)
    assert source == "image"
    j = int(m.landmark_ids[0])
    first = m.observations[m.observations[:, 0] == j]
    first = first[np.argmin(first[:, 1])]
    k, u, v = int(first[1]), int(round(first[2])), int(round(first[3]))
    assert colours[0].tolist() == [int(_image(k)[v, u])] * 3
    missing = _make_run(tmp_path / "other", str(tmp_path / "no-such-log"))
    colours2, source2 = landmark_colours(load_run_map(missing))
    assert source2 == "n_obs colour map" and colours2.shape == (len(m.landmark_ids), 3)


def test_colmap_model_parses_and_reprojects(run_with_log: Path, tmp_path: Path) -> None:
    m = load_run_map(run_with_log)
    export_map(run_with_log, "colmap", tmp_path / "colmap")
    cameras, images, points = _parse_colmap(tmp_path / "colmap")
    assert len(cameras) == 1 and cameras[1][:3] == ("PINHOLE", W, H)
    assert len(images) == N_KF and len(points) == len(m.landmark_ids)
    assert sum(len(i[4]) for i in images.values()) == len(m.observations)
    assert [i[3] for i in images.values()] == [f"{t}.png" for t in KF_T_NS]
    fx, fy, cx, cy = cameras[1][3]
    worst = 0.0
    for pid, (xyz, _, track) in points.items():
        for iid, idx in track:
            q, t, _, _, p2d = images[iid]
            x, y, p3d = p2d[idx]
            assert p3d == pid
            pc = rot_from_quat_wxyz(q) @ xyz + t
            worst = max(worst, abs(fx * pc[0] / pc[2] + cx - x), abs(fy * pc[1] / pc[2] + cy - y))
    assert worst < 1e-3


def test_tum_and_kitti_round_trip(run_with_log: Path, tmp_path: Path) -> None:
    m = load_run_map(run_with_log)
    export_map(run_with_log, "tum", tmp_path / "kf.tum")
    traj = read_tum(tmp_path / "kf.tum")
    np.testing.assert_array_equal(traj.t_ns, m.keyframe_t_ns)
    np.testing.assert_allclose(traj.positions_m, m.keyframe_poses[:, :3], atol=1e-8)
    np.testing.assert_allclose(np.abs(np.sum(traj.quats_wxyz * m.keyframe_poses[:, 3:7], axis=1)), 1.0, atol=1e-8)
    res = export_map(run_with_log, "kitti", tmp_path / "kf.txt")
    kt = read_kitti(tmp_path / "kf.txt", times=res.extra_files[0])
    np.testing.assert_array_equal(kt.t_ns, m.keyframe_t_ns)
    np.testing.assert_allclose(kt.positions_m, m.keyframe_poses[:, :3], atol=1e-8)


def test_rrd_written(run_with_log: Path, tmp_path: Path) -> None:
    export_map(run_with_log, "rrd", tmp_path / "map.rrd")
    assert (tmp_path / "map.rrd").stat().st_size > 0


def test_errors(run_with_log: Path, tmp_path: Path) -> None:
    with pytest.raises(LogFormatError):
        export_map(tmp_path / "nothing", "ply", tmp_path / "x.ply")
    with pytest.raises(FgslamError, match="unknown export format"):
        export_map(run_with_log, "obj", tmp_path / "x.obj")
    (tmp_path / "afile").write_text("")
    with pytest.raises(FgslamError):
        export_map(run_with_log, "ply", tmp_path / "afile" / "x.ply")


def test_cli(run_with_log: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    r = runner.invoke(app, ["export", str(run_with_log), "--format", "ply", "--out", str(tmp_path / "c.ply")])
    assert r.exit_code == 0, r.output
    assert "points" in r.output and (tmp_path / "c.ply").is_file()
    r = runner.invoke(app, ["export", str(run_with_log), "--format", "colmap", "--out", str(tmp_path / "cm")])
    assert r.exit_code == 0 and (tmp_path / "cm" / "points3D.txt").is_file()
    r = runner.invoke(app, ["export", str(tmp_path / "empty"), "--format", "tum", "--out", str(tmp_path / "t.tum")])
    assert r.exit_code == 1 and "error" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["export", str(run_with_log), "--format", "obj", "--out", str(tmp_path / "x")])
    assert r.exit_code == 1 and "unknown export format" in r.output


def test_colmap_model_loads_in_pycolmap(run_with_log: Path, tmp_path: Path) -> None:
    pycolmap = pytest.importorskip("pycolmap")
    m = load_run_map(run_with_log)
    export_map(run_with_log, "colmap", tmp_path / "colmap")
    r = pycolmap.Reconstruction(str(tmp_path / "colmap"))
    assert r.num_images() == N_KF and r.num_points3D() == len(m.landmark_ids)


@pytest.mark.parametrize(("distortion", "model"), [((-0.2, 0.05, 0.002, -0.001, 0.0), "OPENCV"),
                                                   ((-0.2, 0.05, 0.002, -0.001, 0.01), "FULL_OPENCV")])
def test_colmap_distorted_camera_model_and_raw_pixels(tmp_path: Path, distortion: tuple, model: str) -> None:
    """A distorted log: the camera is written with its coefficients and the (undistorted) map observations are
    moved back to the raw pixels of the images named, so COLMAP reprojects them exactly."""
    import cv2

    pycolmap = pytest.importorskip("pycolmap")
    run = _make_run(tmp_path, str(_make_log(tmp_path / "log", distortion)))
    m = load_run_map(run)
    res = export_map(run, "colmap", tmp_path / "colmap")
    assert res.note.startswith(model)
    cameras, images, _ = _parse_colmap(tmp_path / "colmap")
    name, w, h, params = cameras[1]
    k1, k2, p1, p2, k3 = distortion
    expected = [F, F, 80.0, 60.0, k1, k2, p1, p2] + ([k3, 0.0, 0.0, 0.0] if model == "FULL_OPENCV" else [])
    assert (name, w, h) == (model, W, H) and params == pytest.approx(expected, abs=1e-12)
    obs = m.observations[m.observations[:, 1] == 2]
    x = np.column_stack([(obs[:, 2] - 79.5) / F, (obs[:, 3] - 59.5) / F, np.ones(len(obs))])
    raw, _ = cv2.projectPoints(x, np.zeros(3), np.zeros(3), K, np.asarray(distortion))
    np.testing.assert_allclose(np.array([(u, v) for u, v, _ in images[3][4]]), raw.reshape(-1, 2) + 0.5, atol=1e-9)
    rec = pycolmap.Reconstruction(str(tmp_path / "colmap"))
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() < 1e-6  # the synthetic observations are exact projections


def test_colmap_reprojection_errors_match_fgslam(tmp_path_factory: pytest.TempPathFactory, tmp_path: Path) -> None:
    """A simulated flight with the AR.Drone lens distortion: pycolmap's reprojection errors of the exported
    OPENCV model (raw pixels) match fgslam's own (the bundle adjustment's pinhole errors in undistorted pixels)
    within 0.1 px per point, and the ERROR column written is pycolmap's."""
    pycolmap = pytest.importorskip("pycolmap")
    run, log = distorted_isam2_run(tmp_path_factory)
    m = load_run_map(run)
    res = export_map(run, "colmap", tmp_path / "colmap")
    cam = LogReader(log, load_images=False).meta.camera
    assert cam.has_distortion and res.note.startswith("OPENCV")
    rec = pycolmap.Reconstruction(str(tmp_path / "colmap"))
    assert rec.num_images() == len(m.keyframe_index) and rec.num_points3D() == len(m.landmark_ids)
    assert rec.cameras[1].model.name == "OPENCV"
    written = {pid: p.error for pid, p in rec.points3D.items()}
    rec.update_point_3d_errors()
    # fgslam's reprojection error of each observation: pinhole K, undistorted pixels, as its projection factors
    T_wb = {int(k): T for k, T in zip(m.keyframe_index.tolist(), _kf_T(m), strict=True)}
    row = {int(j): r for r, j in enumerate(m.landmark_ids.tolist())}
    K_map = np.array([[m.camera["fx"], 0, m.camera["cx"]], [0, m.camera["fy"], m.camera["cy"]], [0, 0, 1]])
    per_point: dict[int, list[float]] = {}
    for j, k, u, v in m.observations.tolist():
        T_cw = inv_T(T_wb[int(k)] @ m.T_body_cam)
        pc = T_cw[:3, :3] @ m.landmark_xyz_m[row[int(j)]] + T_cw[:3, 3]
        uv = (K_map @ pc)[:2] / pc[2]
        per_point.setdefault(int(j), []).append(float(np.hypot(uv[0] - u, uv[1] - v)))
    diff = np.array([rec.points3D[j].error - np.mean(e) for j, e in per_point.items()])
    assert np.abs(diff).max() < 0.1
    assert abs(rec.compute_mean_reprojection_error() - np.mean(np.concatenate(list(per_point.values())))) < 0.1
    np.testing.assert_allclose([written[j] for j in per_point], [rec.points3D[j].error for j in per_point],
                               atol=1e-4)


def _kf_T(m: MapData) -> np.ndarray:
    from fgslam.io.export import keyframe_T_world_body

    return keyframe_T_world_body(m)
