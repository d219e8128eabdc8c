"""The 2016 visual odometry (``vo`` method), the replay runner and the replay / eval commands."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fgslam.config import Config, load_config
from fgslam.errors import ConfigError
from fgslam.frontend.vo2016 import Vo2016Config, project_to_floor, run_vo2016, visual_poses
from fgslam.geometry import T_BODY_CAM_BOTTOM, floor_homography, make_T, rot_from_euler
from fgslam.types import UCL_DRONE_BOTTOM


@pytest.fixture(scope="module")
def short_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 3 s flight: 0.5 s hover, 0.4 m along +y in 2 s, 0.5 s hover, over the textured floor with posters."""
    from fgslam.sim.scenarios import Scenario
    from fgslam.sim.simulate import simulate
    from fgslam.sim.trajectory import Waypoint, min_jerk_trajectory
    from fgslam.sim.world import WorldSpec

    def build(rng: np.random.Generator):
        return min_jerk_trajectory((0.0, 0.0, 1.0), [Waypoint((0.0, 0.4, 1.0), hold_s=0.5, move_s=2.0)],
                                   initial_hold_s=0.5, name="short-y")

    out = tmp_path_factory.mktemp("vo") / "short-y"
    simulate(Scenario("short-y", "test", 3.0, build, WorldSpec(posters_per_m2=1.0)), out, seed=3)
    return out


def test_workspace_transformation_matches_floor_homography() -> None:
    cam = UCL_DRONE_BOTTOM
    T_world_body = make_T(rot_from_euler(0.05, -0.08, 0.7), [0.3, -0.2, 1.2])
    T_world_cam = T_world_body @ T_BODY_CAM_BOTTOM
    rng = np.random.default_rng(0)
    px = rng.uniform([0, 0], [cam.width, cam.height], size=(50, 2))
    pts, valid = project_to_floor(px, cam, T_world_cam)
    assert valid.all() and np.allclose(pts[:, 2], 0.0)
    H = floor_homography(cam.K, T_world_cam)
    back = (H @ np.column_stack([pts[:, :2], np.ones(len(pts))]).T).T
    np.testing.assert_allclose(back[:, :2] / back[:, 2:], px, atol=1e-6)
    # a ray that points up never meets the floor
    up = make_T(rot_from_euler(np.pi, 0.0, 0.0), [0, 0, 1.0]) @ T_BODY_CAM_BOTTOM
    assert not project_to_floor(px[:3], cam, up)[1].any()


def test_config_section_and_validation(tmp_path: Path) -> None:
    assert Config().vo == Vo2016Config()
    assert load_config({"vo": {"features": "sift"}}).vo.features == "sift"
    with pytest.raises(ConfigError, match="vo.features"):
        Vo2016Config(features="surf")
    with pytest.raises(ConfigError, match="vo.refine"):
        load_config({"vo": {"refine": "dlt"}})


def test_vo_short_flight_small_error(short_log: Path) -> None:
    from fgslam.eval.metrics import trajectory_metrics
    from fgslam.io.logformat import LogReader
    from fgslam.io.tum import trajectory_from_poses

    reader = LogReader(short_log)
    run = run_vo2016(reader)
    assert run.stats["frames"] == len(reader.image_files())
    assert run.stats["tracking_lost_frames"] <= 2
    assert run.stats["keyframes"] >= 1
    est = trajectory_from_poses([p.t_ns for p in run.poses], [p.T_world_body for p in run.poses])
    m = trajectory_metrics(est, reader.ground_truth())
    assert m["final_position_error_m"] < 0.02, m
    assert m["ate_rmse_m"] < 0.02, m
    poses = visual_poses(reader)
    t, T, n = poses[1]
    assert isinstance(t, int) and T.shape == (4, 4) and n >= 7


def test_replay_and_eval_cli(short_log: Path, tmp_path: Path) -> None:
    from fgslam.cli import app

    runner = CliRunner()
    run_dir = tmp_path / "run"
    res = runner.invoke(app, ["replay", str(short_log), "--method", "vo", "--out", str(run_dir), "--json"])
    assert res.exit_code == 0, res.output
    metrics = json.loads((run_dir / "metrics.json").read_text())
    for key in ("frames", "keyframes", "wall_s", "ms_per_frame_p50", "ms_per_frame_p95", "visual_rate_hz",
                "ate_rmse_m", "ate_rmse_se3_m", "final_position_error_m", "path_length_m", "drift_percent",
                "max_jump_m"):
        assert key in metrics, key
    assert metrics["visual_rate_hz"] > 25.0
    assert (run_dir / "trajectory.tum").is_file()
    assert load_config(run_dir / "config.yaml") == Config()
    res = runner.invoke(app, ["eval", str(short_log), str(run_dir), "--json", "--align", "se3"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert out["ape_rmse_m"] == pytest.approx(metrics["ate_rmse_se3_m"], rel=1e-6)
    # bad input: one line on stderr, exit code 1
    res = runner.invoke(app, ["replay", str(tmp_path / "nope"), "--out", str(tmp_path / "r2")])
    assert res.exit_code == 1 and "fgslam: error:" in res.output
    res = runner.invoke(app, ["replay", str(short_log), "--method", "magic", "--out", str(tmp_path / "r3")])
    assert res.exit_code == 1 and "unknown method" in res.output
    bad = tmp_path / "bad.tum"
    bad.write_text("0 0 0 0 0 0 0 1\n1 0 0\n")
    res = runner.invoke(app, ["eval", str(bad), str(bad)])
    assert res.exit_code == 1 and "bad.tum:2" in res.output
