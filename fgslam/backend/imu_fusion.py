"""iSAM2 with IMU preintegration: pose, velocity and IMU bias per state (issue #4), for sources with raw IMU.

:class:`ImuIsam2Fusion` reuses :class:`~fgslam.backend.isam2.Isam2Fusion`'s sonar, attitude and landmark factors
and replaces navdata odometry by GTSAM's ``CombinedImuFactor``:

* **States** ``X(i)`` (pose), ``V(i)`` (world velocity), ``B(i)`` (accelerometer + gyroscope bias) at keyframe
  capture times and, while no camera frames arrive, every ``sensor_state_interval_s``. Between consecutive
  states the IMU samples are preintegrated (:func:`~fgslam.factors.imu.preintegrate`, zero-order hold) on the
  bias estimate of the first state; the factor includes the bias random walk.
* **Start**: the first ``init_static_s`` of IMU is averaged (the vehicle is assumed still): roll and pitch from
  gravity in the accelerometer (or the AHRS attitude when the log has one), yaw from the AHRS or 0, height from
  the sonar or 0, bias prior at the mean gyro rate and at the mean specific force minus gravity (in the start
  attitude), velocity prior at zero.
* **Navdata** (AR.Drone) is not used by default; with ``use_navdata`` its odometry ``BetweenFactorPose3`` is added
  beside the IMU factor.
* **Output**: one pose per IMU sample, the last optimized state propagated by the IMU samples since (with its
  bias), re-anchored after each update.
* **Recovery**: a failed iSAM2 update rebuilds the smoother from every factor (QR, started from a
  Levenberg-Marquardt solution); the base class's recovery knows only poses and points.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from fgslam.backend.config import Isam2Config
from fgslam.backend.plugins.sonar import nearest
from fgslam.backend.smoother.core import Smoother
from fgslam.backend.smoother.state import NavSample, State
from fgslam.errors import FgslamError
from fgslam.factors.imu import ImuNoiseConfig, imu_factor, preintegrate, preintegration_params
from fgslam.factors.keys import B, V, X
from fgslam.factors.noise import diagonal, pose_sigmas
from fgslam.geometry import rot_from_euler
from fgslam.types import Measurement, PoseEstimate, Sensor

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ImuFusionConfig:
    """Settings of the IMU part (SI units); the rest comes from :class:`~fgslam.backend.config.Isam2Config`."""

    # IMU noise densities and bias random walks (ImuNoiseConfig)
    noise: ImuNoiseConfig = field(default_factory=ImuNoiseConfig)
    # the first this long of IMU, vehicle at rest, gives the start tilt and bias priors (initial value)
    init_static_s: float = 0.2
    # prior on the first roll/pitch: as the iSAM2 back-end's prior_tilt_sigma_rad
    init_tilt_sigma_rad: float = 0.02
    # prior on the first velocity, at zero (initial value)
    velocity_prior_sigma_mps: float = 0.05
    # prior on the first accelerometer bias: twice the simulated bias std (0.1 m/s^2)
    accel_bias_prior_sigma_mps2: float = 0.2
    # prior on the first gyro bias: twice the simulated bias std (0.005 rad/s)
    gyro_bias_prior_sigma_radps: float = 0.01
    # navdata odometry factors beside the IMU factor: off, the IMU replaces them
    use_navdata: bool = False
    # IMU samples kept behind the newest state (as backend.navdata_buffer_s)
    imu_buffer_s: float = 5.0
    # the static start sets the accelerometer bias prior to the mean specific force minus gravity (else 0)
    static_accel_bias: bool = True

    def __post_init__(self) -> None:
        from fgslam.errors import ConfigError

        for name in ("init_static_s", "init_tilt_sigma_rad", "velocity_prior_sigma_mps",
                     "accel_bias_prior_sigma_mps2", "gyro_bias_prior_sigma_radps", "imu_buffer_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"imu.{name}: must be positive, got {getattr(self, name)}")


class ImuIsam2Fusion(Smoother):
    """Online IMU + vision + sonar + attitude fusion (see the module docstring). No I/O."""

    name = "isam2-imu"

    def __init__(self, K_px: np.ndarray | None, T_body_cam: np.ndarray | None, config: Isam2Config | None = None,
                 T_world_body0: np.ndarray | None = None, imu: ImuFusionConfig | None = None) -> None:
        super().__init__(K_px, T_body_cam, config, T_world_body0)
        if self.config.window_s > 0:
            from fgslam.errors import ConfigError

            raise ConfigError("backend.window_s: the IMU back-end has no fixed-lag variant (use 0)")
        self.name = "isam2-imu"
        self.imu_config = imu or ImuFusionConfig()
        self._pim_params = preintegration_params(self.imu_config.noise)
        self._imu: deque[tuple[int, np.ndarray]] = deque()
        self._last_imu_t: int | None = None
        self._pim_out: gtsam.PreintegratedCombinedMeasurements | None = None
        self._pim_out_t = 0
        self._nav_out: gtsam.NavState | None = None
        self._bias_out = gtsam.imuBias.ConstantBias()
        self.imu_samples = 0

    # -- public ------------------------------------------------------------------------------------------
    def process(self, m: Measurement) -> PoseEstimate | None:
        """Consume one measurement; returns the fused pose for IMU samples once initialised."""
        if m.sensor is Sensor.IMU:
            return self._on_imu(m)
        if m.sensor is Sensor.NAVDATA:
            self._on_navdata_sample(m)
            return None
        if m.sensor is Sensor.CAMERA:
            self._on_frame(m)  # keyframes only, timed against the IMU (not the core's navdata-timed vision)
            return None
        return super().process(m)

    def velocity(self) -> np.ndarray | None:
        """World velocity (m/s) of the latest state."""
        if not self.states:
            return None
        return np.asarray(self.estimate.atVector(V(self.states[-1].index)), dtype=float)

    def bias(self) -> gtsam.imuBias.ConstantBias | None:
        """IMU bias estimate of the latest state."""
        if not self.states:
            return None
        return self.estimate.atConstantBias(B(self.states[-1].index))

    def stats(self) -> dict[str, Any]:
        s = super().stats()
        s["imu_samples"] = self.imu_samples
        b = self.bias()
        if b is not None:
            s["accel_bias_mps2"] = np.asarray(b.accelerometer()).tolist()
            s["gyro_bias_radps"] = np.asarray(b.gyroscope()).tolist()
        return s

    # -- sensors -----------------------------------------------------------------------------------------
    def _on_navdata_sample(self, m: Measurement) -> None:
        """Navdata is buffered only (for the optional odometry factor, sonar gating and attitude fallback)."""
        d = m.data
        vals = (d.vx_mps, d.vy_mps, d.vz_mps, d.roll_rad, d.pitch_rad, d.yaw_rad, d.altitude_m)
        if not all(math.isfinite(v) for v in vals):
            self.skip("navdata", f"non-finite value at t_ns={m.t_ns}")
            return
        if self.nav.last_t_ns is not None and m.t_ns <= self.nav.last_t_ns:
            self.skip("navdata", f"non-increasing timestamp {m.t_ns}")
            return
        self.nav.last_t_ns = int(m.t_ns)
        self.nav.samples.append(NavSample(int(m.t_ns), np.array(vals[:3]), np.array(vals[3:6]), float(d.altitude_m)))
        nav = self.nav.samples
        while len(nav) > 2 and (m.t_ns - nav[0].t_ns) > self.config.navdata_buffer_s * 1e9 and \
                (not self.states or nav[1].t_ns <= self.states[-1].t_ns):
            nav.popleft()

    def _on_imu(self, m: Measurement) -> PoseEstimate | None:
        d = np.array(m.data[:6], dtype=float)
        t = int(m.t_ns)
        if not np.all(np.isfinite(d)):
            self.skip("imu", f"non-finite value at t_ns={t}")
            return None
        if self._last_imu_t is not None and t <= self._last_imu_t:
            self.skip("imu", f"{'duplicate' if t == self._last_imu_t else 'out-of-order'} timestamp {t}")
            return None
        prev = self._imu[-1] if self._imu else None
        self._imu.append((t, d))
        self._last_imu_t = t
        self.imu_samples += 1
        cfg = self.imu_config
        if not self.states:
            if t - self._imu[0][0] >= cfg.init_static_s * 1e9:
                self._initialise_imu()
            return None
        if self._pim_out is not None and prev is not None:
            start = max(prev[0], self._pim_out_t)
            if t > start:
                self._pim_out.integrateMeasurement(prev[1][3:6], prev[1][0:3], (t - start) / 1e9)
                self._pim_out_t = t
        while len(self._imu) > 2 and (t - self._imu[0][0]) > cfg.imu_buffer_s * 1e9 and \
                self._imu[1][0] <= self.states[-1].t_ns:
            self._imu.popleft()
        while self.vision.waiting and self.vision.waiting[0].t_ns <= t:
            self.vision.frame(self.vision.waiting.popleft())
        no_camera = not self.vision.active or (
            t - (self.vision.last_frame_t if self.vision.last_frame_t is not None else self.states[0].t_ns)
            > self.config.camera_timeout_s * 1e9)
        if no_camera and (t - self.states[-1].t_ns) >= self.config.sensor_state_interval_s * 1e9:
            self.make_state(t, frame=None)
        T = self._output_pose()
        self.output.t_ns.append(t)
        self.output.T.append(T)
        return PoseEstimate(t, T)

    def _on_frame(self, m: Measurement) -> None:
        fr = m.data
        self.vision.frames += 1
        last = self.vision.last_frame_t
        self.vision.last_frame_t = int(m.t_ns) if last is None else max(last, int(m.t_ns))
        for lm in (*fr.new_landmarks, *fr.updated_landmarks):
            if lm.landmark_id not in self.vision.in_graph:
                self.vision.init_positions[lm.landmark_id] = np.asarray(lm.p_world_m, dtype=float)
        if not fr.is_keyframe or not self.states:
            return
        if abs(fr.t_ns - self.states[-1].t_ns) <= self.config.same_state_tolerance_s * 1e9:
            if self.config.use_vision and self.K is not None:
                values = gtsam.Values()
                self.vision.strategy.add_observations(self.states[-1], fr, values)
                self.update(values)
            return
        if self._last_imu_t is None or fr.t_ns > self._last_imu_t + int(self.config.keyframe_wait_s * 1e9):
            self.skip("keyframe", f"keyframe at {fr.t_ns} has no IMU up to its time")
            return
        if fr.t_ns > self._last_imu_t or self.vision.waiting:
            self.vision.waiting.append(fr)
            return
        self.vision.frame(fr)

    # -- graph building ----------------------------------------------------------------------------------
    def _imu_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        t = np.fromiter((s[0] for s in self._imu), np.int64, len(self._imu))
        d = np.array([s[1] for s in self._imu], dtype=float).reshape(-1, 6)
        return t, d

    def _initialise_imu(self) -> None:
        t_arr, d = self._imu_arrays()
        t0 = int(t_arr[0])
        cfg, icfg = self.config, self.imu_config
        acc = d[:, 3:6].mean(axis=0)
        gyro = d[:, 0:3].mean(axis=0)
        att = self.attitude.attitude_at(t0)
        if self.T_world_body0 is not None:
            T0 = np.asarray(self.T_world_body0, dtype=float)
        else:
            if att is not None:
                roll, pitch, yaw = (float(a) for a in att)
            else:
                roll = math.atan2(acc[1], acc[2])
                pitch = math.atan2(-acc[0], math.hypot(acc[1], acc[2]))
                yaw = 0.0
            T0 = np.eye(4)
            T0[:3, :3] = rot_from_euler(roll, pitch, yaw)
            h = nearest(self.sonar.heights, t0, 0.5)
            T0[2, 3] = float(h) if h is not None else 0.0
        st = State(0, t0)
        self.states.append(st)
        self.state_times.append(t0)
        # static start: the gyroscope reads its bias; the accelerometer reads gravity rotated into the body plus
        # its bias (with roll/pitch from the accelerometer itself only the part along gravity, the magnitude error,
        # is left: the rest went into the tilt)
        g_body = T0[:3, :3].T @ np.array([0.0, 0.0, icfg.noise.gravity_mps2])
        bias0 = gtsam.imuBias.ConstantBias(acc - g_body if icfg.static_accel_bias else np.zeros(3), gyro)
        values = gtsam.Values()
        values.insert(X(0), gtsam.Pose3(T0))
        values.insert(V(0), np.zeros(3))
        values.insert(B(0), bias0)
        self.pending.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(T0), diagonal(pose_sigmas(
            np.array([icfg.init_tilt_sigma_rad, icfg.init_tilt_sigma_rad, cfg.prior_rotation_sigma_rad]),
            cfg.prior_position_sigma_m))))
        self.pending.add(gtsam.PriorFactorVector(V(0), np.zeros(3),
                                                  gtsam.noiseModel.Isotropic.Sigma(3, icfg.velocity_prior_sigma_mps)))
        self.pending.add(gtsam.PriorFactorConstantBias(B(0), bias0, diagonal(np.r_[
            np.full(3, icfg.accel_bias_prior_sigma_mps2), np.full(3, icfg.gyro_bias_prior_sigma_radps)])))
        self.ahrs.on_state(st, None, values, None)
        self.sonar.attach(st)
        self.attitude.attach(st)
        self.update(values)
        self.reanchor()
        # the initialisation window's own samples are propagated to give the first outputs
        for t in t_arr[1:].tolist():
            self.output.t_ns.append(int(t))
        T_now = self._output_pose()
        self.output.T.extend([T_now] * (len(t_arr) - 1))

    def make_state(self, t_ns: int, frame: Any | None) -> None:
        prev = self.states[-1]
        st = State(prev.index + 1, int(t_ns))
        t_arr, d = self._imu_arrays()
        bias_prev = self.estimate.atConstantBias(B(prev.index))
        pim = preintegrate(t_arr, d, prev.t_ns, int(t_ns), self._pim_params, bias_prev)
        nav_prev = gtsam.NavState(self.estimate.atPose3(X(prev.index)), self.estimate.atVector(V(prev.index)))
        pred = pim.predict(nav_prev, bias_prev)
        T_init = pred.pose()
        pose = getattr(frame, "pose", None) if frame is not None else None
        if pose is not None and np.linalg.norm(pose.T_world_body[:3, 3] - T_init.translation()) < 0.5:
            T_init = gtsam.Pose3(pose.T_world_body)
        values = gtsam.Values()
        values.insert(X(st.index), T_init)
        values.insert(V(st.index), np.asarray(pred.velocity(), dtype=float))
        values.insert(B(st.index), bias_prev)
        self.pending.add(imu_factor(pim, X(prev.index), V(prev.index), X(st.index), V(st.index), B(prev.index),
                                     B(st.index)))
        if self.imu_config.use_navdata and self.nav.samples and self.nav.samples[0].t_ns <= prev.t_ns and \
                self.nav.samples[-1].t_ns >= t_ns - int(self.config.navdata.max_gap_s * 1e9):
            odo = self.nav.integrate(prev.t_ns, int(t_ns))
            self.pending.add(odo.factor(X(prev.index), X(st.index)))
        self.states.append(st)
        self.state_times.append(int(t_ns))
        self.ahrs.on_state(st, prev, values, None)
        self.sonar.attach(st)
        self.attitude.attach(st)
        if frame is not None and self.config.use_vision and self.K is not None:
            z = float(T_init.translation()[2])
            if self.sonar.heights and z < self.config.min_vision_height_m:
                self.skip("vision-low", f"no landmark factors at {z:.2f} m above the floor (t_ns={t_ns})")
            else:
                self.vision.strategy.add_observations(st, frame, values)
                st.has_vision = len(frame.obs_ids) >= 10
        self.update(values)
        self.reanchor()

    # -- solving -----------------------------------------------------------------------------------------
    def update(self, values: gtsam.Values, new_state: bool = False) -> None:
        graph = self.pending
        self.pending = gtsam.NonlinearFactorGraph()
        t0 = time.perf_counter()
        try:
            self.isam.update(graph, values)
            self.estimate = self.isam.calculateEstimate()
            for i in range(graph.size()):
                self.all_factors.add(graph.at(i))
        except RuntimeError as exc:
            log.warning("iSAM2 update failed (%s); rebuilding with QR", " ".join(str(exc).split())[:160])
            self.recoveries += 1
            full = gtsam.NonlinearFactorGraph(self.all_factors)
            for i in range(graph.size()):
                full.add(graph.at(i))
            init = gtsam.Values(self.estimate)
            init.insert(values)
            try:
                init = gtsam.LevenbergMarquardtOptimizer(full, init, gtsam.LevenbergMarquardtParams()).optimize()
                qr = gtsam.ISAM2Params()
                qr.setRelinearizeThreshold(self.config.relinearize_threshold)
                qr.relinearizeSkip = self.config.relinearize_skip
                qr.setFactorization("QR")
                self.params = qr
                self.isam = gtsam.ISAM2(qr)
                self.isam.update(full, init)
                self.estimate = self.isam.calculateEstimate()
                self.all_factors = full
            except RuntimeError as exc2:
                raise FgslamError("the IMU factor graph cannot be solved even after recovery: "
                                  f"{' '.join(str(exc2).split())[:200]}") from exc2
        self.update_ms.append(1e3 * (time.perf_counter() - t0))

    def reanchor(self) -> None:
        """Restart the high-rate output from the latest optimized state and re-integrate the IMU since."""
        st = self.states[-1]
        bias = self.estimate.atConstantBias(B(st.index))
        self._nav_out = gtsam.NavState(self.estimate.atPose3(X(st.index)), self.estimate.atVector(V(st.index)))
        self._bias_out = bias
        last = self._last_imu_t if self._last_imu_t is not None else st.t_ns
        t_arr, d = self._imu_arrays()
        self._pim_out = preintegrate(t_arr, d, st.t_ns, max(last, st.t_ns), self._pim_params, bias)
        self._pim_out_t = max(last, st.t_ns)
        self.output.anchor = self.estimate.atPose3(X(st.index)).matrix()

    def _output_pose(self) -> np.ndarray:
        assert self._pim_out is not None and self._nav_out is not None
        if self._pim_out.deltaTij() <= 0:
            return self._nav_out.pose().matrix()
        return self._pim_out.predict(self._nav_out, self._bias_out).pose().matrix()
