"""Visual-inertial alignment and adjustment over a window that starts in motion, on EuRoC moving-90's real IMU."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fgslam.backend.vi_window import extend_window, scale_points, vi_align, vi_bundle_adjust
from fgslam.errors import FgslamError
from fgslam.eval.metrics import ape_statistics, interpolate
from fgslam.frontend.camera import CameraModel
from fgslam.frontend.sfm import incremental_sfm
from fgslam.geometry import quat_wxyz_from_rot
from fgslam.io.datasets import EurocReader
from fgslam.types import Sensor, Trajectory


def test_metric_window_from_the_first_frames_and_the_imu(datasets_dir: Path) -> None:
    r = EurocReader(datasets_dir / "euroc_v101_moving_90")
    frames = [(m.t_ns, m.data.image) for _, m in zip(range(45), r.stream((Sensor.CAMERA,)), strict=False)]
    t = np.array([f[0] for f in frames], dtype=np.int64)
    cam = CameraModel.from_intrinsics(r.camera)
    imu_t, imu = r.times(Sensor.IMU), r.values(Sensor.IMU)
    sfm = incremental_sfm([f[1] for f in frames], cam)
    win = extend_window(vi_align(t[:30], sfm.T_world_cam[:30], r.T_body_cam, imu_t, imu), t, sfm.T_world_cam,
                        r.T_body_cam)
    assert win.T_world_body[0][2, 2] > 0.9  # z up: the body's z axis near the world's
    win.points_m = scale_points(sfm.points_m, sfm.T_world_cam[0], win, r.T_body_cam)
    ba = vi_bundle_adjust(win, sfm.tracks, cam, r.T_body_cam, imu_t, imu)
    assert ba.stats["error_after"] < ba.stats["error_before"]
    gt = interpolate(r.ground_truth(), t)
    est = Trajectory(t, np.array([T[:3, 3] for T in ba.T_world_body]),
                     np.array([quat_wxyz_from_rot(T[:3, :3]) for T in ba.T_world_body]))
    assert ape_statistics(est, gt, "se3")["rmse"] < 0.03  # metric: the IMU gave the scale
    assert ape_statistics(est, gt, "sim3")["scale"] == pytest.approx(1.0, abs=0.1)
    # EuRoC V1's gyro reads about 0.08 rad/s about its forward (FLU x) axis at rest
    assert ba.gyro_bias_radps[0] == pytest.approx(0.08, abs=0.02)


def test_alignment_needs_frames() -> None:
    with pytest.raises(FgslamError, match="at least 4 frames"):
        vi_align(np.arange(3), [np.eye(4)] * 3, np.eye(4), np.arange(10), np.zeros((10, 6)))
