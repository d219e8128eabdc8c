"""A simulated calibration video: a planar checkerboard seen through a known, distorted camera.

Rendered by inverse mapping, so the lens model is exact: every output pixel is split into ``supersample`` x
``supersample`` sub-pixels, each is undistorted to its ray (:meth:`CameraModel.undistort_points`, then refined
until it re-distorts onto the sub-pixel within 1e-6 px), the ray is intersected with the board plane and takes the
board's colour there (black/white squares, a white quiet zone one square wide, grey beyond); the sub-pixels are
averaged (anti-aliasing). The rays depend on the camera only, so they are computed once for all frames.

The board frame: origin at the first inner corner, x along the ``cols`` inner corners, y along the ``rows``, z into
the board (the camera sees it from z < 0); inner corner ``(i, j)`` is at ``(i * square_m, j * square_m, 0)`` -
the order :func:`fgslam.frontend.calibrate.board_points` uses.

:func:`checkerboard_video` moves the camera smoothly through well-spread key poses (tilted up to ~45 deg, the board
in every part of the image, near and far): consecutive frames are near-duplicates, and in-between frames may cut
the board off at the image border (a board not found), as in a real calibration video.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fgslam.frontend.camera import CameraModel
from fgslam.geometry import make_T, rot_from_euler
from fgslam.types import CameraIntrinsics

# the test cameras: a pinhole with strong barrel (radtan) distortion, and a wide-angle equidistant lens
RADTAN_CAMERA = CameraModel(CameraIntrinsics(640, 480, 520.0, 515.0, 322.5, 236.0,
                                             (-0.28, 0.09, 0.0008, -0.0005, -0.012)))
FISHEYE_CAMERA = CameraModel(CameraIntrinsics(640, 480, 290.0, 288.0, 318.0, 243.5, (0.06, -0.015, 0.004, -0.001, 0.0)),
                             "equidistant")

BACKGROUND_DN = 110.0
WHITE_DN = 225.0
BLACK_DN = 25.0


@dataclass
class CheckerboardVideo:
    """Frames (8-bit gray) of a board of ``board`` = (cols, rows) inner corners of ``square_m``, seen by
    ``camera`` from ``T_cam_board`` (one 4x4 per frame); ``visible``: frames whose inner corners are all inside
    the image by 5 px."""

    frames: list[np.ndarray]
    camera: CameraModel
    board: tuple[int, int]
    square_m: float
    T_cam_board: list[np.ndarray] = field(default_factory=list)
    visible: list[bool] = field(default_factory=list)


def board_corners_m(board: tuple[int, int], square_m: float) -> np.ndarray:
    """The (cols * rows, 3) inner corners in the board frame, row by row."""
    cols, rows = board
    j, i = np.mgrid[0:rows, 0:cols]
    return np.column_stack([i.ravel() * square_m, j.ravel() * square_m, np.zeros(cols * rows)])


def _exact_rays(camera: CameraModel, uv_px: np.ndarray, tol_px: float = 1e-6) -> np.ndarray:
    """Normalized coordinates of raw pixels, refined by fixed-point steps until they re-distort within tol_px."""
    xy = camera.undistort_points(uv_px)
    f = np.array([camera.intrinsics.fx, camera.intrinsics.fy])
    for _ in range(30):
        err = camera.distort_normalized(xy) - uv_px
        if np.abs(err).max() < tol_px:
            break
        xy = xy - err / f  # the distortion's Jacobian is near the identity (scaled by f) inside the image
    return xy


def _sub_pixel_rays(camera: CameraModel, supersample: int) -> np.ndarray:
    """(H, W, s*s, 3) ray directions (z = 1) of the sub-pixel centres."""
    w, h, s = camera.width, camera.height, supersample
    offs = (np.arange(s) + 0.5) / s - 0.5
    ox, oy = np.meshgrid(offs, offs)
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    uv = np.stack([u[..., None] + ox.ravel(), v[..., None] + oy.ravel()], axis=-1).reshape(-1, 2)
    xy = _exact_rays(camera, uv)
    return np.concatenate([xy, np.ones((len(xy), 1))], axis=1).reshape(h, w, s * s, 3)


def render_board(rays: np.ndarray, T_cam_board: np.ndarray, board: tuple[int, int], square_m: float) -> np.ndarray:
    """One frame (uint8, H x W) of the board from ``T_cam_board`` given the sub-pixel rays of the camera."""
    T_board_cam = np.linalg.inv(T_cam_board)
    R, c = T_board_cam[:3, :3], T_board_cam[:3, 3]
    d = rays @ R.T  # ray directions in the board frame
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -c[2] / d[..., 2]
    hit = np.isfinite(t) & (t > 0)
    x = (c[0] + t * d[..., 0]) / square_m  # board coordinates in squares; inner corners at integers
    y = (c[1] + t * d[..., 1]) / square_m
    cols, rows = board
    # the squares span [-1, cols] x [-1, rows] (cols+1 by rows+1 squares); the quiet zone one square more
    on_board = hit & (x >= -1) & (x < cols) & (y >= -1) & (y < rows)
    on_margin = hit & (x >= -2) & (x < cols + 1) & (y >= -2) & (y < rows + 1)
    parity = (np.floor(np.where(on_board, x, 0)) + np.floor(np.where(on_board, y, 0))) % 2
    dn = np.where(on_board, np.where(parity == 0, BLACK_DN, WHITE_DN), np.where(on_margin, WHITE_DN, BACKGROUND_DN))
    return np.clip(np.rint(dn.mean(axis=-1)), 0, 255).astype(np.uint8)


def _key_poses(camera: CameraModel, board: tuple[int, int], square_m: float, n: int,
               rng: np.random.Generator) -> list[np.ndarray]:
    """``n`` poses that see every inner corner 15 px inside the image, spread in position, distance and tilt."""
    cols, rows = board
    centre = np.array([(cols - 1) * square_m / 2, (rows - 1) * square_m / 2, 0.0])
    size_m = max(cols, rows) * square_m
    corners = board_corners_m(board, square_m)
    f = camera.focal_px
    poses: list[np.ndarray] = []
    for _ in range(20000):
        if len(poses) == n:
            break
        # tilt the board about the camera's x and y, spin it about its normal; distance: the board fills 35-80 %
        R = rot_from_euler(rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.8), rng.uniform(-np.pi, np.pi))
        dist_m = f * size_m / (rng.uniform(0.35, 0.8) * camera.width)
        # where the board centre appears: anywhere in the central 70 % of the image
        u = rng.uniform(0.15, 0.85) * camera.width
        v = rng.uniform(0.15, 0.85) * camera.height
        ray = camera.rays(np.array([[u, v]]))[0]
        p_c = ray / ray[2] * dist_m
        T = make_T(R, p_c - R @ centre)
        p_cam = corners @ T[:3, :3].T + T[:3, 3]
        uv, front = camera.project(p_cam)
        if front.all() and p_cam[:, 2].min() > 0.05 and camera.in_image(uv, 15.0).all():
            poses.append(T)
    return poses


def _interpolate(T0: np.ndarray, T1: np.ndarray, s: float) -> np.ndarray:
    """The pose a fraction ``s`` of the way from T0 to T1 (rotation by slerp, translation linearly)."""
    from scipy.spatial.transform import Rotation, Slerp

    rots = Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]]))
    R = Slerp([0.0, 1.0], rots)([s]).as_matrix()[0]
    return make_T(R, (1 - s) * T0[:3, 3] + s * T1[:3, 3])


def checkerboard_video(camera: CameraModel = RADTAN_CAMERA, board: tuple[int, int] = (9, 6), square_m: float = 0.03,
                       key_poses: int = 12, frames_between: int = 3, supersample: int = 3, noise_dn: float = 2.0,
                       seed: int = 0) -> CheckerboardVideo:
    """Render a seeded calibration video: ``key_poses`` well-spread views with ``frames_between`` interpolated
    frames after each (near-duplicates, some with the board cut off), Gaussian noise of ``noise_dn``."""
    rng = np.random.default_rng(seed)
    keys = _key_poses(camera, board, square_m, key_poses, rng)
    poses: list[np.ndarray] = []
    for k, T in enumerate(keys):
        poses.append(T)
        if k + 1 < len(keys):
            poses.extend(_interpolate(T, keys[k + 1], (m + 1) / (frames_between + 1)) for m in range(frames_between))
    rays = _sub_pixel_rays(camera, supersample)
    corners = board_corners_m(board, square_m)
    frames, visible = [], []
    for T in poses:
        img = render_board(rays, T, board, square_m).astype(float)
        if noise_dn > 0:
            img += rng.normal(0.0, noise_dn, img.shape)
        frames.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
        uv, front = camera.project(corners @ T[:3, :3].T + T[:3, 3])
        visible.append(bool(front.all() and camera.in_image(uv, 5.0).all()))
    return CheckerboardVideo(frames, camera, board, square_m, poses, visible)


__all__ = ["FISHEYE_CAMERA", "RADTAN_CAMERA", "CheckerboardVideo", "board_corners_m", "checkerboard_video",
           "render_board"]
