"""Sensor models of a simulated AR.Drone 2.0: navdata, ultrasonic altitude, attitude, IMU, ground truth.

Everything is vectorised over the samples of a stream and deterministic for a given
:class:`numpy.random.Generator`. Each stream draws from its own child generator
(``rng.spawn``), so enabling the IMU or changing one stream's rate leaves the others' noise
unchanged.

Default magnitudes (see :class:`SensorModelConfig`) follow the 2016 thesis (Appendix B: navdata
velocity drift "1 cm/s and 6 cm/s" in x and y, a non-deterministic yaw drift, roll/pitch that
hold in flight) and were checked against the real AR.Drone 2.0 flight with OptiTrack in
``datasets/ardrone2_tud_optitrack`` (navdata-minus-mocap body velocity error std 0.036 / 0.049
m/s on x / y including slow error, about 0.01 m/s of it fast; altd-minus-mocap z offset -3 cm,
std 1.1 cm, about 3 mm fast; roll/pitch fast noise 0.07-0.09 deg, pitch offset 0.8 deg; yaw drift
-0.57 deg/s on average with jumps; static gyro noise 6.7e-4 rad/s at 200 Hz; static accel noise
0.03 m/s^2 on x).

Noise profiles (:func:`noise_profile`, ``sim.noise_profile``) make the simulated sensors differ from the
estimator's model: ``default`` (the fields' defaults), ``tud`` (:meth:`SensorModelConfig.tud_flight_2020`) and
``harsh`` (:meth:`SensorModelConfig.harsh`: every noise std, bias std and drift rate of :data:`HARSH_DOUBLED`
doubled, plus bias jumps). Bias jumps (``bias_jump_rate_hz`` > 0) step the navdata velocity bias, the AHRS
roll/pitch bias and yaw, and the sonar offset (the sonar range and the onboard altitude alike) by
``N(0, *_jump_std^2)`` at Poisson times, each term at its own; they come from a child generator of their own, so
a config without jumps draws exactly what it drew before. :func:`jitter_stamps` perturbs stamps
(``sim.time_jitter_ms``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.signal import lfilter

from fgslam.geometry import quat_wxyz_from_rot, wrap_angle
from fgslam.sim.trajectory import SimTrajectory
from fgslam.types import (
    Attitude,
    GroundTruthPose,
    Imu,
    Measurement,
    Navdata,
    Sensor,
    SonarAltitude,
)

SurfaceHeightFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``surface_height(x_m, y_m) -> z_m`` of whatever is below (floor 0, box tops), vectorised."""

NAVDATA_COLUMNS = ("vx_mps", "vy_mps", "vz_mps", "roll_rad", "pitch_rad", "yaw_rad", "altitude_m",
                   "battery_pct", "state")
IMU_COLUMNS = ("wx_radps", "wy_radps", "wz_radps", "ax_mps2", "ay_mps2", "az_mps2")
GROUNDTRUTH_COLUMNS = ("px_m", "py_m", "pz_m", "qw", "qx", "qy", "qz")


@dataclass(frozen=True)
class SensorModelConfig:
    """Rates and noise of every simulated stream (SI units, named in the field names).

    Navdata velocities are body-frame (FLU) horizontal velocities plus a first-order Gauss-Markov
    bias (steady-state std ``navdata_v{x,y}_bias_std_mps``, time constant
    ``navdata_vel_bias_tau_s``: over a 10 s flight it is mostly the offset drawn at the start) plus
    noise (white when ``navdata_vel_noise_tau_s`` is 0, else first-order low-passed with that time
    constant and the same std), all after multiplying the true velocity by a per-flight, per-axis
    scale factor ``1 + N(0, navdata_vel_scale_error_std^2)`` (optical-flow scale error). Angles
    come from one AHRS error model shared by navdata and the attitude stream: a constant roll/pitch
    bias plus white noise, and a yaw drift that starts at a random rate and whose rate random-walks.
    ``altitude_m`` in navdata is the onboard estimate: the tilt-compensated sonar height above the
    surface below, low-passed, without outliers, plus ``navdata_altitude_offset_m``. The sonar
    stream is the raw range along the body -z axis.
    """

    # gravity: the standard 9.81 m/s^2
    gravity_mps2: float = 9.81
    # navdata rate: 200 Hz, as ardrone_autonomy's realtime_navdata delivers it
    navdata_rate_hz: float = 200.0
    # std of the navdata velocity bias on body x: the thesis's 1 cm/s drift (Appendix B)
    navdata_vx_bias_std_mps: float = 0.01
    # the same on body y: the thesis's 6 cm/s drift (Appendix B)
    navdata_vy_bias_std_mps: float = 0.06
    # time constant of that Gauss-Markov bias: long, over one flight it is mostly the offset drawn at the start
    navdata_vel_bias_tau_s: float = 60.0
    # navdata velocity noise std: about the TU Delft flight's residual against OptiTrack (0.024-0.033 m/s)
    navdata_vel_noise_std_mps: float = 0.025
    # correlation time of that noise (0 = white): white by default; TU Delft's is 0.15 s (tud_flight_2020)
    navdata_vel_noise_tau_s: float = 0.0
    # per-flight, per-axis velocity scale error std (optical flow): 0 by default; TU Delft's 0.15 (tud_flight_2020)
    navdata_vel_scale_error_std: float = 0.0
    # navdata vz noise std (initial value)
    navdata_vz_noise_std_mps: float = 0.02
    # report vz as exactly 0, as real AR.Drone logs do (tud_flight_2020 sets it); off: a simulated vz
    navdata_vz_reports_zero: bool = False
    # time constant of the onboard altitude's low-pass: about altd's 90 ms lag behind OptiTrack (TU Delft)
    navdata_altitude_lowpass_tau_s: float = 0.1
    # onboard altitude noise std: about the fast part of altd's error on the TU Delft flight (3 mm)
    navdata_altitude_noise_std_m: float = 0.003
    # onboard altitude offset: 0 by default (TU Delft altd: -3 cm, the back-end's sonar_offset_m)
    navdata_altitude_offset_m: float = 0.0
    # battery at the start (%): a charged battery
    navdata_battery_start_pct: float = 95.0
    # battery drain (%/s): empty after about 13 min, the order of an AR.Drone 2.0 flight
    navdata_battery_drain_pct_per_s: float = 0.12
    # navdata drone state: 3, flying (ardrone_autonomy's state codes)
    navdata_state: int = 3
    # rate of the attitude stream (the onboard AHRS, also the navdata angles; initial value)
    attitude_rate_hz: float = 50.0
    # AHRS roll/pitch white noise std: 0.1 deg, about the TU Delft flight's fast 0.07-0.09 deg
    ahrs_roll_pitch_noise_std_rad: float = math.radians(0.1)
    # std of the constant roll/pitch bias of a flight: the thesis's 0.34 deg flat-trim roll error (Table B.1)
    ahrs_roll_pitch_bias_std_rad: float = math.radians(0.3)
    # AHRS yaw white noise std: as roll/pitch
    ahrs_yaw_noise_std_rad: float = math.radians(0.1)
    # std of the yaw offset at the start: 0, the first yaw is the world's heading
    ahrs_yaw_initial_offset_std_rad: float = 0.0
    # std of the initial yaw drift rate: the thesis's non-deterministic yaw drift (Appendix B; initial value)
    ahrs_yaw_drift_rate_std_radps: float = math.radians(0.3)
    # random walk of that drift rate (initial value)
    ahrs_yaw_drift_rate_random_walk_radps_per_sqrt_s: float = math.radians(0.02)
    # rate of the ultrasonic range finder (altitude.csv): the AR.Drone 2.0 ultrasound's 25 Hz
    altitude_rate_hz: float = 25.0
    # sonar range noise std: about altd's error std against OptiTrack on the TU Delft flight (1.1 cm)
    sonar_noise_std_m: float = 0.01
    # constant error of every sonar range (m): a mounting offset or the speed of sound; 0 by default
    sonar_bias_m: float = 0.0
    # share of sonar readings that are outliers (echoes; initial value)
    sonar_outlier_probability: float = 0.01
    # shortest sonar range; below it the sonar reads nothing (initial value)
    sonar_min_range_m: float = 0.05
    # longest sonar range: the AR.Drone ultrasound's 6 m
    sonar_max_range_m: float = 6.0
    # simulate an IMU stream (imu0): off, the AR.Drone back-ends do not need one
    imu_enabled: bool = False
    # IMU rate: 200 Hz, as the AR.Drone's /ardrone/imu (198 Hz on the TU Delft flight) and EuRoC's ADIS16448
    imu_rate_hz: float = 200.0
    # gyro white noise density: between the TU Delft AR.Drone's 5e-5 and the ADIS16448's 1.7e-4
    imu_gyro_noise_density_radps_per_sqrt_hz: float = 1.0e-4
    # std of the gyro bias at the start (initial value)
    imu_gyro_bias_std_radps: float = 0.005
    # gyro bias random walk: about the ADIS16448's 1.9e-5 (EuRoC)
    imu_gyro_bias_random_walk_radps2_per_sqrt_hz: float = 2.0e-5
    # accelerometer white noise density: the ADIS16448's (EuRoC)
    imu_accel_noise_density_mps2_per_sqrt_hz: float = 2.0e-3
    # std of the accelerometer bias at the start (initial value)
    imu_accel_bias_std_mps2: float = 0.1
    # accelerometer bias random walk: the ADIS16448's (EuRoC)
    imu_accel_bias_random_walk_mps3_per_sqrt_hz: float = 3.0e-3
    # ground-truth rate: OptiTrack's 120 Hz on the TU Delft flight
    groundtruth_rate_hz: float = 120.0
    # mean rate of bias jumps (1/s, Poisson, each error term at its own times): 0, the biases never jump
    bias_jump_rate_hz: float = 0.0
    # std of a jump of the navdata velocity bias (each of x, y): 0, as the jumps are off (harsh: 0.05)
    navdata_vel_bias_jump_std_mps: float = 0.0
    # std of a jump of the AHRS roll/pitch bias: 0 (harsh: 0.5 deg)
    ahrs_roll_pitch_bias_jump_std_rad: float = 0.0
    # std of a jump of the AHRS yaw (the TU Delft yaw drifts "with jumps"): 0 (harsh: 2 deg)
    ahrs_yaw_jump_std_rad: float = 0.0
    # std of a jump of the sonar offset (sonar range and onboard altitude): 0 (harsh: 5 cm)
    sonar_bias_jump_std_m: float = 0.0

    @classmethod
    def tud_flight_2020(cls, **overrides: Any) -> SensorModelConfig:
        """Navdata errors as measured on the TU Delft AR.Drone 2.0 flight with OptiTrack (2020-10-29).

        Against mocap the navdata velocities there had a 0.75 / 0.85 scale on x / y, a slow error of
        about 0.007 m/s std and a residual of 0.024 / 0.033 m/s correlated over about 0.15 s, vz
        reported as 0, and a yaw drift averaging -0.57 deg/s. This preset models that flight more
        closely than the thesis-based defaults; ``overrides`` replace any field.
        """
        measured: dict[str, Any] = dict(
            navdata_vx_bias_std_mps=0.007, navdata_vy_bias_std_mps=0.007, navdata_vel_noise_std_mps=0.03,
            navdata_vel_noise_tau_s=0.15, navdata_vel_scale_error_std=0.15, navdata_vz_reports_zero=True,
            ahrs_yaw_drift_rate_std_radps=math.radians(0.6), ahrs_roll_pitch_bias_std_rad=math.radians(0.8),
        )
        measured.update(overrides)
        return cls(**measured)

    @classmethod
    def harsh(cls, **overrides: Any) -> SensorModelConfig:
        """Twice as bad as the defaults: every field of :data:`HARSH_DOUBLED` (noise stds, bias stds, drift rates,
        outlier share) doubled, and bias jumps about every 5 s per error term (navdata velocity 5 cm/s, AHRS
        roll/pitch 0.5 deg and yaw 2 deg, sonar 5 cm std). ``overrides`` replace any field."""
        default = cls()
        values: dict[str, Any] = {name: 2.0 * getattr(default, name) for name in HARSH_DOUBLED}
        values.update(bias_jump_rate_hz=0.2, navdata_vel_bias_jump_std_mps=0.05,
                      ahrs_roll_pitch_bias_jump_std_rad=math.radians(0.5), ahrs_yaw_jump_std_rad=math.radians(2.0),
                      sonar_bias_jump_std_m=0.05)
        values.update(overrides)
        return cls(**values)

    def __post_init__(self) -> None:
        for name in ("navdata_rate_hz", "attitude_rate_hz", "altitude_rate_hz", "imu_rate_hz", "groundtruth_rate_hz"):
            value = getattr(self, name)
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        signed = {"gravity_mps2", "navdata_altitude_offset_m", "navdata_battery_start_pct", "sonar_bias_m"}
        for name, value in vars(self).items():
            if isinstance(value, float) and name not in signed and not value >= 0.0:
                raise ValueError(f"{name} must be a non-negative number, got {value}")
        if not 0.0 <= self.sonar_outlier_probability <= 1.0:
            raise ValueError(f"sonar_outlier_probability must be in [0, 1], got {self.sonar_outlier_probability}")
        if not 0.0 <= self.sonar_min_range_m < self.sonar_max_range_m:
            raise ValueError("need 0 <= sonar_min_range_m < sonar_max_range_m")


HARSH_DOUBLED = (
    "navdata_vx_bias_std_mps", "navdata_vy_bias_std_mps", "navdata_vel_noise_std_mps", "navdata_vz_noise_std_mps",
    "navdata_altitude_noise_std_m", "ahrs_roll_pitch_noise_std_rad", "ahrs_roll_pitch_bias_std_rad",
    "ahrs_yaw_noise_std_rad", "ahrs_yaw_drift_rate_std_radps", "ahrs_yaw_drift_rate_random_walk_radps_per_sqrt_s",
    "sonar_noise_std_m", "sonar_outlier_probability", "imu_gyro_noise_density_radps_per_sqrt_hz",
    "imu_gyro_bias_std_radps", "imu_gyro_bias_random_walk_radps2_per_sqrt_hz",
    "imu_accel_noise_density_mps2_per_sqrt_hz", "imu_accel_bias_std_mps2",
    "imu_accel_bias_random_walk_mps3_per_sqrt_hz",
)
"""The :class:`SensorModelConfig` fields that the ``harsh`` profile doubles."""

NOISE_PROFILES = ("default", "tud", "harsh")
"""The names of ``sim.noise_profile`` / ``fgslam simulate --noise-profile``."""


def noise_profile(name: str, **overrides: Any) -> SensorModelConfig:
    """The sensor model of a noise profile (:data:`NOISE_PROFILES`); ValueError naming the known ones if unknown."""
    if name == "default":
        return SensorModelConfig(**overrides)
    if name == "tud":
        return SensorModelConfig.tud_flight_2020(**overrides)
    if name == "harsh":
        return SensorModelConfig.harsh(**overrides)
    raise ValueError(f"unknown noise profile {name!r} (known: {', '.join(NOISE_PROFILES)})")


@dataclass
class SensorStreams:
    """Simulated streams as numpy arrays; ``*_t_ns`` are int64 nanoseconds from the trajectory start.

    ``navdata`` columns are :data:`NAVDATA_COLUMNS`, ``imu`` :data:`IMU_COLUMNS`, ``groundtruth``
    :data:`GROUNDTRUTH_COLUMNS` (``qw >= 0``). The remaining fields are the true error terms, for
    diagnostics and tests.
    """

    navdata_t_ns: np.ndarray
    navdata: np.ndarray
    altitude_t_ns: np.ndarray
    altitude_m: np.ndarray
    attitude_t_ns: np.ndarray
    attitude: np.ndarray
    imu_t_ns: np.ndarray | None
    imu: np.ndarray | None
    groundtruth_t_ns: np.ndarray
    groundtruth: np.ndarray
    navdata_vel_bias_mps: np.ndarray
    navdata_yaw_drift_rad: np.ndarray
    ahrs_roll_pitch_bias_rad: np.ndarray
    altitude_true_m: np.ndarray
    altitude_is_outlier: np.ndarray
    imu_gyro_bias_radps: np.ndarray | None = None
    imu_accel_bias_mps2: np.ndarray | None = None
    # times (s) of the bias jumps by error term ("navdata_vel", "ahrs_roll_pitch", "ahrs_yaw", "sonar"); none: {}
    bias_jump_times_s: dict[str, np.ndarray] = field(default_factory=dict)
    # the true navdata sample times when its stamps are jittered (jitter_stamps), else None
    navdata_true_t_ns: np.ndarray | None = None

    def measurements(self) -> list[Measurement]:
        """All samples as :class:`~fgslam.types.Measurement` records, merged in time order.

        Ties keep the stream order navdata, altitude, attitude, IMU, ground truth.
        """
        items: list[tuple[int, int, Measurement]] = []
        for t, row in zip(self.navdata_t_ns.tolist(), self.navdata.tolist(), strict=True):
            items.append((t, 0, Measurement(t, Sensor.NAVDATA, Navdata(*row[:8], int(row[8])))))
        for t, alt in zip(self.altitude_t_ns.tolist(), self.altitude_m.tolist(), strict=True):
            items.append((t, 1, Measurement(t, Sensor.ALTITUDE, SonarAltitude(alt))))
        for t, row in zip(self.attitude_t_ns.tolist(), self.attitude.tolist(), strict=True):
            items.append((t, 2, Measurement(t, Sensor.ATTITUDE, Attitude(*row))))
        if self.imu_t_ns is not None and self.imu is not None:
            for t, row in zip(self.imu_t_ns.tolist(), self.imu.tolist(), strict=True):
                items.append((t, 3, Measurement(t, Sensor.IMU, Imu(*row))))
        for t, row in zip(self.groundtruth_t_ns.tolist(), self.groundtruth.tolist(), strict=True):
            items.append((t, 4, Measurement(t, Sensor.GROUND_TRUTH, GroundTruthPose(*row))))
        items.sort(key=lambda it: (it[0], it[1]))
        return [m for _, _, m in items]


def sample_times(duration_s: float, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``k = 0..floor(duration * rate)``: times in seconds and ``t_ns = round(k * 1e9 / rate)``."""
    n = int(math.floor(duration_s * rate_hz + 1e-9)) + 1
    k = np.arange(n)
    t_ns = np.rint(k * (1e9 / rate_hz)).astype(np.int64)
    return k / rate_hz, t_ns


def gauss_markov(rng: np.random.Generator, n: int, dt_s: float, std: np.ndarray | float, tau_s: float,
                 dims: int = 1) -> np.ndarray:
    """Stationary first-order Gauss-Markov process, (n, dims): ``b[0] ~ N(0, std^2)``,
    ``b[k+1] = phi b[k] + sqrt(1 - phi^2) std w[k]`` with ``phi = exp(-dt / tau)``.

    ``tau_s == 0`` gives white noise of the same std.
    """
    std_arr = np.broadcast_to(np.asarray(std, dtype=float), (dims,))
    w = rng.standard_normal((n, dims))
    if tau_s <= 0.0 or n == 0:
        return w * std_arr
    phi = math.exp(-dt_s / tau_s)
    drive = w.copy()
    drive[1:] *= math.sqrt(1.0 - phi * phi)
    out = lfilter([1.0], [1.0, -phi], drive, axis=0)
    return out * std_arr


def jitter_stamps(t_ns: np.ndarray, std_ns: float, rng: np.random.Generator) -> np.ndarray:
    """Stamps ``t_ns`` (strictly increasing) plus Gaussian jitter of std ``std_ns``, kept non-negative and strictly
    increasing: the jittered stamps are sorted (a driver stamps samples in arrival order) and ties moved 1 ns
    apart. The jitter's std is ``std_ns`` when it is small against the sample period; sorting lowers it a little
    when it is not."""
    t = np.asarray(t_ns, dtype=np.int64)
    if std_ns <= 0.0 or len(t) == 0:
        return t.copy()
    out = np.sort(np.maximum(t + np.rint(rng.standard_normal(len(t)) * std_ns).astype(np.int64), 0))
    k = np.arange(len(out), dtype=np.int64)
    return np.maximum.accumulate(out - k) + k


def _jumps(rng: np.random.Generator, t0_s: float, t1_s: float, rate_hz: float, std: float,
           dims: int) -> tuple[np.ndarray, np.ndarray]:
    """Poisson jump times in ``(t0, t1]`` (sorted) and their ``N(0, std^2)`` sizes ``(n, dims)``."""
    n = int(rng.poisson(rate_hz * max(t1_s - t0_s, 0.0)))
    times = np.sort(t0_s + (t1_s - t0_s) * (1.0 - rng.random(n)))
    return times, rng.standard_normal((n, dims)) * std


def _steps_at(times: np.ndarray, sizes: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """The sum of the jumps at or before each of ``t_s``, ``(len(t_s), dims)``."""
    cum = np.vstack([np.zeros((1, sizes.shape[1])), np.cumsum(sizes, axis=0)])
    return cum[np.searchsorted(times, t_s, side="right")]


def _first_order_lowpass(x: np.ndarray, dt_s: float, tau_s: float) -> np.ndarray:
    """Discrete first-order low-pass, initialised at ``x[0]`` (no start-up transient)."""
    if tau_s <= 0.0 or len(x) == 0:
        return x.copy()
    alpha = 1.0 - math.exp(-dt_s / tau_s)
    y, _ = lfilter([alpha], [1.0, alpha - 1.0], x, zi=[(1.0 - alpha) * x[0]])
    return y


def sonar_range(traj: SimTrajectory, surface_height: SurfaceHeightFn, t_s: np.ndarray) -> np.ndarray:
    """True range (m) along the body -z axis from the body origin to the surface below.

    The surface height is looked up where the ray meets it (two fixed-point iterations, starting
    directly below the drone), and the range is ``(z - h) / cos(tilt)``. Returns +inf where the
    ray does not point down.
    """
    p = traj.position(t_s)
    down = -traj.rotation(t_s).as_matrix()[:, :, 2]
    cos_tilt = -down[:, 2]
    h = np.asarray(surface_height(p[:, 0], p[:, 1]), dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        rng_m = (p[:, 2] - h) / cos_tilt
        for _ in range(2):
            hit = p + rng_m[:, None] * down
            ok = np.isfinite(rng_m) & (rng_m > 0.0)
            h = np.where(ok, np.asarray(surface_height(hit[:, 0], hit[:, 1]), dtype=float), h)
            rng_m = (p[:, 2] - h) / cos_tilt
    return np.where(cos_tilt > 1e-6, rng_m, np.inf)


@dataclass(frozen=True)
class _AhrsErrors:
    """One realisation of the AHRS error on a fine time grid (the navdata grid)."""

    t_s: np.ndarray
    yaw_drift_rad: np.ndarray
    roll_pitch_bias_rad: np.ndarray
    # roll/pitch bias jumps: (times, sizes (n, 2)); yaw jumps are in yaw_drift_rad
    roll_pitch_jumps: tuple[np.ndarray, np.ndarray] | None = None

    def yaw_drift_at(self, t_s: np.ndarray) -> np.ndarray:
        return np.interp(t_s, self.t_s, self.yaw_drift_rad)

    def roll_pitch_bias_at(self, t_s: np.ndarray) -> np.ndarray:
        """Roll/pitch bias, (2,) without jumps, else (len(t_s), 2)."""
        if self.roll_pitch_jumps is None:
            return self.roll_pitch_bias_rad
        return self.roll_pitch_bias_rad + _steps_at(*self.roll_pitch_jumps, t_s)


def _ahrs_errors(config: SensorModelConfig, t_s: np.ndarray, rng: np.random.Generator) -> _AhrsErrors:
    n = len(t_s)
    dt = 1.0 / config.navdata_rate_hz
    bias = rng.standard_normal(2) * config.ahrs_roll_pitch_bias_std_rad
    offset = rng.standard_normal() * config.ahrs_yaw_initial_offset_std_rad
    rate0 = rng.standard_normal() * config.ahrs_yaw_drift_rate_std_radps
    rate_steps = rng.standard_normal(n) * (config.ahrs_yaw_drift_rate_random_walk_radps_per_sqrt_s * math.sqrt(dt))
    rate_steps[0] = 0.0
    rate = rate0 + np.cumsum(rate_steps)
    drift = offset + np.concatenate([[0.0], np.cumsum(rate[:-1]) * dt])
    return _AhrsErrors(t_s, drift, bias)


def _ahrs_angles(traj: SimTrajectory, t_s: np.ndarray, errors: _AhrsErrors, config: SensorModelConfig,
                 rng: np.random.Generator) -> np.ndarray:
    """(roll, pitch, yaw) as the onboard AHRS reports them at ``t_s``; yaw wrapped to [-pi, pi)."""
    euler = traj.euler(t_s)
    n = len(t_s)
    out = np.empty((n, 3))
    out[:, :2] = (euler[:, :2] + errors.roll_pitch_bias_at(t_s)
                  + rng.standard_normal((n, 2)) * config.ahrs_roll_pitch_noise_std_rad)
    out[:, 2] = wrap_angle(euler[:, 2] + errors.yaw_drift_at(t_s)
                           + rng.standard_normal(n) * config.ahrs_yaw_noise_std_rad)
    return out


def _random_walk_bias(rng: np.random.Generator, n: int, dt_s: float, initial_std: float,
                      rw_density: float) -> np.ndarray:
    """(n, 3) bias: ``N(0, initial_std^2)`` at the start plus a random walk of density ``rw_density``."""
    steps = rng.standard_normal((n, 3)) * (rw_density * math.sqrt(dt_s))
    steps[0] = rng.standard_normal(3) * initial_std
    return np.cumsum(steps, axis=0)


def simulate_sensors(traj: SimTrajectory, surface_height: SurfaceHeightFn, config: SensorModelConfig,
                     rng: np.random.Generator) -> SensorStreams:
    """Simulate every stream of ``config`` along ``traj`` over the surface ``surface_height``."""
    nav_rng, ahrs_rng, sonar_rng, att_rng, imu_rng = rng.spawn(5)
    g = config.gravity_mps2
    jump_times: dict[str, np.ndarray] = {}
    jumping = config.bias_jump_rate_hz > 0.0
    # a child of its own, spawned only with jumps: without them every other draw is what it was
    jump_rngs = rng.spawn(1)[0].spawn(4) if jumping else []

    # --- navdata
    nav_t, nav_t_ns = sample_times(traj.duration_s, config.navdata_rate_hz)
    n = len(nav_t)
    nav_dt = 1.0 / config.navdata_rate_hz
    v_body = traj.velocity_body(nav_t)
    vel_bias = gauss_markov(nav_rng, n, nav_dt, np.array([config.navdata_vx_bias_std_mps,
                                                          config.navdata_vy_bias_std_mps]),
                            config.navdata_vel_bias_tau_s, dims=2)
    vel_noise = gauss_markov(nav_rng, n, nav_dt, config.navdata_vel_noise_std_mps,
                             config.navdata_vel_noise_tau_s, dims=2)
    vz_noise = nav_rng.standard_normal(n) * config.navdata_vz_noise_std_mps
    vel_scale = 1.0 + nav_rng.standard_normal(2) * config.navdata_vel_scale_error_std
    ahrs = _ahrs_errors(config, nav_t, ahrs_rng)
    sonar_jumps: tuple[np.ndarray, np.ndarray] | None = None
    if jumping:
        t_end = float(nav_t[-1])
        rate = config.bias_jump_rate_hz
        vt, vs = _jumps(jump_rngs[0], 0.0, t_end, rate, config.navdata_vel_bias_jump_std_mps, 2)
        vel_bias = vel_bias + _steps_at(vt, vs, nav_t)
        rp = _jumps(jump_rngs[1], 0.0, t_end, rate, config.ahrs_roll_pitch_bias_jump_std_rad, 2)
        yt, ys = _jumps(jump_rngs[2], 0.0, t_end, rate, config.ahrs_yaw_jump_std_rad, 1)
        ahrs = _AhrsErrors(ahrs.t_s, ahrs.yaw_drift_rad + _steps_at(yt, ys, nav_t)[:, 0], ahrs.roll_pitch_bias_rad,
                           roll_pitch_jumps=rp)
        sonar_jumps = _jumps(jump_rngs[3], 0.0, t_end, rate, config.sonar_bias_jump_std_m, 1)
        jump_times = {"navdata_vel": vt, "ahrs_roll_pitch": rp[0], "ahrs_yaw": yt, "sonar": sonar_jumps[0]}
    nav_angles = _ahrs_angles(traj, nav_t, ahrs, config, nav_rng)
    p_nav = traj.position(nav_t)
    height = p_nav[:, 2] - np.asarray(surface_height(p_nav[:, 0], p_nav[:, 1]), dtype=float)
    altitude_est = (_first_order_lowpass(height, nav_dt, config.navdata_altitude_lowpass_tau_s)
                    + config.navdata_altitude_offset_m
                    + nav_rng.standard_normal(n) * config.navdata_altitude_noise_std_m)
    if sonar_jumps is not None:
        altitude_est = altitude_est + _steps_at(*sonar_jumps, nav_t)[:, 0]
    battery = np.maximum(np.floor(config.navdata_battery_start_pct - config.navdata_battery_drain_pct_per_s * nav_t),
                         0.0)
    navdata = np.empty((n, 9))
    navdata[:, 0:2] = v_body[:, :2] * vel_scale + vel_bias + vel_noise
    navdata[:, 2] = 0.0 if config.navdata_vz_reports_zero else v_body[:, 2] + vz_noise
    navdata[:, 3:6] = nav_angles
    navdata[:, 6] = altitude_est
    navdata[:, 7] = battery
    navdata[:, 8] = config.navdata_state

    # --- sonar
    alt_t, alt_t_ns = sample_times(traj.duration_s, config.altitude_rate_hz)
    m = len(alt_t)
    true_range = sonar_range(traj, surface_height, alt_t)
    meas = true_range + config.sonar_bias_m + sonar_rng.standard_normal(m) * config.sonar_noise_std_m
    if sonar_jumps is not None:
        meas = meas + _steps_at(*sonar_jumps, alt_t)[:, 0]
    outlier = sonar_rng.random(m) < config.sonar_outlier_probability
    short = sonar_rng.random(m) < 0.5
    u = sonar_rng.random(m)
    lo, hi = config.sonar_min_range_m, config.sonar_max_range_m
    capped = np.clip(true_range, lo, hi)
    spurious = np.where(short, lo + u * (capped - lo), capped + u * (hi - capped))
    altitude_m = np.clip(np.where(outlier, spurious, meas), lo, hi)

    # --- attitude stream (same AHRS realisation, its own white noise)
    att_t, att_t_ns = sample_times(traj.duration_s, config.attitude_rate_hz)
    attitude = _ahrs_angles(traj, att_t, ahrs, config, att_rng)

    # --- IMU
    imu_t_ns: np.ndarray | None = None
    imu: np.ndarray | None = None
    gyro_bias: np.ndarray | None = None
    accel_bias: np.ndarray | None = None
    if config.imu_enabled:
        imu_t, imu_t_ns = sample_times(traj.duration_s, config.imu_rate_hz)
        k = len(imu_t)
        imu_dt = 1.0 / config.imu_rate_hz
        gyro_bias = _random_walk_bias(imu_rng, k, imu_dt, config.imu_gyro_bias_std_radps,
                                      config.imu_gyro_bias_random_walk_radps2_per_sqrt_hz)
        accel_bias = _random_walk_bias(imu_rng, k, imu_dt, config.imu_accel_bias_std_mps2,
                                       config.imu_accel_bias_random_walk_mps3_per_sqrt_hz)
        sqrt_rate = math.sqrt(config.imu_rate_hz)
        specific_force_world = traj.acceleration_world(imu_t) + np.array([0.0, 0.0, g])
        imu = np.empty((k, 6))
        imu[:, 0:3] = (traj.angular_velocity_body(imu_t) + gyro_bias
                       + imu_rng.standard_normal((k, 3)) * config.imu_gyro_noise_density_radps_per_sqrt_hz * sqrt_rate)
        imu[:, 3:6] = (traj.rotation(imu_t).inv().apply(specific_force_world) + accel_bias
                       + imu_rng.standard_normal((k, 3)) * config.imu_accel_noise_density_mps2_per_sqrt_hz * sqrt_rate)

    # --- ground truth
    gt_t, gt_t_ns = sample_times(traj.duration_s, config.groundtruth_rate_hz)
    groundtruth = np.empty((len(gt_t), 7))
    groundtruth[:, 0:3] = traj.position(gt_t)
    groundtruth[:, 3:7] = quat_wxyz_from_rot(traj.rotation(gt_t).as_matrix())

    return SensorStreams(
        navdata_t_ns=nav_t_ns, navdata=navdata,
        altitude_t_ns=alt_t_ns, altitude_m=altitude_m,
        attitude_t_ns=att_t_ns, attitude=attitude,
        imu_t_ns=imu_t_ns, imu=imu,
        groundtruth_t_ns=gt_t_ns, groundtruth=groundtruth,
        navdata_vel_bias_mps=vel_bias, navdata_yaw_drift_rad=ahrs.yaw_drift_rad,
        ahrs_roll_pitch_bias_rad=ahrs.roll_pitch_bias_rad,
        altitude_true_m=true_range, altitude_is_outlier=outlier,
        imu_gyro_bias_radps=gyro_bias, imu_accel_bias_mps2=accel_bias, bias_jump_times_s=jump_times,
    )
