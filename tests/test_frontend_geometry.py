"""Camera model against OpenCV, triangulation, PnP (synthetic, seeded)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from fgslam.errors import FrontendError
from fgslam.frontend.camera import CameraModel
from fgslam.frontend.multiview import intersect_plane, solve_pnp, triangulate, triangulate_two_view
from fgslam.geometry import inv_T, make_T, rot_from_euler
from fgslam.types import ARDRONE_BOTTOM_CALIB, ARDRONE_FRONT_CALIB


@pytest.mark.parametrize("intr", [ARDRONE_BOTTOM_CALIB, ARDRONE_FRONT_CALIB])
def test_project_matches_opencv_and_round_trips(intr) -> None:
    cam = CameraModel.from_intrinsics(intr)
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(-0.4, 0.4, 200), rng.uniform(-0.25, 0.25, 200), rng.uniform(1.0, 3.0, 200)])
    uv, front = cam.project(p)
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    assert front.all()
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-9)
    xy = cam.undistort_points(uv)
    np.testing.assert_allclose(xy, p[:, :2] / p[:, 2:], atol=1e-7)
    np.testing.assert_allclose(cam.distort_normalized(xy), uv, atol=1e-5)


def test_euroc_strong_distortion_round_trip(datasets_dir) -> None:
    cam, T_body_cam = CameraModel.from_euroc_yaml(datasets_dir / "euroc_v101_micro/mav0/cam0/sensor.yaml")
    assert (cam.width, cam.height) == (752, 480) and cam.intrinsics.fx == pytest.approx(458.654)
    np.testing.assert_allclose(T_body_cam[:3, :3] @ T_body_cam[:3, :3].T, np.eye(3), atol=1e-6)
    u, v = np.meshgrid(np.linspace(5, 747, 25), np.linspace(5, 475, 15))
    uv = np.column_stack([u.ravel(), v.ravel()])
    xy = cam.undistort_points(uv)
    np.testing.assert_allclose(cam.distort_normalized(xy), uv, atol=1e-4)
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist, criteria=(3, 50, 1e-12)).reshape(-1, 2)
    np.testing.assert_allclose(xy, ref, atol=1e-6)


def test_ros_camera_info(datasets_dir, tmp_path) -> None:
    cam = CameraModel.from_ros_yaml(datasets_dir / "ardrone_autonomy_reference/camera_info/ardrone_bottom.yaml")
    assert cam.intrinsics == ARDRONE_BOTTOM_CALIB
    bad = tmp_path / "bad.yaml"
    bad.write_text("image_width: 640\n")
    with pytest.raises(FrontendError):
        CameraModel.from_ros_yaml(bad)


def _views(rng: np.random.Generator, n_views: int) -> list[np.ndarray]:
    return [make_T(rot_from_euler(np.pi + rng.normal(0, 0.05), rng.normal(0, 0.05), rng.uniform(-np.pi, np.pi)),
                   [rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.0 + rng.uniform(-0.1, 0.1)])
            for _ in range(n_views)]


def _observe(T_world_cam: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    p = p_world @ inv_T(T_world_cam)[:3, :3].T + inv_T(T_world_cam)[:3, 3]
    return p[:, :2] / p[:, 2:]


def test_triangulation_accuracy_on_synthetic_views() -> None:
    rng = np.random.default_rng(1)
    views = _views(rng, 4)
    pts = np.column_stack([rng.uniform(-0.3, 0.3, 50), rng.uniform(-0.3, 0.3, 50), rng.uniform(0.0, 0.4, 50)])
    obs = [_observe(T, pts) + rng.normal(0, 0.5 / 500, (50, 2)) for T in views]
    est = np.array([triangulate(views, np.array([o[i] for o in obs])) for i in range(50)])
    err = np.linalg.norm(est - pts, axis=1)
    assert np.median(err) < 0.005 and err.max() < 0.03
    two = triangulate_two_view(views[0], views[1], obs[0], obs[1])
    assert np.median(np.linalg.norm(two - pts, axis=1)) < 0.01


def test_floor_intersection_exact() -> None:
    T = _views(np.random.default_rng(2), 1)[0]
    pts = np.column_stack([np.linspace(-0.3, 0.3, 10), np.linspace(0.2, -0.2, 10), np.full(10, 0.1)])
    p, ok = intersect_plane(T, _observe(T, pts), 0.1)
    assert ok.all()
    np.testing.assert_allclose(p, pts, atol=1e-9)


@pytest.mark.parametrize("flat", [True, False])
def test_pnp_accuracy_with_outliers(flat: bool) -> None:
    rng = np.random.default_rng(3)
    T = _views(rng, 1)[0]
    n = 200
    z = np.zeros(n) if flat else rng.uniform(0.0, 0.4, n)
    pts = np.column_stack([T[0, 3] + rng.uniform(-0.5, 0.5, n), T[1, 3] + rng.uniform(-0.3, 0.3, n), z])
    xy = _observe(T, pts) + rng.normal(0, 0.5 / 529, (n, 2))
    out = rng.choice(n, 40, replace=False)
    xy[out] += rng.uniform(-0.1, 0.1, (40, 2))
    res = solve_pnp(pts, xy, 529.0, 2.0, 12)
    assert res is not None
    assert np.linalg.norm(res.T_world_cam[:3, 3] - T[:3, 3]) < 0.01
    R_err = res.T_world_cam[:3, :3].T @ T[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 0.5
    assert len(res.inliers) >= 150 and not set(res.inliers.tolist()) & set(out[np.abs(xy[out] - _observe(
        T, pts[out])).max(axis=1) > 0.01].tolist())


def test_pnp_rejects_too_few_points() -> None:
    assert solve_pnp(np.zeros((5, 3)), np.zeros((5, 2)), 500.0, 2.0, 12) is None
