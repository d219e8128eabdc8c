"""Navdata odometry: the default motion model (the heartbeat, the factor between states, the published output),
the navdata buffer the other plug-ins read, and the velocity bias.

Each sample is checked (finite, increasing time), its yaw re-references removed (``YawStepFilter``), and a vz of
exactly 0 (none reported) replaced by the take-off climb from the IMU, else by the sonar's climb rate until
tracking starts. Between two states the samples give an odometry factor whose covariance grows with the
interval. With ``navdata_calibration`` (the default) each state has a variable ``N(i)`` = (scale x, scale y,
bias x, bias y) of the body velocities (``v_true = scale * v - bias``), a random walk between states, and the
odometry factor of (i, j] is a function of ``N(i)``; the newest estimate corrects the prediction. Without it, the
factor is a ``BetweenFactorPose3`` and (``estimate_velocity_bias``) the bias is re-estimated outside the graph
from the smoothed states of the last ``bias_window_s``.

As the motion model (``Smoother(motion=...)``, the default) each sample is the heartbeat: the first one (after
the alignment) makes the first state, each one may make a state without camera, and each publishes a pose.
Beside another motion model (the IMU's) it only buffers the samples (``buffer_only``).
"""

from __future__ import annotations

import bisect
import itertools
import logging
import math
from collections import deque
from typing import Any

import gtsam
import numpy as np

from fgslam.backend.dead_reckoning import YawStepFilter
from fgslam.backend.plugins.base import PluginBase
from fgslam.backend.smoother.state import NavSample, State
from fgslam.factors.keys import N, X
from fgslam.factors.navdata import NavdataIntegrator
from fgslam.factors.noise import diagonal, pose_sigmas, robust
from fgslam.geometry import rot_from_euler
from fgslam.types import Measurement, PoseEstimate, Sensor

log = logging.getLogger(__name__)


def _sample_time(s: NavSample) -> int:
    return s.t_ns


class NavdataOdometry(PluginBase):
    name = "navdata"
    sensors = frozenset({Sensor.NAVDATA})
    heartbeat = Sensor.NAVDATA  # as the motion model: the measurement that drives states and the output
    tracks_frames = True  # tracking frames are refined on the graph's landmarks, predicted by the navdata
    iterate = True  # updates may iterate (update_iterations_max)
    # the settings it owns (backend.*; a test checks that each belongs to exactly one part)
    config_keys = ("navdata", "navdata_buffer_s", "sensor_state_interval_s", "camera_timeout_s", "bias_window_s",
                   "estimate_velocity_bias", "navdata_calibration", "navdata_scale_prior_sigma",
                   "navdata_scale_walk_per_sqrt_s", "navdata_bias_walk_mps_per_sqrt_s",
                   "prior_position_sigma_m", "prior_height_sigma_m",
                   "prior_rotation_sigma_rad", "prior_tilt_sigma_rad")

    def __init__(self, buffer_only: bool = False) -> None:
        # buffer_only: beside another motion model, samples are kept as they come (no yaw or vz repair)
        self.buffer_only = buffer_only

    def bind(self, core: Any) -> None:
        super().bind(core)
        self.samples: deque[NavSample] = deque()
        self.last_t_ns: int | None = None
        self.raw_vz_t_ns = -1  # the newest sample whose navdata vz was reported (not exactly 0)
        self.yaw_filter = YawStepFilter(self.config.navdata)
        self.vel_bias_mps = np.zeros(3)
        self.vel_scale = np.ones(2)
        # integrate()'s last integration: ((t_from, bias, scale), integrator), continued by the next call
        self._memo: tuple[tuple[Any, ...], NavdataIntegrator] | None = None

    def accept(self, m: Measurement) -> NavSample | None:  # type: ignore[override]
        """The checked sample (appended to the buffer), or None if it was skipped."""
        vals = self._checked(m)
        if vals is None:
            return None
        if self.buffer_only:
            return self._buffer(m, vals)
        d = m.data
        if self.last_t_ns is not None and m.t_ns - self.last_t_ns > self.config.navdata.max_gap_s * 1e9:
            log.warning("navdata gap of %.3f s before t_ns=%d: velocity held for %.2f s only",
                        (m.t_ns - self.last_t_ns) / 1e9, m.t_ns, self.config.navdata.max_gap_s)
        self.last_t_ns = m.t_ns
        steps = self.yaw_filter.steps
        rpy = np.array([vals[3], vals[4], self.yaw_filter(int(m.t_ns), vals[5])])
        if self.yaw_filter.steps > steps:
            log.warning("navdata yaw re-referenced at t_ns=%d (a step no rotation explains): yaw offset now %.1f deg",
                        m.t_ns, math.degrees(self.yaw_filter.offset_rad))
        v = np.array(vals[:3])
        if v[2] != 0.0:
            self.raw_vz_t_ns = int(m.t_ns)  # navdata's own vz (not a substitute from the sonar or the IMU)
        if v[2] == 0.0:
            vz_world = self.core.sonar.vz_substitute_mps(int(m.t_ns))
            if vz_world is not None:
                R = rot_from_euler(*rpy)
                v[2] = (vz_world - R[2, 0] * v[0] - R[2, 1] * v[1]) / max(R[2, 2], 0.5)
        s = NavSample(int(m.t_ns), v, rpy, float(d.altitude_m),
                      vz_known=v[2] != 0.0 or self.config.navdata.vz_unreported_sigma_mps <= 0)
        self.samples.append(s)
        return s

    def _checked(self, m: Measurement) -> tuple[float, ...] | None:
        """The sample's values if they are finite and its time is after the last one's (else skipped: None)."""
        d = m.data
        vals = (d.vx_mps, d.vy_mps, d.vz_mps, d.roll_rad, d.pitch_rad, d.yaw_rad, d.altitude_m)
        if not all(math.isfinite(v) for v in vals):
            self.core.skip("navdata", f"non-finite value at t_ns={m.t_ns}")
            return None
        if self.last_t_ns is not None and m.t_ns <= self.last_t_ns:
            kind = "duplicate" if m.t_ns == self.last_t_ns else "out-of-order"
            self.core.skip("navdata", f"{kind} timestamp {m.t_ns}")
            return None
        return vals

    def _buffer(self, m: Measurement, vals: tuple[float, ...]) -> NavSample:
        """A sample kept as it comes (beside another motion model), the buffer trimmed to ``navdata_buffer_s``."""
        self.last_t_ns = int(m.t_ns)
        s = NavSample(int(m.t_ns), np.array(vals[:3]), np.array(vals[3:6]), float(vals[6]))
        nav, states = self.samples, self.core.states
        nav.append(s)
        while len(nav) > 2 and (m.t_ns - nav[0].t_ns) > self.config.navdata_buffer_s * 1e9 and \
                (not states or nav[1].t_ns <= states[-1].t_ns):
            nav.popleft()
        return s

    # -- the motion model ----------------------------------------------------------------------------------
    def on_heartbeat(self, m: Measurement) -> PoseEstimate | None:
        """A navdata sample: the first state (after the alignment), states without camera, the published pose
        (the sample that ends the alignment in the air returns the first state's pose, at its time)."""
        s = self.accept(m)
        if s is None:
            return None
        core, cfg = self.core, self.config
        out, align = core.output, core.alignment
        if not core.states:
            if align.waiting_on_floor(s):
                align.samples += 1
                return None
            self._first_state(s)
        else:
            if out.pred.started and s.t_ns > out.pred.t_last_ns:
                out.pred.add(s.t_ns, *s.v, *s.rpy, vz_known=s.vz_known, airborne=self.airborne(s), R_k=s.R)
            core.vision.on_time(s.t_ns)
            core.attitude.on_navdata(s.t_ns)
            self.trim(s.t_ns, core.states[-1].t_ns)
            last_frame = core.vision.last_frame_t
            no_camera = not core.vision.active or (
                s.t_ns - (last_frame if last_frame is not None else core.states[0].t_ns)
                > cfg.camera_timeout_s * 1e9)
            if no_camera and (s.t_ns - core.states[-1].t_ns) >= cfg.sensor_state_interval_s * 1e9:
                core.make_state(s.t_ns, frame=None)
        if align.air_until is not None and s.t_ns >= align.air_until:
            return align.finish_in_air(s.t_ns)
        T = out.pose_now(s.t_ns)
        out.publish(s.t_ns, T)
        if align.air_until is not None:
            align.samples += 1
            return None  # aligning: a provisional pose, for the front-end's prediction only
        return PoseEstimate(s.t_ns, T)

    def _first_state(self, s: NavSample) -> None:
        core, cfg = self.core, self.config
        T0, core.ahrs.bias0, height_sigma_m = core.alignment.first_pose(s)
        st = core.start_state(s.t_ns)
        prior = gtsam.PriorFactorPose3(X(0), gtsam.Pose3(T0), diagonal(pose_sigmas(
            np.array([cfg.prior_tilt_sigma_rad, cfg.prior_tilt_sigma_rad, cfg.prior_rotation_sigma_rad]),
            np.array([cfg.prior_position_sigma_m, cfg.prior_position_sigma_m, height_sigma_m]))))
        values = gtsam.Values()
        values.insert(X(0), gtsam.Pose3(T0))
        core.add(prior, (0,))
        if cfg.navdata_calibration:
            c0 = np.array([1.0, 1.0, 0.0, 0.0])
            values.insert(N(0), c0)
            n = cfg.navdata
            core.add(gtsam.PriorFactorVector(N(0), c0, diagonal(np.array([
                cfg.navdata_scale_prior_sigma, cfg.navdata_scale_prior_sigma, n.vel_bias_x_mps, n.vel_bias_y_mps]))),
                (0,))
        core.attach(st, None, values, None)
        core.update(values)
        self.reanchor()

    def between(self, prev: State, st: State, frame: Any | None, values: gtsam.Values) -> None:
        """The odometry factor of (prev, st] and the new state's initial pose (refined on the map by vision)."""
        core = self.core
        odo = self.integrate(prev.t_ns, st.t_ns)
        st.raw_translation_m = odo.raw_translation_m()
        st.interval_s = odo.duration_s
        cfg = self.config
        calibrated = cfg.navdata_calibration and core.estimate.exists(N(prev.index))
        # the prediction under the current navdata calibration (the raw delta is 13-20 % short on a real AR.Drone)
        delta = odo.calibrated_delta(core.estimate.atVector(N(prev.index))) if calibrated else odo.delta()
        T_init = core.vision.initial_pose(frame, core.estimate.atPose3(X(prev.index)).compose(delta), odo.sigmas())
        values.insert(X(st.index), T_init)
        if calibrated:
            # (an interval of exactly zero vx, vy is a landed drone: it did not move, whatever the calibration)
            core.add(odo.calibrated_factor(X(prev.index), X(st.index), N(prev.index)) if odo.horizontal_motion
                     else odo.factor(X(prev.index), X(st.index)), (prev.index, st.index))
            values.insert(N(st.index), core.estimate.atVector(N(prev.index)))
            dt = max(odo.duration_s, 1e-3)
            walk = np.array([cfg.navdata_scale_walk_per_sqrt_s] * 2 + [cfg.navdata_bias_walk_mps_per_sqrt_s] * 2)
            core.add(gtsam.BetweenFactorVector(N(prev.index), N(st.index), np.zeros(4), robust(
                diagonal(walk * math.sqrt(dt)), *cfg.bias_step("navdata"))), (prev.index, st.index))
        else:
            core.add(odo.factor(X(prev.index), X(st.index)), (prev.index, st.index))

    def after_state(self, st: State) -> None:
        if self.config.navdata_calibration:
            self.read_calibration()
        elif self.config.estimate_velocity_bias:
            self.estimate_velocity_bias()

    def read_calibration(self) -> None:
        """The prediction's velocity scale and bias from the newest state's ``N`` (kept if it has none)."""
        c = self.calibration()
        if c is not None and np.all(np.isfinite(c)):
            self.vel_scale = c[:2].copy()
            self.vel_bias_mps = np.array([c[2], c[3], 0.0])

    def calibration(self) -> np.ndarray | None:
        """The newest navdata calibration estimate (scale x, scale y, bias x m/s, bias y m/s), or None."""
        st = self.core.states[-1] if self.core.states else None
        if st is None or not self.core.estimate.exists(N(st.index)):
            return None
        return np.asarray(self.core.estimate.atVector(N(st.index)), dtype=float)

    def reanchor(self) -> None:
        """Restart the output from the latest optimized state and re-integrate navdata since."""
        core = self.core
        st = core.states[-1]
        last = self.samples[-1].t_ns if self.samples else st.t_ns
        core.output.set_anchor(core.estimate.atPose3(X(st.index)).matrix(),
                               self.integrate(st.t_ns, max(last, st.t_ns)))

    def height_known(self) -> bool:
        """The height is measured (navdata altitude, sonar): vision waits above ``min_vision_height_m``."""
        return True

    def trim(self, t_now_ns: int, t_state_ns: int) -> None:
        """Drop samples older than ``navdata_buffer_s`` that lie before the newest state."""
        nav = self.samples
        while len(nav) > 2 and nav[0].t_ns < t_state_ns and (t_now_ns - nav[0].t_ns) > \
                self.config.navdata_buffer_s * 1e9:
            nav.popleft()

    # -- queries of the buffer ---------------------------------------------------------------------------
    def integrate(self, t_from: int, t_to: int) -> NavdataIntegrator:
        """Navdata integrated over (t_from, t_to], anchored at the attitude of the sample at/before t_from.

        The integration from the last ``t_from`` asked for is kept and continued: the tracking frames after a state
        each ask for the interval from that state, and the samples are added in the same order either way (the
        result is the same to the bit)."""
        samples = self.samples
        key = (t_from, tuple(self.vel_bias_mps.tolist()), tuple(self.vel_scale.tolist()))
        memo = self._memo
        if memo is not None and memo[0] == key and memo[1].t_last_ns <= t_to and \
                (not samples or samples[0].t_ns <= t_from):
            integ = memo[1]
        else:
            integ = NavdataIntegrator(self.config.navdata)
            i0 = max(bisect.bisect_right(samples, t_from, key=_sample_time) - 1, 0)
            integ.reset(t_from, *samples[i0].rpy, vel_bias_mps=self.vel_bias_mps, vel_scale=self.vel_scale)
        # the samples in (integ's last, t_to]; the memo holds the integration without extend_to
        start = bisect.bisect_right(samples, max(integ.t_last_ns, t_from), key=_sample_time)
        for s in itertools.islice(samples, start, None):
            if s.t_ns > t_to:
                break
            integ.add(s.t_ns, *s.v, *s.rpy, vz_known=s.vz_known, airborne=self.airborne(s), R_k=s.R)
        self._memo = (key, integ)
        out = integ.copy()
        out.extend_to(t_to)
        return out

    def airborne(self, s: NavSample) -> bool:
        """In the air, so the velocity calibration applies: the altitude reads (a landed AR.Drone's flow has no
        altitude to scale it); always without calibration in the graph."""
        return not self.config.navdata_calibration or s.altitude_m >= self.config.sonar_min_range_m

    def climb_m(self, t_from: int, t_to: int) -> float:
        """Vertical displacement (world z) integrated from navdata velocities over (t_from, t_to]."""
        dz = 0.0
        prev_t = None
        # the interval is recent: walk back from the newest sample instead of through the whole buffer
        seg: list[NavSample] = []
        for s in reversed(self.samples):
            if s.t_ns > t_to:
                continue
            if s.t_ns <= t_from:
                prev_t = s.t_ns
                break
            seg.append(s)
        for s in reversed(seg):
            if prev_t is not None:
                R = rot_from_euler(*s.rpy)
                dz += float(R[2] @ s.v) * min((s.t_ns - prev_t) / 1e9, self.config.navdata.max_gap_s)
            prev_t = s.t_ns
        return dz

    def rpy_at(self, t_ns: int) -> np.ndarray | None:
        """Roll/pitch/yaw of the sample within 10 ms of ``t_ns``."""
        for s in reversed(self.samples):
            if abs(s.t_ns - t_ns) <= 0.01e9:
                return s.rpy
            if s.t_ns < t_ns:
                break
        return None

    def estimate_velocity_bias(self) -> None:
        """Navdata velocity bias (body x, y) from the smoothed states of the last ``bias_window_s``.

        Over each recent interval whose both ends saw landmarks, the raw integrated navdata translation minus the
        smoothed one (both in the frame of the interval's first state) is bias times duration; the estimate is
        their ratio of sums. z is left to the sonar. Without vision in the window the previous estimate is kept.
        """
        core = self.core
        states, estimate = core.states, core.estimate
        t_end = states[-1].t_ns
        num = np.zeros(3)
        den = 0.0
        for a, b in zip(reversed(states[:-1]), reversed(states[1:]), strict=True):
            if (t_end - b.t_ns) > self.config.bias_window_s * 1e9 or not estimate.exists(X(a.index)):
                # older states have no estimate: a fixed-lag window shorter than bias_window_s dropped them, or
                # the smoother restarted after them
                break
            if b.raw_translation_m is None or not (a.has_vision or a.index == 0) or not b.has_vision:
                continue
            Ta = estimate.atPose3(X(a.index))
            Tb = estimate.atPose3(X(b.index))
            d_opt = Ta.rotation().matrix().T @ (Tb.translation() - Ta.translation())
            num += b.raw_translation_m - d_opt
            den += b.interval_s
        if den >= 0.5:
            bias = num / den
            self.vel_bias_mps = np.array([bias[0], bias[1], 0.0])

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {"yaw_steps": self.yaw_filter.steps}
        c = self.calibration()
        if c is not None:
            out["navdata_scale"] = [round(float(v), 4) for v in c[:2]]
            out["navdata_bias_mps"] = [round(float(v), 4) for v in c[2:]]
        return out
