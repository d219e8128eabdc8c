from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from fgslam import __version__
from fgslam.cli import app

from .test_simulate import write_tum

runner = CliRunner()


def test_version_and_help():
    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and __version__ in r.output
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0 and "simulate" in r.output and "config" in r.output
    r = runner.invoke(app, ["simulate", "--help"])
    assert r.exit_code == 0 and "Examples" in r.output


def test_simulate_list_names_every_scenario():
    r = runner.invoke(app, ["simulate", "--list"])
    assert r.exit_code == 0
    for name in ("translate-x-2m", "translate-y-2m", "cluttered-y-2m", "back-and-forth-y-2m", "hover-60s",
                 "fixed-81cm", "square-loop-4m", "texture-gap", "moving-target", "neon-flicker"):
        assert name in r.output


def test_simulate_trajectory_then_info(tmp_path: Path):
    tum = write_tum(tmp_path / "t.tum", duration_s=1.0)
    out = tmp_path / "log"
    r = runner.invoke(app, ["simulate", "--trajectory", str(tum), "--out", str(out), "--seed", "2", "-q"])
    assert r.exit_code == 0, r.output
    assert (out / "config.yaml").is_file()
    r = runner.invoke(app, ["info", str(out), "--json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.output)
    assert info["streams"]["navdata"]["rate_hz"] == 200.0
    assert info["streams"]["cam0"]["count"] == 31
    r = runner.invoke(app, ["info", str(out)])
    assert r.exit_code == 0 and "navdata" in r.output


def test_errors_are_one_line_and_exit_1(tmp_path: Path):
    r = runner.invoke(app, ["simulate", "--scenario", "no-such", "--out", str(tmp_path / "x")])
    assert r.exit_code == 1
    assert "no-such" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["info", str(tmp_path / "missing")])
    assert r.exit_code == 1 and len(r.output.strip().splitlines()) == 1
    bad = tmp_path / "bad.yaml"
    bad.write_text("sim:\n  sensors:\n    navdata_rat_hz: 3\n")
    r = runner.invoke(app, ["config", "check", str(bad)])
    assert r.exit_code == 1 and "sim.sensors.navdata_rat_hz" in r.output
    r = runner.invoke(app, ["simulate", "--scenario", "translate-y-2m", "--out", str(tmp_path / "y"),
                            "--config", str(bad)])
    assert r.exit_code == 1 and "navdata_rat_hz" in r.output


def test_config_dump_is_valid_config(tmp_path: Path):
    r = runner.invoke(app, ["config", "dump"])
    assert r.exit_code == 0 and "sim:" in r.output
    p = tmp_path / "c.yaml"
    p.write_text(r.output)
    assert runner.invoke(app, ["config", "check", str(p)]).exit_code == 0
    r = runner.invoke(app, ["config", "dump", "--section", "sim.sensors"])
    assert r.exit_code == 0 and "navdata_rate_hz" in r.output
