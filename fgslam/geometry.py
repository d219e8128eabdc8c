"""Small numpy helpers for rotations and rigid transforms (pure maths, no I/O).

Euler angles are ZYX (yaw about z, then pitch about y, then roll about x):
``R_world_body = Rz(yaw) @ Ry(pitch) @ Rx(roll)``. Quaternions are ``(w, x, y, z)``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation


def rot_from_euler(roll_rad: float | np.ndarray, pitch_rad: float | np.ndarray,
                   yaw_rad: float | np.ndarray) -> np.ndarray:
    """``Rz(yaw) Ry(pitch) Rx(roll)`` as a 3x3 matrix, or an (N, 3, 3) stack for arrays of angles.

    Written out (it runs for every 200 Hz navdata sample: a few us, against ~60 us through scipy's Rotation)."""
    if np.ndim(roll_rad) == 0 and np.ndim(pitch_rad) == 0 and np.ndim(yaw_rad) == 0:
        cr, sr = math.cos(roll_rad), math.sin(roll_rad)
        cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
        cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
        return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                         [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                         [-sp, cp * sr, cp * cr]])
    r, p, y = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (roll_rad, pitch_rad, yaw_rad)))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.empty(r.shape + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def euler_from_rot(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rot_from_euler`: ``(roll, pitch, yaw)`` of a 3x3 (or (N, 3, 3)) rotation."""
    ypr = Rotation.from_matrix(R).as_euler("ZYX")
    return ypr[..., ::-1]


def quat_wxyz_from_rot(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (or stack)."""
    q = Rotation.from_matrix(R).as_quat(scalar_first=True)
    return np.where(q[..., :1] < 0, -q, q)


def rot_from_quat_wxyz(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (or stack) of quaternion(s) (w, x, y, z); normalised first."""
    return Rotation.from_quat(np.asarray(q, dtype=float), scalar_first=True).as_matrix()


def make_T(R: np.ndarray, t: np.ndarray | list[float] | tuple[float, ...]) -> np.ndarray:
    """4x4 homogeneous transform from rotation and translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform."""
    Ti = np.eye(4)
    R = T[:3, :3]
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ T[:3, 3]
    return Ti


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angle(s) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


# Camera mounts (columns of R_body_cam are the camera axes expressed in the body FLU frame).
# Bottom camera: optical axis down (-z_body), image right = body right (-y_body), image down = body back (-x_body):
# the image's long side (640 px) runs along body y, as in the thesis (5.1.2).
R_BODY_CAM_BOTTOM = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]).T
# Front camera: optical axis forward (+x_body), image right = -y_body, image down = -z_body.
R_BODY_CAM_FRONT = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]).T

T_BODY_CAM_BOTTOM = make_T(R_BODY_CAM_BOTTOM, [0.05, 0.0, -0.03])
T_BODY_CAM_FRONT = make_T(R_BODY_CAM_FRONT, [0.20, 0.0, 0.0])


def floor_homography(K: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """Homography mapping floor points ``(x, y, 1)`` (world plane z = 0) to pixels of a pinhole camera."""
    T_cam_world = inv_T(T_world_cam)
    H = K @ np.column_stack([T_cam_world[:3, 0], T_cam_world[:3, 1], T_cam_world[:3, 3]])
    return H / H[2, 2]


def image_to_image_floor_homography(K: np.ndarray, T_world_cam1: np.ndarray, T_world_cam2: np.ndarray) -> np.ndarray:
    """Homography taking pixels of camera 1 to pixels of camera 2 for points on the floor (z = 0)."""
    H = floor_homography(K, T_world_cam2) @ np.linalg.inv(floor_homography(K, T_world_cam1))
    return H / H[2, 2]
