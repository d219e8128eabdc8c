"""Simulator effects that break the estimator's model (issue 21): motion blur, rolling shutter, auto-exposure,
noise profiles with bias jumps, stamp jitter; their config keys and ``fgslam simulate`` options."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from fgslam.cli import app
from fgslam.config import SimConfig, merge
from fgslam.errors import ConfigError
from fgslam.geometry import T_BODY_CAM_BOTTOM, make_T
from fgslam.io.logformat import LogMeta, LogReader, LogWriter
from fgslam.sim.render import RenderConfig, Renderer
from fgslam.sim.scenarios import SCENARIOS, get_scenario, scenario_from_trajectory_file
from fgslam.sim.sensors import (
    HARSH_DOUBLED,
    SensorModelConfig,
    jitter_stamps,
    noise_profile,
    simulate_sensors,
)
from fgslam.sim.simulate import resolve_sim_config, simulate
from fgslam.sim.trajectory import static_trajectory
from fgslam.sim.world import World, WorldSpec
from fgslam.types import UCL_DRONE_BOTTOM, GroundTruthPose, Measurement, Navdata, Sensor

from .test_simulate import write_tum

runner = CliRunner()
CLEAN = dict(noise_sigma_dn=0.0, vignetting=0.0)
EXTENT = (-2.0, 3.0, -2.0, 2.0)
HEIGHT_M = 1.0


@pytest.fixture(scope="module")
def world() -> World:
    return World(WorldSpec(posters_per_m2=1.0), seed=7, extent_m=EXTENT)


def renderer(world: World, **cfg: object) -> Renderer:
    return Renderer(world, UCL_DRONE_BOTTOM, T_BODY_CAM_BOTTOM, RenderConfig(**{**CLEAN, **cfg}), seed=3)


def sideways(v_mps: float):
    """Level body moving along world y at ``v_mps``, 1 m up (the bottom camera's image x is the body's -y)."""
    return lambda t: make_T(np.eye(3), [0.0, v_mps * t, HEIGHT_M])


def sharpness(img: np.ndarray) -> float:
    return float(cv2.Laplacian(img.astype(np.float64), cv2.CV_64F).var())


# ------------------------------------------------------------------ motion blur
def test_motion_blur_lowers_sharpness_of_a_moving_camera_only(world: World) -> None:
    sharp = renderer(world)
    blur = renderer(world, exposure_ms=8.0)
    moving = sideways(1.0)  # 529 px/s: ~4 px over 8 ms
    n_sub, n_bands = blur.frame_renders(moving, 0.5)
    assert n_bands == 1 and 4 <= n_sub <= 6  # one sub-frame per pixel of motion
    a, b = sharp.render_frame(moving, 0.5), blur.render_frame(moving, 0.5)
    assert sharpness(b) < 0.7 * sharpness(a)
    assert abs(float(b.mean()) - float(a.mean())) < 2.0  # blur moves no light
    # fast motion: capped sub-frames
    assert blur.frame_renders(sideways(20.0), 0.5)[0] == 16
    # a static camera: one sub-frame, the very same image
    still = sideways(0.0)
    assert blur.frame_renders(still, 0.5) == (1, 1)
    np.testing.assert_array_equal(blur.render_frame(still, 0.5), sharp.render(still(0.5), 0.5))


def test_defaults_render_frame_is_render(world: World) -> None:
    r = Renderer(world, UCL_DRONE_BOTTOM, T_BODY_CAM_BOTTOM, RenderConfig(), seed=3)
    assert not r.has_motion_effects and r.row_time_s == RenderConfig().row_readout_s
    pose = sideways(1.0)
    np.testing.assert_array_equal(r.render_frame(pose, 0.4), r.render(pose(0.4), 0.4))


# ------------------------------------------------------------------ rolling shutter
def _shift_px(a: np.ndarray, b: np.ndarray) -> float:
    win = cv2.createHanningWindow(a.shape[::-1], cv2.CV_32F)
    (dx, dy), _ = cv2.phaseCorrelate(a.astype(np.float32), b.astype(np.float32), win)
    return float(math.hypot(dx, dy))


def test_rolling_shutter_shifts_rows_in_proportion_to_their_readout_time(world: World) -> None:
    rs_ms = 30.0
    v = 2.0
    r = renderer(world, rolling_shutter_ms=rs_ms)
    H = UCL_DRONE_BOTTOM.height
    assert r.row_time_s == pytest.approx(rs_ms * 1e-3 / H)
    pose = sideways(v)
    t = 0.3
    assert r.frame_renders(pose, t) == (1, 16)
    rs = r.render_frame(pose, t)
    glob = renderer(world).render(pose(t), t)  # the global-shutter frame at the stamp (= first row)
    px_per_row = v * UCL_DRONE_BOTTOM.fx / HEIGHT_M * r.row_time_s
    rows = np.arange(0, H - 40, 40)
    shifts = np.array([_shift_px(glob[r0:r0 + 40], rs[r0:r0 + 40]) for r0 in rows])
    expected = (rows + 19.5) * px_per_row
    np.testing.assert_allclose(shifts, expected, atol=1.5)  # bands quantise the time: about 1 px steps
    assert shifts[-1] > 25.0
    # each band is the global image of its own time
    r0, r1 = 0, H // 16
    tb = t + 0.5 * (r0 + r1 - 1) * r.row_time_s
    np.testing.assert_array_equal(rs[r0:r1], renderer(world).render(pose(tb), tb)[r0:r1])


def test_rolling_shutter_sets_the_flicker_row_time(world: World) -> None:
    r = renderer(world, rolling_shutter_ms=20.0, flicker=True)
    g = r.flicker_gain(0.0)
    phase = 2 * math.pi * 100.0 * np.arange(UCL_DRONE_BOTTOM.height) * 20e-3 / UCL_DRONE_BOTTOM.height
    np.testing.assert_allclose(g, 1.0 - 0.35 * 0.5 * (1.0 + np.cos(phase)))


def test_blur_with_rolling_shutter_caps_the_renders(world: World) -> None:
    r = renderer(world, exposure_ms=30.0, rolling_shutter_ms=30.0)
    n_sub, n_bands = r.frame_renders(sideways(3.0), 0.5)
    assert n_bands == 16 and n_sub * n_bands <= 64 and n_sub >= 1


# ------------------------------------------------------------------ auto-exposure
def test_auto_exposure_steps_brightness_and_settles(world: World) -> None:
    ae = renderer(world, auto_exposure=True, exposure_gain=0.6)  # no clipping at +40 %
    plain = renderer(world, exposure_gain=0.6)
    pose = sideways(0.0)(0.0)
    t = np.arange(0.0, 20.0, 1.0 / 30.0)
    g = np.array([ae.auto_exposure_gain(x) for x in t])
    assert np.all([plain.auto_exposure_gain(x) == 1.0 for x in t[:10]])
    jumps = np.abs(np.diff(g))
    steps = np.flatnonzero(jumps > 0.15)
    assert 4 <= len(steps) <= 10  # about one every 3 s
    assert np.all(jumps[steps] <= 0.41)
    assert np.mean(np.abs(g - 1.0) < 0.05) > 0.5  # settled most of the time
    for k in steps:  # back within 5 % of the step 1.5 s later unless another step came
        later = k + 45
        if later < len(g) and not np.any(steps[(steps > k) & (steps <= later)]):
            assert abs(g[later] - 1.0) < 0.05 * abs(g[k + 1] - 1.0) + 1e-3
    base = float(plain.render(pose, 0.0).mean())
    for k in steps[:3]:
        x = float(t[k + 1])
        assert float(ae.render(pose, x).mean()) == pytest.approx(base * g[k + 1], rel=0.01)
    other = Renderer(world, UCL_DRONE_BOTTOM, T_BODY_CAM_BOTTOM, ae.config, seed=4)
    assert [other.auto_exposure_gain(x) for x in t] != g.tolist()  # seeded


# ------------------------------------------------------------------ noise profiles, bias jumps
def test_harsh_profile_is_twice_default_with_jumps() -> None:
    d, h = SensorModelConfig(), noise_profile("harsh")
    for name in HARSH_DOUBLED:
        assert getattr(h, name) == pytest.approx(2.0 * getattr(d, name)) and getattr(h, name) > 0, name
    assert d.bias_jump_rate_hz == 0.0 and h.bias_jump_rate_hz > 0.0
    assert noise_profile("tud") == SensorModelConfig.tud_flight_2020()
    assert noise_profile("default") == d
    with pytest.raises(ValueError, match="unknown noise profile"):
        noise_profile("nope")


def test_bias_jumps_step_the_biases() -> None:
    traj = static_trajectory((0.0, 0.0, 1.0), 40.0)
    harsh = noise_profile("harsh", sonar_outlier_probability=0.0)
    s = simulate_sensors(traj, lambda x, y: np.zeros_like(x), harsh, np.random.default_rng(5))
    assert set(s.bias_jump_times_s) == {"navdata_vel", "ahrs_roll_pitch", "ahrs_yaw", "sonar"}
    vt = s.bias_jump_times_s["navdata_vel"]
    assert 2 <= len(vt) <= 20
    nav_t = s.navdata_t_ns / 1e9
    steps = np.linalg.norm(np.diff(s.navdata_vel_bias_mps, axis=0), axis=1)
    at_jumps = np.searchsorted(nav_t, vt) - 1
    quiet = np.delete(steps, at_jumps)
    assert np.median(steps[at_jumps]) > 10 * quiet.max()
    # the sonar offset steps in the sonar range and the onboard altitude alike
    st = s.bias_jump_times_s["sonar"]
    assert len(st) >= 2
    err = s.altitude_m - s.altitude_true_m
    before = err[(s.altitude_t_ns / 1e9) < st[0]].mean()
    after = err[((s.altitude_t_ns / 1e9) > st[0]) & ((s.altitude_t_ns / 1e9) < (st[1] if len(st) > 1 else 41))]
    assert abs(after.mean() - before) > 3 * 0.02 / math.sqrt(max(len(after), 1))
    # default: no jumps, and the same draws as a config that only names jump stds
    d1 = simulate_sensors(traj, lambda x, y: np.zeros_like(x), SensorModelConfig(), np.random.default_rng(5))
    d2 = simulate_sensors(traj, lambda x, y: np.zeros_like(x), SensorModelConfig(sonar_bias_jump_std_m=0.1),
                          np.random.default_rng(5))
    assert d1.bias_jump_times_s == {}
    np.testing.assert_array_equal(d1.navdata, d2.navdata)
    np.testing.assert_array_equal(d1.altitude_m, d2.altitude_m)


# ------------------------------------------------------------------ stamp jitter
@pytest.mark.parametrize(("rate_hz", "std_ms", "rel"), [(30.0, 2.0, 0.1), (200.0, 0.5, 0.15)])
def test_jittered_stamps_increase_with_the_requested_std(rate_hz: float, std_ms: float, rel: float) -> None:
    t = np.rint(np.arange(4000) * 1e9 / rate_hz).astype(np.int64)
    j = jitter_stamps(t, std_ms * 1e6, np.random.default_rng(1))
    assert j.dtype == np.int64 and np.all(np.diff(j) > 0) and j[0] >= 0
    err = (j - t)[10:]
    assert np.std(err) == pytest.approx(std_ms * 1e6, rel=rel)
    assert abs(np.mean(err)) < 0.1 * std_ms * 1e6
    np.testing.assert_array_equal(jitter_stamps(t, 0.0, np.random.default_rng(1)), t)
    # a jitter as large as the period still leaves them strictly increasing
    assert np.all(np.diff(jitter_stamps(t, 2e9 / rate_hz, np.random.default_rng(2))) > 0)


def test_simulate_jitters_navdata_and_camera_stamps_only(tmp_path: Path) -> None:
    sc = scenario_from_trajectory_file(write_tum(tmp_path / "t.tum", duration_s=1.0))
    plain = LogReader(simulate(sc, tmp_path / "plain", seed=1).path)
    cfg = merge(SimConfig(), {"time_jitter_ms": 1.0}, "sim")
    jit = LogReader(simulate(sc, tmp_path / "jit", seed=1, config=cfg).path)
    for sensor in (Sensor.CAMERA, Sensor.NAVDATA):
        a, b = plain.times(sensor), jit.times(sensor)
        assert len(a) == len(b) and np.all(np.diff(b) > 0)
        assert 0.3e6 < np.std(b - a) < 2e6, sensor
    np.testing.assert_array_equal(jit.values(Sensor.NAVDATA), plain.values(Sensor.NAVDATA))  # true-time data
    for sensor in (Sensor.GROUND_TRUTH, Sensor.ALTITUDE, Sensor.ATTITUDE):
        np.testing.assert_array_equal(jit.times(sensor), plain.times(sensor))
    ia = plain.read_image(plain.image_files()[5])
    ib = jit.read_image(jit.image_files()[5])
    np.testing.assert_array_equal(ia, ib)  # rendered at the true time


# ------------------------------------------------------------------ config, scenarios, CLI
def test_config_keys_and_bad_values() -> None:
    cfg = merge(SimConfig(), {"render": {"exposure_ms": 8, "rolling_shutter_ms": 10.8, "auto_exposure": True},
                              "noise_profile": "harsh", "time_jitter_ms": 1.5}, "sim")
    assert cfg.render.exposure_ms == 8.0 and cfg.render.auto_exposure and cfg.time_jitter_ms == 1.5
    bad = [({"render": {"exposure_ms": -1}}, "exposure_ms"), ({"render": {"rolling_shutter_ms": 40}}, "frame period"),
           ({"render": {"auto_exposure_step": 1.5}}, "auto_exposure_step"), ({"noise_profile": "x"}, "noise_profile"),
           ({"time_jitter_ms": -1}, "time_jitter_ms"), ({"render": {"auto_exposure": "yes"}}, "true/false")]
    for overrides, what in bad:
        with pytest.raises(ConfigError, match=what) as exc:
            merge(SimConfig(), overrides, "sim")
        assert "\n" not in str(exc.value)


def test_noise_profile_layers_under_sensor_keys() -> None:
    sc = get_scenario("harsh-back-and-forth-y-2m")
    cfg = resolve_sim_config(sc, SimConfig(), None, None)
    assert cfg.noise_profile == "harsh" and cfg.sensors == SensorModelConfig.harsh()
    assert sc.sensor_config() == SensorModelConfig.harsh()  # what the fake drivers fly
    cfg = resolve_sim_config(sc, SimConfig(), {"sensors": {"sonar_noise_std_m": 0.5}}, None)
    assert cfg.sensors == SensorModelConfig.harsh(sonar_noise_std_m=0.5)
    cfg = resolve_sim_config(sc, SimConfig(), {"noise_profile": "default"}, None, {"noise_profile": "tud"})
    assert cfg.sensors == SensorModelConfig.tud_flight_2020()
    cfg = resolve_sim_config(get_scenario("blur-square-loop-4m"), SimConfig(), None, None)
    assert cfg.render.exposure_ms == 8.0 and cfg.sensors == SensorModelConfig()
    for name in ("blur-square-loop-4m", "rolling-shutter-square-loop-4m", "auto-exposure-translate-y-2m",
                 "harsh-back-and-forth-y-2m"):
        assert name in SCENARIOS


def test_cli_effect_options(tmp_path: Path) -> None:
    tum = write_tum(tmp_path / "t.tum", duration_s=0.5)
    out = tmp_path / "log"
    r = runner.invoke(app, ["simulate", "--trajectory", str(tum), "--out", str(out), "-q", "--exposure-ms", "8",
                            "--rolling-shutter-ms", "10", "--auto-exposure", "--noise-profile", "harsh",
                            "--time-jitter-ms", "1"])
    assert r.exit_code == 0, r.output
    sim = yaml.safe_load((out / "config.yaml").read_text())["sim"]
    assert sim["render"]["exposure_ms"] == 8.0 and sim["render"]["rolling_shutter_ms"] == 10.0
    assert sim["render"]["auto_exposure"] is True and sim["noise_profile"] == "harsh"
    assert sim["time_jitter_ms"] == 1.0 and sim["sensors"]["bias_jump_rate_hz"] > 0
    r = runner.invoke(app, ["simulate", "--list"])
    assert "blur-square-loop-4m" in r.output and "harsh-back-and-forth-y-2m" in r.output
    r = runner.invoke(app, ["simulate", "--help"])
    assert "--exposure-ms" in r.output and "--noise-profile" in r.output
    for args, what in ((["--exposure-ms", "-2"], "exposure_ms"), (["--noise-profile", "loud"], "noise_profile"),
                       (["--rolling-shutter-ms", "100"], "rolling_shutter_ms"), (["--time-jitter-ms", "-1"],
                                                                                  "time_jitter_ms")):
        r = runner.invoke(app, ["simulate", "--trajectory", str(tum), "--out", str(tmp_path / "bad"), *args])
        assert r.exit_code == 1 and what in r.output and r.output.count("\n") == 1, (args, r.output)


def test_augment_renders_camera_effects_and_rejects_sensor_ones(tmp_path: Path) -> None:
    src = tmp_path / "real"
    with LogWriter(src, LogMeta(streams=(Sensor.NAVDATA, Sensor.GROUND_TRUTH), source="unit")) as w:
        for k in range(100):
            t_ns = 10**9 + k * 10_000_000
            w.write(Measurement(t_ns, Sensor.GROUND_TRUTH, GroundTruthPose(1.0 * k / 100, 0.0, 1.0, 1.0, 0, 0, 0)))
            w.write(Measurement(t_ns + 1, Sensor.NAVDATA, Navdata(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)))
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("sim:\n  camera:\n    rate_hz: 10.0\n  render:\n    noise_sigma_dn: 0.0\n")
    outs = {}
    for name, extra in (("sharp", []), ("blur", ["--exposure-ms", "20"])):
        outs[name] = tmp_path / name
        r = runner.invoke(app, ["simulate", "--augment", str(src), "--out", str(outs[name]), "--config", str(cfg),
                                "-q", *extra])
        assert r.exit_code == 0, r.output
    a, b = LogReader(outs["sharp"]), LogReader(outs["blur"])
    k = len(a.image_files()) // 2
    assert sharpness(b.read_image(b.image_files()[k])) < 0.8 * sharpness(a.read_image(a.image_files()[k]))
    r = runner.invoke(app, ["simulate", "--augment", str(src), "--out", str(tmp_path / "x"), "--noise-profile",
                            "harsh"])
    assert r.exit_code == 1 and "--augment" in r.output
