"""What ``fgslam run`` measures of itself (CPU, memory, per-minute records) and which smoother it uses by default."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fgslam.backend.run import FIXED_LAG_DEFAULT_WINDOW_S, online_config
from fgslam.cli import app
from fgslam.config import Config, load_config, user_section
from fgslam.drivers import open_driver
from fgslam.errors import ScenarioError
from fgslam.io.logformat import LogReader
from fgslam.io.tum import read_tum
from fgslam.online import Pipeline
from fgslam.sim.scenarios import get_scenario, scenario_from_trajectory_file
from fgslam.sim.simulate import simulate
from fgslam.types import Sensor

from .test_simulate import write_tum


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("online-metrics")
    out = root / "sim"
    simulate(scenario_from_trajectory_file(write_tum(root / "t.tum")), out, seed=0)
    return out


def test_run_metrics_carry_cpu_memory_and_per_minute_records(sim_log: Path, tmp_path: Path) -> None:
    m = Pipeline(open_driver("log", sim_log), Config(), tmp_path / "run", replay_speed=2.0, minute_s=0.25).run()
    written = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert written["per_minute"] == m["per_minute"] and written["cpu_process_s"] == m["cpu_process_s"]
    # the process, its threads, the machine
    assert 0 < m["cpu_process_s"] and 0 < m["cpu_utilisation"] <= (os.cpu_count() or 1) + 0.1
    assert 0 < m["cpu_estimator_thread_s"] <= m["cpu_process_s"] + 0.05
    assert 0 < m["cpu_driver_thread_s"] <= m["cpu_process_s"] + 0.05
    assert m["cpu_finish_s"] >= 0
    if Path("/proc/stat").is_file():
        cores = m["cpu_per_core_utilisation"]
        assert len(cores) == os.cpu_count() and all(0.0 <= c <= 1.0 for c in cores)
        assert 10 < m["rss_mb_end"] <= m["rss_mb_peak"]
    # one record per 0.25 s of the run; together they hold every frame, drop and output
    recs = m["per_minute"]
    assert len(recs) >= 3 and [r["minute"] for r in recs] == list(range(1, len(recs) + 1))
    assert np.all(np.diff([r["t_s"] for r in recs]) > 0) and recs[-1]["t_s"] <= m["wall_s"] + 0.1
    for key in ("frames_received", "frames_dropped", "frames_processed", "outputs"):
        assert sum(r[key] for r in recs) == m[key], key
    assert sum(r["latency_samples"] for r in recs) == m["latency_samples"]
    for r in recs:
        assert 0 < r["span_s"] <= 0.25 + 0.2
        if r["latency_samples"]:
            assert 0 < r["latency_ms_p50"] <= r["latency_ms_p95"] <= r["latency_ms_max"] <= m["latency_ms_max"]
        if Path("/proc/self/status").is_file():
            assert r["rss_mb"] > 10


def test_run_uses_fixed_lag_by_default_with_the_map_and_the_final_ba(sim_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["run", "--driver", "log", "--path", str(sim_log), "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["method"] == "fixed-lag" and m["window_s"] == FIXED_LAG_DEFAULT_WINDOW_S
    assert load_config(out / "config.yaml").backend.window_s == FIXED_LAG_DEFAULT_WINDOW_S
    for name in ("map/meta.yaml", "map/landmarks.csv", "keyframes_ba.tum"):
        assert (out / name).is_file(), name
    assert len(read_tum(out / "keyframes_ba.tum")) == len(read_tum(out / "keyframes.tum")) > 0


def test_fixed_lag_final_ba_keeps_the_states_that_left_the_window(sim_log: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "small-window.yaml"
    cfg.write_text("backend:\n  window_s: 0.5\n  window_rebase_every: 3\n  window_catchup_steps: 0\n")
    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["run", "--driver", "log", "--path", str(sim_log), "--out", str(out), "--quiet",
                                   "--config", str(cfg)])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["method"] == "fixed-lag" and m["window_s"] == 0.5 and m["rebases"] > 0
    kf, ba = read_tum(out / "keyframes.tum"), read_tum(out / "keyframes_ba.tum")
    assert len(ba) == len(kf) == m["keyframes"] > m["ba_states"] > 0
    # the states before the window were not adjusted: as the fixed-lag estimate left them
    first = len(kf) - m["ba_states"]
    assert np.allclose(ba.positions_m[:first], kf.positions_m[:first])
    assert (out / "map" / "meta.yaml").is_file()


def test_the_config_or_method_picks_the_smoother(tmp_path: Path) -> None:
    full = tmp_path / "full.yaml"
    full.write_text("backend:\n  window_s: 0\n")
    other = tmp_path / "other.yaml"
    other.write_text("backend:\n  pixel_sigma_px: 1.5\n")

    def window_s(path: Path | None, method: str | None) -> float:
        cfg = load_config(path) if path is not None else Config()
        user = user_section(path, "backend") if path is not None else {}
        return online_config(cfg, method, user).backend.window_s

    assert window_s(None, None) == FIXED_LAG_DEFAULT_WINDOW_S
    assert window_s(full, None) == 0.0  # an explicit 0 keeps the full smoother
    assert window_s(other, None) == FIXED_LAG_DEFAULT_WINDOW_S
    assert window_s(full, "fixed-lag") == FIXED_LAG_DEFAULT_WINDOW_S
    assert window_s(None, "isam2") == 0.0


def test_cli_run_method_isam2_and_config_window_zero(sim_log: Path, tmp_path: Path) -> None:
    full = tmp_path / "full.yaml"
    full.write_text("backend:\n  window_s: 0\n")
    for args, name in ((["--method", "isam2"], "a"), (["--config", str(full)], "b")):
        out = tmp_path / name
        res = CliRunner().invoke(app, ["run", "--driver", "log", "--path", str(sim_log), "--out", str(out),
                                       "--quiet", *args])
        assert res.exit_code == 0, res.output
        m = json.loads((out / "metrics.json").read_text())
        assert m["method"] == "isam2" and m["window_s"] == 0.0 and (out / "map" / "meta.yaml").is_file()
    bad = CliRunner().invoke(app, ["run", "--driver", "log", "--path", str(sim_log), "--out", str(tmp_path / "c"),
                                   "--method", "ekf"])
    assert bad.exit_code != 0 and "fixed-lag" in bad.output


def _closed_tum(path: Path, duration_s: float = 1.0) -> Path:
    t = np.linspace(0.0, duration_s, 21)
    y = 0.2 * np.sin(np.pi * t / duration_s) ** 2  # out and back, at rest at both ends
    path.write_text("".join(f"{tk:.3f} 0.0 {yk:.6f} 1.0 0 0 0 1\n" for tk, yk in zip(t, y, strict=True)))
    return path


def test_repeated_trajectory_flies_the_laps_back_to_back(tmp_path: Path) -> None:
    one = get_scenario("back-and-forth-y-2m")
    sc = one.repeated(3)
    assert sc.name == "back-and-forth-y-2m-x3" and sc.duration_s == 3 * one.duration_s
    t1, t3 = one.trajectory(0), sc.trajectory(0)
    assert t3.duration_s == pytest.approx(3 * t1.duration_s)
    ts = np.linspace(0.0, t3.duration_s, 301)
    lap_t = np.mod(ts, t1.duration_s)
    assert np.allclose(t3.position(ts), t1.position(lap_t), atol=1e-9)
    assert np.allclose(t3.velocity_world(ts), t1.velocity_world(lap_t), atol=1e-9)
    with pytest.raises(ScenarioError, match="cannot be repeated"):
        get_scenario("translate-y-2m").repeated(2).trajectory(0)


def test_cli_simulate_repeat(tmp_path: Path) -> None:
    tum = _closed_tum(tmp_path / "loop.tum")
    res = CliRunner().invoke(app, ["simulate", "--trajectory", str(tum), "--repeat", "2", "--out",
                                   str(tmp_path / "log"), "--quiet"])
    assert res.exit_code == 0, res.output
    reader = LogReader(tmp_path / "log", load_images=False)
    nav = reader.times(Sensor.NAVDATA)
    assert (nav[-1] - nav[0]) / 1e9 == pytest.approx(2.0, abs=0.01)
    assert reader.meta.scenario == "custom-x2"
    bad = CliRunner().invoke(app, ["simulate", "--scenario", "translate-y-2m", "--repeat", "2", "--out",
                                   str(tmp_path / "bad"), "--quiet"])
    assert bad.exit_code == 1 and "cannot be repeated" in bad.output
