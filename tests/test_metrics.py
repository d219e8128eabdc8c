"""Trajectory metrics: evo's archived reference numbers, and synthetic trajectories with known errors."""

from __future__ import annotations

import math
import zipfile
from pathlib import Path

import numpy as np
import pytest

from fgslam.errors import FgslamError
from fgslam.eval.metrics import ape_statistics, associate, interpolate, rpe_statistics, trajectory_metrics
from fgslam.geometry import quat_wxyz_from_rot, rot_from_euler
from fgslam.io.tum import read_kitti, read_tum
from fgslam.types import Trajectory


def _line(n: int = 101, length_m: float = 2.0, dt_ns: int = 33_333_333, t0_ns: int = 0) -> Trajectory:
    s = np.linspace(0.0, length_m, n)
    p = np.column_stack([np.zeros(n), s, np.ones(n)])
    return Trajectory(t0_ns + np.arange(n) * dt_ns, p, np.tile([1.0, 0, 0, 0], (n, 1)), name="gt")


def test_kitti00_ape_se3_matches_evo_reference(datasets_dir: Path) -> None:
    d = datasets_dir / "evo_test_data"
    gt = read_kitti(d / "KITTI_00_gt.txt")
    for name, rmse, mean, mx in (("ORB", 1.3034497, 1.1569971, 3.5879491), ("SPTAM", 3.7384879, 3.4909766, 7.7689774)):
        e, g = associate(read_kitti(d / f"KITTI_00_{name}.txt"), gt)
        stats = ape_statistics(e, g, "se3")
        assert stats["rmse"] == pytest.approx(rmse, abs=1e-4)
        assert stats["mean"] == pytest.approx(mean, abs=1e-4)
        assert stats["max"] == pytest.approx(mx, abs=1e-4)
    assert trajectory_metrics(read_kitti(d / "KITTI_00_ORB.txt"), gt)["ate_rmse_se3_m"] == pytest.approx(1.3034497,
                                                                                                          abs=1e-4)


def test_kitti00_rpe_matches_evo_reference(datasets_dir: Path) -> None:
    """RPE, delta 10 m, consecutive pairs. evo's 2018 archive lacks the first pair (0, k) that today's evo
    includes; without it the RMSE is the archived 0.2262613 m and the errors equal the archived array."""
    d = datasets_dir / "evo_test_data"
    from evo.core import metrics
    from evo.core.units import Unit

    from fgslam.eval.metrics import _evo_traj

    e, g = associate(read_kitti(d / "KITTI_00_ORB.txt"), read_kitti(d / "KITTI_00_gt.txt"))
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=10, delta_unit=Unit.meters)
    rpe.process_data((_evo_traj(g), _evo_traj(e)))
    with zipfile.ZipFile(d / "res_files" / "orb_rpe.zip") as z, z.open("error_array.npz") as f:
        archived = np.load(f)
    np.testing.assert_allclose(rpe.error[1:], archived, atol=1e-4)
    assert float(np.sqrt(np.mean(rpe.error[1:] ** 2))) == pytest.approx(0.2262613, abs=1e-4)
    assert rpe_statistics(e, g, 10, "meters")["rmse"] == pytest.approx(float(rpe.get_all_statistics()["rmse"]))


def test_tum_association_by_time(datasets_dir: Path) -> None:
    d = datasets_dir / "evo_test_data"
    gt = read_tum(d / "freiburg1_xyz-groundtruth.txt")
    est = read_tum(d / "freiburg1_xyz-rgbdslam.txt")
    nearest = trajectory_metrics(est, gt, max_diff_s=0.01)
    interp = trajectory_metrics(est, gt)
    assert 0.0 < nearest["ate_rmse_se3_m"] < 0.05
    assert interp["ate_rmse_se3_m"] == pytest.approx(nearest["ate_rmse_se3_m"], rel=0.05)
    assert nearest["ate_rmse_se3_m"] <= nearest["ate_rmse_m"]


def test_anchoring_removes_start_offset_and_yaw() -> None:
    gt = _line()
    # the estimate lives in another frame: rotated by 30 deg and shifted, but moves exactly like gt
    R = rot_from_euler(0.0, 0.0, np.radians(30.0))
    p = (R @ gt.positions_m.T).T + [5.0, -3.0, 0.2]
    est = Trajectory(gt.t_ns, p, np.tile(quat_wxyz_from_rot(R), (len(gt), 1)))
    m = trajectory_metrics(est, gt)
    assert m["ate_rmse_m"] < 1e-9 and m["final_position_error_m"] < 1e-9 and m["max_jump_m"] < 1e-9
    assert m["path_length_m"] == pytest.approx(2.0)


def test_known_scale_drift_and_jump() -> None:
    gt = _line()
    p = gt.positions_m.copy()
    p[:, 1] *= 1.05  # 5 % scale error: 0.1 m at the end of 2 m
    p[60:, 0] += 0.03  # one 3 cm sideways jump between outputs 59 and 60
    est = Trajectory(gt.t_ns, p, gt.quats_wxyz)
    m = trajectory_metrics(est, gt)
    final = float(np.hypot(0.1, 0.03))
    assert m["final_position_error_m"] == pytest.approx(final, abs=1e-9)
    assert m["drift_percent"] == pytest.approx(100 * final / 2.0, abs=1e-7)
    assert m["max_jump_m"] == pytest.approx(np.hypot(0.03, 0.05 * 0.02), abs=1e-9)
    err = np.hypot(0.05 * gt.positions_m[:, 1], np.where(np.arange(len(gt)) >= 60, 0.03, 0.0))
    assert m["ate_rmse_m"] == pytest.approx(float(np.sqrt(np.mean(err**2))), abs=1e-9)
    assert m["ate_rmse_se3_m"] < m["ate_rmse_m"]


def test_interpolation_at_other_stamps() -> None:
    gt = _line(n=201, dt_ns=10_000_000)
    est_t = np.arange(5, 1995, 33) * 1_000_000
    est = interpolate(gt, est_t)
    np.testing.assert_allclose(est.positions_m[:, 1], est_t / 1e9, atol=1e-12)
    m = trajectory_metrics(est, gt)
    assert m["ate_rmse_m"] < 1e-12 and m["poses_compared"] == len(est_t)
    with pytest.raises(FgslamError, match="do not overlap"):
        trajectory_metrics(Trajectory(gt.t_ns + 10**12, gt.positions_m, gt.quats_wxyz), gt)


def test_anchoring_on_the_first_pose_or_on_its_position_and_yaw():
    """The anchored ATE puts the whole first pose on the ground truth's; the position + yaw anchor (the gauge of
    z-up worlds) leaves a tilted first estimate as it is."""
    from fgslam.eval.metrics import anchor_to_first

    t_ns = np.arange(50, dtype=np.int64) * 100_000_000
    p_gt = np.column_stack([np.linspace(0, 2, 50), np.zeros(50), np.full(50, 1.0)])
    q_gt = np.tile(quat_wxyz_from_rot(rot_from_euler(0.0, 0.0, 0.3)), (50, 1))
    gt = Trajectory(t_ns, p_gt, q_gt)
    # the same flight in a world turned by 90 deg and moved, its first pose tilted by a 1 deg AHRS error
    R = rot_from_euler(0.0, 0.0, math.pi / 2)
    p_est = p_gt @ R.T + np.array([5.0, -1.0, 0.0])
    q_est = np.tile(quat_wxyz_from_rot(R @ rot_from_euler(math.radians(1.0), 0.0, 0.3)), (50, 1))
    est = Trajectory(t_ns, p_est, q_est)
    np.testing.assert_allclose(anchor_to_first(est, gt, full_pose=False), p_gt, atol=1e-9)
    tilted = anchor_to_first(est, gt)
    assert np.abs(tilted - p_gt).max() > 0.005  # a 1 deg tilt of the whole 2 m flight
    m = trajectory_metrics(est, gt)
    assert m["ate_rmse_posyaw_m"] < 1e-9 < m["ate_rmse_m"]


def test_position_yaw_error_split_and_tilt_error():
    """The position + yaw ATE splits into a horizontal and a vertical part; the tilt error is the roll/pitch error
    alone, blind to a yaw offset of the whole estimate's world."""
    t_ns = np.arange(40, dtype=np.int64) * 100_000_000
    p_gt = np.column_stack([np.linspace(0, 1, 40), np.zeros(40), np.full(40, 0.8)])
    gt = Trajectory(t_ns, p_gt, np.tile(quat_wxyz_from_rot(rot_from_euler(0.0, 0.0, 0.2)), (40, 1)))
    # the estimate reads 3 cm low after its first pose (a sonar offset), 4 cm to the side, and is rolled by 2 deg,
    # in a world turned by 40 deg
    R = rot_from_euler(0.0, 0.0, math.radians(40.0))
    p_est = p_gt + np.where(np.arange(40)[:, None] > 0, [0.0, 0.04, -0.03], 0.0)
    q_est = np.tile(quat_wxyz_from_rot(R @ rot_from_euler(math.radians(2.0), 0.0, 0.2)), (40, 1))
    est = Trajectory(t_ns, p_est @ R.T, q_est)
    m = trajectory_metrics(est, gt)
    rms = math.sqrt(39 / 40)
    assert m["ate_rmse_posyaw_z_m"] == pytest.approx(0.03 * rms, abs=1e-9)
    assert m["ate_rmse_posyaw_xy_m"] == pytest.approx(0.04 * rms, abs=1e-9)
    assert m["ate_rmse_posyaw_m"] == pytest.approx(0.05 * rms, abs=1e-9)
    assert m["tilt_rmse_deg"] == pytest.approx(2.0, abs=1e-6)
