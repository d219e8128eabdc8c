"""Map save / reload: the map format (v2 with descriptors, v1 still read), and relocalising a second flight in the
map of a first one (``fgslam replay --map``, ``fgslam run --map``), on short simulated flights over one floor."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from fgslam.backend.estimator import Estimator
from fgslam.backend.run import replay
from fgslam.cli import app
from fgslam.errors import FgslamError, FrontendError, LogFormatError
from fgslam.eval.metrics import ape_statistics, associate
from fgslam.frontend.camera import CameraModel
from fgslam.frontend.config import FrontendConfig
from fgslam.frontend.frontend import Frontend
from fgslam.geometry import T_BODY_CAM_BOTTOM
from fgslam.io.logformat import LogReader
from fgslam.io.mapformat import MapData, read_map, write_map
from fgslam.io.tum import read_trajectory
from fgslam.sim.scenarios import Scenario, get_scenario
from fgslam.sim.simulate import simulate
from fgslam.sim.trajectory import Waypoint, min_jerk_trajectory
from fgslam.types import UCL_DRONE_BOTTOM, Trajectory

runner = CliRunner()


# -- the format ----------------------------------------------------------------------------------------------
def _map(n: int = 6, features: str | None = "orb", seed: int = 0) -> MapData:
    rng = np.random.default_rng(seed)
    poses = np.array([[0.1 * k, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0] for k in range(3)])
    desc = None
    if features == "orb":
        desc = rng.integers(0, 256, size=(n, 32), dtype=np.uint8)
    elif features == "sift":
        desc = rng.uniform(0, 200, size=(n, 128)).astype(np.float32)
    obs = np.array([[j, k, 10.0 + j, 20.5 + k] for j in range(n) for k in range(2)], dtype=float)
    return MapData(np.arange(3), np.array([0, 33_333_333, 1_000_000_007], dtype=np.int64), poses,
                   np.arange(n, dtype=np.int64) * 3 + 1, rng.normal(size=(n, 3)), np.full(n, 2, np.int64), obs,
                   {"fx": 529.1, "fy": 529.1, "cx": 350.6, "cy": 182.2, "width": 640, "height": 360},
                   T_BODY_CAM_BOTTOM, "test", desc, features or "")


@pytest.mark.parametrize("features", ["orb", "sift"])
def test_map_v2_round_trip_with_descriptors(tmp_path: Path, features: str) -> None:
    m = _map(features=features)
    back = read_map(write_map(tmp_path / "map", m))
    assert back.version == 2 and back.features == features
    np.testing.assert_array_equal(back.keyframe_t_ns, m.keyframe_t_ns)  # exact nanoseconds
    np.testing.assert_array_equal(back.landmark_ids, m.landmark_ids)
    np.testing.assert_array_equal(back.landmark_xyz_m, m.landmark_xyz_m)  # repr(float) round-trips exactly
    np.testing.assert_array_equal(back.observations, m.observations)
    assert back.descriptors is not None and back.descriptors.dtype == m.descriptors.dtype
    np.testing.assert_array_equal(back.descriptors, m.descriptors)
    meta = yaml.safe_load((tmp_path / "map" / "meta.yaml").read_text())
    assert meta["descriptor"]["type"] == features
    assert (tmp_path / "map" / "descriptors.csv").read_text().splitlines()[0] == "id,descriptor_hex"


def test_map_v1_still_reads_and_has_no_descriptors(tmp_path: Path) -> None:
    p = write_map(tmp_path / "map", _map(features=None))
    meta = yaml.safe_load((p / "meta.yaml").read_text())
    meta["version"] = 1
    (p / "meta.yaml").write_text(yaml.safe_dump(meta))
    back = read_map(p)
    assert back.version == 1 and back.descriptors is None and len(back.landmark_ids) == 6
    cam = CameraModel.from_intrinsics(UCL_DRONE_BOTTOM)
    with pytest.raises(FgslamError, match="no landmark descriptors"):
        Estimator(cam, T_BODY_CAM_BOTTOM, prior_map=back)


def _expect(p: Path, match: str, line: int | None = None) -> None:
    with pytest.raises(LogFormatError, match=match) as info:
        read_map(p)
    assert info.value.line == line, str(info.value)


def test_bad_map_files_name_file_and_line(tmp_path: Path) -> None:
    p = write_map(tmp_path / "map", _map())
    good = {f.name: f.read_text() for f in p.iterdir()}

    def restore() -> None:
        for name, text in good.items():
            (p / name).write_text(text)

    lines = good["descriptors.csv"].splitlines()
    (p / "descriptors.csv").write_text("\n".join([lines[0], lines[1], lines[2][:-2]] + lines[3:]) + "\n")
    _expect(p, r"descriptors.csv:3: descriptor_hex must have 64 hexadecimal digits", 3)
    (p / "descriptors.csv").write_text("\n".join([lines[0], lines[1][:-2] + "zz"] + lines[2:]) + "\n")
    _expect(p, r"descriptors.csv:2: descriptor_hex is not hexadecimal", 2)
    (p / "descriptors.csv").write_text("\n".join(lines[:-1]) + "\n")
    _expect(p, r"descriptors.csv: no descriptor for 1 landmark")
    (p / "descriptors.csv").unlink()
    _expect(p, r"descriptors.csv: missing file")
    restore()
    lm = good["landmarks.csv"].splitlines()
    (p / "landmarks.csv").write_text("\n".join(lm[:3] + ["7,0.1,abc,0.3,2"] + lm[3:]) + "\n")
    _expect(p, r"landmarks.csv:4: y_m must be a number, got 'abc'", 4)
    (p / "landmarks.csv").write_text("\n".join(lm[:2] + [lm[1]] + lm[2:]) + "\n")
    _expect(p, r"landmarks.csv:3: duplicate landmark id 1", 3)
    (p / "landmarks.csv").write_text("\n".join(lm[:2] + ["9,0.1,0.2"] + lm[2:]) + "\n")
    _expect(p, r"landmarks.csv:3: expected 5 columns", 3)
    restore()
    (p / "observations.csv").write_text("landmark_id,keyframe,u_px,v_px\n")
    _expect(p, r"observations.csv:1: header must be", 1)
    restore()
    (p / "meta.yaml").write_text(good["meta.yaml"].replace("version: 2", "version: 7"))
    _expect(p, r"version 7 is not supported")
    (p / "meta.yaml").write_text(good["meta.yaml"].replace("type: orb", "type: surf"))
    _expect(p, r"descriptor.type must be one of")
    restore()
    read_map(p)  # and the untouched map reads
    with pytest.raises(LogFormatError, match="no such map folder"):
        read_map(tmp_path / "nothing")


def test_seed_map_checks_its_input() -> None:
    cam = CameraModel.from_intrinsics(UCL_DRONE_BOTTOM)
    fe = Frontend(cam, T_BODY_CAM_BOTTOM, FrontendConfig())
    with pytest.raises(FrontendError, match="32-long orb descriptors"):
        fe.seed_map(np.arange(3), np.zeros((3, 3)), np.zeros((3, 128), np.float32))
    fe.seed_map(np.array([4, 9]), np.zeros((2, 3)), np.zeros((2, 32), np.uint8))
    assert set(fe.landmarks) == {4, 9}
    np.testing.assert_array_equal(fe.landmark_descriptors(np.array([9])), np.zeros((1, 32), np.uint8))
    with pytest.raises(FrontendError, match="already started"):
        fe.seed_map(np.arange(3), np.zeros((3, 3)), np.zeros((3, 32), np.uint8))
    # the map's features must be the front-end's
    m = _map(n=30, features="sift")
    with pytest.raises(FgslamError, match="holds sift descriptors but the front-end uses orb"):
        Estimator(cam, T_BODY_CAM_BOTTOM, prior_map=m)


# -- relocalisation ------------------------------------------------------------------------------------------
def _flight(out: Path, name: str, start: tuple[float, float, float], yaw_deg: float,
            to: tuple[float, float, float], move_s: float, hold_s: float) -> Path:
    """A short flight over translate-y-2m's floor (seed 0: the same floor every time)."""
    def build(rng: np.random.Generator):
        return min_jerk_trajectory(start, [Waypoint(to, yaw_rad=0.0, hold_s=0.3, move_s=move_s)],
                                   start_yaw_rad=np.radians(yaw_deg), initial_hold_s=hold_s, name=name)

    sc = Scenario(name, name, hold_s + move_s + 0.3, build, get_scenario("translate-y-2m").world)
    simulate(sc, out, seed=0)
    return out


@pytest.fixture(scope="module")
def flights(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("reload")
    first = _flight(d / "first", "map-flight", (0.0, 0.0, 1.0), 0.0, (0.0, 0.6, 1.0), move_s=1.5, hold_s=0.3)
    # 0.36 m from the first flight's start, yawed 30 degrees
    second = _flight(d / "second", "offset-flight", (0.2, 0.3, 1.0), 30.0, (0.0, 0.6, 1.0), move_s=1.0,
                     hold_s=0.3)
    run = replay(first, "isam2", d / "first-run")
    assert run.metrics["map_landmarks"] > 100
    return {"dir": d, "first": first, "second": second, "map": d / "first-run" / "map"}


def _unaligned_ate_m(est: Trajectory, log: Path) -> float:
    gt = LogReader(log, load_images=False).ground_truth()
    assert gt is not None
    e, g = associate(est, gt)
    return ape_statistics(e, g, "none")["rmse"]


def test_replay_map_has_descriptors_of_every_landmark(flights: dict[str, Path]) -> None:
    m = read_map(flights["map"])
    assert m.version == 2 and m.features == "orb"
    assert m.descriptors is not None and m.descriptors.shape == (len(m.landmark_ids), 32)
    assert len(np.unique(m.descriptors, axis=0)) > 0.9 * len(m.landmark_ids)  # real, distinct descriptors
    assert np.median(np.abs(m.landmark_xyz_m[:, 2])) < 0.01  # on the floor


def test_second_flight_relocalises_in_the_map_frame(flights: dict[str, Path]) -> None:
    out = flights["dir"] / "second-in-map"
    res = runner.invoke(app, ["replay", str(flights["second"]), "--method", "isam2", "--map", str(flights["map"]),
                              "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["relocalised"] is True
    assert metrics["relocalised_at_s"] is not None and metrics["relocalised_at_s"] <= 1.0
    assert metrics["relocalise_inliers"] >= 25 and metrics["map_landmarks_anchored"] > 20
    with_map = _unaligned_ate_m(read_trajectory(out / "trajectory.tum"), flights["second"])
    assert with_map < 0.03, with_map
    assert metrics["ate_rmse_unaligned_m"] == pytest.approx(with_map, rel=1e-3)
    # the new run's map holds the old landmarks (same ids) plus new ones, with descriptors: reloadable again
    m2 = read_map(out / "map")
    old = set(read_map(flights["map"]).landmark_ids.tolist())
    assert len(old & set(m2.landmark_ids.tolist())) > 20 and m2.descriptors is not None


def test_no_relocalisation_in_a_foreign_map_falls_back(flights: dict[str, Path]) -> None:
    m = read_map(flights["map"])
    rng = np.random.default_rng(1)
    m.descriptors = rng.integers(0, 256, size=m.descriptors.shape, dtype=np.uint8)  # nothing will match
    r = LogReader(flights["second"])
    est = Estimator(CameraModel.from_intrinsics(r.meta.camera), r.meta.T_body_cam, prior_map=m,
                    relocalise_timeout_s=0.3)
    for x in r.stream():
        est.process(x)
    est.finish()
    s = est.stats()
    assert s["relocalised"] is False and s["relocalised_at_s"] is None and s["relocalise_attempts"] >= 5
    assert len(est.trajectory()) > 100  # it went on, without the map:
    # its first pose is the origin, off by the 0.36 m between the two starts
    assert _unaligned_ate_m(est.trajectory(), flights["second"]) > 0.3


def test_replay_map_errors(flights: dict[str, Path], tmp_path: Path) -> None:
    res = runner.invoke(app, ["replay", str(flights["second"]), "--method", "vo", "--map", str(flights["map"]),
                              "--out", str(tmp_path / "x")])
    assert res.exit_code == 1 and "--map works with the isam2 and fixed-lag methods" in res.output
    res = runner.invoke(app, ["replay", str(flights["second"]), "--method", "isam2", "--map", str(tmp_path / "no"),
                              "--out", str(tmp_path / "x")])
    assert res.exit_code == 1 and "no such map folder" in res.output


def test_online_run_relocalises_in_the_map(flights: dict[str, Path]) -> None:
    out = flights["dir"] / "second-online"
    res = runner.invoke(app, ["run", "--driver", "log", "--path", str(flights["second"]), "--map",
                              str(flights["map"]), "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["relocalised"] is True and metrics["relocalised_at_s"] <= 1.0
    assert _unaligned_ate_m(read_trajectory(out / "trajectory.tum"), flights["second"]) < 0.05
    assert read_map(out / "map").descriptors is not None
