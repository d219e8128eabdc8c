"""Tuning apart from scoring: the generated flights, sets files and their split, the set report's interval."""

from __future__ import annotations

import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from fgslam.bench.report import cluster_interval
from fgslam.bench.suite import load_sets, load_suite, parse_sets, parse_suite
from fgslam.errors import SplitError, SuiteError
from fgslam.sim.flights import FlightSpec, flight_tum, random_flight
from fgslam.sim.trajectory import SimTrajectory

REPO = Path(__file__).resolve().parents[1]
SETS_FILE = REPO / "benchmarks" / "suites" / "compare.yaml"


@pytest.fixture(autouse=True)
def flights_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Generated flights go to a temporary folder, not the user's cache."""
    d = tmp_path / "flights-cache"
    monkeypatch.setenv("FGSLAM_FLIGHTS_DIR", str(d))
    return d


# ---------------------------------------------------------------------- the generator
def test_random_flight_is_deterministic_in_its_seed(tmp_path: Path):
    assert random_flight(3) == random_flight(3)
    assert random_flight(3).tum_text() == random_flight(3).tum_text()
    assert random_flight(3).tum_text() != random_flight(4).tum_text()
    a, b = flight_tum("smooth", 3, 40, tmp_path / "a"), flight_tum("smooth", 3, 40, tmp_path / "b")
    assert a.name == b.name and a.read_bytes() == b.read_bytes()  # named by the hash of its text


@pytest.mark.parametrize("seed", [0, 1, 7, 101, 105])
def test_random_flight_is_smooth_starts_and_ends_at_rest_and_stays_in_its_area(tmp_path: Path, seed: int):
    spec = FlightSpec()
    flight = random_flight(seed)
    traj = SimTrajectory.from_tum(flight_tum("smooth", seed, 40, tmp_path))  # what the simulator flies
    assert traj.duration_s == pytest.approx(40.0)
    t = traj.sample_times_s(100.0)
    speed = np.linalg.norm(traj.velocity_world(t), axis=1)
    accel = np.linalg.norm(traj.acceleration_world(t), axis=1)
    pos = traj.position(t)
    assert speed.max() <= spec.max_speed_mps + 0.02
    assert accel.max() <= spec.max_accel_mps2 * 1.15  # the spline of the samples overshoots the bound a little
    assert np.linalg.norm(traj.angular_velocity_body(t), axis=1).max() <= spec.max_yaw_rate_radps + 0.05
    assert speed[0] < 1e-3 and speed[-1] < 1e-3
    assert np.degrees(np.abs(traj.euler(t)[:, :2])).max() < 5.0  # gentle tilt
    lo = np.array([spec.x_range_m[0], spec.y_range_m[0], spec.z_range_m[0]]) - 1e-3
    hi = np.array([spec.x_range_m[1], spec.y_range_m[1], spec.z_range_m[1]]) + 1e-3
    assert (pos >= lo).all() and (pos <= hi).all()
    # take-off hover at the origin heading +x, a final hover: both >= 1 s of rest
    hover = t <= 1.0
    assert np.allclose(pos[hover, :2], 0.0, atol=1e-6) and np.allclose(traj.euler(t[hover])[:, 2], 0.0, atol=1e-6)
    assert speed[t >= 39.0].max() < 1e-3
    assert 1.0 <= flight.takeoff_hover_s <= 3.0 and len(flight.waypoints) >= 2
    assert np.ptp(pos[:, 0]) > 1.0 or np.ptp(pos[:, 1]) > 1.0  # it goes somewhere


# ---------------------------------------------------------------------- suites and sets
def test_flights_key_materialises_tum_files_like_trajectories(tmp_path: Path):
    data = {"name": "f", "methods": ["navdata"], "seeds": [0, 1],
            "flights": {"generator": "smooth", "seeds": [11, 12], "duration_s": 20, "dir": "gen"}}
    suite = parse_suite(data, "s.yaml", tmp_path)
    assert [(lg.kind, lg.label, lg.seed) for lg in suite.logs] == [
        ("trajectory", "smooth-11-20s", 0), ("trajectory", "smooth-11-20s", 1),
        ("trajectory", "smooth-12-20s", 0), ("trajectory", "smooth-12-20s", 1)]
    assert suite.flights == (("smooth", 11), ("smooth", 12))
    files = sorted((tmp_path / "gen").glob("*.tum"))
    assert len(files) == 2 and all(f.name.startswith("smooth-1") for f in files)
    again = parse_suite(data, "s.yaml", tmp_path)
    assert [lg.cache_key() for lg in again.logs] == [lg.cache_key() for lg in suite.logs]
    with pytest.raises(SuiteError, match="flights.generator"):
        parse_suite({**data, "flights": {"generator": "wild", "seeds": [1]}}, "s.yaml", tmp_path)
    with pytest.raises(SuiteError, match="flights.seeds"):
        parse_suite({**data, "flights": {"generator": "smooth"}}, "s.yaml", tmp_path)


def _sets(tuning: dict, evaluation: dict) -> dict:
    return {"name": "x", "methods": ["navdata"], "sets": {"tuning": tuning, "evaluation": evaluation}}


@pytest.mark.parametrize(("tuning", "evaluation", "message"), [
    ({"flights": {"seeds": [1, 2], "duration_s": 12}, "seeds": [7]},
     {"flights": {"seeds": [2, 3], "duration_s": 12}, "seeds": [0]}, r"share generated-flight seeds \[2\]"),
    ({"flights": {"seeds": [1], "duration_s": 12}, "seeds": [7]},
     {"flights": {"seeds": [1], "duration_s": 20}, "seeds": [0]}, r"share generated-flight seeds \[1\]"),
    ({"scenarios": ["translate-y-2m"], "seeds": [0]},
     {"scenarios": ["translate-y-2m", "hover-60s"], "seeds": [0, 1]},
     "share the flight 'translate-y-2m' with sim seed 0"),
])
def test_split_check_rejects_overlapping_sets(tmp_path: Path, tuning: dict, evaluation: dict, message: str):
    with pytest.raises(SplitError, match=message):
        parse_sets(_sets(tuning, evaluation), "sets.yaml", tmp_path)


def test_split_check_knows_a_generated_flight_given_as_a_tum_file(tmp_path: Path):
    flight_tum("smooth", 5, 12, tmp_path / "copy")
    tum = next((tmp_path / "copy").glob("*.tum"))
    with pytest.raises(SplitError, match="share the flight"):
        parse_sets(_sets({"trajectories": [str(tum)], "seeds": [0]},
                         {"flights": {"seeds": [5], "duration_s": 12}, "seeds": [0]}), "sets.yaml", tmp_path)
    # the same scenario with other sim seeds is allowed
    sets = parse_sets(_sets({"scenarios": ["translate-y-2m"], "seeds": [7]},
                            {"scenarios": ["translate-y-2m"], "seeds": [0]}), "sets.yaml", tmp_path)
    assert {k: s.role for k, s in sets.items()} == {"tuning": "tuning", "evaluation": "evaluation"}


def test_evaluation_sets_refuse_grids_and_tuning_runs(tmp_path: Path):
    with pytest.raises(SplitError, match="evaluation set may not sweep a grid"):
        parse_sets(_sets({"scenarios": ["hover-60s"], "seeds": [7]},
                         {"scenarios": ["hover-60s"], "seeds": [0], "grid": {"backend.window_s": [0.0, 5.0]}}),
                   "sets.yaml", tmp_path)
    (tmp_path / "sets.yaml").write_text(yaml.safe_dump(_sets({"scenarios": ["hover-60s"], "seeds": [7]},
                                                             {"scenarios": ["hover-60s"], "seeds": [0]})))
    evaluation = load_suite(f"{tmp_path / 'sets.yaml'}#evaluation")
    assert (evaluation.set_name, evaluation.role) == ("evaluation", "evaluation")
    with pytest.raises(SplitError, match="is an evaluation set; tuning may not run on it"):
        evaluation.require_tuning_allowed()
    load_suite(tmp_path / "sets.yaml", "tuning").require_tuning_allowed()
    # a standalone grid suite that names the sets file as its split may not touch the evaluation flights
    grid = {"name": "g", "methods": ["navdata"], "scenarios": ["hover-60s"], "grid": {"backend.window_s": [0.0, 5.0]},
            "split": "sets.yaml"}
    with pytest.raises(SplitError, match="share the flight 'hover-60s' with sim seed 0"):
        parse_suite({**grid, "seeds": [0]}, "grid.yaml", tmp_path)
    assert parse_suite({**grid, "seeds": [9]}, "grid.yaml", tmp_path).is_tuning
    with pytest.raises(SuiteError, match="name one, as"):
        load_suite(tmp_path / "sets.yaml")
    with pytest.raises(SuiteError, match="no set 'holdout'"):
        load_suite(tmp_path / "sets.yaml", "holdout")


def test_compare_tune_ekf_refuses_the_evaluation_set_in_one_line():
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "compare.py"), "--tune-ekf", "--suite",
                           str(SETS_FILE), "--set", "evaluation", "--out", "/nonexistent/never-made"],
                          capture_output=True, text=True, timeout=120, cwd=REPO)
    assert proc.returncode == 1
    assert proc.stderr.strip().count("\n") == 0 and "is an evaluation set" in proc.stderr
    from benchmarks.compare import tuning_suite

    assert tuning_suite(SETS_FILE, "tuning", 0).role == "tuning"
    assert tuning_suite(None, None, 0).logs[0].label == "square-loop-4m"  # checked against SETS_FILE: disjoint


def test_the_compare_sets_file_parses_and_is_split():
    sets = load_sets(SETS_FILE)
    stress = [f"stress-{k}" for k in ("ramp", "uneven", "checkerboard", "harsh", "blur")]
    stress_tuning = [f"tuning-{k}" for k in ("flat", "ramp", "uneven", "harsh")]
    assert {k: s.role for k, s in sets.items()} == {"tuning": "tuning", "evaluation": "evaluation",
                                                    **{k: "evaluation" for k in stress},
                                                    **{k: "tuning" for k in stress_tuning}}
    # the stress worlds' tuning flights are the tuning set's (their flat rows: tuning-flat)
    assert all(sets[k].flights == sets["tuning"].flights and sets[k].seeds == (7,) for k in stress_tuning)
    ev, tu = sets["evaluation"], sets["tuning"]
    assert ev.flights == tuple(("smooth", s) for s in range(101, 106)) and ev.seeds == (0, 1, 2)
    assert tu.flights == tuple(("smooth", s) for s in range(1, 6)) and tu.seeds == (7, 8)
    assert {"square-loop-4m", "own-40s"} <= {lg.label for lg in tu.logs}
    assert ev.metric == "ate_rmse_posyaw_m" and not ev.grid and ev.baseline == "replace"
    assert all(lg.sim == {} for lg in ev.logs) and all(lg.sim for k in stress for lg in sets[k].logs)
    # the tuning set's own-40s is compare.py's own flight, byte for byte (one cached simulation for both)
    from benchmarks.compare import own_trajectory_tum

    own = next(lg for lg in tu.logs if lg.label == "own-40s")
    with tempfile.TemporaryDirectory() as d:
        assert own_trajectory_tum(Path(d) / "own.tum").read_bytes() == Path(own.path).read_bytes()

# ---------------------------------------------------------------------- the interval and the set report
def test_cluster_interval_on_known_numbers():
    # two flights, ratios 1 and 3 on every seed: the resampled means are 1, 2, 3 with chances 1/4, 1/2, 1/4
    s = cluster_interval([[1.0, 1.0], [3.0, 3.0]])
    assert (s["n_flights"], s["n"], s["mean"], s["lo"], s["hi"]) == (2, 4, 2.0, 1.0, 3.0)
    one = cluster_interval([[0.4, 0.4, 0.4]])
    assert one["mean"] == pytest.approx(0.4) and one["lo"] == pytest.approx(0.4) and one["hi"] == pytest.approx(0.4)
    data = [[0.2, 0.25, 0.3], [0.5, 0.45], [0.1, 0.15, 0.12]]
    a, b = cluster_interval(data), cluster_interval(data)
    assert a == b  # a fixed rng seed
    assert a["mean"] == pytest.approx(np.mean([x for g in data for x in g]))
    assert a["lo"] < a["mean"] < a["hi"] and 0.1 <= a["lo"] and a["hi"] <= 0.5
    empty = cluster_interval([[], [math.nan]])
    assert empty["n"] == 0 and empty["mean"] is None


def test_set_report_ratios_are_data_driven():
    from benchmarks.compare import evaluate_rows, set_summary_markdown

    rows = []
    for flight, base in (("smooth-101", 1.0), ("smooth-102", 2.0)):
        for seed in (0, 1):
            for method, factor in (("isam2", 0.1), ("replace", 1.0), ("ekf", 0.5), ("ekf-fe", 0.2)):
                v = base * factor * (1 + 0.1 * seed)
                rows.append({"cell_id": f"{method}-{flight}-{seed}", "log": flight, "seed": seed, "method": method,
                             "ate_rmse_posyaw_m": v, "ate_rmse_m": v, "error": None})
    rows.append({"cell_id": "broken", "log": "smooth-103", "seed": 0, "method": "isam2", "error": "Timeout: x"})
    rep = evaluate_rows(rows, ["isam2", "replace", "ekf", "ekf-fe"])
    lead = rep["ratios"]["ate_rmse_posyaw_m"]
    assert list(lead) == ["isam2/replace", "isam2/ekf", "isam2/ekf-fe"]
    assert rep["skipped_ratios"] == ["isam2/replace-fe"]
    assert lead["isam2/replace"]["mean"] == pytest.approx(0.1) and lead["isam2/replace"]["n"] == 4
    assert lead["isam2/ekf"]["lo"] == pytest.approx(0.2) and lead["isam2/ekf"]["hi"] == pytest.approx(0.2)
    assert lead["isam2/ekf-fe"]["per_flight"]["smooth-102"]["per_seed"] == {"0": pytest.approx(0.5),
                                                                            "1": pytest.approx(0.5)}
    assert rep["failed_cells"] == [{"cell_id": "broken", "error": "Timeout: x"}]
    rep = {"source": {"suite": "compare", "suite_file": "f#evaluation", "set": "evaluation", "role": "evaluation",
                      "flights": 2, "seeds": [0, 1], "methods": ["isam2"], "cells": 17}, **rep}
    text = set_summary_markdown(rep)
    assert "## `ate_rmse_posyaw_m` ratios" in text and "| isam2/replace | 2 | 4 | 0.100 |" in text
    assert text.index("ate_rmse_posyaw_m") < text.index("## `ate_rmse_m` ratios")
