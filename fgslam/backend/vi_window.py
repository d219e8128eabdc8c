"""Visual-inertial estimation over a window of frames that starts in motion: alignment, then a joint adjustment.

1. :func:`vi_align` (the linear initialisation of Qin & Shen's VINS-Mono, 2017) on the window's first frames
   (:func:`extend_window` carries it to the rest): camera poses known up to scale
   (:func:`fgslam.frontend.sfm.incremental_sfm`) and the IMU preintegrated between the frames (zero bias) give,
   by linear least squares, the metric scale, gravity in the visual frame and every frame's velocity; gravity is
   then held at its known magnitude (two tangent corrections, re-solved) and the world turned z up.
2. :func:`vi_bundle_adjust`: one GTSAM Levenberg-Marquardt adjustment of poses, velocities, IMU biases and points,
   with the reprojection factors (``GenericProjectionFactorCal3_S2`` through ``T_body_cam``) and a
   ``CombinedImuFactor`` between consecutive frames; the gauge is the first pose (held), nothing from ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from fgslam.errors import FgslamError
from fgslam.frontend.camera import CameraModel
from fgslam.geometry import inv_T

if TYPE_CHECKING:
    from fgslam.backend.method import MethodOutput
    from fgslam.config import Config
    from fgslam.io.logformat import LogReader


@dataclass
class ViWindow:
    """Metric body poses ``T_world_body`` (z up), velocities (m/s), the scale applied to the visual model, gravity
    as the visual model saw it, IMU biases after the adjustment, and the adjustment's figures."""

    t_ns: np.ndarray
    T_world_body: list[np.ndarray]
    velocities_mps: np.ndarray
    scale: float
    gravity_visual: np.ndarray
    points_m: dict[int, np.ndarray] = field(default_factory=dict)
    accel_bias_mps2: np.ndarray | None = None
    gyro_bias_radps: np.ndarray | None = None
    stats: dict[str, float] = field(default_factory=dict)
    # the alignment: world = R_up @ (scale * visual + lever) - p0
    R_up: np.ndarray | None = None
    p0: np.ndarray | None = None


def _rot_a_to_b(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * (1.0 / (1.0 + c))


def vi_align(t_ns: np.ndarray, T_world_cam: list[np.ndarray], T_body_cam: np.ndarray, imu_t_ns: np.ndarray,
             imu: np.ndarray, gravity_mps2: float = 9.81) -> ViWindow:
    """Scale, gravity and velocities from up-to-scale camera poses and the IMU (see the module doc)."""
    from fgslam.factors.imu import preintegrate, preintegration_params

    n = len(t_ns)
    if n < 4:
        raise FgslamError(f"visual-inertial alignment needs at least 4 frames, got {n}")
    import gtsam

    params = preintegration_params()
    T_cb = inv_T(T_body_cam)
    R_wb = [T[:3, :3] @ T_cb[:3, :3] for T in T_world_cam]
    c = np.array([T[:3, 3] for T in T_world_cam])
    lever = np.array([T[:3, :3] @ T_cb[:3, 3] for T in T_world_cam])  # body origin from the camera, metric

    def preint(bg: np.ndarray) -> list:
        bias = gtsam.imuBias.ConstantBias(np.zeros(3), bg)
        return [preintegrate(imu_t_ns, imu, int(t_ns[k]), int(t_ns[k + 1]), params, bias) for k in range(n - 1)]

    def rot_residuals(bg: np.ndarray) -> np.ndarray:
        out = []
        for k, pim in enumerate(preint(bg)):
            dR = gtsam.Rot3(R_wb[k].T @ R_wb[k + 1])
            out.append(gtsam.Rot3.Logmap(pim.deltaRij().between(dR)))
        return np.concatenate(out)

    # gyro bias first, from the visual rotations (Gauss-Newton, numeric Jacobian): a bias of a few 0.01 rad/s
    # (EuRoC V1's z gyro reads ~0.08 rad/s at rest) bends the preintegrated velocities and the scale with them
    bg = np.zeros(3)
    for _ in range(3):
        r0 = rot_residuals(bg)
        J = np.column_stack([(rot_residuals(bg + 1e-4 * e) - r0) / 1e-4 for e in np.eye(3)])
        bg = bg - np.linalg.lstsq(J, r0, rcond=None)[0]
    pims = preint(bg)

    def solve(g_fixed: np.ndarray | None, tangent: np.ndarray | None) -> np.ndarray:
        # unknowns: s, [g (3) | tangent corrections (2)], v_0..v_{n-1}
        ng = 0 if g_fixed is not None and tangent is None else (3 if g_fixed is None else 2)
        m = 1 + ng + 3 * n
        A = np.zeros((6 * (n - 1), m))
        y = np.zeros(6 * (n - 1))
        for k, pim in enumerate(pims):
            dt = pim.deltaTij()
            r = 6 * k
            vk = 1 + ng + 3 * k
            # position: s (c1 - c0) - v_k dt - g dt^2 / 2 = R_k dP - (lever1 - lever0)
            A[r:r + 3, 0] = c[k + 1] - c[k]
            A[r:r + 3, vk:vk + 3] = -np.eye(3) * dt
            rhs_p = R_wb[k] @ pim.deltaPij() - (lever[k + 1] - lever[k])
            # velocity: v_{k+1} - v_k - g dt = R_k dV
            A[r + 3:r + 6, vk:vk + 3] = -np.eye(3)
            A[r + 3:r + 6, vk + 3:vk + 6] = np.eye(3)
            rhs_v = R_wb[k] @ pim.deltaVij()
            if g_fixed is None:
                A[r:r + 3, 1:4] = -0.5 * dt**2 * np.eye(3)
                A[r + 3:r + 6, 1:4] = -dt * np.eye(3)
            else:
                rhs_p = rhs_p + 0.5 * dt**2 * g_fixed
                rhs_v = rhs_v + dt * g_fixed
                if tangent is not None:
                    A[r:r + 3, 1:3] = -0.5 * dt**2 * tangent
                    A[r + 3:r + 6, 1:3] = -dt * tangent
            y[r:r + 3], y[r + 3:r + 6] = rhs_p, rhs_v
        x, *_ = np.linalg.lstsq(A, y, rcond=None)
        return x

    x = solve(None, None)
    g = x[1:4]
    for _ in range(4):  # hold |g|: correct it in its tangent plane, renormalise
        g = gravity_mps2 * g / np.linalg.norm(g)
        b1 = np.cross(g, [1.0, 0.0, 0.0] if abs(g[0]) < 0.9 * np.linalg.norm(g) else [0.0, 1.0, 0.0])
        b1 /= np.linalg.norm(b1)
        b2 = np.cross(g / np.linalg.norm(g), b1)
        B = np.column_stack([b1, b2])
        x = solve(g, B)
        g = g + B @ x[1:3]
    g = gravity_mps2 * g / np.linalg.norm(g)
    x = solve(g, None)
    s = float(x[0])
    if not np.isfinite(s) or s <= 0:
        raise FgslamError(f"visual-inertial alignment failed: scale {s:.4g} (too little acceleration?)")
    v = x[1:].reshape(n, 3)
    # world z up: gravity to (0, 0, -g)
    R_up = _rot_a_to_b(g, np.array([0.0, 0.0, -1.0]))
    poses = []
    for k in range(n):
        T = np.eye(4)
        T[:3, :3] = R_up @ R_wb[k]
        T[:3, 3] = R_up @ (s * c[k] + lever[k])
        poses.append(T)
    p0 = poses[0][:3, 3].copy()
    for T in poses:
        T[:3, 3] -= p0
    return ViWindow(np.asarray(t_ns, dtype=np.int64), poses, (R_up @ v.T).T, s, g, gyro_bias_radps=bg,
                    stats={"gravity_tilt_deg": float(np.degrees(np.arccos(np.clip(-g[2] / gravity_mps2, -1, 1)))),
                           "init_frames": float(n)},
                    R_up=R_up, p0=p0)


def extend_window(win: ViWindow, t_ns: np.ndarray, T_world_cam: list[np.ndarray], T_body_cam: np.ndarray) -> ViWindow:
    """The alignment of the first frames applied to all of ``T_world_cam`` (the same visual model): metric body
    poses by the same scale and rotation, velocities by central differences of the positions (the first frames
    keep the aligned ones)."""
    if win.R_up is None or win.p0 is None:
        raise FgslamError("the window has no alignment to extend (made by vi_align?)")
    T_cb = inv_T(T_body_cam)
    poses = []
    for T in T_world_cam:
        P = np.eye(4)
        P[:3, :3] = win.R_up @ T[:3, :3] @ T_cb[:3, :3]
        P[:3, 3] = win.R_up @ (win.scale * T[:3, 3] + T[:3, :3] @ T_cb[:3, 3]) - win.p0
        poses.append(P)
    t_s = (np.asarray(t_ns, dtype=np.int64) - int(t_ns[0])) / 1e9
    p = np.array([P[:3, 3] for P in poses])
    v = np.gradient(p, t_s, axis=0)
    k = len(win.t_ns)
    v[:k] = win.velocities_mps
    return ViWindow(np.asarray(t_ns, dtype=np.int64), poses, v, win.scale, win.gravity_visual,
                    gyro_bias_radps=win.gyro_bias_radps, stats=dict(win.stats), R_up=win.R_up, p0=win.p0)


def vi_bundle_adjust(win: ViWindow, tracks: dict[int, dict[int, np.ndarray]], camera: CameraModel,
                     T_body_cam: np.ndarray, imu_t_ns: np.ndarray, imu: np.ndarray, iterations: int = 50) -> ViWindow:
    """Joint adjustment of the aligned window (see the module doc) with its points ``win.points_m`` (metric, from
    :func:`scale_points`); ``tracks``: point id -> {frame index: normalized xy}."""
    import gtsam

    from fgslam.factors.imu import imu_factor, preintegrate, preintegration_params

    X, V, B, L = (gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.V, gtsam.symbol_shorthand.B,
                  gtsam.symbol_shorthand.L)
    n = len(win.t_ns)
    params = preintegration_params()
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    i = camera.intrinsics
    K = gtsam.Cal3_S2(i.fx, i.fy, 0.0, i.cx, i.cy)
    pix = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345),
                                         gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    body_P_cam = gtsam.Pose3(T_body_cam)
    bg0 = win.gyro_bias_radps if win.gyro_bias_radps is not None else np.zeros(3)
    bias0 = gtsam.imuBias.ConstantBias(np.zeros(3), np.asarray(bg0, dtype=float))
    for k in range(n):
        values.insert(X(k), gtsam.Pose3(win.T_world_body[k]))
        values.insert(V(k), np.asarray(win.velocities_mps[k], dtype=float))
        values.insert(B(k), bias0)
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(win.T_world_body[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
    graph.add(gtsam.PriorFactorConstantBias(B(0), bias0,
                                            gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1] * 3 + [0.01] * 3))))
    for k in range(n - 1):
        pim = preintegrate(imu_t_ns, imu, int(win.t_ns[k]), int(win.t_ns[k + 1]), params, bias0)
        graph.add(imu_factor(pim, X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1)))
    n_obs = 0
    for pid, p in win.points_m.items():
        obs = tracks.get(pid, {})
        obs = {j: xy for j, xy in obs.items() if j < n}
        if len(obs) < 2:
            continue
        values.insert(L(pid), gtsam.Point3(*p))
        for j, xy in obs.items():
            uv = camera.normalized_to_pixels(np.asarray(xy).reshape(1, 2)).reshape(2)
            graph.add(gtsam.GenericProjectionFactorCal3_S2(uv, pix, X(j), L(pid), K, body_P_cam))
            n_obs += 1
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(iterations)
    err0 = graph.error(values)
    out = gtsam.LevenbergMarquardtOptimizer(graph, values, lm).optimize()
    poses = [out.atPose3(X(k)).matrix() for k in range(n)]
    vel = np.array([out.atVector(V(k)) for k in range(n)])
    bias = out.atConstantBias(B(n - 1))
    pts = {pid: np.asarray(out.atPoint3(L(pid))) for pid in win.points_m if out.exists(L(pid))}
    stats = dict(win.stats)
    stats.update({"error_before": float(err0), "error_after": float(graph.error(out)), "observations": float(n_obs)})
    return ViWindow(win.t_ns, poses, vel, win.scale, win.gravity_visual, pts, np.asarray(bias.accelerometer()),
                    np.asarray(bias.gyroscope()), stats, win.R_up, win.p0)


def scale_points(points_visual: dict[int, np.ndarray], T_world_cam_visual0: np.ndarray, win: ViWindow,
                 T_body_cam: np.ndarray) -> dict[int, np.ndarray]:
    """The visual model's points in the aligned metric world: the similarity that took the first visual camera
    pose to the first aligned one (rotation, scale ``win.scale``, translation)."""
    T_wc0 = win.T_world_body[0] @ T_body_cam  # first camera, aligned world
    R = T_wc0[:3, :3] @ T_world_cam_visual0[:3, :3].T
    c0 = T_world_cam_visual0[:3, 3]
    return {pid: R @ (win.scale * (p - c0)) + T_wc0[:3, 3] for pid, p in points_visual.items()}


# the alignment's frames: about 1.5 s at 20 Hz, VINS-Mono's window of about 1-2 s (set before any run)
INIT_FRAMES = 30


def run_vi_window(reader: LogReader, config: Config) -> MethodOutput:
    """``fgslam replay LOG --method vi-window``: the whole log as one window (camera + IMU, a calibrated camera):
    SfM, the alignment on its first :data:`INIT_FRAMES` frames, the joint adjustment; body poses at the frame
    times. A batch over every frame: meant for short recordings (EuRoC moving-90), not for a flight."""
    import time

    from fgslam.backend.method import MethodOutput
    from fgslam.frontend.sfm import incremental_sfm
    from fgslam.io.tum import trajectory_from_poses
    from fgslam.types import Sensor

    meta = reader.meta
    if meta.camera is None or Sensor.CAMERA not in reader.streams or Sensor.IMU not in reader.streams:
        raise FgslamError("vi-window needs a camera with its calibration and an IMU stream")
    t0 = time.perf_counter()
    t = np.asarray(reader.times(Sensor.CAMERA), dtype=np.int64)
    images = [reader.read_image(f) for f in reader.image_files()]
    cam = CameraModel.from_intrinsics(meta.camera)
    sfm = incremental_sfm(images, cam)
    keep = [k for k, T in enumerate(sfm.T_world_cam) if T is not None]
    if len(keep) < len(t):  # frames that did not register are left out of the window (their tracks too)
        raise FgslamError(f"vi-window: {len(t) - len(keep)} of {len(t)} frames did not register")
    imu_t, imu = reader.times(Sensor.IMU), reader.values(Sensor.IMU)
    T_bc = np.asarray(meta.T_body_cam, dtype=float)
    k = min(INIT_FRAMES, len(t))
    win = extend_window(vi_align(t[:k], sfm.T_world_cam[:k], T_bc, imu_t, imu), t, sfm.T_world_cam, T_bc)
    win.points_m = scale_points(sfm.points_m, sfm.T_world_cam[0], win, T_bc)
    ba = vi_bundle_adjust(win, sfm.tracks, cam, T_bc, imu_t, imu)
    stats = {"frames": len(t), "frames_registered": sfm.registered, "landmarks": len(sfm.points_m),
             "sfm_rms_px": sfm.rms_px_after, "vi_init_frames": k, "vi_scale": win.scale,
             "gyro_bias_radps": [round(float(v), 5) for v in ba.gyro_bias_radps],
             "accel_bias_mps2": [round(float(v), 4) for v in ba.accel_bias_mps2],
             "method_wall_s": time.perf_counter() - t0}
    return MethodOutput(trajectory_from_poses(list(t), ba.T_world_body, name="vi-window"), stats)


__all__ = ["INIT_FRAMES", "ViWindow", "extend_window", "run_vi_window", "scale_points", "vi_align",
           "vi_bundle_adjust"]
