from __future__ import annotations

import json
from pathlib import Path

import pytest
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


# -- a consistent command line: choices, --json / --quiet, progress, completion, help -------------------------

def _commands(group, prefix=()):
    """(name path, click command) of every command of the app, sub-groups' included."""
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):
            yield from _commands(cmd, (*prefix, name))
        else:
            yield (*prefix, name), cmd


def test_every_command_has_a_description_an_example_and_no_bool_labels():
    import typer.main

    root = typer.main.get_command(app)
    names = []
    for path, cmd in _commands(root):
        names.append(" ".join(path))
        first = (cmd.help or "").strip().split("\n\n")[0]
        assert first and "\n" not in first and first.endswith("."), f"{path}: not a one-line description"
        assert "Example" in cmd.help, f"{path}: no example in its help"
        r = runner.invoke(app, [*path, "--help"])
        assert r.exit_code == 0, path
        assert "<bool>" not in r.output, f"{path}: a flag shown as taking a value"
    assert {"simulate", "replay", "compare", "run", "record", "export", "config check", "inspect pave"} <= set(names)


def test_help_lists_choices_panels_and_completion(monkeypatch):
    import shellingham

    r = runner.invoke(app, ["--help"])
    assert "--install-completion" in r.output and "--show-completion" in r.output
    # --show-completion detects the shell from the process tree (shellingham): a detached run (no controlling
    # terminal, e.g. nohup or setsid) has none to detect, so the test names it
    monkeypatch.setattr(shellingham, "detect_shell", lambda *a, **k: ("bash", "/bin/bash"))
    r = runner.invoke(app, ["--show-completion"])
    assert r.exit_code == 0 and "_FGSLAM_COMPLETE" in r.output
    wide = {"COLUMNS": "200"}
    for args, shown in ((["replay"], ("isam2-smart", "fixed-lag", "tud")), (["compare"], ("isam2-imu", "rosbag")),
                        (["export"], ("rosbag2", "colmap", "sqlite3|mcap")), (["track"], ("orb|sift",)),
                        (["eval"], ("none|se3|sim3",)), (["convert"], ("ulog", "mavlink")),
                        (["fake-drone"], ("64|68",)), (["inspect-tlog"], ("--lenient", "--strict"))):
        out = runner.invoke(app, [*args, "--help"], env=wide).output
        for text in shown:
            assert text in out, (args, text)
    out = runner.invoke(app, ["run", "--help"], env=wide).output
    for text in ("AR.Drone driver (--driver ardrone)", "MAVLink driver (--driver mavlink)", "Recorded data",
                 "[default: 192.168.1.1]", "[default: udpin:0.0.0.0:14550]", "front|bottom",
                 "odometry|vision_position_estimate", "--rosbag2", "sqlite3|mcap", "save|spawn|serve"):
        assert text in out, text
    assert "AR.Drone driver (--driver ardrone)" in runner.invoke(app, ["record", "--help"], env=wide).output


def test_a_bad_choice_is_one_line_naming_the_allowed_values(tmp_path: Path):
    for args, said in ((["replay", "x", "--out", "y", "-m", "nope"], "unknown method 'nope' (known: vo, isam2"),
                       (["compare", "x", "--out", "y", "-m", "vo", "-m", "bad"], "unknown method 'bad'"),
                       (["export", "x", "-f", "obj", "--out", "y"], "unknown export format 'obj' (known: ply"),
                       (["convert", "x", "--out", "y", "-f", "csv"], "unknown recording format 'csv'"),
                       (["track", "x", "--out", "y", "--features", "surf"], "unknown feature type 'surf'"),
                       (["run", "--driver", "px4"], "unknown driver 'px4' (known: ardrone, mavlink, log"),
                       (["run", "--driver", "log", "--path", "x", "--rerun", "show"], "save, spawn, serve")):
        r = runner.invoke(app, args)
        assert r.exit_code == 1, (args, r.output)
        assert said in r.output and len(r.output.strip().splitlines()) == 1, r.output


def test_the_choices_are_the_library_registries():
    import inspect

    from fgslam.backend.run import METHODS, ONLINE_METHODS
    from fgslam.commands import choices as ch
    from fgslam.commands.driver_options import ARDRONE_DEFAULTS, MAVLINK_DEFAULTS, RECORDING_DRIVERS
    from fgslam.drivers import DRIVERS
    from fgslam.drivers.ardrone.driver import ArdroneConfig
    from fgslam.drivers.mavlink.driver import POSE_MESSAGES, MavlinkDriver
    from fgslam.drivers.mavlink.frames import LOCAL_FRAMES
    from fgslam.io.export import FORMATS
    from fgslam.io.rosbag2_export import STORAGES

    assert [m.value for m in ch.Method] == list(METHODS)
    assert tuple(m.value for m in ch.OnlineMethod) == ONLINE_METHODS
    assert {d.value for d in ch.DriverName} == set(DRIVERS)
    assert {r.value for r in ch.ReaderFormat} == set(DRIVERS) - {"ardrone"} == set(RECORDING_DRIVERS) | {"mavlink"}
    assert tuple(f.value for f in ch.ExportFormat) == FORMATS
    assert tuple(s.value for s in ch.BagStorage) == STORAGES
    assert tuple(p.value for p in ch.PoseMessage) == POSE_MESSAGES
    assert tuple(f.value for f in ch.LocalFrame) == LOCAL_FRAMES
    defaults = ArdroneConfig()
    assert {k: getattr(defaults, k) for k in ARDRONE_DEFAULTS} == ARDRONE_DEFAULTS
    params = inspect.signature(MavlinkDriver.__init__).parameters
    assert {k: params[k].default for k in MAVLINK_DEFAULTS} == {k: getattr(v, "value", v)
                                                                for k, v in MAVLINK_DEFAULTS.items()}


def test_driver_options_reach_only_their_driver(tmp_path: Path):
    r = runner.invoke(app, ["run", "--driver", "mavlink", "--host", "10.0.0.1", "--out", str(tmp_path / "r")])
    assert r.exit_code == 1 and "--host is an option of --driver ardrone, not of --driver mavlink" in r.output
    r = runner.invoke(app, ["record", "--driver", "log", "--out", str(tmp_path / "r")])
    assert r.exit_code == 1 and "give it with --path" in r.output
    r = runner.invoke(app, ["run", "--driver", "ardrone", "--video-channel", "side"])
    assert r.exit_code == 1 and "front, bottom" in r.output


@pytest.fixture(scope="module")
def small_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("cli")
    out = root / "log"
    r = runner.invoke(app, ["simulate", "--trajectory", str(write_tum(root / "t.tum", duration_s=1.0)), "--out",
                            str(out), "-q"])
    assert r.exit_code == 0, r.output
    return out


def test_json_is_one_document_on_stdout_and_quiet_prints_nothing(small_log: Path, tmp_path: Path):
    commands = [
        ["info", str(small_log)],
        ["dataset-info", str(small_log)],
        ["eval", str(small_log), str(small_log)],
        ["config", "check", str(_defaults(tmp_path))],
        ["replay", str(small_log), "-m", "navdata", "--out", str(tmp_path / "nav")],
        ["compare", str(small_log), "-m", "navdata", "--no-plots", "--out", str(tmp_path / "cmp")],
        ["convert", str(write_tum(tmp_path / "gt.tum")), "--out", str(tmp_path / "gt"), "--overwrite"],
        ["simulate", "--trajectory", str(write_tum(tmp_path / "t.tum", duration_s=0.5)), "--out",
         str(tmp_path / "sim"), "--overwrite"],
    ]
    for args in commands:
        r = runner.invoke(app, [*args, "--json"])
        assert r.exit_code == 0, (args, r.output)
        assert isinstance(json.loads(r.stdout), dict), args
        r = runner.invoke(app, [*args, "--quiet"])
        assert r.exit_code == 0 and r.output == "", (args, r.output)
        r = runner.invoke(app, [*args, "--quiet", "--json"])
        assert r.exit_code == 0 and r.stderr == "" and json.loads(r.stdout), args
    assert json.loads(runner.invoke(app, ["replay", str(small_log), "-m", "navdata", "--out",
                                          str(tmp_path / "nav"), "--json"]).stdout)["method"] == "navdata"


def _defaults(tmp_path: Path) -> Path:
    p = tmp_path / "defaults.yaml"
    p.write_text(runner.invoke(app, ["config", "dump"]).output)
    return p


def test_config_check_json_says_what_is_wrong(tmp_path: Path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("backend:\n  bogus_key: 1\n")
    r = runner.invoke(app, ["config", "check", str(bad), "--json"])
    assert r.exit_code == 1
    doc = json.loads(r.stdout)
    assert doc["ok"] is False and "bogus_key" in doc["error"] and "bogus_key" in r.stderr


def test_inspect_tlog_is_lenient_by_default_and_strict_on_request(tmp_path: Path):
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(bytes(range(256)) * 4)
    for args in ([], ["--lenient"]):
        r = runner.invoke(app, ["inspect-tlog", str(junk), *args])
        assert r.exit_code == 0 and "records" in json.loads(r.stdout), r.output
    r = runner.invoke(app, ["inspect-tlog", str(junk), "--strict"])
    assert r.exit_code == 1 and len(r.output.strip().splitlines()) == 1, r.output
    assert runner.invoke(app, ["inspect-tlog", str(junk), "-q"]).output == ""


def test_progress_is_drawn_only_on_a_terminal_and_on_stderr(small_log: Path, tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch):
    import io

    from fgslam import progress

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    monkeypatch.setattr("sys.stderr", io.StringIO())
    assert not progress.progress_enabled()
    monkeypatch.setattr("sys.stderr", Tty())
    assert progress.progress_enabled() and not progress.progress_enabled(quiet=True)
    with progress.progress_bar("x", "y", quiet=True) as bar:
        assert bar is None
    monkeypatch.undo()
    # under the test runner stderr is no terminal: no bar at all
    r = runner.invoke(app, ["replay", str(small_log), "-m", "isam2", "--out", str(tmp_path / "a")])
    assert r.exit_code == 0 and "━" not in r.stderr and "frames" not in r.stderr
    # forced on (a terminal): the bar goes to stderr, stdout keeps only the JSON document
    from rich.console import Console

    monkeypatch.setattr(progress, "progress_enabled", lambda quiet=False: not quiet)
    monkeypatch.setattr(progress, "_console", lambda: Console(stderr=True, force_terminal=True))
    r = runner.invoke(app, ["replay", str(small_log), "-m", "isam2", "--out", str(tmp_path / "b"), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["method"] == "isam2" and "frames" in r.stderr


def test_progress_viewer_counts_frames_or_measurements():
    from fgslam.progress import ProgressViewer
    from fgslam.types import Measurement, Sensor

    calls: list[tuple[int, int]] = []
    seen: list[Sensor] = []

    class Inner:
        def step(self, m, step, estimate):
            seen.append(m.sensor)

    v = ProgressViewer(lambda d, t: calls.append((d, t)), total_frames=2, total_measurements=5, inner=Inner())
    for s in (Sensor.NAVDATA, Sensor.CAMERA, Sensor.NAVDATA, Sensor.CAMERA):
        v.step(Measurement(0, s, None), None, None)  # type: ignore[arg-type]
    assert calls == [(0, 2), (1, 2), (2, 2)] and len(seen) == 4
    calls.clear()
    v = ProgressViewer(lambda d, t: calls.append((d, t)), total_frames=0, total_measurements=2)
    for _ in range(2):
        v.step(Measurement(0, Sensor.NAVDATA, None), None, None)  # type: ignore[arg-type]
    assert calls == [(0, 2), (1, 2), (2, 2)]
