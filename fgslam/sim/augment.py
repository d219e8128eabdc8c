"""``fgslam simulate --augment LOG``: a rendered camera along a real recording's ground truth.

The real streams (navdata, IMU, sonar, attitude, ground truth) are copied unchanged; camera frames are rendered
at the camera rate over the simulated floor (:class:`~fgslam.sim.world.World` of a default
:class:`~fgslam.sim.world.WorldSpec` with the floor ``sim.world.floor`` or ``--world``, flat by default: the real
sonar does not see a non-flat one; its extent the ground-truth path plus the camera footprint) from the
ground-truth pose interpolated at each frame time (linear position, slerp orientation; motion blur and rolling
shutter, ``sim.render``, render along that interpolation, clamped to its span). On the TU Delft flight
this gives real AR.Drone sensor errors with a camera that sees what the drone would have seen. Frames are made
only while the camera is at least ``min_camera_height_m`` above the floor (a drone on the ground sees nothing).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fgslam import __version__
from fgslam.config import SimConfig
from fgslam.errors import ConfigError, FgslamError
from fgslam.geometry import make_T
from fgslam.io.logformat import LogMeta, LogWriter
from fgslam.sim.render import Renderer
from fgslam.sim.world import World, WorldSpec
from fgslam.types import Sensor, Trajectory

ProgressFn = Callable[[int, int], None]


@dataclass
class AugmentResult:
    """What :func:`augment` wrote."""

    path: Path
    source: str
    frames: int
    counts: dict[str, int]
    duration_s: float
    wall_s: float


def poses_at(gt: Trajectory, t_ns: np.ndarray) -> np.ndarray:
    """``T_world_body`` (N, 4, 4) interpolated at ``t_ns`` (inside the trajectory's span)."""
    from scipy.spatial.transform import Rotation, Slerp

    t = np.asarray(t_ns, dtype=np.int64)
    tg = gt.t_ns
    x = (t - tg[0]).astype(float)
    xg = (tg - tg[0]).astype(float)
    p = np.stack([np.interp(x, xg, gt.positions_m[:, i]) for i in range(3)], axis=1)
    R = Slerp(xg, Rotation.from_quat(gt.quats_wxyz, scalar_first=True))(x).as_matrix()
    return np.stack([make_T(Ri, pi) for Ri, pi in zip(R, p, strict=True)]) if len(t) else np.zeros((0, 4, 4))


def pose_interpolator(gt: Trajectory) -> Callable[[float], np.ndarray]:
    """``pose_at(t_s) -> T_world_body`` of the ground truth at one time (s, as ``t_ns / 1e9``), clamped to its span
    (the slerp is built once: the sub-frames of motion blur and rolling shutter query it many times a frame)."""
    from scipy.spatial.transform import Rotation, Slerp

    tg = gt.t_ns
    xg = (tg - tg[0]).astype(float)
    slerp = Slerp(xg, Rotation.from_quat(gt.quats_wxyz, scalar_first=True))

    def pose_at(t_s: float) -> np.ndarray:
        x = float(np.clip(t_s * 1e9 - float(tg[0]), xg[0], xg[-1]))
        p = [float(np.interp(x, xg, gt.positions_m[:, i])) for i in range(3)]
        return make_T(slerp(x).as_matrix(), p)

    return pose_at


def floor_extent(gt: Trajectory, reach_per_m_height: float, margin_m: float = 1.0) -> tuple[float, float, float,
                                                                                            float]:
    """Floor region seen along the ground truth: its xy bounding box plus the footprint at the top height."""
    p = gt.positions_m
    r = float(max(p[:, 2].max(), 0.1)) * reach_per_m_height + margin_m
    return (float(p[:, 0].min() - r), float(p[:, 0].max() + r), float(p[:, 1].min() - r), float(p[:, 1].max() + r))


def augment(source: str | Path, out: str | Path, *, seed: int = 0, config: SimConfig | None = None,
            world: WorldSpec | None = None, fmt: str | None = None, overwrite: bool = False,
            min_camera_height_m: float = 0.05, progress: ProgressFn | None = None) -> AugmentResult:
    """Copy the real streams of ``source`` (a log, or any recording ``fgslam convert`` reads) to ``out`` and add
    camera frames rendered along its ground truth. Camera model, rate, distortion and renderer come from
    ``config`` (``SimConfig``: ``camera``, ``render``, ``workers``, ``png_compression``)."""
    from fgslam.io.convert import REFERENCE_FILE, open_recording
    from fgslam.io.tum import write_tum
    from fgslam.sim.simulate import camera_for

    t0 = time.perf_counter()
    cfg = config or SimConfig()
    if cfg.noise_profile != "default" or cfg.time_jitter_ms > 0.0:
        raise ConfigError("sim.noise_profile / sim.time_jitter_ms: change simulated sensors; --augment keeps the "
                          "recording's real ones (leave them at default / 0)")
    name, reader = open_recording(source, fmt)
    with reader:
        gt = reader.ground_truth()
        if gt is None or len(gt) < 2:
            raise FgslamError(f"{source}: no ground truth to render a camera along (augment needs one)")
        streams = tuple(getattr(reader, "streams", ()))
        real = [m for m in (reader.stream(streams) if streams else reader.stream())  # type: ignore[call-arg]
                if m.sensor is not Sensor.CAMERA]
        src_meta = getattr(reader, "meta", None)
        src_rates = dict(src_meta.rates_hz) if src_meta is not None else dict(getattr(reader, "rates_hz", dict)())
        src_text = (src_meta.source if src_meta is not None else getattr(reader, "source", "")) or str(source)
        # the recording's own estimate (the TU Delft driver's /ardrone/odometry), kept beside the log as convert does
        reference_fn = getattr(reader, "reference", None)
        reference = reference_fn() if callable(reference_fn) else None
    camera, T_body_cam = camera_for(cfg.camera.model, cfg.camera.distortion, cfg.camera.rate_hz)
    if cfg.camera.model == "front":
        reach = 8.0
    else:
        reach = 1.3 * 0.5 * float(np.hypot(camera.width / camera.fx, camera.height / camera.fy))
    world_seed = int(np.random.SeedSequence(seed).generate_state(1)[0])
    spec = world or WorldSpec(floor=cfg.world.floor or "flat")
    w_obj = World(spec, seed=world_seed, extent_m=floor_extent(gt, reach))
    renderer = Renderer(w_obj, camera, T_body_cam, cfg.render, seed=world_seed)

    # frame times over the span that has both ground truth and real sensor data
    sensed = [m.t_ns for m in real if m.sensor is not Sensor.GROUND_TRUTH]
    t_lo = max(int(gt.t_ns[0]), min(sensed, default=int(gt.t_ns[0])))
    t_hi = min(int(gt.t_ns[-1]), max(sensed, default=int(gt.t_ns[-1])))
    step_ns = 1e9 / cfg.camera.rate_hz
    frame_t = t_lo + np.round(np.arange(int(np.floor((t_hi - t_lo) / step_ns)) + 1) * step_ns).astype(np.int64)
    T_wb = poses_at(gt, frame_t)
    cam_z = (T_wb @ T_body_cam)[:, 2, 3]
    ok = cam_z >= min_camera_height_m
    frame_t, T_wb = frame_t[ok], T_wb[ok]

    rates = {**src_rates, Sensor.CAMERA.value: cfg.camera.rate_hz}
    meta = LogMeta(camera=camera, T_body_cam=T_body_cam, rates_hz=rates, streams=(),
                   source=f"fgslam simulate --augment {__version__} (seed {seed}) of: {src_text}",
                   scenario=f"augment:{Path(source).name}",
                   extra={"seed": seed, "augmented_from": str(source), "augmented_reader": name,
                          "camera_model": cfg.camera.model, "rendered_camera": True,
                          "min_camera_height_m": float(min_camera_height_m)})
    with LogWriter(out, meta, png_compression=cfg.png_compression, overwrite=overwrite) as w:
        for m in real:
            w.write(m)

        pose_at = pose_interpolator(gt) if renderer.has_motion_effects else None

        def render_one(i: int) -> int:
            t_ns = int(frame_t[i])
            if pose_at is not None:
                img = renderer.render_frame(pose_at, t_ns / 1e9)
            else:
                img = renderer.render(T_wb[i], t_ns / 1e9)
            w.write_image_file(t_ns, img)
            return t_ns

        with ThreadPoolExecutor(max_workers=cfg.workers) as pool:
            for k, t_ns in enumerate(pool.map(render_one, range(len(frame_t)))):
                w.write_camera_row(t_ns)
                if progress is not None:
                    progress(k + 1, len(frame_t))
        counts = {s.value: n for s, n in w.counts.items()}
    if reference is not None and len(reference):
        write_tum(Path(out) / REFERENCE_FILE, reference)
    return AugmentResult(path=Path(out), source=str(source), frames=len(frame_t), counts=counts,
                         duration_s=(t_hi - t_lo) / 1e9, wall_s=time.perf_counter() - t0)



def augment_command(source: Path, out: Path, *, seed: int, config_path: Path | None, camera: str | None,
                    distortion: bool, overwrite: bool, quiet: bool,
                    flags: dict[str, Any] | None = None) -> AugmentResult:
    """What ``fgslam simulate --augment`` runs: the user's ``sim`` config and flags (``flags``: ``sim`` keys such as
    ``{"render": {"exposure_ms": 8.0}}``), a progress bar, a summary."""
    import typer

    from fgslam.config import Config, dump_config, merge, user_section
    from fgslam.progress import progress_bar

    cfg = merge(SimConfig(), user_section(config_path, "sim"), "sim")
    if camera is not None:
        cfg = merge(cfg, {"camera": {"model": camera}}, "sim")
    if distortion:
        cfg = merge(cfg, {"camera": {"distortion": True}}, "sim")
    if flags:
        cfg = merge(cfg, flags, "sim")
    with progress_bar("augment", Path(source).name, quiet) as progress:
        res = augment(source, out, seed=seed, config=cfg, overwrite=overwrite, progress=progress)
    dump_config(Config(sim=cfg), Path(out) / "config.yaml")
    if not quiet:
        counts = ", ".join(f"{k} {v}" for k, v in res.counts.items())
        typer.echo(f"wrote {res.path} (augmented {res.source}, seed {seed}, {res.duration_s:.1f} s): {counts}; "
                   f"{res.wall_s:.1f} s wall")
    return res
__all__ = ["AugmentResult", "augment", "augment_command", "floor_extent", "pose_interpolator", "poses_at"]
