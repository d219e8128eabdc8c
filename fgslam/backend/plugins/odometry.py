"""Navdata odometry: the motion model between states, the buffer the output integrates, the velocity bias.

Each sample is checked (finite, increasing time), its yaw re-references removed (``YawStepFilter``), and a vz of
exactly 0 (none reported) replaced by the take-off climb from the IMU, else by the sonar's climb rate until
tracking starts. Between two states the samples give a ``BetweenFactorPose3`` whose covariance grows with the
interval. After each state the body-x/y velocity bias is re-estimated from the smoothed states of the last
``bias_window_s`` (it corrects the prediction and the next odometry factors).
"""

from __future__ import annotations

import bisect
import logging
import math
from collections import deque
from typing import Any

import numpy as np

from fgslam.backend.plugins.base import PluginBase
from fgslam.backend.smoother.state import NavSample, State
from fgslam.factors.keys import X
from fgslam.factors.navdata import NavdataIntegrator, YawStepFilter
from fgslam.geometry import rot_from_euler
from fgslam.types import Measurement, Sensor

log = logging.getLogger(__name__)


class NavdataOdometry(PluginBase):
    name = "navdata"
    sensors = frozenset({Sensor.NAVDATA})

    def bind(self, core: Any) -> None:
        super().bind(core)
        self.samples: deque[NavSample] = deque()
        self.last_t_ns: int | None = None
        self.yaw_filter = YawStepFilter(self.config.navdata)
        self.vel_bias_mps = np.zeros(3)

    def accept(self, m: Measurement) -> NavSample | None:  # type: ignore[override]
        """The checked sample (appended to the buffer), or None if it was skipped."""
        d = m.data
        vals = (d.vx_mps, d.vy_mps, d.vz_mps, d.roll_rad, d.pitch_rad, d.yaw_rad, d.altitude_m)
        if not all(math.isfinite(v) for v in vals):
            self.core.skip("navdata", f"non-finite value at t_ns={m.t_ns}")
            return None
        if self.last_t_ns is not None and m.t_ns <= self.last_t_ns:
            kind = "duplicate" if m.t_ns == self.last_t_ns else "out-of-order"
            self.core.skip("navdata", f"{kind} timestamp {m.t_ns}")
            return None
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
        if v[2] == 0.0:
            vz_world = self.core.sonar.vz_substitute_mps(int(m.t_ns))
            if vz_world is not None:
                R = rot_from_euler(*rpy)
                v[2] = (vz_world - R[2, 0] * v[0] - R[2, 1] * v[1]) / max(R[2, 2], 0.5)
        s = NavSample(int(m.t_ns), v, rpy, float(d.altitude_m),
                      vz_known=v[2] != 0.0 or self.config.navdata.vz_unreported_sigma_mps <= 0)
        self.samples.append(s)
        return s

    def trim(self, t_now_ns: int, t_state_ns: int) -> None:
        """Drop samples older than ``navdata_buffer_s`` that lie before the newest state."""
        nav = self.samples
        while len(nav) > 2 and nav[0].t_ns < t_state_ns and (t_now_ns - nav[0].t_ns) > \
                self.config.navdata_buffer_s * 1e9:
            nav.popleft()

    # -- queries of the buffer ---------------------------------------------------------------------------
    def integrate(self, t_from: int, t_to: int) -> NavdataIntegrator:
        """Navdata integrated over (t_from, t_to], anchored at the attitude of the sample at/before t_from."""
        integ = NavdataIntegrator(self.config.navdata)
        samples = list(self.samples)
        times = [s.t_ns for s in samples]
        i0 = max(bisect.bisect_right(times, t_from) - 1, 0)
        integ.reset(t_from, *samples[i0].rpy, vel_bias_mps=self.vel_bias_mps)
        for s in samples[i0 + 1:]:
            if s.t_ns > t_to:
                break
            if s.t_ns > t_from:
                integ.add(s.t_ns, *s.v, *s.rpy, vz_known=s.vz_known)
        integ.extend_to(t_to)
        return integ

    def climb_m(self, t_from: int, t_to: int) -> float:
        """Vertical displacement (world z) integrated from navdata velocities over (t_from, t_to]."""
        dz = 0.0
        prev_t = None
        for s in self.samples:
            if s.t_ns <= t_from:
                prev_t = s.t_ns
                continue
            if s.t_ns > t_to:
                break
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

    # -- the motion model --------------------------------------------------------------------------------
    def between(self, prev: State, st: State) -> NavdataIntegrator:
        """The navdata of (prev, st]: its odometry factor is ``odo.factor(X(prev), X(st))``."""
        odo = self.integrate(prev.t_ns, st.t_ns)
        st.raw_translation_m = odo.raw_translation_m()
        st.interval_s = odo.duration_s
        return odo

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
        return {"yaw_steps": self.yaw_filter.steps}
