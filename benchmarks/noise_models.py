"""Noise models of the real AR.Drone 2.0 sensors, estimated on the TU Delft flight against OptiTrack.

Prints JSON: navdata body-velocity scale / bias / noise (fast part and correlation time) per axis, onboard altitude
(``altd``) offset and noise against mocap height, roll / pitch offset and noise and yaw drift against mocap, and
the static OptiTrack-z and gyro noise, each next to the simulator default it corresponds to
(:class:`fgslam.sim.sensors.SensorModelConfig`). Only samples in flight (``altd`` > 0.2 m) are used.

Usage: ``python3 benchmarks/noise_models.py [--datasets DIR] [--out results/noise_models.json]``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.spatial.transform import Rotation

from fgslam.io.tud import TudFlightReader, read_noise_tests
from fgslam.sim.sensors import SensorModelConfig
from fgslam.types import Sensor

REPO = Path(__file__).resolve().parents[1]
FLYING_ALTD_M = 0.2
SLOW_WINDOW_S = 1.0


def _corr_time_s(x: np.ndarray, dt_s: float) -> float:
    """Lag at which the autocorrelation of ``x`` first falls below 1/e."""
    x = x - x.mean()
    n = len(x)
    f = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:n]
    ac /= ac[0]
    below = np.nonzero(ac < math.exp(-1.0))[0]
    return float(below[0] * dt_s) if len(below) else float("nan")


def _split(res: np.ndarray, dt_s: float) -> tuple[float, float]:
    """(std of the slow part (1 s moving mean), std of the fast remainder)."""
    slow = uniform_filter1d(res, max(1, int(SLOW_WINDOW_S / dt_s)), mode="nearest")
    return float(slow.std()), float((res - slow).std())


def flight_models(reader: TudFlightReader) -> dict[str, Any]:
    """Navdata, altitude and attitude errors of the flight against OptiTrack."""
    gt = reader.ground_truth()
    assert gt is not None
    t_gt = gt.t_ns / 1e9
    t_nav = reader.times(Sensor.NAVDATA) / 1e9
    nav = reader.values(Sensor.NAVDATA)
    R = Rotation.from_quat(gt.quats_wxyz, scalar_first=True)
    v_world = uniform_filter1d(np.gradient(gt.positions_m, t_gt, axis=0), 12, axis=0)  # 0.1 s smoothing
    v_body = R.inv().apply(v_world)
    inside = (t_nav >= t_gt[0]) & (t_nav <= t_gt[-1])
    fly = inside & (nav[:, 6] > FLYING_ALTD_M)
    tn = t_nav[fly]
    dt = float(np.median(np.diff(tn)))
    out: dict[str, Any] = {"samples_in_flight": int(fly.sum()), "flight_s": float(tn[-1] - tn[0]),
                           "navdata_rate_hz": 1.0 / dt}
    vel: dict[str, Any] = {}
    for i, axis in enumerate(("vx", "vy")):
        m = np.interp(tn, t_gt, v_body[:, i])
        y = nav[fly, i]
        A = np.stack([m, np.ones_like(m)], axis=1)
        (scale, bias), *_ = np.linalg.lstsq(A, y, rcond=None)
        res = y - (scale * m + bias)
        slow, fast = _split(res, dt)
        cross = np.interp(tn, t_gt, v_body[:, 1 - i])
        vel[axis] = {"scale": float(scale), "bias_mps": float(bias), "residual_std_mps": float(res.std()),
                     "slow_std_mps": slow, "fast_std_mps": fast, "correlation_time_s": _corr_time_s(res, dt),
                     "corr_with_mocap": float(np.corrcoef(m, y)[0, 1]),
                     "corr_with_other_axis": float(np.corrcoef(cross, y)[0, 1]),
                     "error_std_unit_scale_mps": float((y - m).std())}
    vel["vz_reported_zero"] = bool(np.all(nav[:, 2] == 0.0))
    out["navdata_velocity"] = vel
    z = np.interp(tn, t_gt, gt.positions_m[:, 2])
    alt_err = nav[fly, 6] - z
    slow, fast = _split(alt_err, dt)
    out["altitude_altd"] = {"offset_m": float(alt_err.mean()), "std_m": float(alt_err.std()), "slow_std_m": slow,
                            "fast_std_m": fast, "corr_with_mocap_z": float(np.corrcoef(z, nav[fly, 6])[0, 1])}
    eul = R.as_euler("ZYX")  # yaw, pitch, roll
    att: dict[str, Any] = {}
    for col, name, k in ((3, "roll", 2), (4, "pitch", 1)):
        e = np.degrees(nav[fly, col] - np.interp(tn, t_gt, eul[:, k]))
        slow_d, fast_d = _split(e, dt)
        att[name] = {"offset_deg": float(e.mean()), "std_deg": float(e.std()), "slow_std_deg": slow_d,
                     "fast_std_deg": fast_d}
    yaw_err = np.unwrap(nav[fly, 5]) - np.interp(tn, t_gt, np.unwrap(eul[:, 0]))
    rate, _ = np.polyfit(tn - tn[0], np.degrees(yaw_err), 1)
    d1 = np.degrees(np.diff(yaw_err))
    att["yaw"] = {"drift_rate_deg_per_s": float(rate), "total_drift_deg": float(np.degrees(yaw_err[-1] - yaw_err[0])),
                  "jumps_over_1deg": int(np.sum(np.abs(d1) > 1.0)),
                  "fast_std_deg": _split(np.degrees(yaw_err - yaw_err.mean()), dt)[1]}
    out["attitude"] = att
    imu = reader.values(Sensor.IMU)[fly]
    out["imu_in_flight"] = {"accel_mean_mps2": imu[:, 3:].mean(0).tolist(),
                            "gyro_std_radps": imu[:, :3].std(0).tolist()}
    ref = reader.reference()
    if ref is not None:
        out["driver_odometry_path_m"] = ref.path_length_m()
        out["mocap_path_m"] = gt.path_length_m()
    return out


def static_models(folder: Path) -> dict[str, Any]:
    """OptiTrack z noise and AR.Drone gyro noise from the static recordings."""
    rec = read_noise_tests(folder)
    z = rec["optitrackNoiseTest.z"]
    tz = rec["optitrackNoiseTest.time"]
    out: dict[str, Any] = {"optitrack_z": {"std_m": float(np.std(z - np.polyval(np.polyfit(tz, z, 1), tz))),
                                           "rate_hz": float(1.0 / np.median(np.diff(tz))), "samples": len(z)}}
    gyro: dict[str, Any] = {}
    for key in ("x", "x1", "x2"):
        x = rec[f"ardroneImuNoiseTest.{key}"]
        t = rec["ardroneImuNoiseTest.time" + key[1:]]
        fs = float(1.0 / np.median(np.diff(t)))
        std = float(np.std(x))
        gyro[key] = {"mean_radps": float(np.mean(x)), "std_radps": std, "rate_hz": fs,
                     "noise_density_radps_per_sqrt_hz": std / math.sqrt(fs), "samples": len(x)}
    out["gyro"] = gyro
    return out


def defaults() -> dict[str, Any]:
    """The simulator defaults these figures correspond to."""
    c = SensorModelConfig()
    return {
        "navdata_vx_bias_std_mps": c.navdata_vx_bias_std_mps, "navdata_vy_bias_std_mps": c.navdata_vy_bias_std_mps,
        "navdata_vel_noise_std_mps": c.navdata_vel_noise_std_mps, "navdata_vel_noise_tau_s": c.navdata_vel_noise_tau_s,
        "navdata_vel_scale_error_std": c.navdata_vel_scale_error_std,
        "navdata_altitude_noise_std_m": c.navdata_altitude_noise_std_m,
        "navdata_altitude_offset_m": c.navdata_altitude_offset_m,
        "ahrs_roll_pitch_noise_std_deg": math.degrees(c.ahrs_roll_pitch_noise_std_rad),
        "ahrs_roll_pitch_bias_std_deg": math.degrees(c.ahrs_roll_pitch_bias_std_rad),
        "ahrs_yaw_drift_rate_std_deg_per_s": math.degrees(c.ahrs_yaw_drift_rate_std_radps),
        "sonar_noise_std_m": c.sonar_noise_std_m,
        "imu_gyro_noise_density_radps_per_sqrt_hz": c.imu_gyro_noise_density_radps_per_sqrt_hz,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datasets", type=Path, default=REPO.parent / "shared" / "datasets")
    ap.add_argument("--out", type=Path, default=None, help="Also write the JSON here.")
    args = ap.parse_args()
    folder = args.datasets / "ardrone2_tud_optitrack"
    reader = TudFlightReader(folder / "getExpData10_29_25.mat")
    result = {"flight": flight_models(reader), "static": static_models(folder), "sim_defaults": defaults()}
    text = json.dumps(result, indent=2)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
