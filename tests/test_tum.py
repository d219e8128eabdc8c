"""TUM / KITTI / EuRoC trajectory files: round trips, exact stamps, malformed rows."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from fgslam.errors import TrajectoryError
from fgslam.geometry import quat_wxyz_from_rot, rot_from_euler
from fgslam.io.tum import (
    guess_format,
    ns_to_seconds_text,
    read_euroc,
    read_kitti,
    read_trajectory,
    read_tum,
    seconds_text_to_ns,
    write_kitti,
    write_tum,
)
from fgslam.types import Trajectory


def _random_traj(n: int = 50, seed: int = 0, t0_ns: int = 1_403_715_524_907_143_168) -> Trajectory:
    rng = np.random.default_rng(seed)
    t = t0_ns + np.cumsum(rng.integers(1_000_000, 50_000_000, size=n))
    R = rot_from_euler(*rng.uniform(-np.pi, np.pi, size=(3, n)))
    return Trajectory(t, rng.normal(size=(n, 3)), quat_wxyz_from_rot(R), name="rand")


def _same_rotation(q1: np.ndarray, q2: np.ndarray, atol: float) -> bool:
    return bool(np.all(np.abs(np.abs(np.sum(q1 * q2, axis=1)) - 1.0) < atol))


def test_stamp_text_exact() -> None:
    assert seconds_text_to_ns("1311868164.363181") == 1_311_868_164_363_181_000
    assert seconds_text_to_ns("1.403715529112143517e+09") == 1_403_715_529_112_143_517
    for t in (0, 1, 999_999_999, 1_403_715_524_907_143_168, -5):
        assert seconds_text_to_ns(ns_to_seconds_text(t)) == t


def test_tum_round_trip(tmp_path: Path) -> None:
    traj = _random_traj()
    write_tum(tmp_path / "a.tum", traj)
    back = read_tum(tmp_path / "a.tum")
    np.testing.assert_array_equal(back.t_ns, traj.t_ns)
    np.testing.assert_allclose(back.positions_m, traj.positions_m, atol=1e-9)
    assert _same_rotation(back.quats_wxyz, traj.quats_wxyz, 1e-8)
    buf = io.StringIO()
    write_tum(buf, traj)
    buf.seek(0)
    assert len(read_tum(buf)) == len(traj)
    assert guess_format(tmp_path / "a.tum") == "tum"


def test_kitti_round_trip_with_times(tmp_path: Path) -> None:
    traj = _random_traj(seed=1)
    write_kitti(tmp_path / "poses.txt", traj, times=tmp_path / "times.txt")
    back = read_kitti(tmp_path / "poses.txt", times=tmp_path / "times.txt")
    np.testing.assert_array_equal(back.t_ns, traj.t_ns)
    np.testing.assert_allclose(back.positions_m, traj.positions_m, atol=1e-8)
    assert _same_rotation(back.quats_wxyz, traj.quats_wxyz, 1e-8)
    no_times = read_kitti(tmp_path / "poses.txt")
    np.testing.assert_array_equal(no_times.t_ns, np.arange(len(traj)) * 1_000_000_000)
    assert guess_format(tmp_path / "poses.txt") == "kitti"


@pytest.mark.parametrize(
    ("row", "reason"),
    [
        ("1.0 0 0 0 0 0 0", "expected 8 columns"),
        ("1.0 0 0 x 0 0 0 1", "non-numeric"),
        ("1.0 0 0 nan 0 0 0 1", "non-finite"),
        ("1.0 0 0 0 0 0 0 0.5", "not unit"),
        ("0.1 0 0 0 0 0 0 1", "out-of-order"),
        ("0.5 0 0 0 0 0 0 1", "duplicate"),
    ],
)
def test_tum_malformed_rows(tmp_path: Path, row: str, reason: str) -> None:
    p = tmp_path / "bad.tum"
    p.write_text("# header\n0.5 0 0 0 0 0 0 1\n" + row + "\n2.0 1 1 1 0 0 0 1\n")
    with pytest.raises(TrajectoryError, match=reason) as info:
        read_tum(p)
    assert info.value.line == 3 and info.value.path == p
    problems: list[TrajectoryError] = []
    lenient = read_tum(p, strict=False, problems=problems)
    assert len(lenient) == 2 and len(problems) == 1


def test_kitti_and_euroc_malformed(tmp_path: Path) -> None:
    p = tmp_path / "k.txt"
    p.write_text("2 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(TrajectoryError, match="not a rotation") as info:
        read_kitti(p)
    assert info.value.line == 1
    p.write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(TrajectoryError, match="12 columns"):
        read_kitti(p)
    e = tmp_path / "gt.csv"
    e.write_text("#timestamp, px, py, pz, qw, qx, qy, qz\n100,0,0,0,1,0,0,0\n90,0,0,0,1,0,0,0\n")
    with pytest.raises(TrajectoryError, match="out-of-order"):
        read_euroc(e)
    with pytest.raises(TrajectoryError, match="missing file"):
        read_tum(tmp_path / "nope.tum")
    (tmp_path / "empty.tum").write_text("# nothing\n")
    with pytest.raises(TrajectoryError, match="no poses"):
        read_tum(tmp_path / "empty.tum")


def test_reads_evo_test_data(datasets_dir: Path) -> None:
    d = datasets_dir / "evo_test_data"
    assert len(read_trajectory(d / "KITTI_00_gt.txt")) == 4541
    assert len(read_trajectory(d / "freiburg1_xyz-groundtruth.txt")) == 3000
    euroc = read_trajectory(d / "V102_groundtruth.csv")
    assert len(euroc) == 16702 and euroc.t_ns[0] == 1403715524907143168
    problems: list[TrajectoryError] = []
    v102 = read_tum(d / "V102.txt", strict=False, problems=problems)
    assert len(v102) == 803 and len(problems) == 4


def test_log_folder_ground_truth(small_log: Path) -> None:
    from fgslam.io.logformat import read_trajectory_or_log

    gt = read_trajectory_or_log(small_log)
    assert len(gt) > 0
    assert len(read_trajectory_or_log(small_log / "groundtruth.csv", "euroc")) == len(gt)
    # a folder is a log, which the trajectory-file module does not read (it would import logformat back)
    with pytest.raises(TrajectoryError, match="read_trajectory_or_log"):
        read_trajectory(small_log)
