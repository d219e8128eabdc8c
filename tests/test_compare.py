"""``fgslam compare``: CLI smoke test on a short simulated flight (compare.json schema, per-method files, PNGs)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fgslam.cli import app
from fgslam.eval.compare import TABLE_COLUMNS

runner = CliRunner()


@pytest.fixture(scope="module")
def short_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2.5 s flight, 0.5 m along x with a 20 deg yaw turn, flown with ``fgslam simulate --trajectory``."""
    root = tmp_path_factory.mktemp("cmp")
    rows = []
    for k in range(26):
        t = 0.1 * k
        s = 0.5 * (1 - math.cos(math.pi * t / 2.5))
        yaw = math.radians(20.0) * s / 1.0
        rows.append(f"{t:.3f} {0.5 * s:.6f} 0.0 1.0 0.0 0.0 {math.sin(yaw / 2):.9f} {math.cos(yaw / 2):.9f}")
    traj = root / "short.tum"
    traj.write_text("\n".join(rows) + "\n")
    res = runner.invoke(app, ["simulate", "--trajectory", str(traj), "--out", str(root / "log")])
    assert res.exit_code == 0, res.output
    return root / "log"


def test_compare_cli_writes_json_trajectories_and_plots(short_log: Path, tmp_path: Path):
    out = tmp_path / "cmp"
    methods = ["isam2", "replace", "ekf", "vo", "navdata"]
    args = ["compare", str(short_log), "--out", str(out)] + [a for m in methods for a in ("--method", m)]
    res = runner.invoke(app, args + ["--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "compare.json").read_text())
    assert json.loads(res.stdout) == doc
    assert doc["log"] == str(short_log)
    assert list(doc["methods"]) == methods
    for name, m in doc["methods"].items():
        assert m["method"] == name
        for key in TABLE_COLUMNS:
            assert key in m, (name, key)
        assert m["poses_compared"] > 10
        assert (out / name / "trajectory.tum").is_file()
        assert json.loads((out / name / "metrics.json").read_text()) == m
    # the fusions publish at the navdata rate, the shared visual poses once
    assert doc["methods"]["replace"]["poses_compared"] == doc["methods"]["navdata"]["poses_compared"]
    assert doc["methods"]["replace"]["frontend_wall_s"] == doc["methods"]["ekf"]["frontend_wall_s"]
    # the fusions beat dead reckoning
    for name in ("isam2", "replace", "ekf"):
        assert doc["methods"][name]["ate_rmse_m"] < doc["methods"]["navdata"]["ate_rmse_m"]
    pngs = {p.name for p in out.glob("*.png")}
    assert {"top_view.png", "position_error.png", "ate.png"} <= pngs
    assert {f"timeseries_{m}.png" for m in methods} <= pngs
    assert all((out / p).stat().st_size > 10_000 for p in pngs)


def test_compare_table_and_bad_method(short_log: Path, tmp_path: Path):
    res = runner.invoke(app, ["compare", str(short_log), "--out", str(tmp_path / "c"), "-m", "replace", "-m",
                              "navdata", "--no-plots"])
    assert res.exit_code == 0, res.output
    assert "replace" in res.stdout and "ATE (m)" in res.stdout
    assert not list((tmp_path / "c").glob("*.png"))
    res = runner.invoke(app, ["compare", str(short_log), "--out", str(tmp_path / "d"), "-m", "nope"])
    assert res.exit_code == 1
    assert "unknown method 'nope'" in res.output


def test_first_tilt_floor_is_the_anchored_ate_of_a_tilted_first_pose(tmp_path: Path):
    """benchmarks/compare.py: a level flight 2 m along x whose AHRS reads 0.5 deg of pitch too much at the start;
    anchoring the first pose turns the line by that pitch, so the error grows as distance x angle: RMS
    2 m / sqrt(3) x 0.5 deg along a uniform line."""
    import numpy as np

    from benchmarks.compare import first_tilt_floor
    from fgslam.io.logformat import LogMeta, LogWriter
    from fgslam.io.tum import write_tum
    from fgslam.types import Attitude, GroundTruthPose, Measurement, Sensor, Trajectory

    pitch_error = math.radians(0.5)
    t_ns = np.arange(0, 401) * 10_000_000  # 4 s, 100 Hz
    x = 2.0 * t_ns / t_ns[-1]
    with LogWriter(tmp_path / "log", LogMeta(streams=(Sensor.ATTITUDE, Sensor.GROUND_TRUTH))) as w:
        for t, xi in zip(t_ns.tolist(), x.tolist(), strict=True):
            w.write(Measurement(t, Sensor.ATTITUDE, Attitude(0.0, pitch_error, 0.0)))
            w.write(Measurement(t, Sensor.GROUND_TRUTH, GroundTruthPose(xi, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0)))
    est = Trajectory(t_ns, np.column_stack([x, np.zeros_like(x), np.ones_like(x)]),
                     np.tile([1.0, 0.0, 0.0, 0.0], (len(x), 1)))
    write_tum(tmp_path / "est.tum", est)
    floor = first_tilt_floor(tmp_path / "log", tmp_path / "est.tum")
    assert floor is not None
    assert floor["first_tilt_error_deg"] == pytest.approx([0.0, 0.5], abs=1e-6)
    expected = math.sqrt(np.mean((x * math.sin(pitch_error)) ** 2 + (x * (1 - math.cos(pitch_error))) ** 2))
    assert floor["ate_rmse_m"] == pytest.approx(expected, rel=1e-6)
    assert floor["ate_rmse_m"] == pytest.approx(2.0 / math.sqrt(3) * pitch_error, rel=0.01)


def test_compare_benchmark_summary_counts_seeds_meeting_the_goals():
    from benchmarks.compare import summarise

    runs = [{"logs": {"own-40s": {"ratios": {"ate_isam2_over_replace": r, "ate_posyaw_isam2_over_ekf": e,
                                             "first_tilt_floor_over_replace": 0.1}}}}
            for r, e in ((0.15, 0.4), (0.25, 0.6), (0.19, None))]
    s = summarise(runs)["own-40s"]
    assert s["ate_isam2_over_replace"]["per_seed"] == [0.15, 0.25, 0.19]
    assert s["ate_isam2_over_replace"]["median"] == pytest.approx(0.19)
    assert s["ate_isam2_over_replace"]["max"] == 0.25
    assert (s["ate_isam2_over_replace"]["goal"], s["ate_isam2_over_replace"]["seeds_meeting_goal"]) == (0.2, 2)
    assert (s["ate_posyaw_isam2_over_ekf"]["goal"], s["ate_posyaw_isam2_over_ekf"]["seeds_meeting_goal"]) == (0.5, 1)
    assert "goal" not in s["first_tilt_floor_over_replace"]
