"""End-to-end simulator checks: a written log's rates, ground truth, geometry and determinism."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from benchmarks.foundation import homography_error_px, navdata_drift
from fgslam.config import SimConfig, merge
from fgslam.io.logformat import LogReader
from fgslam.sim.scenarios import get_scenario, scenario_from_trajectory_file
from fgslam.sim.simulate import simulate
from fgslam.types import Sensor


def write_tum(path: Path, duration_s: float = 2.0) -> Path:
    t = np.linspace(0.0, duration_s, 41)
    y = 0.3 * (1 - np.cos(np.pi * t / duration_s)) / 2
    lines = ["# t x y z qx qy qz qw"]
    for tk, yk in zip(t, y, strict=True):
        lines.append(f"{tk:.3f} 0.0 {yk:.6f} 1.0 0 0 0 1")
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def ty2(tmp_path_factory: pytest.TempPathFactory) -> LogReader:
    out = tmp_path_factory.mktemp("sim") / "ty2"
    simulate(get_scenario("translate-y-2m"), out, seed=0)
    return LogReader(out)


def test_translate_y_2m_ground_truth_and_rates(ty2: LogReader):
    gt = ty2.ground_truth()
    assert gt is not None
    assert gt.path_length_m() == pytest.approx(2.0, abs=2e-3)
    np.testing.assert_allclose(gt.positions_m[-1, :2] - gt.positions_m[0, :2], [0.0, 2.0], atol=2e-3)
    rates = ty2.meta.rates_hz
    for sensor in (Sensor.CAMERA, Sensor.NAVDATA, Sensor.ALTITUDE, Sensor.ATTITUDE, Sensor.GROUND_TRUTH):
        t = ty2.times(sensor)
        span_s = (t[-1] - t[0]) / 1e9
        assert (len(t) - 1) / span_s == pytest.approx(rates[sensor.value], rel=1e-6), sensor
        assert np.all(np.abs(np.diff(t) - 1e9 / rates[sensor.value]) <= 1)  # exact spacing, to 1 ns rounding
    duration_s = ty2.meta.extra["duration_s"]
    assert len(ty2.image_files()) == int(np.floor(duration_s * rates["cam0"] + 1e-9)) + 1


def test_translate_y_2m_images_are_geometrically_right(ty2: LogReader):
    n = len(ty2.image_files())
    res = homography_error_px(ty2, n // 2, n // 2 + 5)
    assert res["inliers"] > 100
    assert res["mean_px"] < 1.0


def test_navdata_integration_drifts(ty2: LogReader):
    drift = navdata_drift(ty2)
    assert 0.02 < drift["final_xy_error_m"] < 1.0


def test_same_seed_same_log_different_seed_different(tmp_path: Path):
    sc = scenario_from_trajectory_file(write_tum(tmp_path / "t.tum"))
    cfg = merge(SimConfig(), {"workers": 2})

    def digest(out: Path) -> str:
        h = hashlib.sha256()
        for p in sorted(out.rglob("*")):
            if p.is_file() and p.name != "meta.yaml":
                h.update(p.relative_to(out).as_posix().encode())
                h.update(p.read_bytes())
        return h.hexdigest()

    a = simulate(sc, tmp_path / "a", seed=7, config=cfg)
    b = simulate(sc, tmp_path / "b", seed=7, config=cfg)
    simulate(sc, tmp_path / "c", seed=8, config=cfg)
    assert a.frames == b.frames > 50
    assert digest(tmp_path / "a") == digest(tmp_path / "b")
    assert digest(tmp_path / "a") != digest(tmp_path / "c")


def test_imu_and_front_camera_options(tmp_path: Path):
    sc = scenario_from_trajectory_file(write_tum(tmp_path / "t.tum", duration_s=1.0))
    cfg = merge(SimConfig(), {"sensors": {"imu_enabled": True}, "camera": {"model": "front"}})
    simulate(sc, tmp_path / "f", seed=1, config=cfg)
    r = LogReader(tmp_path / "f")
    assert Sensor.IMU in r.streams
    imu = r.values(Sensor.IMU)
    assert np.mean(imu[:, 5]) == pytest.approx(9.81, abs=0.3)
    assert r.meta.camera is not None and r.meta.camera.fx == pytest.approx(569.883158064802)
    np.testing.assert_allclose(r.meta.T_body_cam[:3, 2], [1, 0, 0])  # optical axis forward


def test_moving_target_log_carries_the_target_image_to_the_front_end(simulated_log, monkeypatch):
    """The log names its target picture (meta.yaml target_image); fgslam track and the estimator get it from the
    log, not from the simulator."""
    import fgslam.backend.estimator as estimator_module
    from fgslam.frontend.track_log import run_log
    from fgslam.sim.world import TARGET_WIDTH_PX, World

    log = simulated_log("moving-target", 0)
    reader = LogReader(log)
    assert reader.meta.target_image == "target.png" and (log / "target.png").is_file()
    img = reader.target_image()
    world = World(get_scenario("moving-target").world, 0, (-1.0, 1.0, -1.0, 1.0))
    assert img is not None and img.shape[1] == TARGET_WIDTH_PX and np.array_equal(img, world.target_image)

    assert run_log(log, max_frames=1).frontend.target is not None  # fgslam track

    class Built(Exception):
        pass

    seen = {}

    class Spy(estimator_module.Estimator):
        def __init__(self, *args, target_image=None, **kwargs):
            seen["target"] = target_image
            raise Built  # the replay itself is not under test

    monkeypatch.setattr(estimator_module, "Estimator", Spy)
    with pytest.raises(Built):
        estimator_module.run_estimator(reader)
    assert np.array_equal(seen["target"], img)
