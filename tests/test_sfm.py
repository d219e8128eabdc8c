"""fgslam's structure from motion and bundle adjustment (fgslam.frontend.sfm) on real EuRoC frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fgslam.errors import FrontendError
from fgslam.eval.metrics import ape_statistics, interpolate
from fgslam.frontend.camera import CameraModel
from fgslam.frontend.sfm import incremental_sfm
from fgslam.geometry import quat_wxyz_from_rot, rot_from_quat_wxyz
from fgslam.io.datasets import EurocReader
from fgslam.types import CameraIntrinsics, Sensor, Trajectory


def test_sfm_on_the_first_moving_euroc_frames_matches_the_ground_truth(datasets_dir: Path) -> None:
    r = EurocReader(datasets_dir / "euroc_v101_moving_90")
    frames = [(m.t_ns, m.data.image) for _, m in zip(range(30), r.stream((Sensor.CAMERA,)), strict=False)]
    res = incremental_sfm([img for _, img in frames], CameraModel.from_intrinsics(r.camera))
    assert res.registered == 30 and len(res.points_m) > 200 and res.rms_px_after < 2.0
    # camera centres against the truth's (body poses moved by T_body_cam), Sim(3)-aligned: the scale is free
    t = np.array([t for t, _ in frames], dtype=np.int64)
    g = interpolate(r.ground_truth(), t)
    cams = [(p + rot_from_quat_wxyz(q) @ r.T_body_cam[:3, 3], rot_from_quat_wxyz(q) @ r.T_body_cam[:3, :3])
            for p, q in zip(g.positions_m, g.quats_wxyz, strict=True)]
    gt = Trajectory(t, np.array([c[0] for c in cams]), np.array([quat_wxyz_from_rot(c[1]) for c in cams]))
    est = Trajectory(t, np.array([T[:3, 3] for T in res.T_world_cam]),
                     np.array([quat_wxyz_from_rot(T[:3, :3]) for T in res.T_world_cam]))
    ate = ape_statistics(est, gt, "sim3")
    assert ate["rmse"] < 0.01  # the 30 frames move about 0.5 m


def test_sfm_refuses_too_few_or_textureless_images() -> None:
    cam = CameraModel.from_intrinsics(CameraIntrinsics(160, 120, 100.0, 100.0, 80.0, 60.0))
    with pytest.raises(FrontendError, match="at least 3"):
        incremental_sfm([np.zeros((120, 160), np.uint8)] * 2, cam)
    with pytest.raises(FrontendError, match="parallax"):
        incremental_sfm([np.full((120, 160), 90, np.uint8)] * 5, cam)

