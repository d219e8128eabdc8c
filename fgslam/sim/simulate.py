"""``fgslam simulate``: fly a scenario (or any TUM trajectory) over the simulated world and write a log.

The pipeline: scenario → trajectory (seeded) → world around the trajectory → sensor streams (navdata, sonar,
attitude, optional IMU, ground truth) → camera frames rendered at the camera rate → :class:`LogWriter`.
Every random draw comes from one ``--seed`` through independent child streams, so a seed reproduces a log
bit for bit.

Frames are rendered with :meth:`~fgslam.sim.render.Renderer.render_frame` along the true trajectory (motion
blur centred on the stamp, rolling shutter stamped at the first row, auto-exposure: ``sim.render``); the sensor
model starts from ``sim.noise_profile``; with ``sim.time_jitter_ms`` the navdata and camera stamps written are
jittered (:func:`~fgslam.sim.sensors.jitter_stamps`, from a child stream of their own) while the data stays
sampled at the true times (ground truth, sonar and attitude keep exact stamps; a target row takes its frame's
written stamp).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fgslam import __version__
from fgslam.config import SimConfig, merge
from fgslam.errors import ConfigError
from fgslam.geometry import T_BODY_CAM_BOTTOM, T_BODY_CAM_FRONT
from fgslam.io.logformat import LogMeta, LogWriter
from fgslam.sim.render import Renderer
from fgslam.sim.scenarios import Scenario
from fgslam.sim.sensors import SensorStreams, jitter_stamps, noise_profile, simulate_sensors
from fgslam.sim.trajectory import SimTrajectory
from fgslam.sim.world import World
from fgslam.types import (
    ARDRONE_BOTTOM_CALIB,
    ARDRONE_FRONT_CALIB,
    UCL_DRONE_BOTTOM,
    CameraIntrinsics,
    Sensor,
)

ProgressFn = Callable[[int, int], None]


@dataclass
class SimResult:
    """What a simulation wrote and how long it took."""

    path: Path
    scenario: str
    seed: int
    duration_s: float
    frames: int
    counts: dict[str, int]
    wall_s: float
    render_ms_mean: float


def camera_for(model: str, distortion: bool, rate_hz: float) -> tuple[CameraIntrinsics, np.ndarray]:
    """Intrinsics and ``T_body_cam`` of the simulated ``bottom`` or ``front`` camera."""
    if model == "bottom":
        base = ARDRONE_BOTTOM_CALIB if distortion else UCL_DRONE_BOTTOM
        T = T_BODY_CAM_BOTTOM
    else:
        base = ARDRONE_FRONT_CALIB
        T = T_BODY_CAM_FRONT
    dist = base.distortion if distortion else (0.0, 0.0, 0.0, 0.0, 0.0)
    cam = CameraIntrinsics(base.width, base.height, base.fx, base.fy, base.cx, base.cy, dist, rate_hz)
    return cam, T.copy()


def resolve_sim_config(scenario: Scenario, config: SimConfig, user_overrides: dict[str, Any] | None,
                       camera: str | None, flags: dict[str, Any] | None = None) -> SimConfig:
    """Defaults < the scenario's own settings < the user's config file < command-line flags (``flags``: a ``sim``
    mapping, e.g. ``{"render": {"exposure_ms": 8.0}}``).

    The last ``noise_profile`` of those layers picks the sensor model that replaces ``config.sensors`` before the
    layers' ``sensors`` keys apply over it.
    """
    scen: dict[str, Any] = dict(scenario.sim_overrides)
    if scenario.sensor_overrides:
        scen["sensors"] = dict(scenario.sensor_overrides)
    if scenario.render_overrides:
        scen["render"] = dict(scenario.render_overrides)
    if scenario.camera and scenario.camera != config.camera.model:
        scen["camera"] = {"model": scenario.camera}
    layers = [layer for layer in (scen, user_overrides or {}, flags or {}) if layer]
    if camera is not None:
        layers.append({"camera": {"model": camera}})
    cfg = config
    profile = next((layer["noise_profile"] for layer in reversed(layers) if "noise_profile" in layer),
                   config.noise_profile)
    if profile != config.noise_profile:
        cfg = merge(cfg, {"noise_profile": profile}, "sim")  # validates the name
        try:
            cfg = dataclasses.replace(cfg, sensors=noise_profile(profile))
        except ValueError as exc:
            raise ConfigError(f"sim.sensors: {exc}") from None
    for layer in layers:
        cfg = merge(cfg, layer, "sim")
    return cfg


def world_extent(traj: SimTrajectory, camera: CameraIntrinsics, model: str, margin_m: float = 1.0) -> tuple[
        float, float, float, float]:
    """Floor region the camera can see along the trajectory (bounding box plus footprint and margin)."""
    t = np.linspace(0.0, traj.duration_s, max(2, int(traj.duration_s * 20) + 1))
    p = traj.position(t)
    if model == "front":
        reach = 8.0
    else:
        half_diag = 0.5 * np.hypot(camera.width / camera.fx, camera.height / camera.fy)
        reach = float(p[:, 2].max()) * half_diag * 1.3
    r = reach + margin_m
    return (float(p[:, 0].min() - r), float(p[:, 0].max() + r), float(p[:, 1].min() - r), float(p[:, 1].max() + r))


def _rates(cfg: SimConfig) -> dict[str, float]:
    s = cfg.sensors
    rates = {
        Sensor.CAMERA.value: cfg.camera.rate_hz,
        Sensor.NAVDATA.value: s.navdata_rate_hz,
        Sensor.ALTITUDE.value: s.altitude_rate_hz,
        Sensor.ATTITUDE.value: s.attitude_rate_hz,
        Sensor.GROUND_TRUTH.value: s.groundtruth_rate_hz,
    }
    if s.imu_enabled:
        rates[Sensor.IMU.value] = s.imu_rate_hz
    return rates


def _yaw_from_take_off(streams: SensorStreams, start_yaw_rad: float) -> None:
    """The AHRS yaw (navdata and attitude) relative to the heading at take-off, ``start_yaw_rad``."""
    from fgslam.sim.sensors import NAVDATA_COLUMNS

    i = NAVDATA_COLUMNS.index("yaw_rad")
    streams.navdata[:, i] = _wrap(streams.navdata[:, i] - start_yaw_rad)
    streams.attitude[:, 2] = _wrap(streams.attitude[:, 2] - start_yaw_rad)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _write_sensor_streams(w: LogWriter, streams: SensorStreams) -> None:
    for m in streams.measurements():
        w.write(m)


def simulate(scenario: Scenario, out: str | Path, seed: int = 0, config: SimConfig | None = None,
             progress: ProgressFn | None = None, overwrite: bool = False,
             start: tuple[float, float, float] | None = None, world_seed: int | None = None) -> SimResult:
    """Simulate ``scenario`` with ``seed`` and write the log to ``out``; returns counts and timings.

    ``start = (x_m, y_m, yaw_rad)`` flies the scenario from that pose of the world (its trajectory moved by
    :meth:`~fgslam.sim.trajectory.SimTrajectory.moved`): the ground truth and the rendered images are in the
    world frame, so the truth of several flights over one world shares one frame, while the AHRS yaw (navdata and
    attitude) is reported relative to the take-off heading, as the AR.Drone's is: nothing the estimator reads
    gives the start away. ``world_seed`` (default: derived from ``seed``) chooses the world alone, so that
    flights with different ``seed`` (sensor noise) fly over one world.
    """
    t0 = time.perf_counter()
    cfg = config or SimConfig()
    seq = np.random.SeedSequence(seed)
    rng_traj, rng_sensors = (np.random.default_rng(s) for s in seq.spawn(2))
    derived_world_seed = int(seq.generate_state(1)[0])
    if world_seed is not None:
        world_seed = int(np.random.SeedSequence(world_seed).generate_state(1)[0])
    else:
        world_seed = derived_world_seed

    traj = scenario.trajectory(rng_traj)
    if start is not None:
        traj = traj.moved(*start)
    camera, T_body_cam = camera_for(cfg.camera.model, cfg.camera.distortion, cfg.camera.rate_hz)
    spec = scenario.world if cfg.world.floor is None else dataclasses.replace(scenario.world, floor=cfg.world.floor)
    world = World(spec, seed=world_seed, extent_m=world_extent(traj, camera, cfg.camera.model))
    renderer = Renderer(world, camera, T_body_cam, cfg.render, seed=world_seed)
    streams = simulate_sensors(traj, world.height_at, cfg.sensors, rng_sensors)
    if start is not None:
        _yaw_from_take_off(streams, start[2])

    extra: dict[str, Any] = {"seed": seed, "duration_s": float(traj.duration_s),
                             "camera_model": cfg.camera.model, "description": scenario.description}
    if start is not None:
        extra["start"] = {"x_m": float(start[0]), "y_m": float(start[1]), "yaw_rad": float(start[2])}
    if world_seed != derived_world_seed:
        extra["world_seed"] = world_seed
    if spec.floor != "flat":  # a flat world's log stays byte for byte what it was before floors had kinds
        extra["world_floor"] = spec.floor
    meta = LogMeta(camera=camera, T_body_cam=T_body_cam, rates_hz=_rates(cfg),
                   source=f"fgslam simulate {__version__} (seed {seed})", scenario=scenario.name, extra=extra)
    n_frames = int(np.floor(traj.duration_s * cfg.camera.rate_hz + 1e-9)) + 1
    frame_t_ns = np.round(np.arange(n_frames) * (1e9 / cfg.camera.rate_hz)).astype(np.int64)
    stamp_t_ns = frame_t_ns  # what the log says: the true times unless jittered
    if cfg.time_jitter_ms > 0.0:
        rng_jitter = np.random.default_rng(seq.spawn(1)[0])  # a third child: the first two draw as before
        std_ns = cfg.time_jitter_ms * 1e6
        streams.navdata_true_t_ns = streams.navdata_t_ns
        streams.navdata_t_ns = jitter_stamps(streams.navdata_t_ns, std_ns, rng_jitter)
        stamp_t_ns = jitter_stamps(frame_t_ns, std_ns, rng_jitter)

    render_s: list[float] = []
    with LogWriter(out, meta, png_compression=cfg.png_compression, overwrite=overwrite) as w:
        _write_sensor_streams(w, streams)

        def render_one(k: int) -> int:
            r0 = time.perf_counter()
            t_s = int(frame_t_ns[k]) / 1e9
            img = renderer.render_frame(traj.pose, t_s)
            render_s.append(time.perf_counter() - r0)
            t_ns = int(stamp_t_ns[k])
            w.write_image_file(t_ns, img)
            return t_ns

        with ThreadPoolExecutor(max_workers=cfg.workers) as pool:
            for i, t_ns in enumerate(pool.map(render_one, range(n_frames))):
                w.write_camera_row(t_ns)
                if progress is not None:
                    progress(i + 1, n_frames)
        if world.spec.target is not None:
            # the template picture too, so that the front-end finds the target without the simulator
            if world.target_image is not None:
                w.write_target_image(world.target_image)
            for t_ns, stamp_ns in zip(frame_t_ns.tolist(), stamp_t_ns.tolist(), strict=True):
                x, y, yaw = world.target_pose_at(t_ns / 1e9)
                w.write_target(stamp_ns, x, y, yaw)
        counts = {s.value: n for s, n in w.counts.items()}
    return SimResult(path=Path(out), scenario=scenario.name, seed=seed, duration_s=float(traj.duration_s),
                     frames=n_frames, counts=counts, wall_s=time.perf_counter() - t0,
                     render_ms_mean=1e3 * float(np.mean(render_s)) if render_s else 0.0)
