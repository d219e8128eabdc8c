"""The AR.Drone 2.0 as its on-board controller makes it fly: a first-order model of the response to ``AT*PCMD``.

The AR.Drone takes no position or velocity input: ``AT*PCMD`` (flag 1, progressive) sets a roll and a pitch
angle, a vertical speed and a yaw rate, each as a fraction in [-1, 1] of a configured maximum, and the drone's own
attitude and vertical-speed loops track them. With flag 0 (hover) the drone holds its velocity at zero with its
optical-flow estimate, so it drifts at that estimate's error. :class:`DroneDynamics` models this, in FLU/SI
(world z up, body x forward, y left, z up):

* roll and pitch follow their commanded angle as first-order lags (``attitude_tau_s``); the PCMD's
  ``roll`` > 0 banks right (FLU roll > 0), ``pitch`` < 0 lowers the nose (FLU pitch > 0, flies forward);
  the commanded angle is the PCMD value times ``euler_angle_max_rad`` (the SDK's ``control:euler_angle_max``,
  default 0.21 rad = 12 deg);
* the vertical speed follows ``gaz * control_vz_max_mps`` (SDK ``control:control_vz_max``, default 0.7 m/s)
  as a first-order lag (``vz_tau_s``);
* the yaw rate follows ``-yaw * control_yaw_radps`` (SDK ``control:control_yaw``, default 100 deg/s; PCMD
  ``yaw`` > 0 turns clockwise seen from above, a negative FLU yaw rate) as a first-order lag (``yaw_tau_s``);
* the horizontal acceleration is the thrust's tilt, ``g tan(pitch)`` forward and ``-g tan(roll)`` left in the
  heading frame, rotated by the yaw into the world, minus a linear drag ``drag_per_s * v``, plus a slow
  random disturbance (``disturbance_accel_std_mps2``, Gauss-Markov with ``disturbance_tau_s``: air the
  controller has to fight; 0 turns it off).

Where the numbers come from (see ``docs/control.md``): the structure (first-order attitude, yaw-rate and
vertical-speed responses; horizontal acceleration from the tilt minus a linear drag) is the one Engel, Sturm and
Cremers identified for the AR.Drone in "Camera-based navigation of a low-cost quadrocopter" (IROS 2012) and use in
tum_ardrone's prediction model. The constants are the ones recalled from that model, not re-read from its source
in this work: drag 0.58 1/s (their ``c1``; with ``c1 c2`` = 10.3 m/s^2 per rad of tilt, i.e. about g), attitude
and yaw-rate time constants 0.1 s (``c3``, ``c5`` = 10 1/s), vertical-speed time constant 0.7 s (``c7`` = 1.4
1/s). The SDK maxima are the AR.Drone SDK 2.0 defaults. The hover-mode velocity loop (``hover_tau_s`` 0.5 s) is a
guess of this work (the firmware's loop is not published); it only matters when the client sends PCMD flag 0.

Take-off climbs at up to ``takeoff_vz_mps`` (slowing down near the top) to ``takeoff_altitude_m`` (the AR.Drone 2.0
hovers about 0.75-1 m after its automatic take-off) and then holds; landing descends at ``land_vz_mps``; landed
(and in the emergency state) the drone sits at z = 0 with zero velocity. The state is integrated with explicit
Euler steps of ``dt_s`` (200 Hz by default): :meth:`DroneDynamics.step` advances one step;
:meth:`DroneDynamics.advance` any span in such steps. Everything is deterministic given the seed (the disturbance
and the hover mode's drift are the only randomness; the sensors' noise is :class:`NavdataNoise`'s, from
:class:`~fgslam.sim.sensors.SensorModelConfig`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fgslam.geometry import make_T, rot_from_euler, wrap_angle
from fgslam.sim.sensors import SensorModelConfig
from fgslam.types import Imu, Navdata

GRAVITY_MPS2 = 9.81
MODES = ("landed", "takeoff", "flying", "landing")


@dataclass(frozen=True)
class DynamicsConfig:
    """The model's constants (SI); see the module docstring for where each comes from."""

    # SDK control:euler_angle_max: the tilt a PCMD value of 1 asks for (AR.Drone SDK 2.0 default, 12 deg)
    euler_angle_max_rad: float = 0.21
    # SDK control:control_vz_max: the vertical speed a gaz of 1 asks for (SDK default 0.7 m/s)
    control_vz_max_mps: float = 0.7
    # SDK control:control_yaw: the yaw rate a yaw of 1 asks for (SDK default 100 deg/s)
    control_yaw_radps: float = math.radians(100.0)
    # roll/pitch first-order time constant: 1 / c3 of Engel et al. 2012's model (c3 = 10 1/s)
    attitude_tau_s: float = 0.1
    # yaw-rate time constant: 1 / c5 (c5 = 10 1/s)
    yaw_tau_s: float = 0.1
    # vertical-speed time constant: 1 / c7 (c7 = 1.4 1/s)
    vz_tau_s: float = 0.7
    # linear horizontal drag: c1 = 0.58 1/s (terminal speed at 12 deg: about 3.6 m/s)
    drag_per_s: float = 0.58
    # the hover mode's velocity loop (flag 0): a guess, the firmware's loop is unpublished
    hover_tau_s: float = 0.5
    # horizontal disturbance acceleration (std, m/s^2) and its correlation time: slow air movement
    disturbance_accel_std_mps2: float = 0.05
    disturbance_tau_s: float = 2.0
    # automatic take-off: climb rate and the height it stops at; landing's descent rate
    takeoff_vz_mps: float = 0.7
    takeoff_altitude_m: float = 0.8
    land_vz_mps: float = 0.5
    # integration step: 200 Hz
    dt_s: float = 0.005
    gravity_mps2: float = GRAVITY_MPS2


def pcmd_to_flu(roll: float, pitch: float, gaz: float, yaw: float, config: DynamicsConfig
                ) -> tuple[float, float, float, float]:
    """A PCMD's normalised values -> (FLU roll, FLU pitch [rad], vertical speed [m/s], FLU yaw rate [rad/s])."""
    c = [max(-1.0, min(1.0, float(v))) for v in (roll, pitch, gaz, yaw)]
    return (c[0] * config.euler_angle_max_rad, -c[1] * config.euler_angle_max_rad,
            c[2] * config.control_vz_max_mps, -c[3] * config.control_yaw_radps)


def flu_to_pcmd(roll_rad: float, pitch_rad: float, vz_mps: float, yaw_rate_radps: float,
                config: DynamicsConfig) -> tuple[float, float, float, float]:
    """Inverse of :func:`pcmd_to_flu` (not clamped)."""
    return (roll_rad / config.euler_angle_max_rad, -pitch_rad / config.euler_angle_max_rad,
            vz_mps / config.control_vz_max_mps, -yaw_rate_radps / config.control_yaw_radps)


@dataclass
class DroneState:
    """The true state: world position and velocity, FLU Euler angles, yaw rate, vertical speed, mode."""

    p_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    v_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    yaw_rate_radps: float = 0.0
    mode: str = "landed"
    t_s: float = 0.0

    def T_world_body(self) -> np.ndarray:
        return make_T(rot_from_euler(self.roll_rad, self.pitch_rad, self.yaw_rad), self.p_m)

    def v_body(self) -> np.ndarray:
        """The velocity in the body (FLU) frame."""
        R = rot_from_euler(self.roll_rad, self.pitch_rad, self.yaw_rad)
        return R.T @ self.v_mps


class DroneDynamics:
    """The drone's response to PCMD (see the module docstring). ``command(...)`` sets the input held until the next;
    ``set_mode(...)`` follows the take-off / landing state; ``step()`` integrates ``dt_s``."""

    def __init__(self, config: DynamicsConfig | None = None, seed: int = 0,
                 hover_velocity_error_mps: tuple[float, float] = (0.0, 0.0)) -> None:
        self.config = config or DynamicsConfig()
        self.state = DroneState()
        self.rng = np.random.default_rng(seed)
        self._cmd = (0.0, 0.0, 0.0, 0.0)  # FLU roll, pitch, vz, yaw rate targets
        self._hover = True  # no PCMD yet: the drone hovers on its own
        self._dist = np.zeros(2)
        # the optical-flow velocity error the hover mode holds to zero (the navdata bias, when given)
        self.hover_velocity_error_mps = np.asarray(hover_velocity_error_mps, dtype=float)
        self.accel_mps2 = np.zeros(3)  # the last step's world acceleration (the IMU's specific force)

    def command(self, roll: float, pitch: float, gaz: float, yaw: float, hover: bool = False) -> None:
        """A PCMD: normalised values (clamped to [-1, 1]); ``hover`` = flag 0 (the drone's own hover)."""
        self._hover = bool(hover)
        self._cmd = pcmd_to_flu(roll, pitch, gaz, yaw, self.config)

    def set_mode(self, mode: str) -> None:
        """``landed``, ``takeoff``, ``flying`` or ``landing`` (the control state the drone reports)."""
        if mode not in MODES:
            raise ValueError(f"dynamics: unknown mode {mode!r} (known: {', '.join(MODES)})")
        st = self.state
        if mode == st.mode:
            return
        if mode == "takeoff":
            self._hover = True
        if mode == "landed":
            st.p_m[2] = 0.0
            st.v_mps[:] = 0.0
            st.roll_rad = st.pitch_rad = st.yaw_rate_radps = 0.0
        st.mode = mode

    def _targets(self) -> tuple[float, float, float, float]:
        """This step's attitude, vertical-speed and yaw-rate targets (FLU)."""
        c = self.config
        st = self.state
        if st.mode in ("takeoff", "landing") or self._hover:
            # the drone's own velocity hold on its optical-flow estimate (which is off by its bias)
            cy, sy = math.cos(st.yaw_rad), math.sin(st.yaw_rad)
            v_head = np.array([cy * st.v_mps[0] + sy * st.v_mps[1], -sy * st.v_mps[0] + cy * st.v_mps[1]])
            v_meas = v_head + self.hover_velocity_error_mps
            a_des = -v_meas / c.hover_tau_s
            lim = c.euler_angle_max_rad
            pitch = max(-lim, min(lim, math.atan2(a_des[0], c.gravity_mps2)))
            roll = max(-lim, min(lim, -math.atan2(a_des[1], c.gravity_mps2)))
            if st.mode == "takeoff":
                vz = max(0.0, min(c.takeoff_vz_mps, 0.8 * (c.takeoff_altitude_m - float(st.p_m[2]))))
            elif st.mode == "landing":
                vz = -c.land_vz_mps
            else:
                vz = 0.0
            return roll, pitch, vz, 0.0
        return self._cmd

    def step(self) -> None:
        """Integrate one ``dt_s`` step."""
        c = self.config
        st = self.state
        dt = c.dt_s
        st.t_s += dt
        if st.mode == "landed":
            self.accel_mps2 = np.zeros(3)
            return
        roll_t, pitch_t, vz_t, yr_t = self._targets()
        a_att = dt / c.attitude_tau_s
        st.roll_rad += a_att * (roll_t - st.roll_rad)
        st.pitch_rad += a_att * (pitch_t - st.pitch_rad)
        st.yaw_rate_radps += dt / c.yaw_tau_s * (yr_t - st.yaw_rate_radps)
        st.yaw_rad = float(wrap_angle(st.yaw_rad + st.yaw_rate_radps * dt))
        if c.disturbance_accel_std_mps2 > 0:
            phi = math.exp(-dt / c.disturbance_tau_s)
            self._dist = phi * self._dist + math.sqrt(1 - phi * phi) * c.disturbance_accel_std_mps2 * \
                self.rng.standard_normal(2)
        g = c.gravity_mps2
        ax_h, ay_h = g * math.tan(st.pitch_rad), -g * math.tan(st.roll_rad)
        cy, sy = math.cos(st.yaw_rad), math.sin(st.yaw_rad)
        a = np.zeros(3)
        a[0] = cy * ax_h - sy * ay_h - c.drag_per_s * st.v_mps[0] + self._dist[0]
        a[1] = sy * ax_h + cy * ay_h - c.drag_per_s * st.v_mps[1] + self._dist[1]
        vz_new = st.v_mps[2] + dt / c.vz_tau_s * (vz_t - st.v_mps[2])
        a[2] = (vz_new - st.v_mps[2]) / dt
        st.v_mps[:2] += a[:2] * dt
        st.v_mps[2] = vz_new
        st.p_m += st.v_mps * dt
        if st.p_m[2] < 0.0:  # the floor
            st.p_m[2] = 0.0
            st.v_mps[2] = max(0.0, st.v_mps[2])
            if st.mode != "takeoff":
                st.v_mps[:2] *= 0.0
        self.accel_mps2 = a

    def advance(self, span_s: float) -> int:
        """Integrate ``span_s`` in whole ``dt_s`` steps (the remainder is carried by the caller); steps taken."""
        n = int(span_s / self.config.dt_s + 1e-9)
        for _ in range(n):
            self.step()
        return n


class NavdataNoise:
    """Streaming navdata, sonar and IMU readings of the true state, with the noise of
    :class:`~fgslam.sim.sensors.SensorModelConfig` (the magnitudes :func:`~fgslam.sim.sensors.simulate_sensors`
    uses, from the thesis's Appendix B and the TU Delft flight): a Gauss-Markov velocity bias per body axis
    (std ``navdata_v{x,y}_bias_std_mps``, ``navdata_vel_bias_tau_s``) plus white noise, a constant roll/pitch
    bias plus white noise, a yaw drift whose rate random-walks, the onboard altitude low-passed with its noise,
    the raw sonar range with noise and outliers, gyro and accelerometer white noise and bias.
    """

    def __init__(self, config: SensorModelConfig | None = None, seed: int = 0, dt_s: float = 0.005) -> None:
        c = self.config = config or SensorModelConfig()
        self.rng = np.random.default_rng(seed)
        r = self.rng
        self.dt_s = dt_s
        self.vel_bias = r.standard_normal(2) * np.array([c.navdata_vx_bias_std_mps, c.navdata_vy_bias_std_mps])
        self.scale = 1.0 + c.navdata_vel_scale_error_std * r.standard_normal(2)
        self.rp_bias = r.standard_normal(2) * c.ahrs_roll_pitch_bias_std_rad
        self.yaw_offset = float(r.standard_normal() * c.ahrs_yaw_initial_offset_std_rad)
        self.yaw_drift_rate = float(r.standard_normal() * c.ahrs_yaw_drift_rate_std_radps)
        self.gyro_bias = r.standard_normal(3) * c.imu_gyro_bias_std_radps
        self.accel_bias = r.standard_normal(3) * c.imu_accel_bias_std_mps2
        self.altitude_lp: float | None = None
        self.t_s = 0.0

    def advance(self, dt_s: float) -> None:
        """Evolve the slow errors by ``dt_s`` (the velocity bias, the yaw drift)."""
        c = self.config
        r = self.rng
        phi = math.exp(-dt_s / c.navdata_vel_bias_tau_s)
        std = np.array([c.navdata_vx_bias_std_mps, c.navdata_vy_bias_std_mps])
        self.vel_bias = phi * self.vel_bias + math.sqrt(1 - phi * phi) * std * r.standard_normal(2)
        self.yaw_drift_rate += c.ahrs_yaw_drift_rate_random_walk_radps_per_sqrt_s * math.sqrt(dt_s) * \
            float(r.standard_normal())
        self.yaw_offset += self.yaw_drift_rate * dt_s
        self.t_s += dt_s

    def navdata(self, st: DroneState, state_code: int) -> Navdata:
        """One navdata sample of the true state ``st``."""
        c = self.config
        r = self.rng
        vb = st.v_body()
        vx = self.scale[0] * vb[0] + self.vel_bias[0] + c.navdata_vel_noise_std_mps * r.standard_normal()
        vy = self.scale[1] * vb[1] + self.vel_bias[1] + c.navdata_vel_noise_std_mps * r.standard_normal()
        vz = 0.0 if c.navdata_vz_reports_zero else vb[2] + c.navdata_vz_noise_std_mps * r.standard_normal()
        roll = st.roll_rad + self.rp_bias[0] + c.ahrs_roll_pitch_noise_std_rad * r.standard_normal()
        pitch = st.pitch_rad + self.rp_bias[1] + c.ahrs_roll_pitch_noise_std_rad * r.standard_normal()
        yaw = float(wrap_angle(st.yaw_rad + self.yaw_offset + c.ahrs_yaw_noise_std_rad * r.standard_normal()))
        z = float(st.p_m[2]) + c.navdata_altitude_offset_m
        a = min(1.0, self.dt_s / max(c.navdata_altitude_lowpass_tau_s, 1e-6))
        self.altitude_lp = z if self.altitude_lp is None else self.altitude_lp + a * (z - self.altitude_lp)
        alt = self.altitude_lp + c.navdata_altitude_noise_std_m * r.standard_normal()
        battery = max(0.0, c.navdata_battery_start_pct - c.navdata_battery_drain_pct_per_s * self.t_s)
        return Navdata(float(vx), float(vy), float(vz), float(roll), float(pitch), yaw, float(alt), battery,
                       state=int(state_code))

    def sonar(self, st: DroneState) -> float:
        """The raw range along the body -z axis to the floor (z = 0), with noise and outliers."""
        c = self.config
        r = self.rng
        tilt = max(0.2, math.cos(st.roll_rad) * math.cos(st.pitch_rad))
        rng_m = float(st.p_m[2]) / tilt + c.sonar_bias_m + c.sonar_noise_std_m * r.standard_normal()
        if r.random() < c.sonar_outlier_probability:
            rng_m = float(r.uniform(c.sonar_min_range_m, c.sonar_max_range_m))
        return max(0.0, min(c.sonar_max_range_m, rng_m))

    def imu(self, st: DroneState, accel_world_mps2: np.ndarray) -> Imu:
        """Gyro (the yaw rate about body z; roll/pitch rates neglected) and specific force in the body frame."""
        c = self.config
        r = self.rng
        R = rot_from_euler(st.roll_rad, st.pitch_rad, st.yaw_rad)
        f = R.T @ (np.asarray(accel_world_mps2) + np.array([0.0, 0.0, c.gravity_mps2]))
        gyro_std = c.imu_gyro_noise_density_radps_per_sqrt_hz * math.sqrt(c.imu_rate_hz)
        acc_std = c.imu_accel_noise_density_mps2_per_sqrt_hz * math.sqrt(c.imu_rate_hz)
        w = np.array([0.0, 0.0, st.yaw_rate_radps]) + self.gyro_bias + gyro_std * r.standard_normal(3)
        a = f + self.accel_bias + acc_std * r.standard_normal(3)
        return Imu(*(float(v) for v in w), *(float(v) for v in a))


__all__ = ["DroneDynamics", "DroneState", "DynamicsConfig", "NavdataNoise", "flu_to_pcmd", "pcmd_to_flu"]
