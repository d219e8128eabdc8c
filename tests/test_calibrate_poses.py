"""Self-calibration at known poses (fgslam.frontend.selfcal): synthetic floor-point tracks through a known lens."""

from __future__ import annotations

import json

import numpy as np
import pytest

gtsam = pytest.importorskip("gtsam")

from fgslam.frontend import selfcal  # noqa: E402

W, H = 320, 240
TRUE_RADTAN = [236.0, 233.0, 0.0, 158.5, 121.5, -0.30, 0.08, 0.001, -0.0008]
TRUE_FISHEYE = [236.0, 233.0, 0.0, 158.5, 121.5, 0.02, -0.01, 0.004, -0.001]


def _poses(n: int, rng: np.random.Generator, vary_altitude: bool = True, tilt: bool = True) -> np.ndarray:
    """(n, 4, 4) T_world_cam of a downward camera: altitude 0.15-1.3 m (or 0.6 m), a few degrees of tilt, yaw."""
    from scipy.spatial.transform import Rotation

    k = np.arange(n)
    z = 0.15 + 1.15 * 0.5 * (1 - np.cos(2 * np.pi * k / n * 2)) if vary_altitude else np.full(n, 0.6)
    xy = np.column_stack([0.15 * np.sin(2 * np.pi * k / n * 3), 0.3 * np.sin(2 * np.pi * k / n * 1.3)])
    roll = np.radians(8.0) * np.sin(2 * np.pi * k / n * 5) if tilt else np.zeros(n)
    pitch = np.radians(8.0) * np.cos(2 * np.pi * k / n * 4) if tilt else np.zeros(n)
    yaw = np.radians(60.0) * np.sin(2 * np.pi * k / n) + 0.1 * rng.standard_normal(n) * tilt
    down = np.diag([1.0, -1.0, -1.0])  # camera z along world -z
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = Rotation.from_euler("xyz", [roll[i], pitch[i], yaw[i]]).as_matrix() @ down
        T[i, :3, 3] = [xy[i, 0], xy[i, 1], z[i]]
    return T


def _tracks(cal_values: list[float], model: str, T: np.ndarray, plane_z_m: float, rng: np.random.Generator,
            n_points: int = 1500, noise_px: float = 0.3) -> list[dict[int, np.ndarray]]:
    """Random floor points projected through the lens into every view (0.3 px noise), cut into visible runs."""
    cal = selfcal._make_cal(model, cal_values)
    pts = np.column_stack([rng.uniform(-1.2, 1.2, n_points), rng.uniform(-1.4, 1.4, n_points),
                           np.full(n_points, plane_z_m)])
    tracks = []
    for p in pts:
        run: dict[int, np.ndarray] = {}
        for v in range(len(T)):
            d = np.linalg.inv(T[v]) @ np.append(p, 1.0)
            uv = selfcal._project(model, cal, T[v], p) if d[2] > 0.05 else None
            # the field of view: inside the image and within 65 deg of the axis (where the lens model holds)
            ok = uv is not None and 2 <= uv[0] < W - 2 and 2 <= uv[1] < H - 2 and np.hypot(d[0], d[1]) < 2.1 * d[2]
            if ok:
                run[v] = uv + noise_px * rng.standard_normal(2)
            elif run:
                if len(run) >= 5:
                    tracks.append(run)
                run = {}
        if len(run) >= 5:
            tracks.append(run)
    return tracks


@pytest.mark.parametrize("model,truth", [("radtan", TRUE_RADTAN), ("fisheye", TRUE_FISHEYE)])
def test_recovers_intrinsics_at_known_poses(model: str, truth: list[float]) -> None:
    rng = np.random.default_rng(1)
    T = _poses(120, rng)
    tracks = _tracks(truth, model, T, plane_z_m=-0.02, rng=rng)
    tracks = selfcal.select_tracks(tracks, np.ones(len(T), bool), 5, 1200)
    r = selfcal.solve_selfcal(tracks, T, (W, H), model, focal_px=225.0, centre_px=(160.0, 120.0), plane_z_m=0.0)
    got = [r.K[0, 0], r.K[1, 1], r.K[0, 2], r.K[1, 2]]
    for g, t in zip(got, [truth[0], truth[1], truth[3], truth[4]], strict=True):
        assert abs(g - t) / t < 0.005, (got, truth)
    # the distortion: the rays seen inside the image land within 0.3 px of where the true lens puts them
    true_cal, got_cal = selfcal._make_cal(model, truth), selfcal._make_cal(model, selfcal._cal_vector(model, r.cal))
    g = np.linspace(-1.2, 1.2, 25)
    rays = [np.array([x, y]) for x in g for y in g if np.hypot(x, y) < 2.0]
    rays = [p for p in rays if 0 <= true_cal.uncalibrate(p)[0] < W and 0 <= true_cal.uncalibrate(p)[1] < H]
    dev = max(np.linalg.norm(np.asarray(true_cal.uncalibrate(p)) - np.asarray(got_cal.uncalibrate(p))) for p in rays)
    assert dev < 0.3, dev
    if model == "radtan":
        np.testing.assert_allclose(r.dist[:2], truth[5:7], atol=0.01)
    assert abs(r.plane_z_m + 0.02) < 0.003
    assert r.rms_px < 0.5
    assert not r.degenerate
    assert r.std["fx_px"] < 1.0


def test_fits_the_camera_mounting_that_the_poses_lack() -> None:
    """Poses given without the camera's lever arm and a 2 deg mounting error: --fit-mounting recovers both (and the
    intrinsics, which without it come out 5 % off with 11 % of the observations rejected)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    T_true = _poses(120, rng)
    E = np.eye(4)
    E[:3, :3] = Rotation.from_euler("xyz", [1.5, -1.0, 1.2], degrees=True).as_matrix()
    E[:3, 3] = [0.01, -0.013, 0.05]
    tracks = _tracks(TRUE_RADTAN, "radtan", T_true, plane_z_m=0.0, rng=rng)
    tracks = selfcal.select_tracks(tracks, np.ones(len(T_true), bool), 5, 1200)
    r = selfcal.solve_selfcal(tracks, T_true @ np.linalg.inv(E), (W, H), "radtan", focal_px=225.0,
                              centre_px=(160.0, 120.0), plane_z_m=0.0, fit_plane=False, fit_mounting=True)
    err_deg = np.degrees(np.linalg.norm(Rotation.from_matrix(r.cam_correction[:3, :3].T @ E[:3, :3]).as_rotvec()))
    assert err_deg < 0.1 and np.abs(r.cam_correction[:3, 3] - E[:3, 3]).max() < 0.002, r.cam_correction
    assert abs(r.K[0, 0] - TRUE_RADTAN[0]) / TRUE_RADTAN[0] < 0.005 and r.outliers / r.observations < 0.01
    assert np.all(r.cam_correction_std < 0.01)


def test_constant_altitude_without_tilt_is_flagged() -> None:
    rng = np.random.default_rng(2)
    T = _poses(80, rng, vary_altitude=False, tilt=False)
    tracks = _tracks(TRUE_RADTAN, "radtan", T, plane_z_m=0.0, rng=rng, n_points=800)
    tracks = selfcal.select_tracks(tracks, np.ones(len(T), bool), 5, 600)
    r = selfcal.solve_selfcal(tracks, T, (W, H), "radtan", focal_px=225.0, plane_z_m=0.0, fit_plane=True)
    assert r.degenerate, r.std


def test_run_selfcal_with_tum_poses(tmp_path) -> None:
    """The command path: rendered-free frames are not needed for the solve, so check the loader + writer on a
    TUM file and images named by their stamps (tracking on a textured plane warped per pose)."""
    import cv2

    from fgslam.frontend.camera import CameraModel

    rng = np.random.default_rng(3)
    n = 60
    T = _poses(n, rng, tilt=True)
    # a textured floor (1 px = 2 mm) warped into each view through the lens: pinhole homography + radtan remap
    tex = cv2.GaussianBlur((rng.random((1400, 1400)) * 255).astype(np.uint8), (0, 0), 2.5)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX)
    cal = selfcal._make_cal("radtan", TRUE_RADTAN)
    uu, vv = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    xy = np.array([cal.calibrate(np.array([u, v])) for u, v in zip(uu.ravel(), vv.ravel(), strict=True)])
    img_dir = tmp_path / "images"
    img_dir.mkdir()
    lines = []
    for i in range(n):
        R, t = T[i, :3, :3], T[i, :3, 3]
        d = (R @ np.column_stack([xy, np.ones(len(xy))]).T).T
        s = (0.0 - t[2]) / d[:, 2]
        p = t[None, :2] + s[:, None] * d[:, :2]
        mx = (p[:, 0] / 0.002 + 700).reshape(H, W).astype(np.float32)
        my = (p[:, 1] / 0.002 + 700).reshape(H, W).astype(np.float32)
        img = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderValue=0)
        stamp = 100.0 + i / 30.0
        cv2.imwrite(str(img_dir / f"{stamp:.6f}.png"), img)
        from scipy.spatial.transform import Rotation

        q = Rotation.from_matrix(R).as_quat()
        lines.append(f"{stamp:.6f} {t[0]} {t[1]} {t[2]} {q[0]} {q[1]} {q[2]} {q[3]}")
    (tmp_path / "gt.tum").write_text("\n".join(lines) + "\n")
    out = tmp_path / "calib"
    rep = selfcal.run_selfcal(img_dir, tmp_path / "gt.tum", out, every=1, focal_px=225.0)
    cam = CameraModel.from_ros_yaml(out / "camera_info.yaml")
    assert abs(cam.intrinsics.fx - TRUE_RADTAN[0]) / TRUE_RADTAN[0] < 0.01, rep["parameters"]
    saved = json.loads((out / "report.json").read_text())
    assert saved["rms_px"] < 0.5 and saved["reliable"], saved["warnings"]
    assert saved["mounting"]["fitted"] is False and saved["mounting"]["lever_arm_m"] == [0.0, 0.0, 0.0]
    assert (out / "undistorted.png").is_file()
