"""Two drones at once, one ``fgslam run`` process each (issue #26, item 3): the merger places the second drone; a
drone whose process fails or dies is a typed error and the others run on.

One fleet run (module fixture) of four drones on short simulated logs (driver ``log``, unpaced: every frame fused):
two flights over the same floor (the second starts 0.2 m off, turned 20 deg), a third whose process is killed after
its first pose, a fourth whose log is broken (its pipeline raises in the child).
"""

from __future__ import annotations

import math
import os
import shutil
import signal
from pathlib import Path
from typing import Any

import numpy as np
import pytest


def _flight(tmp: Path, name: str, start: tuple[float, float, float], seed: int) -> Path:
    from fgslam.sim.scenarios import scenario_from_trajectory_file
    from fgslam.sim.simulate import simulate

    t = np.linspace(0.0, 2.0, 21)
    tum = tmp / f"{name}.tum"
    tum.write_text("".join(f"{tk:.3f} {0.25 * tk:.4f} 0.0 1.0 0 0 0 1\n" for tk in t))
    simulate(scenario_from_trajectory_file(tum), tmp / name, seed=seed, start=start, world_seed=3)
    return tmp / name


@pytest.fixture(scope="module")
def fleet_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from fgslam.maps.fleet import FleetConfig
    from fgslam.maps.fleet_proc import DroneSpec, FleetProcesses, RunSettings, SharedPose

    tmp = tmp_path_factory.mktemp("fleet")
    a = _flight(tmp, "a", (0.0, 0.0, 0.0), 1)
    b = _flight(tmp, "b", (0.2, 0.1, math.radians(20.0)), 2)
    broken = tmp / "broken"
    shutil.copytree(a, broken)
    (broken / "meta.yaml").write_text("format: [not a log\n")
    specs = [DroneSpec("a", "log", {"path": str(a)}), DroneSpec("b", "log", {"path": str(b)}),
             DroneSpec("killed", "log", {"path": str(a)}), DroneSpec("broken", "log", {"path": str(broken)})]
    fleet: FleetProcesses

    def on_pose(sp: SharedPose) -> None:
        if sp.pose.drone == "killed" and fleet.procs["killed"].is_alive():
            os.kill(fleet.procs["killed"].pid, signal.SIGKILL)

    fleet = FleetProcesses(specs, tmp / "out", RunSettings(snapshot_every_s=0.3, min_keyframes=4),
                           FleetConfig(merge_every_s=0.3), on_pose=on_pose)
    return {"result": fleet.run(), "out": tmp / "out"}


def test_the_second_drone_is_placed_in_the_first_drones_frame(fleet_run: dict[str, Any]) -> None:
    res = fleet_run["result"]
    assert set(res.metrics) == {"a", "b"}  # both ran to the end of their logs
    assert res.metrics["a"]["frames_dropped"] == 0 and res.metrics["a"]["frames_processed"] > 50
    assert "b" in res.frame.T, [ev.verification.reason for ev in res.frame.events]
    shared_b = [sp.pose for sp in res.poses if sp.pose.drone == "b" and sp.pose.T_shared_body is not None]
    assert shared_b
    # the flights share one world: b's start is 0.2 m, 0.1 m and 20 deg from a's (the frames start at each
    # drone's first pose, at the same height)
    T = res.frame.T["b"]
    assert np.allclose(T[:2, 3], [0.2, 0.1], atol=0.05)
    assert abs(math.degrees(math.atan2(T[1, 0], T[0, 0])) - 20.0) < 3.0
    assert (fleet_run["out"] / "a" / "trajectory.tum").is_file()  # each drone's own RUN folder


def test_a_drone_that_dies_or_fails_is_a_typed_error_and_the_others_run_on(fleet_run: dict[str, Any]) -> None:
    from fgslam.errors import FgslamError
    from fgslam.maps.fleet_proc import DroneProcessError

    res = fleet_run["result"]
    errors = {e.drone: e for e in res.errors}
    assert set(errors) == {"killed", "broken"}
    assert all(isinstance(e, DroneProcessError) and isinstance(e, FgslamError) for e in errors.values())
    assert errors["killed"].exitcode == -signal.SIGKILL and errors["killed"].kind is None
    assert errors["broken"].kind is not None and "broken" in str(errors["broken"])
    assert res.metrics["a"]["end_reason"] == "stream ended"  # ran on after the deaths


def test_run_drone_options_are_checked(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from fgslam.cli import app

    runner = CliRunner()
    one = runner.invoke(app, ["run", "--drone", "ardrone:127.0.0.1:47554", "--out", str(tmp_path / "o")])
    assert one.exit_code == 1 and "two or more" in one.output
    both = runner.invoke(app, ["run", "--driver", "log", "--drone", "ardrone:127.0.0.1:47554", "--drone",
                               "ardrone:127.0.0.1:47564", "--out", str(tmp_path / "o")])
    assert both.exit_code == 1 and "no --driver" in both.output
    bad = runner.invoke(app, ["run", "--drone", "ardrone:127.0.0.1", "--drone", "ardrone:127.0.0.1:47564",
                              "--out", str(tmp_path / "o")])
    assert bad.exit_code == 1 and "ardrone:HOST:PORT_BASE" in bad.output
    neither = runner.invoke(app, ["run", "--out", str(tmp_path / "o")])
    assert neither.exit_code == 1 and "--drone" in neither.output
    assert not (tmp_path / "o").exists()
