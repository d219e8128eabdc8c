"""Tests of the simulated world (fgslam.sim.world) and its camera renderer (fgslam.sim.render)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from fgslam.geometry import T_BODY_CAM_BOTTOM, T_BODY_CAM_FRONT, inv_T, make_T, rot_from_euler
from fgslam.sim.render import RenderConfig, Renderer, clip_polygon, project_points
from fgslam.sim.world import BoxSpec, TargetSpec, World, WorldSpec
from fgslam.types import ARDRONE_BOTTOM_CALIB, UCL_DRONE_BOTTOM, CameraIntrinsics

EXTENT = (-2.0, 2.0, -2.0, 2.0)
CLEAN = RenderConfig(noise_sigma_dn=0.0, vignetting=0.0)


def body_pose(x: float, y: float, z: float, roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    return make_T(rot_from_euler(roll, pitch, yaw), [x, y, z])


def body_pose_with_camera_at(x: float, y: float, z: float, T_body_cam: np.ndarray) -> np.ndarray:
    """Level body pose (yaw 0) that puts the camera centre at (x, y, z)."""
    return body_pose(x, y, z) @ make_T(np.eye(3), -T_body_cam[:3, 3])


def floor_homography(camera: CameraIntrinsics, T_world_cam: np.ndarray) -> np.ndarray:
    """Image <- floor (x, y, 1) homography K [r1 r2 t] of T_cam_world."""
    T_cw = inv_T(T_world_cam)
    return camera.K @ T_cw[:3, [0, 1, 3]]


def ray_floor(camera: CameraIntrinsics, T_world_cam: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """World (x, y) where the rays of pixels (u, v) meet the floor z = 0."""
    d_cam = np.linalg.inv(camera.K) @ np.stack([u, v, np.ones_like(u)])
    d = T_world_cam[:3, :3] @ d_cam
    c = T_world_cam[:3, 3:4]
    s = -c[2] / d[2]
    return (c + s * d)[:2]


@pytest.fixture(scope="module")
def textured_world() -> World:
    return World(WorldSpec(posters_per_m2=1.0), seed=7, extent_m=EXTENT)


def test_world_texture_is_deterministic_and_extent_independent(textured_world: World) -> None:
    spec = WorldSpec(posters_per_m2=1.0)
    again = World(spec, seed=7, extent_m=EXTENT)
    assert np.array_equal(again.floor_texture, textured_world.floor_texture)
    other = World(spec, seed=8, extent_m=EXTENT)
    assert np.mean(np.abs(other.floor_texture.astype(int) - textured_world.floor_texture)) > 10
    small = World(spec, seed=7, extent_m=(-0.7, 1.3, -1.1, 0.4))
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.6, 1.2, 5000)
    y = rng.uniform(-1.0, 0.3, 5000)
    diff = np.abs(small.sample_floor(x, y) - textured_world.sample_floor(x, y))
    assert diff.mean() < 0.3 and diff.max() <= 3.0
    assert textured_world.floor_texture.std() > 25


def test_render_is_deterministic(textured_world: World) -> None:
    T = body_pose(0.1, -0.2, 1.0, 0.05, -0.03, 0.4)
    a = Renderer(textured_world, UCL_DRONE_BOTTOM, T_BODY_CAM_BOTTOM, seed=3).render(T, 1.5)
    b = Renderer(textured_world, UCL_DRONE_BOTTOM, T_BODY_CAM_BOTTOM, seed=3).render(T, 1.5)
    assert a.dtype == np.uint8 and a.shape == (360, 640)
    assert np.array_equal(a, b)
    c = Renderer(textured_world, UCL_DRONE_BOTTOM, T_BODY_CAM_BOTTOM, seed=4).render(T, 1.5)
    assert not np.array_equal(a, c)
    d = Renderer(textured_world, UCL_DRONE_BOTTOM, T_BODY_CAM_BOTTOM, seed=3).render(T, 1.5 + 1 / 30)
    assert not np.array_equal(a, d)
    other_world = World(WorldSpec(posters_per_m2=1.0), seed=9, extent_m=EXTENT)
    e = Renderer(other_world, UCL_DRONE_BOTTOM, T_BODY_CAM_BOTTOM, seed=3).render(T, 1.5)
    assert np.mean(np.abs(a.astype(int) - e)) > 10


def test_floor_pixels_sample_the_texture_at_the_ray_hit(textured_world: World) -> None:
    """Exact perspective: each pixel shows the texture at the world point its ray meets the floor."""
    renderer = Renderer(textured_world, UCL_DRONE_BOTTOM, T_BODY_CAM_BOTTOM, CLEAN)
    T = body_pose(0.3, 0.2, 0.9, 0.08, -0.06, 0.7)
    img = renderer.render(T, 0.0)
    uu, vv = np.meshgrid(np.arange(10, 630, 7.0), np.arange(10, 350, 7.0))
    xy = ray_floor(UCL_DRONE_BOTTOM, renderer.camera_pose(T), uu.ravel(), vv.ravel())
    expected = textured_world.sample_floor(xy[0], xy[1])
    got = img[vv.ravel().astype(int), uu.ravel().astype(int)].astype(float)
    assert np.mean(np.abs(got - expected)) < 1.0


def _orb_homography(img1: np.ndarray, img2: np.ndarray) -> np.ndarray:
    orb = cv2.ORB_create(nfeatures=3000)
    k1, d1 = orb.detectAndCompute(img1, None)
    k2, d2 = orb.detectAndCompute(img2, None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d1, d2)
    p1 = np.float32([k1[m.queryIdx].pt for m in matches])
    p2 = np.float32([k2[m.trainIdx].pt for m in matches])
    H, inliers = cv2.findHomography(p1, p2, cv2.RANSAC, 2.0)
    assert H is not None and int(inliers.sum()) > 100
    return H


def test_orb_homography_matches_ground_truth(textured_world: World) -> None:
    """The floor homography from the poses equals the one ORB + RANSAC estimates from the images (< 1 px)."""
    cam = UCL_DRONE_BOTTOM
    renderer = Renderer(textured_world, cam, T_BODY_CAM_BOTTOM, RenderConfig(), seed=1)
    T1 = body_pose(0.0, -0.15, 1.0, yaw=0.02)
    T2 = body_pose(0.02, 0.15, 1.0, yaw=0.08)
    img1, img2 = renderer.render(T1, 0.0), renderer.render(T2, 1 / 30)
    H_true = floor_homography(cam, renderer.camera_pose(T2)) @ np.linalg.inv(
        floor_homography(cam, renderer.camera_pose(T1))
    )
    H_est = _orb_homography(img1, img2)
    uu, vv = np.meshgrid(np.linspace(0, 639, 17), np.linspace(0, 359, 10))
    grid = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])
    p_true = H_true @ grid
    p_est = H_est @ grid
    p_true, p_est = p_true[:2] / p_true[2], p_est[:2] / p_est[2]
    inside = (p_true[0] >= 0) & (p_true[0] <= 639) & (p_true[1] >= 0) & (p_true[1] <= 359)
    err_px = np.linalg.norm(p_true - p_est, axis=0)[inside]
    print(f"ORB homography mean transfer error {err_px.mean():.3f} px (max {err_px.max():.3f})")
    assert inside.sum() > 50
    assert err_px.mean() < 1.0


def test_height_at() -> None:
    box = BoxSpec(1.0, -0.5, 0.4, 0.2, 0.3, yaw_rad=np.pi / 2)
    world = World(WorldSpec(texture=False, boxes=(box,)), seed=0, extent_m=(-1, 2, -1, 1))
    h = world.height_at(np.array([1.0, 1.0, 1.15, 1.0, 0.0]), np.array([-0.5, -0.31, -0.5, -0.75, 0.0]))
    assert np.allclose(h, [0.3, 0.3, 0.0, 0.0, 0.0])


def test_random_boxes_are_placed_without_overlap() -> None:
    world = World(WorldSpec(random_boxes=6), seed=5, extent_m=(-2, 2, -2, 4))
    assert len(world.boxes) == 6
    for i, a in enumerate(world.boxes):
        for b in world.boxes[i + 1 :]:
            ra = 0.5 * np.hypot(a.spec.length_m, a.spec.width_m)
            rb = 0.5 * np.hypot(b.spec.length_m, b.spec.width_m)
            assert np.hypot(a.spec.x_m - b.spec.x_m, a.spec.y_m - b.spec.y_m) > ra + rb
    again = World(WorldSpec(random_boxes=6), seed=5, extent_m=(-2, 2, -2, 4))
    assert [b.spec for b in again.boxes] == [b.spec for b in world.boxes]
    assert np.array_equal(again.boxes[2].faces[1].levels[0], world.boxes[2].faces[1].levels[0])


def test_box_top_corners_project_where_expected() -> None:
    box = BoxSpec(0.2, 0.1, 0.3, 0.2, 0.25, flat_gray_dn=250)
    world = World(WorldSpec(texture=False, boxes=(box,)), seed=0, extent_m=(-1, 1, -1, 1))
    renderer = Renderer(world, UCL_DRONE_BOTTOM, T_BODY_CAM_BOTTOM, CLEAN)
    T = body_pose_with_camera_at(0.22, 0.08, 1.1, T_BODY_CAM_BOTTOM)
    img = renderer.render(T, 0.0)
    top = world.boxes[0].faces[0].corners_world
    uv = project_points(UCL_DRONE_BOTTOM, renderer.camera_pose(T), top)
    rows, cols = np.nonzero(img > 200)
    assert abs(cols.min() - uv[:, 0].min()) < 1.0 and abs(cols.max() - uv[:, 0].max()) < 1.0
    assert abs(rows.min() - uv[:, 1].min()) < 1.0 and abs(rows.max() - uv[:, 1].max()) < 1.0


def test_box_occludes_the_floor_behind_it() -> None:
    box = BoxSpec(0.3, 0.0, 0.3, 0.3, 0.4, flat_gray_dn=30)
    world = World(WorldSpec(posters_per_m2=0.0, boxes=(box,)), seed=2, extent_m=(-1.5, 1.5, -1.5, 1.5))
    renderer = Renderer(world, UCL_DRONE_BOTTOM, T_BODY_CAM_BOTTOM, CLEAN)
    T = body_pose(0.0, 0.0, 1.0)
    T_wc = renderer.camera_pose(T)
    img = renderer.render(T, 0.0)
    # A point on the side face x = 0.15 (facing the camera), and the floor point hidden behind it.
    side_point = np.array([0.15, 0.02, 0.1])
    centre = T_wc[:3, 3]
    d = side_point - centre
    hidden_floor = centre + d * (-centre[2] / d[2])
    uv_side, uv_floor = project_points(UCL_DRONE_BOTTOM, T_wc, [side_point, hidden_floor])
    assert np.allclose(uv_side, uv_floor, atol=1e-6)
    u, v = np.round(uv_side).astype(int)
    assert 0 <= u < 640 and 0 <= v < 360
    assert abs(int(img[v, u]) - 30) <= 1
    floor_dn = world.sample_floor(np.array([hidden_floor[0]]), np.array([hidden_floor[1]]))[0]
    assert abs(floor_dn - 30) > 5
    top_uv = np.round(project_points(UCL_DRONE_BOTTOM, T_wc, [[0.2, 0.0, 0.4]])[0]).astype(int)
    assert 0 <= top_uv[0] < 640 and 0 <= top_uv[1] < 360
    assert abs(int(img[top_uv[1], top_uv[0]]) - 30) <= 1


def test_front_camera_shows_background_above_horizon() -> None:
    cam = CameraIntrinsics(640, 360, 570.0, 570.0, 320.0, 180.0)
    world = World(WorldSpec(), seed=1, extent_m=(-1, 4, -2, 2))
    cfg = RenderConfig(noise_sigma_dn=0.0, vignetting=0.0, background_dn=77)
    img = Renderer(world, cam, T_BODY_CAM_FRONT, cfg).render(body_pose(0.0, 0.0, 1.0), 0.0)
    assert np.all(img[:178] == 77)
    assert np.mean(img[200:] == 77) < 0.05
    assert img[300:].std() > 10


BARREL_CAM = CameraIntrinsics(640, 360, 560.0, 560.0, 330.0, 175.0, (-0.30, 0.10, 0.002, -0.001, 0.0))


@pytest.mark.parametrize(("cam", "min_shift_px"), [(ARDRONE_BOTTOM_CALIB, 2.0), (BARREL_CAM, 8.0)])
def test_distortion_matches_project_points(cam: CameraIntrinsics, min_shift_px: float) -> None:
    """A small bright dot near the image corner appears where cv2.projectPoints (with distortion) puts it."""
    dot = BoxSpec(-0.12, -0.36, 0.02, 0.02, 0.0005, flat_gray_dn=255)
    world = World(WorldSpec(texture=False, boxes=(dot,)), seed=0, extent_m=(-1, 1, -1, 1))
    renderer = Renderer(world, cam, T_BODY_CAM_BOTTOM, RenderConfig(noise_sigma_dn=0.0, vignetting=0.0))
    T = body_pose(0.0, 0.0, 1.0)
    T_wc = renderer.camera_pose(T)
    img = renderer.render(T, 0.0)
    weight = np.clip(img.astype(float) - 128.0, 0.0, None)
    rows, cols = np.indices(img.shape)
    centroid = np.array([(weight * cols).sum(), (weight * rows).sum()]) / weight.sum()
    point = [[dot.x_m, dot.y_m, dot.height_m]]
    uv = project_points(cam, T_wc, point)[0]
    uv_pinhole = project_points(CameraIntrinsics(640, 360, cam.fx, cam.fy, cam.cx, cam.cy), T_wc, point)[0]
    assert np.linalg.norm(uv - uv_pinhole) > min_shift_px
    print(f"distortion: dot centroid vs projectPoints {np.linalg.norm(centroid - uv):.3f} px")
    assert np.linalg.norm(centroid - uv) < 0.5


def test_untextured_patch_has_almost_no_features(textured_world: World) -> None:
    world = World(
        WorldSpec(posters_per_m2=1.0, untextured_patches=((-1.0, 1.0, -1.0, 1.0),)), seed=7, extent_m=EXTENT
    )
    renderer = Renderer(world, UCL_DRONE_BOTTOM, T_BODY_CAM_BOTTOM, RenderConfig())
    orb = cv2.ORB_create(nfeatures=2000)
    blank = renderer.render(body_pose(0.0, 0.0, 1.0), 0.0)
    textured = Renderer(textured_world, UCL_DRONE_BOTTOM, T_BODY_CAM_BOTTOM).render(body_pose(0.0, 0.0, 1.0), 0.0)
    assert len(orb.detect(blank, None)) <= 5
    assert len(orb.detect(textured, None)) > 300


def test_flicker_bands_move_between_frames(textured_world: World) -> None:
    cfg = RenderConfig(noise_sigma_dn=0.0, vignetting=0.0, flicker=True)
    flick = Renderer(textured_world, UCL_DRONE_BOTTOM, T_BODY_CAM_BOTTOM, cfg)
    plain = Renderer(textured_world, UCL_DRONE_BOTTOM, T_BODY_CAM_BOTTOM, CLEAN)
    T = body_pose(0.0, 0.0, 1.0)
    base = plain.render(T, 0.0).astype(float).mean(axis=1)
    ratios = []
    for t in (0.0, 0.0133):
        ratio = flick.render(T, t).astype(float).mean(axis=1) / base
        assert np.allclose(ratio, flick.flicker_gain(t), atol=0.02)
        assert ratio.max() - ratio.min() > 0.25
        ratios.append(ratio)
    assert np.abs(ratios[0] - ratios[1]).max() > 0.1


def test_target_moves_and_is_drawn() -> None:
    target = TargetSpec(path=((0.0, 0.0, 0.0, 0.0), (2.0, 0.4, 0.2, 1.0)), size_m=(0.3, 0.3))
    world = World(WorldSpec(texture=False, target=target), seed=0, extent_m=(-1, 1, -1, 1))
    assert world.target_pose_at(-1.0) == (0.0, 0.0, 0.0)
    assert np.allclose(world.target_pose_at(1.0), (0.2, 0.1, 0.5))
    assert np.allclose(world.target_pose_at(5.0), (0.4, 0.2, 1.0))
    corners = world.target_corners_world(1.0)
    assert corners.shape == (4, 3)
    assert np.allclose(corners.mean(axis=0), [0.2, 0.1, 0.001])
    assert world.target_image is not None and world.target_image.dtype == np.uint8
    renderer = Renderer(world, UCL_DRONE_BOTTOM, T_BODY_CAM_BOTTOM, CLEAN)
    T = body_pose(0.2, 0.1, 1.0)
    img = renderer.render(T, 1.0)
    centre = corners.mean(axis=0)
    just_inside = centre + 0.97 * (corners - centre)
    uv = np.round(project_points(UCL_DRONE_BOTTOM, renderer.camera_pose(T), just_inside)).astype(int)
    assert np.all(img[uv[:, 1], uv[:, 0]] < 40)
    assert np.all(img[img.shape[0] // 2 - 100, :5] == 128)


def test_clip_polygon_near_plane() -> None:
    square = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, -1.0], [1.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    clipped = clip_polygon(square, np.array([0.0, 0.0, 1.0]), -0.01)
    assert clipped.shape == (4, 3) and np.all(clipped[:, 2] >= 0.01 - 1e-12)
    assert len(clip_polygon(square, np.array([0.0, 0.0, 1.0]), -2.0)) == 0
