"""``fgslam simulate --sensors-from LOG``: simulated AR.Drone sensors along a real recording's ground truth.

The reverse of ``--augment``: the recording's real camera frames (images and stamps) and its ground truth are
copied unchanged; navdata (body velocities with the navdata bias/noise model, AHRS roll/pitch/yaw, onboard
altitude), the sonar range and the attitude stream are synthesized from the ground truth by
:func:`fgslam.sim.sensors.simulate_sensors` (``sim.sensors``, from ``--noise-profile``), over a flat floor at
z = 0 of the recording's world. Any other stream of the recording (a real IMU, real navdata) is left out.

Motion capture is quantised (0.5 mm on the CityU flight) and sampled fast, so its derivative is noisy: the
trajectory the sensors are sampled on is the ground truth averaged over :data:`SMOOTH_WINDOW_S` and resampled
at :data:`RESAMPLE_HZ` before its spline is differentiated.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fgslam import __version__
from fgslam.config import SimConfig, merge
from fgslam.errors import ConfigError, FgslamError
from fgslam.io.logformat import LogMeta, LogWriter
from fgslam.sim.sensors import SensorStreams, noise_profile, simulate_sensors
from fgslam.sim.trajectory import SimTrajectory
from fgslam.types import Measurement, Sensor, Trajectory

# box average of the ground-truth position before differentiation: removes mocap quantisation, keeps flight motion
SMOOTH_WINDOW_S = 0.04
# rate of the smoothed trajectory the spline runs through
RESAMPLE_HZ = 100.0


@dataclass
class SensorsFromResult:
    """What :func:`sensors_from` wrote."""

    path: Path
    source: str
    counts: dict[str, int]
    duration_s: float
    wall_s: float


def smoothed_trajectory(gt: Trajectory, window_s: float = SMOOTH_WINDOW_S,
                        rate_hz: float = RESAMPLE_HZ) -> SimTrajectory:
    """The ground truth as a :class:`SimTrajectory` (time 0 at its first sample): positions box-averaged over
    ``window_s`` (shorter at the ends), orientations slerped, both resampled at ``rate_hz``."""
    from scipy.spatial.transform import Rotation, Slerp

    t_s = (gt.t_ns - gt.t_ns[0]) / 1e9
    grid = np.arange(0.0, t_s[-1], 1.0 / rate_hz)
    grid = np.append(grid, t_s[-1]) if t_s[-1] - grid[-1] > 1e-6 else grid
    # running integral of position: its difference over a window / the window's length is the window mean
    p = gt.positions_m
    integral = np.vstack([np.zeros((1, 3)),
                          np.cumsum(0.5 * (p[1:] + p[:-1]) * np.diff(t_s)[:, None], axis=0)])
    lo = np.clip(grid - window_s / 2, t_s[0], t_s[-1])
    hi = np.clip(grid + window_s / 2, t_s[0], t_s[-1])
    span = hi - lo
    mean = np.stack([(np.interp(hi, t_s, integral[:, i]) - np.interp(lo, t_s, integral[:, i]))
                     / np.where(span > 0, span, 1.0) for i in range(3)], axis=1)
    point = np.stack([np.interp(grid, t_s, p[:, i]) for i in range(3)], axis=1)
    mean = np.where((span > 0)[:, None], mean, point)
    rot = Slerp(t_s, Rotation.from_quat(gt.quats_wxyz, scalar_first=True))(grid)
    return SimTrajectory.from_samples(grid, mean, rot, name=gt.name)


def _shifted(streams: SensorStreams, t0_ns: int) -> list[Measurement]:
    """Navdata, sonar and attitude of ``streams`` (times from 0) on the recording's clock."""
    out = []
    for m in streams.measurements():
        if m.sensor in (Sensor.NAVDATA, Sensor.ALTITUDE, Sensor.ATTITUDE):
            out.append(Measurement(m.t_ns + t0_ns, m.sensor, m.data))
    return out


def sensors_from(source: str | Path, out: str | Path, *, seed: int = 0, config: SimConfig | None = None,
                 fmt: str | None = None, overwrite: bool = False) -> SensorsFromResult:
    """Copy the camera and ground truth of ``source`` (a log, or any recording ``fgslam convert`` reads) to ``out``
    and add navdata, sonar altitude and attitude simulated along its ground truth with ``config.sensors``."""
    from fgslam.io.convert import open_recording

    t0 = time.perf_counter()
    cfg = config or SimConfig()
    if cfg.sensors.imu_enabled:
        raise ConfigError("sim.sensors.imu_enabled: --sensors-from simulates navdata, sonar and attitude only")
    name, reader = open_recording(source, fmt)
    with reader:
        gt = reader.ground_truth()
        if gt is None or len(gt) < 2:
            raise FgslamError(f"{source}: no ground truth to simulate sensors from (--sensors-from needs one)")
        streams = tuple(getattr(reader, "streams", ()))
        if Sensor.CAMERA not in streams:
            raise FgslamError(f"{source}: no camera frames to keep (--sensors-from copies the real camera)")
        src_meta = getattr(reader, "meta", None)
        camera = src_meta.camera if src_meta is not None else getattr(reader, "camera", None)
        T_body_cam = np.asarray(src_meta.T_body_cam if src_meta is not None
                                else getattr(reader, "T_body_cam", np.eye(4)))
        src_rates = dict(src_meta.rates_hz) if src_meta is not None else dict(getattr(reader, "rates_hz", dict)())
        src_text = (src_meta.source if src_meta is not None else getattr(reader, "source", "")) or str(source)

        traj = smoothed_trajectory(gt)
        rng = np.random.default_rng(np.random.SeedSequence(seed))
        sim = simulate_sensors(traj, lambda x, y: np.zeros_like(np.asarray(x, dtype=float)), cfg.sensors, rng)
        synthetic = _shifted(sim, int(gt.t_ns[0]))
        s = cfg.sensors
        rates = {k: v for k, v in src_rates.items() if k in (Sensor.CAMERA.value, Sensor.GROUND_TRUTH.value)}
        rates.update({Sensor.NAVDATA.value: s.navdata_rate_hz, Sensor.ALTITUDE.value: s.altitude_rate_hz,
                      Sensor.ATTITUDE.value: s.attitude_rate_hz})
        meta = LogMeta(camera=camera, T_body_cam=T_body_cam, rates_hz=rates, streams=(),
                       source=f"fgslam simulate --sensors-from {__version__} (seed {seed}) of: {src_text}",
                       scenario=f"sensors-from:{Path(source).name}",
                       extra={"seed": seed, "sensors_from": str(source), "sensors_from_reader": name,
                              "noise_profile": cfg.noise_profile, "simulated_sensors": True,
                              "smooth_window_s": SMOOTH_WINDOW_S})
        with LogWriter(out, meta, png_compression=cfg.png_compression, overwrite=overwrite) as w:
            real = reader.stream((Sensor.CAMERA, Sensor.GROUND_TRUTH))  # type: ignore[call-arg]
            # both are time-ordered: merge them by time (ties: the real sample first)
            pending = iter(synthetic)
            nxt = next(pending, None)
            for m in real:
                while nxt is not None and nxt.t_ns < m.t_ns:
                    w.write(nxt)
                    nxt = next(pending, None)
                w.write(m)
            while nxt is not None:
                w.write(nxt)
                nxt = next(pending, None)
            counts = {k.value: n for k, n in w.counts.items()}
    return SensorsFromResult(path=Path(out), source=str(source), counts=counts, duration_s=traj.duration_s,
                             wall_s=time.perf_counter() - t0)


def sensors_config(config_path: Path | None, profile: str | None) -> SimConfig:
    """The user's ``sim`` config with the sensor model of ``profile`` (else the config's ``noise_profile``) under
    the config's own ``sim.sensors`` keys."""
    from fgslam.config import user_section

    user = user_section(config_path, "sim")
    name = profile or user.get("noise_profile", "default")
    cfg = merge(SimConfig(), {k: v for k, v in user.items() if k != "sensors"}, "sim")
    cfg = merge(cfg, {"noise_profile": name}, "sim")  # validates the name
    try:
        cfg = dataclasses.replace(cfg, sensors=noise_profile(name))
    except ValueError as exc:
        raise ConfigError(f"sim.sensors: {exc}") from None
    if "sensors" in user:
        cfg = merge(cfg, {"sensors": user["sensors"]}, "sim")
    return cfg


def sensors_from_command(source: Path, out: Path, *, seed: int, config_path: Path | None, profile: str | None,
                         overwrite: bool, quiet: bool) -> SensorsFromResult:
    """What ``fgslam simulate --sensors-from`` runs: the config, the simulation, a summary line."""
    import typer

    from fgslam.config import Config, dump_config

    cfg = sensors_config(config_path, profile)
    res = sensors_from(source, out, seed=seed, config=cfg, overwrite=overwrite)
    dump_config(Config(sim=cfg), Path(out) / "config.yaml")
    if not quiet:
        counts = ", ".join(f"{k} {v}" for k, v in res.counts.items())
        typer.echo(f"wrote {res.path} (sensors from {res.source}, seed {seed}, {cfg.noise_profile} noise, "
                   f"{res.duration_s:.1f} s): {counts}; {res.wall_s:.1f} s wall")
    return res


__all__ = ["RESAMPLE_HZ", "SMOOTH_WINDOW_S", "SensorsFromResult", "sensors_config", "sensors_from",
           "sensors_from_command", "smoothed_trajectory"]
