"""Worlds that break the model (issue 21): ramp, steps, uneven and checkerboard floors (fgslam.sim.world ``floor``),
their per-pixel height-field rendering, the sonar over them, and the config / CLI keys that select them."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from fgslam.config import SimConfig, load_config, merge
from fgslam.errors import ConfigError
from fgslam.geometry import T_BODY_CAM_BOTTOM, make_T, rot_from_euler
from fgslam.sim.render import RenderConfig, Renderer
from fgslam.sim.scenarios import SCENARIOS, get_scenario
from fgslam.sim.sensors import sonar_range
from fgslam.sim.world import (
    FLOOR_KINDS,
    RAMP_LENGTH_M,
    RAMP_RISE_M,
    RAMP_START_Y_M,
    STEP_EDGES_Y_M,
    STEP_RISE_M,
    BoxSpec,
    World,
    WorldSpec,
)
from fgslam.types import CameraIntrinsics

from .test_simulate import write_tum

EXTENT = (-1.5, 1.5, -1.0, 3.0)
CLEAN = RenderConfig(noise_sigma_dn=0.0, vignetting=0.0)
# 2 mm/pixel at 1 m: the renderer reads texture level 0, so the image is the texture at the hit points
SHARP_CAM = CameraIntrinsics(160, 120, 500.0, 500.0, 80.0, 60.0, rate_hz=30.0)
SMALL_CAM = CameraIntrinsics(160, 120, 132.0, 132.0, 80.0, 60.0, rate_hz=30.0)


def pose(x: float, y: float, z: float, roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    return make_T(rot_from_euler(roll, pitch, yaw), [x, y, z])


def pixel_rays(camera: CameraIntrinsics, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (3,) and world ray directions (N, 3) of every pixel, row-major."""
    uu, vv = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
    d_cam = np.linalg.inv(camera.K) @ np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])
    return T_world_cam[:3, 3], (T_world_cam[:3, :3] @ d_cam).T


def ray_ramp(c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """First hit (N, 3) of rays ``c + s d`` with the ramp, solved exactly on each of its three planes."""
    y0, y1, rise = RAMP_START_Y_M, RAMP_START_Y_M + RAMP_LENGTH_M, RAMP_RISE_M
    slope = rise / RAMP_LENGTH_M
    best = np.full(len(d), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        # z = 0 (y <= y0), z = rise (y >= y1), z = slope (y - y0) (y0 <= y <= y1)
        for s, ok in (
            (-c[2] / d[:, 2], lambda p: p[:, 1] <= y0 + 1e-12),
            ((rise - c[2]) / d[:, 2], lambda p: p[:, 1] >= y1 - 1e-12),
            ((slope * (c[1] - y0) - c[2]) / (d[:, 2] - slope * d[:, 1]),
             lambda p: (p[:, 1] >= y0 - 1e-12) & (p[:, 1] <= y1 + 1e-12)),
        ):
            p = c + s[:, None] * d
            valid = (s > 0) & ok(p)
            best = np.where(valid & (s < best), s, best)
    return c + best[:, None] * d


@pytest.fixture(scope="module")
def ramp() -> World:
    return World(WorldSpec(posters_per_m2=1.0, floor="ramp"), seed=4, extent_m=EXTENT)


# -------------------------------------------------------------------------------------------- the floor kinds


def test_floor_kinds_and_the_cli_choices_agree():
    from fgslam.cli import WorldChoice

    assert tuple(w.value for w in WorldChoice) == FLOOR_KINDS
    assert WorldSpec().floor == "flat"


def test_takeoff_area_is_on_the_floor_and_the_height_changes_are_under_the_flights():
    r = np.linspace(0.0, 0.4, 9)
    a = np.linspace(0.0, 2 * np.pi, 37)
    x, y = (r[:, None] * np.cos(a)).ravel(), (r[:, None] * np.sin(a)).ravel()
    for kind in FLOOR_KINDS:
        w = World(WorldSpec(floor=kind), seed=3, extent_m=EXTENT)
        np.testing.assert_array_equal(w.height_at(x, y), 0.0)
        # along the y flights (x = 0, y 0..2 m) the non-flat floors rise by 10-20 cm (uneven: varies by +-10 cm)
        line = w.height_at(np.zeros(201), np.linspace(0.0, 2.0, 201))
        if kind in ("ramp", "steps"):
            assert 0.1 <= line.max() - line.min() <= 0.2, kind
    np.testing.assert_allclose(World(WorldSpec(floor="ramp"), 0, EXTENT).height_at([0.0, 1.15, 2.0], [1.0, 1.15, 1.9]),
                               [0.06, 0.075, 0.15], atol=1e-12)
    steps = World(WorldSpec(floor="steps"), 0, EXTENT).height_at(np.zeros(4), [0.59, 0.61, 1.39, 1.41])
    np.testing.assert_allclose(steps, [0.0, 0.1, 0.1, 0.2], atol=1e-12)


def test_uneven_floor_is_bounded_smooth_seeded_and_extent_independent():
    w = World(WorldSpec(floor="uneven"), seed=11, extent_m=EXTENT)
    xs, ys = np.meshgrid(np.linspace(-1.5, 1.5, 301), np.linspace(-1.0, 3.0, 401))
    h = w.height_at(xs, ys)
    assert np.abs(h).max() <= 0.10 and np.abs(h).max() > 0.05 and np.abs(h).mean() > 0.02
    gy, gx = np.gradient(h, 0.01)
    assert np.hypot(gx, gy).max() < 0.6  # smooth: no slope steeper than ~30 deg, no jumps
    curvature = np.abs(np.diff(h, 2, axis=0)).max() / 0.01**2
    assert curvature < 6.0  # 1/m: bumps of ~1 m, not noise
    again = World(WorldSpec(floor="uneven"), seed=11, extent_m=(-0.5, 0.8, 0.2, 2.0))
    x, y = np.random.default_rng(0).uniform([-0.5, 0.2], [0.8, 2.0], (500, 2)).T
    np.testing.assert_allclose(again.height_at(x, y), w.height_at(x, y), atol=2e-4)
    other = World(WorldSpec(floor="uneven"), seed=12, extent_m=EXTENT)
    assert np.abs(other.height_at(xs, ys) - h).mean() > 0.01


def test_checkerboard_repeats_every_mat_and_renders_the_same_a_mat_away():
    w = World(WorldSpec(floor="checkerboard"), seed=2, extent_m=(-2.0, 2.0, -2.0, 2.0))
    assert set(np.unique(w.floor_texture)) == {30, 128, 220} and not w.posters_m
    tex = w.floor_texture.astype(int)
    mat = round(1.0 / w.floor_resolution_m)  # texture pixels per mat: the texture repeats exactly
    np.testing.assert_array_equal(tex[:, mat:], tex[:, :-mat])
    np.testing.assert_array_equal(tex[mat:], tex[:-mat])
    # inside a mat the checkerboard repeats every two squares (16 cm); the squares are half dark, half light
    x, y = np.meshgrid(np.arange(0.031, 0.80, 0.0173), np.arange(0.031, 0.97, 0.0191))
    base = w.sample_floor(x, y)
    np.testing.assert_allclose(w.sample_floor(x + 0.16, y), base, atol=0.1)
    np.testing.assert_allclose(w.sample_floor(x + 1.0, y - 1.0), base, atol=0.1)
    assert 0.4 < np.mean(base < 40) < 0.6 and np.mean((base < 40) | (base > 210)) > 0.9
    r = Renderer(w, SMALL_CAM, T_BODY_CAM_BOTTOM, CLEAN)
    a = r.render(pose(0.2, 0.1, 1.0), 0.0).astype(int)
    b = r.render(pose(1.2, 0.1, 1.0), 0.0).astype(int)
    assert a.std() > 40 and np.mean(np.abs(a - b)) < 0.5


def test_box_stands_on_the_ramp():
    w = World(WorldSpec(floor="ramp", boxes=(BoxSpec(0.0, 1.0, 0.4, 0.4, 0.2),)), seed=0, extent_m=EXTENT)
    base = RAMP_RISE_M * (0.8 - RAMP_START_Y_M) / RAMP_LENGTH_M
    assert w.boxes[0].base_z_m == pytest.approx(base)
    assert float(w.height_at([0.0], [1.0])[0]) == pytest.approx(base + 0.2)
    assert float(w.height_at([0.5], [1.0])[0]) == pytest.approx(0.06)


def test_bad_floor_is_a_config_error():
    with pytest.raises(ConfigError, match=r"world.floor: must be one of flat, ramp, steps, uneven, checkerboard"):
        WorldSpec(floor="hill")


# -------------------------------------------------------------------------------------------- rendering


DIGEST_OPENCV = "5.1.0"  # the OpenCV of constraints.txt that rendered the digest (its interpolation decides bits)


@pytest.mark.skipif(cv2.__version__ != DIGEST_OPENCV, reason=f"the digest was rendered with OpenCV {DIGEST_OPENCV}")
def test_flat_world_renders_the_same_images_as_before():
    """The digest of two frames rendered by the code before issue 21 (flat floor, a box, noise on)."""
    w = World(WorldSpec(posters_per_m2=1.0, boxes=(BoxSpec(0.3, 0.2, 0.3, 0.2, 0.2, 0.4),)), seed=5,
              extent_m=(-2, 2, -2, 2))
    r = Renderer(w, SMALL_CAM, T_BODY_CAM_BOTTOM, RenderConfig(), seed=5)
    h = hashlib.sha256()
    for p in (pose(0.1, 0.2, 1.0, yaw=0.3), pose(-0.5, 0.4, 0.6, 0.4, -0.3, 1.0)):
        h.update(r.render(p, 0.5).tobytes())
    assert h.hexdigest() == "d831079c6c2519eb3b16a0359ef6ff3c47326956d8a2c5101af55e64b0b0b21c"


@pytest.mark.parametrize("body", [pose(0.0, 0.45, 1.0, 0.15, -0.1, 0.3), pose(0.1, 1.85, 0.7, -0.2, 0.25, 2.0),
                                  pose(-0.2, 1.1, 1.2, 0.0, 0.3, -1.0)])
def test_ramp_pixels_hit_the_ramp_within_a_millimetre(ramp: World, body: np.ndarray):
    r = Renderer(ramp, SHARP_CAM, T_BODY_CAM_BOTTOM, CLEAN)
    T_wc = r.camera_pose(body)
    x, y, z, hit = r.floor_hits(T_wc)
    c, d = pixel_rays(SHARP_CAM, T_wc)
    ref = ray_ramp(c, d)
    assert hit.all()
    np.testing.assert_allclose(z.ravel(), ref[:, 2], atol=1e-3)
    np.testing.assert_allclose(np.stack([x.ravel(), y.ravel()], 1), ref[:, :2], atol=1e-3)
    assert np.abs(z.ravel() - ref[:, 2]).max() < 1e-4  # in fact a tenth of that
    assert ref[:, 2].max() - ref[:, 2].min() > 0.01  # the view does see the slope (or a kink)
    # the image is the texture at those points (level 0 at this resolution): the renderer uses that geometry
    img = r.render(body, 0.0).astype(float)
    expected = ramp.sample_floor(ref[:, 0], ref[:, 1]).reshape(img.shape)
    assert np.mean(np.abs(img - expected)) < 1.5
    flat_view = ramp.sample_floor(*(c + (-c[2] / d[:, 2])[:, None] * d)[:, :2].T).reshape(img.shape)
    assert np.mean(np.abs(img - flat_view)) > 3 * np.mean(np.abs(img - expected))  # the z = 0 floor is not it


def test_steps_hits_are_on_a_terrace_or_a_riser():
    w = World(WorldSpec(floor="steps"), seed=1, extent_m=EXTENT)
    r = Renderer(w, SMALL_CAM, T_BODY_CAM_BOTTOM, CLEAN)
    for body in (pose(0.0, 0.45, 1.0), pose(0.0, 1.2, 1.0)):
        x, y, z, hit = r.floor_hits(r.camera_pose(body))
        terrace = np.isclose(z, 0.0, atol=1e-5) | np.isclose(z, STEP_RISE_M, atol=1e-5) | np.isclose(
            z, 2 * STEP_RISE_M, atol=1e-5)
        riser = np.min(np.abs(y[..., None] - np.array(STEP_EDGES_Y_M)), axis=-1) < 1e-3
        assert hit.all() and (terrace | riser).all()
        assert np.allclose(w.floor_height(x[terrace], y[terrace]), z[terrace], atol=1e-5)
        assert riser.sum() > 0 or body[1, 3] > 1.0  # looking at the first step from below, its riser shows
    # the same pose over a flat floor puts the floor further away: the steps change the image
    flat = Renderer(World(WorldSpec(), seed=1, extent_m=EXTENT), SMALL_CAM, T_BODY_CAM_BOTTOM, CLEAN)
    stepped = r.render(pose(0.0, 1.2, 1.0), 0.0).astype(int)
    assert np.mean(np.abs(stepped - flat.render(pose(0.0, 1.2, 1.0), 0.0))) > 5


def test_height_field_path_on_a_zero_floor_matches_the_homography_path(ramp: World):
    """Where the ramp is still at z = 0 the per-pixel path must draw what the flat floor's homography draws."""
    flat = World(WorldSpec(posters_per_m2=1.0), seed=4, extent_m=EXTENT)
    body = pose(0.0, -0.6, 0.8, 0.1, -0.1, 0.5)
    for cam in (SMALL_CAM, SHARP_CAM):
        a = Renderer(ramp, cam, T_BODY_CAM_BOTTOM, CLEAN).render(body, 0.0).astype(int)
        b = Renderer(flat, cam, T_BODY_CAM_BOTTOM, CLEAN).render(body, 0.0).astype(int)
        assert np.mean(np.abs(a - b)) < 1.0, cam


def test_uneven_rendering_is_consistent_with_the_height_field():
    w = World(WorldSpec(floor="uneven"), seed=8, extent_m=EXTENT)
    r = Renderer(w, SMALL_CAM, T_BODY_CAM_BOTTOM, CLEAN)
    for body in (pose(1.0, 1.0, 1.0, 0.2, 0.1, 0.7), pose(-0.8, 2.0, 0.6, -0.3, 0.2, 0.0)):
        T_wc = r.camera_pose(body)
        x, y, z, hit = r.floor_hits(T_wc)
        assert hit.all()
        np.testing.assert_allclose(w.floor_height(x, y), z, atol=1e-4)
        c, d = pixel_rays(SMALL_CAM, T_wc)  # and (x, y, z) is on each pixel's ray
        s = (z.ravel() - c[2]) / d[:, 2]
        np.testing.assert_allclose(c[:2] + s[:, None] * d[:, :2], np.stack([x.ravel(), y.ravel()], 1), atol=1e-4)


# -------------------------------------------------------------------------------------------- sensors


def test_sonar_over_the_ramp_is_the_height_above_the_ramp(ramp: World):
    traj = get_scenario("ramp-back-and-forth-y-2m").trajectory(0)
    t = np.linspace(0.0, traj.duration_s, 301)
    rng_m = sonar_range(traj, ramp.height_at, t)
    p = traj.position(t)
    down = -traj.rotation(t).as_matrix()[:, :, 2]
    exact = np.array([np.linalg.norm(ray_ramp(pk, dk[None])[0] - pk) for pk, dk in zip(p, down, strict=True)])
    np.testing.assert_allclose(rng_m, exact, atol=1e-3)
    assert exact.max() - exact.min() > 0.14  # the flight does cross the whole ramp


# -------------------------------------------------------------------------------------------- config, CLI


def test_world_floor_is_a_config_key():
    cfg = load_config({"sim": {"world": {"floor": "steps"}}})
    assert cfg.sim.world.floor == "steps" and SimConfig().world.floor is None
    with pytest.raises(ConfigError) as exc:
        load_config({"sim": {"world": {"floor": "hill"}}})
    assert str(exc.value) == "sim.world.floor: must be one of flat, ramp, steps, uneven, checkerboard, got 'hill'"
    with pytest.raises(ConfigError, match="sim.world.floor: expected a string"):
        merge(SimConfig(), {"world": {"floor": 3}}, "sim")


def test_the_world_scenarios_are_listed():
    for name, floor in (("ramp-back-and-forth-y-2m", "ramp"), ("steps-back-and-forth-y-2m", "steps"),
                        ("uneven-square-loop-4m", "uneven"), ("checkerboard-square-loop-4m", "checkerboard")):
        assert SCENARIOS[name].world.floor == floor
        base = SCENARIOS[name.split("-", 1)[1]]
        assert SCENARIOS[name].duration_s == base.duration_s
    from fgslam.cli import app

    r = CliRunner().invoke(app, ["simulate", "--list"])
    assert r.exit_code == 0 and "ramp-back-and-forth-y-2m" in r.output and "checkerboard-square-loop-4m" in r.output


def test_cli_world_option_and_its_bad_value(tmp_path: Path):
    from fgslam.cli import app

    runner = CliRunner()
    tum = write_tum(tmp_path / "t.tum", duration_s=0.3)
    r = runner.invoke(app, ["simulate", "--trajectory", str(tum), "--world", "hill",
                            "--out", str(tmp_path / "x")])
    assert r.exit_code == 1 and len(r.output.strip().splitlines()) == 1
    assert "--world: unknown world 'hill' (known: flat, ramp, steps, uneven, checkerboard)" in r.output
    bad = tmp_path / "bad.yaml"
    bad.write_text("sim:\n  world:\n    floor: hill\n")
    r = runner.invoke(app, ["simulate", "--trajectory", str(tum), "--config", str(bad),
                            "--out", str(tmp_path / "y")])
    assert r.exit_code == 1 and "sim.world.floor: must be one of" in r.output
    assert len(r.output.strip().splitlines()) == 1

    cfg = tmp_path / "c.yaml"
    cfg.write_text("sim:\n  camera:\n    rate_hz: 10.0\n  sensors:\n    sonar_outlier_probability: 0.0\n")
    out = tmp_path / "ramp"
    r = runner.invoke(app, ["simulate", "--trajectory", str(tum), "--world", "steps", "--config", str(cfg),
                            "--out", str(out), "--seed", "2", "--quiet"])
    assert r.exit_code == 0, r.output
    assert yaml.safe_load((out / "config.yaml").read_text())["sim"]["world"]["floor"] == "steps"
    from fgslam.io.logformat import LogReader
    from fgslam.types import Sensor

    log = LogReader(out)
    assert log.meta.extra["world_floor"] == "steps"
    assert len(log.times(Sensor.CAMERA)) == 4


def test_front_camera_over_steps_sees_the_horizon_and_the_risers():
    from fgslam.geometry import T_BODY_CAM_FRONT

    w = World(WorldSpec(floor="steps"), seed=1, extent_m=(-2.0, 2.0, -2.0, 8.0))
    r = Renderer(w, SMALL_CAM, T_BODY_CAM_FRONT, CLEAN)
    body = pose(0.0, -1.5, 0.8, yaw=np.pi / 2)  # looking along +y, at the steps 2-3 m ahead
    x, y, z, hit = r.floor_hits(r.camera_pose(body))
    assert 0.2 < hit.mean() < 0.8  # the upper half of the image is above the horizon
    riser = hit & (np.min(np.abs(y[..., None] - np.array(STEP_EDGES_Y_M)), axis=-1) < 1e-3)
    assert riser.sum() > SMALL_CAM.width  # at least a row of pixels on each riser
    np.testing.assert_allclose(w.floor_height(x[hit & ~riser], y[hit & ~riser]), z[hit & ~riser], atol=1e-4)
    img = r.render(body, 0.0)
    assert np.all(img[~hit] == CLEAN.background_dn)


def test_a_bench_suite_selects_the_world():
    from fgslam.bench.suite import LogSpec

    plain = LogSpec("scenario", "translate-y-2m", seed=0)
    ramp = LogSpec("scenario", "translate-y-2m", seed=0, sim={"world": {"floor": "ramp"}})
    assert ramp.sim_inputs()["sim"]["world"]["floor"] == "ramp"
    assert ramp.cache_key() != plain.cache_key()
    assert "world" not in plain.sim_inputs()["sim"]  # the cache keys of the logs made before floors had kinds
