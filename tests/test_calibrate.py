"""fgslam calibrate on rendered checkerboard videos of known lenses (radtan and fisheye), and its bad inputs."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from fgslam.cli import app
from fgslam.errors import CalibrationError
from fgslam.frontend.calibrate import board_points, detect_board, parse_board, run_calibration, select_views
from fgslam.frontend.camera import CameraModel
from fgslam.io.logformat import LogMeta, LogWriter
from fgslam.sim.checkerboard import FISHEYE_CAMERA, RADTAN_CAMERA, board_corners_m, checkerboard_video
from fgslam.types import CameraFrame, Measurement, Sensor

runner = CliRunner()


@pytest.fixture(scope="module")
def radtan_video():
    return checkerboard_video(RADTAN_CAMERA, key_poses=10, frames_between=1, seed=1)


@pytest.fixture(scope="module")
def fisheye_video():
    return checkerboard_video(FISHEYE_CAMERA, key_poses=10, frames_between=1, seed=2)


def _write_pngs(folder: Path, frames: list[np.ndarray]) -> Path:
    folder.mkdir(parents=True)
    for k, f in enumerate(frames):
        cv2.imwrite(str(folder / f"view{k}.png"), f)  # view2 before view10: natural order
    return folder


def _write_video(path: Path, frames: list[np.ndarray]) -> Path:
    import av

    h, w = frames[0].shape
    with av.open(str(path), "w") as c:
        s = c.add_stream("ffv1", rate=30)  # lossless: the test measures the calibration, not a codec
        s.width, s.height, s.pix_fmt = w, h, "gray"
        for f in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(f, format="gray")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


def _errors_pct(params: dict, cam: CameraModel) -> dict[str, float]:
    i = cam.intrinsics
    return {k: 100 * abs(params[f"{k}_px"] - getattr(i, k)) / getattr(i, k) for k in ("fx", "fy", "cx", "cy")}


def _pixel_agreement_px(a: CameraModel, b: CameraModel) -> float:
    """Largest distance (px) between where the two cameras put the same rays, over the inner 80 % of the image.

    From ~18 views the principal point alone is off by ~0.2 % (0.7 px; OpenCV's own std is 0.3 px from 40)."""
    u, v = np.meshgrid(np.linspace(0.1, 0.9, 9) * a.width, np.linspace(0.1, 0.9, 7) * a.height)
    uv = np.column_stack([u.ravel(), v.ravel()])
    return float(np.linalg.norm(b.distort_normalized(a.undistort_points(uv)) - uv, axis=1).max())


def test_radtan_png_folder_through_the_cli(radtan_video, tmp_path: Path) -> None:
    src = _write_pngs(tmp_path / "imgs", radtan_video.frames)
    (src / "broken.png").write_bytes(b"\x89PNG not really")
    out = tmp_path / "cal"
    r = runner.invoke(app, ["calibrate", str(src), "--board", "9x6", "--square-m", "0.03", "--out", str(out),
                            "--json"])
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)
    assert report["frames"]["unreadable"] == 1 and "skipped 1 unreadable" in r.stderr
    errs = _errors_pct(report["parameters"], RADTAN_CAMERA)
    assert max(errs.values()) < 0.5, errs
    assert report["rms_px"] < 0.5 and report["coverage"]["fraction"] > 0.6
    assert report["std"]["fx_px"] > 0 and report["distortion_model"] == "plumb_bob"
    assert report["frames"]["used"] >= 10 and len(report["views"]) == report["frames"]["selected"]
    assert all(v["rms_px"] < 0.5 for v in report["views"] if v["used"])
    assert (out / "undistorted.png").is_file() and cv2.imread(str(out / "undistorted.png")).shape == (480, 1280, 3)
    cam = CameraModel.from_ros_yaml(out / "camera_info.yaml")
    assert cam.distortion_model == "plumb_bob" and (cam.width, cam.height) == (640, 480)
    assert cam.intrinsics.fx == pytest.approx(report["parameters"]["fx_px"])
    assert _pixel_agreement_px(cam, RADTAN_CAMERA) < 1.5


def test_fisheye_video_and_equidistant_round_trip(fisheye_video, tmp_path: Path) -> None:
    video = _write_video(tmp_path / "calib.mkv", fisheye_video.frames)
    res = run_calibration(video, tmp_path / "cal", (9, 6), 0.03, "fisheye", max_frames=30)
    assert res.report["input"] == "video" and res.report["frames"]["read"] == len(fisheye_video.frames)
    errs = _errors_pct(res.report["parameters"], FISHEYE_CAMERA)
    assert max(errs.values()) < 0.5, errs
    assert res.report["rms_px"] < 0.5 and res.report["std"] is None
    cam = CameraModel.from_ros_yaml(tmp_path / "cal" / "camera_info.yaml")
    assert cam.is_fisheye and cam.dist.shape == (4,)
    assert _pixel_agreement_px(cam, FISHEYE_CAMERA) < 1.5


def test_equidistant_camera_model_matches_opencv() -> None:
    cam = FISHEYE_CAMERA
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(-1, 1, 100), rng.uniform(-0.8, 0.8, 100), rng.uniform(0.5, 2.0, 100)])
    uv, front = cam.project(p)
    ref, _ = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist)
    assert front.all()
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-9)
    np.testing.assert_allclose(cam.undistort_points(uv), p[:, :2] / p[:, 2:], atol=1e-7)


def test_rendered_corners_are_where_the_lens_puts_them(radtan_video) -> None:
    # the renderer's ground truth: detected corners lie on the true projections (noise 2 DN: < 0.3 px)
    v = radtan_video
    found = detect_board(v.frames[0], v.board)
    assert found is not None
    T = v.T_cam_board[0]
    truth, _ = v.camera.project(board_corners_m(v.board, v.square_m) @ T[:3, :3].T + T[:3, 3])
    corners = found[0]
    if np.linalg.norm(corners[0] - truth[0]) > np.linalg.norm(corners[0] - truth[-1]):
        corners = corners[::-1]  # a symmetric board may be found from its other end
    assert np.linalg.norm(corners - truth, axis=1).max() < 0.3
    np.testing.assert_allclose(board_points(9, 6, 0.03), board_corners_m((9, 6), 0.03))


def test_log_folder_input(radtan_video, tmp_path: Path) -> None:
    log = tmp_path / "log"
    meta = LogMeta(camera=RADTAN_CAMERA.intrinsics, streams=(Sensor.CAMERA,), source="unit")
    with LogWriter(log, meta) as w:
        for k, f in enumerate(radtan_video.frames):
            w.write(Measurement(k * 33_000_000, Sensor.CAMERA, CameraFrame(f)))
    first = sorted((log / "cam0" / "data").iterdir())[0]
    first.write_bytes(b"corrupt")
    res = run_calibration(log, tmp_path / "cal", (9, 6), 0.03, every=2)
    assert res.report["input"] == "log" and res.report["frames"]["unreadable"] == 1
    assert max(_errors_pct(res.report["parameters"], RADTAN_CAMERA).values()) < 1.0


def test_selection_skips_near_duplicates(radtan_video) -> None:
    from fgslam.frontend.calibrate import View

    found = detect_board(radtan_video.frames[0], (9, 6))
    assert found is not None
    views = [View(f"v{k}", found[0] + 0.01 * k, board_points(9, 6, 1.0), (9, 6)) for k in range(5)]
    assert len(select_views(views, 640, 480, max_frames=5)) == 1


@pytest.mark.parametrize("text", ["9x", "1x6", "nine by six", "9x6x2", ""])
def test_bad_board_strings(text: str) -> None:
    with pytest.raises(CalibrationError, match="--board"):
        parse_board(text)
    assert parse_board(" 9X6 ") == (9, 6)


def test_cli_errors_are_one_line(radtan_video, tmp_path: Path) -> None:
    src = _write_pngs(tmp_path / "imgs", radtan_video.frames[:6])
    blank = tmp_path / "blank"
    blank.mkdir()
    for k in range(3):
        cv2.imwrite(str(blank / f"b{k}.png"), np.full((120, 160), 128, np.uint8))
    empty = tmp_path / "empty"
    empty.mkdir()
    cases = [
        (["calibrate", str(tmp_path / "missing"), "--out", str(tmp_path / "o")], "no such file"),
        (["calibrate", str(empty), "--out", str(tmp_path / "o")], "no images"),
        (["calibrate", str(blank), "--board", "9x6", "--out", str(tmp_path / "o")], "no 9x6 board found"),
        (["calibrate", str(src), "--board", "9-6", "--out", str(tmp_path / "o")], "--board"),
        (["calibrate", str(src), "--board", "9x6", "--min-views", "20", "--max-frames", "40",
          "--out", str(tmp_path / "o")], "need at least 20"),
        (["calibrate", str(src), "--model", "pinhole", "--out", str(tmp_path / "o")], "unknown lens model"),
    ]
    for args, text in cases:
        r = runner.invoke(app, args)
        assert r.exit_code == 1, (args, r.output)
        assert text in r.output and len(r.output.strip().splitlines()) == 1 and "Traceback" not in r.output
