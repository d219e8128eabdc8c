"""The position controller and the mission runner (fgslam/control/): saturation, missions, failures, YAML errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgslam.control.controller import ControllerConfig, MissionRunner, PoseSample, PositionController
from fgslam.control.mission import load_mission, mission_from_dict, square_mission
from fgslam.control.simloop import fly_in_sim, truth_estimate
from fgslam.errors import MissionError
from fgslam.sim.dynamics import DynamicsConfig, pcmd_to_flu

ISSUE_MISSION = {
    "takeoff_height_m": 1.0,
    "steps": [{"hold": {"x_m": 0.0, "y_m": 0.0, "z_m": 1.0, "yaw_deg": 0.0, "duration_s": 5}},
              {"goto": {"x_m": 1.0, "y_m": 0.0, "z_m": 1.0, "tolerance_m": 0.1, "timeout_s": 20}}],
    "land": True,
}


def test_controller_saturates_tilt_and_vertical_speed() -> None:
    cfg = ControllerConfig()
    c = PositionController(cfg)
    pose = PoseSample(0.0, 0.0, 0.0, 1.0, 0.3)
    cmd = c.update(pose, (50.0, -40.0, 9.0, 3.0), 0.03)
    roll, pitch, vz, yr = pcmd_to_flu(*cmd, DynamicsConfig())
    assert math.hypot(roll, pitch) == pytest.approx(cfg.max_tilt_rad, rel=1e-6)
    assert vz == pytest.approx(cfg.max_vz_mps)
    assert abs(yr) == pytest.approx(cfg.max_yaw_rate_radps)
    assert c.saturated == {"speed": True, "tilt": True, "vz": True, "yaw_rate": True}
    # anti-windup: saturated loops did not integrate
    for k in range(200):
        c.update(PoseSample(0.03 * (k + 1), 0.0, 0.0, 1.0, 0.3), (50.0, -40.0, 9.0, 3.0), 0.03)
    assert np.all(c._i_xy == 0.0) and c._i_z == 0.0


def test_controller_signs_fly_towards_the_setpoint() -> None:
    c = PositionController()
    # setpoint ahead (+x) with yaw 0: nose down (PCMD pitch < 0); to the left (+y): roll left (PCMD roll < 0)
    cmd = c.update(PoseSample(0.0, 0.0, 0.0, 1.0, 0.0), (0.5, 0.0, 1.0, 0.0), 0.03)
    assert cmd.pitch < 0 and abs(cmd.roll) < 1e-9
    c.reset()
    cmd = c.update(PoseSample(0.0, 0.0, 0.0, 1.0, 0.0), (0.0, 0.5, 1.0, 0.0), 0.03)
    assert cmd.roll < 0 and abs(cmd.pitch) < 1e-9
    c.reset()
    # facing +y (yaw 90 deg), a setpoint at +y is ahead
    cmd = c.update(PoseSample(0.0, 0.0, 0.0, 1.0, math.pi / 2), (0.0, 0.5, 1.0, math.pi / 2), 0.03)
    assert cmd.pitch < 0 and abs(cmd.roll) < 1e-9


def test_the_issue_mission_flies_in_sim_and_lands() -> None:
    m = mission_from_dict(ISSUE_MISSION)
    f = fly_in_sim(m, truth_estimate, seed=0, max_s=60.0)
    assert f.runner.abort_reason is None
    assert f.phases[-1] in ("land", "done") and f.runner.phase == "done"
    truth = np.array(f.truth_m)
    hold = [i for i, (p, s) in enumerate(zip(f.phases, f.steps, strict=True)) if p == "step" and s == 0]
    assert np.sqrt(np.mean(np.sum((truth[hold] - [0, 0, 1]) ** 2, axis=1))) < 0.1
    goto_end = max(i for i, (p, s) in enumerate(zip(f.phases, f.steps, strict=True)) if p == "step" and s == 1)
    assert np.linalg.norm(truth[goto_end] - [1, 0, 1]) < 0.15
    cfg = ControllerConfig()
    assert f.tilt_max_rad <= cfg.max_tilt_rad * 1.02  # the drone's tilt follows the limited command
    assert f.speed_max_mps <= cfg.max_speed_mps * 1.15


def test_an_estimate_that_fails_lands_the_drone() -> None:
    m = mission_from_dict(ISSUE_MISSION)

    def failing(t_s, st, nav):  # noqa: ANN001, ANN202
        return truth_estimate(t_s, st, nav) if t_s < 6.0 else None

    f = fly_in_sim(m, failing, seed=0, max_s=60.0)
    assert f.runner.abort_reason is not None and "stale" in f.runner.abort_reason
    assert f.runner.phase == "done"
    assert f.truth_m[-1][2] <= 0.05
    aborted = next(e["t_s"] for e in f.runner.events if e["event"] == "abort")
    cfg = f.runner.config
    assert 5.9 + cfg.pose_timeout_s < aborted < 6.0 + cfg.pose_timeout_s + 0.1  # at the pose timeout
    assert f.runner.stale_ticks > 0  # it hovered on its own meanwhile


def test_a_diverged_estimate_and_a_goto_timeout_abort() -> None:
    m = mission_from_dict(ISSUE_MISSION)
    f = fly_in_sim(m, lambda t, st, nav: truth_estimate(t, st, nav)._replace(x_m=float(st.p_m[0]) + (
        5.0 if t > 5.0 else 0.0)), max_s=60.0)
    assert "from the setpoint" in (f.runner.abort_reason or "")
    short = mission_from_dict({**ISSUE_MISSION, "steps": [{"goto": {"x_m": 2.5, "y_m": 0.0, "timeout_s": 1}}]})
    f = fly_in_sim(short, max_s=60.0)
    assert "not reached" in (f.runner.abort_reason or "") and f.runner.phase == "done"


def test_runner_takeoff_phases() -> None:
    r = MissionRunner(mission_from_dict(ISSUE_MISSION))
    assert r.update(0.0, None, None).action is None
    d = r.update(0.03, PoseSample(0.03, 0, 0, 0, 0), 0.0)
    assert d.action == "takeoff"
    r.takeoff_confirmed(2.0)
    d = r.update(2.03, PoseSample(2.03, 0, 0, 0.8, 0), 0.0)
    assert d.phase == "climb" and d.setpoint == (0.0, 0.0, 1.0, 0.0) and d.command is not None


@pytest.mark.parametrize(("data", "message"), [
    ({"steps": [{"hold": {"x_m": 0, "y_m": 0, "duration_s": 1}}]}, "missing key 'takeoff_height_m'"),
    ({**ISSUE_MISSION, "speed": 2}, "unknown key 'speed'"),
    ({**ISSUE_MISSION, "steps": [{"hover": {}}]}, "unknown step 'hover'"),
    ({**ISSUE_MISSION, "steps": [{"hold": {"x_m": 0, "y_m": 0}}]}, "steps[0].hold: missing key 'duration_s'"),
    ({**ISSUE_MISSION, "steps": [{"goto": {"x_m": "a", "y_m": 0}}]}, "steps[0].goto.x_m: must be a number"),
    ({**ISSUE_MISSION, "steps": [{"goto": {"x_m": 1, "y_m": 0, "tol": 1}}]}, "unknown key 'tol'"),
    ({**ISSUE_MISSION, "steps": []}, "non-empty list"),
    ({**ISSUE_MISSION, "land": "yes"}, "land: must be true or false"),
    ([1, 2], "a mission is a mapping"),
])
def test_mission_errors_name_the_key(data: object, message: str) -> None:
    with pytest.raises(MissionError, match=message.replace("[", r"\[").replace("]", r"\]")):
        mission_from_dict(data)


def test_mission_yaml_file(tmp_path) -> None:  # noqa: ANN001
    p = tmp_path / "m.yaml"
    p.write_text("takeoff_height_m: 1.0\nsteps:\n  - hold: {x_m: 0.0, y_m: 0.0, z_m: 1.0, yaw_deg: 0.0, "
                 "duration_s: 30}\n  - goto: {x_m: 1.0, y_m: 0.0, z_m: 1.0, tolerance_m: 0.1, timeout_s: 20}\n"
                 "land: true\n")
    m = load_mission(p)
    assert [s.kind for s in m.steps] == ["hold", "goto"] and m.steps[1].timeout_s == 20
    with pytest.raises(MissionError, match="not valid YAML"):
        p.write_text("steps: [\n")
        load_mission(p)
    with pytest.raises(MissionError, match="cannot read"):
        load_mission(tmp_path / "none.yaml")
    assert len(square_mission().steps) == 9


def _sim_commands(f) -> dict[str, np.ndarray]:  # noqa: ANN001
    rows = [(t, ph, st, *(c or (np.nan,) * 4), *(sp or (np.nan,) * 4), *(e if e is not None else (np.nan,) * 3),
             0.0, 0.0, 0.0)
            for t, ph, st, c, sp, e in zip(f.t_s, f.phases, f.steps, f.commands, f.setpoints, f.estimate_m,
                                           strict=True)]
    from fgslam.control.figures import COMMAND_COLUMNS

    return {k: np.asarray([r[i] for r in rows], dtype=object if k == "phase" else float)
            for i, k in enumerate(COMMAND_COLUMNS)}


def test_control_figures_of_a_sim_flight() -> None:
    from fgslam.control.figures import control_figures

    m = mission_from_dict(ISSUE_MISSION)
    f = fly_in_sim(m, truth_estimate, seed=0, max_s=60.0)
    fig = control_figures(_sim_commands(f), f.runner.events, m, np.asarray(f.t_s), np.asarray(f.truth_m))
    assert fig["truth"] and fig["steps_flown"] == 2
    assert 0.0 < fig["hold_rms_m"] < 0.1
    g = fig["goto"][0]
    assert g["leg_m"] == pytest.approx(1.0) and 0.0 <= g["overshoot_m"] < 0.2
    assert g["path_error_rms_m"] < 0.1 and g["time_s"] > 1.0
    assert fig["command_jerk_mps3_rms"] > 0.0
    assert fig["command_period_ms_p50"] == pytest.approx(30.0, abs=0.5)
    # an estimate offset by 0.3 m: the true hold error shows it
    f2 = fly_in_sim(m, lambda t, st, nav: truth_estimate(t, st, nav)._replace(x_m=float(st.p_m[0]) + 0.3),
                    seed=0, max_s=60.0)
    fig2 = control_figures(_sim_commands(f2), f2.runner.events, m, np.asarray(f2.t_s), np.asarray(f2.truth_m))
    assert fig2["hold_rms_m"] == pytest.approx(0.3, abs=0.06)


def test_compare_tabulates_fly_runs(tmp_path) -> None:  # noqa: ANN001
    import json

    from typer.testing import CliRunner

    from fgslam.cli import app

    for name, rms in (("a", 0.05), ("b", 0.2)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "control.json").write_text(json.dumps({"method": name, "hold_rms_m": rms,
                                                                  "completed": True}))
    res = CliRunner().invoke(app, ["compare", str(tmp_path / "a"), "--run", str(tmp_path / "b"), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["runs"][str(tmp_path / "b")]["hold_rms_m"] == 0.2
    res = CliRunner().invoke(app, ["compare", str(tmp_path / "a"), "--run", str(tmp_path / "none")])
    assert res.exit_code == 1 and "not a fgslam fly RUN" in res.output


def test_fly_cli_bad_mission_is_one_line(tmp_path) -> None:  # noqa: ANN001
    from typer.testing import CliRunner

    from fgslam.cli import app

    p = tmp_path / "m.yaml"
    p.write_text("takeoff_height_m: 1.0\nsteps:\n  - hold: {x_m: 0, y_m: 0, duration: 3}\n")
    res = CliRunner().invoke(app, ["fly", "--mission", str(p), "--out", str(tmp_path / "run")])
    assert res.exit_code == 1
    assert "unknown key 'duration'" in res.output and "Traceback" not in res.output
    res = CliRunner().invoke(app, ["fake-drone", "--scenario", "translate-x-2m", "--truth-out", str(p)])
    assert res.exit_code == 1 and "--truth-out needs --dynamics" in res.output


def test_fly_methods_choice_is_the_registry() -> None:
    from fgslam.commands.choices import FlyMethod
    from fgslam.control.fly import FLY_METHODS

    assert tuple(m.value for m in FlyMethod) == FLY_METHODS
