"""Sonar height: a robust ``PoseTranslationPrior3D`` on z per state, gated against box tops; the take-off climb.

A sonar range (plus ``sonar_offset_m``) is tilt-corrected with the AHRS attitude and accepted if it continues
the last accepted height moved by the navdata's own climb since (a box top or a spurious echo is a step); after
``sonar_reaccept_s`` of rejections the reference resets (a real change of floor level). While navdata reports
no vz, the IMU's take-off climb (:mod:`fgslam.backend.climb`) stands in until the sonar reads, and then the
sonar's climb rate until tracking starts.

With ``sonar_bias_prior_sigma_m`` > 0 the sonar's bias is estimated in the graph instead of fixed: each state
has a variable ``O(i)`` (range + ``sonar_offset_m`` = z + bias), a random walk from the previous state's, and
its sonar factor is ``z + O(i) = h`` (GTSAM's native ``BarometricFactor``, :func:`biased_altitude_factor`).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from typing import Any

import gtsam
import numpy as np

from fgslam.backend.climb import TakeOffClimb
from fgslam.backend.plugins.base import PluginBase
from fgslam.backend.smoother.state import State
from fgslam.factors.altitude import altitude_factor, biased_altitude_factor, sonar_height_m
from fgslam.factors.keys import O, X
from fgslam.types import Measurement, Sensor

log = logging.getLogger(__name__)


def nearest(buf: deque, t_ns: int, max_dt_s: float) -> Any | None:
    """The value of the ``(t_ns, value)`` buffer entry nearest ``t_ns`` within ``max_dt_s``, else None."""
    best, best_dt = None, max_dt_s * 1e9
    for t, v in reversed(buf):
        dt = abs(t - t_ns)
        if dt <= best_dt:
            best, best_dt = v, dt
        elif t < t_ns:
            break
    return best


class Sonar(PluginBase):
    name = "sonar"
    sensors = frozenset({Sensor.ALTITUDE})
    config_keys = ("sonar_sigma_m", "sonar_kernel", "sonar_k", "sonar_max_dt_s", "sonar_gate_m", "sonar_reaccept_s",
                   "sonar_max_climb_mps", "sonar_min_range_m", "sonar_offset_m", "sonar_vz_window_s",
                   "takeoff_imu_threshold_mps2", "takeoff_imu_max_s", "sonar_bias_prior_sigma_m",
                   "sonar_bias_walk_m_per_sqrt_s")

    def bind(self, core: Any) -> None:
        super().bind(core)
        cfg = self.config
        self.heights: deque[tuple[int, float]] = deque(maxlen=400)
        self._ref: tuple[int, float] | None = None
        self._rejected_since: int | None = None
        # the take-off's climb from the IMU while navdata reports no vz and the sonar reads nothing yet
        self.climb = (TakeOffClimb(cfg.takeoff_imu_threshold_mps2, max_climb_s=cfg.takeoff_imu_max_s)
                      if cfg.takeoff_imu_threshold_mps2 > 0 else None)

    def accept(self, m: Measurement) -> None:
        z = m.data.altitude_m
        if not math.isfinite(z):
            self.core.skip("altitude", f"non-finite value at t_ns={m.t_ns}")
            return
        if z < self.config.sonar_min_range_m:
            self.core.skip("altitude-range",
                           f"sonar {z:.3f} m below its minimum range (on the ground?) at t_ns={m.t_ns}")
            return
        z += self.config.sonar_offset_m
        rpy = self.core.attitude.attitude_at(int(m.t_ns))
        if rpy is None:
            rpy = self.core.nav.rpy_at(int(m.t_ns))
        h = sonar_height_m(float(z), rpy[0], rpy[1]) if rpy is not None else float(z)
        if not self._plausible(int(m.t_ns), h):
            return
        self.heights.append((int(m.t_ns), h))
        if self.climb is not None and self.climb.phase != "done":
            self.climb.end()  # the sonar measures the height from here on
            log.info("take-off climb from the IMU ends at the first sonar height %.3f m (integrated: %.3f m)",
                     h, self.climb.height_m)
        # a sonar sample that arrives after its state was made is attached late
        states = self.core.states
        if states:
            st = states[-1]
            if not st.has_altitude and abs(m.t_ns - st.t_ns) <= self.config.sonar_max_dt_s * 1e9:
                self.attach(st)

    def on_state(self, st: State, prev: State | None, values: gtsam.Values, frame: Any | None) -> None:
        if self.config.sonar_bias_prior_sigma_m > 0:
            self._bias_variable(st, prev, values)
        self.attach(st)

    def _bias_variable(self, st: State, prev: State | None, values: gtsam.Values) -> None:
        """The state's sonar bias ``O(i)``: a random walk from the previous state's, else a prior at 0."""
        cfg, core = self.config, self.core
        if prev is not None and core.estimate.exists(O(prev.index)):
            values.insert(O(st.index), core.estimate.atDouble(O(prev.index)))
            sigma = cfg.sonar_bias_walk_m_per_sqrt_s * math.sqrt(max((st.t_ns - prev.t_ns) / 1e9, 1e-3))
            core.add(gtsam.BetweenFactorDouble(O(prev.index), O(st.index), 0.0,
                                               gtsam.noiseModel.Isotropic.Sigma(1, sigma)), (prev.index, st.index))
        else:
            values.insert(O(st.index), 0.0)
            core.add(gtsam.PriorFactorDouble(O(st.index), 0.0, gtsam.noiseModel.Isotropic.Sigma(
                1, cfg.sonar_bias_prior_sigma_m)), (st.index,))

    def bias_m(self) -> float | None:
        """The newest state's sonar bias estimate (None without ``sonar_bias_prior_sigma_m``)."""
        states, est = self.core.states, self.core.estimate
        if not states or not est.exists(O(states[-1].index)):
            return None
        return float(est.atDouble(O(states[-1].index)))

    def attach(self, st: State) -> None:
        """Sonar factor from the plausible sonar height nearest the state's time (if close enough)."""
        h = nearest(self.heights, st.t_ns, self.config.sonar_max_dt_s)
        if h is None:
            return
        cfg = self.config
        st.has_altitude = True
        if cfg.sonar_bias_prior_sigma_m > 0:
            self.core.add(biased_altitude_factor(X(st.index), O(st.index), h, cfg.sonar_sigma_m, cfg.sonar_kernel,
                                                 cfg.sonar_k), (st.index,))
        else:
            self.core.add(altitude_factor(X(st.index), h, cfg.sonar_sigma_m, cfg.sonar_kernel, cfg.sonar_k),
                          (st.index,))

    def stats(self) -> dict[str, Any]:
        b = self.bias_m()
        return {} if b is None else {"sonar_bias_m": round(b, 5)}

    def _plausible(self, t_ns: int, h_m: float) -> bool:
        """Is this sonar height the floor's? (see the module docstring)"""
        cfg = self.config
        ref = self._ref
        if ref is None:
            self._ref = (t_ns, h_m)
            return True
        t_ref, h_ref = ref
        dz = self.core.nav.climb_m(t_ref, t_ns)
        # navdata vz is often reported as 0 (real AR.Drone logs): allow the drone's own climb rate too
        tolerance = cfg.sonar_gate_m + cfg.sonar_max_climb_mps * max(t_ns - t_ref, 0) / 1e9
        if abs(h_m - (h_ref + dz)) <= tolerance:
            self._ref = (t_ns, h_m)
            self._rejected_since = None
            return True
        if self._rejected_since is None:
            self._rejected_since = t_ns
        if t_ns - self._rejected_since > cfg.sonar_reaccept_s * 1e9:
            log.warning("sonar reads %.3f m for %.1f s against %.3f m expected: taking it as the new floor level",
                        h_m, (t_ns - self._rejected_since) / 1e9, h_ref + dz)
            self._ref = (t_ns, h_m)
            self._rejected_since = None
            return True
        self.core.skip("altitude-gate", f"sonar height {h_m:.3f} m vs {h_ref + dz:.3f} m expected at t_ns={t_ns}")
        return False

    def vz_substitute_mps(self, t_ns: int) -> float | None:
        """World vz for a navdata sample that reports none: the IMU's climb, else (until tracking starts) the
        sonar's climb rate; None if neither."""
        if self.climb is not None and self.climb.climbing:
            return self.climb.vz_mps
        if self.config.sonar_vz_window_s > 0 and not self.core.vision.tracking_ready:
            return self.climb_rate_mps(t_ns)
        return None

    def climb_rate_mps(self, t_ns: int) -> float | None:
        """Vertical velocity (world z) as the least-squares slope of the plausible sonar heights of the last
        ``sonar_vz_window_s`` before ``t_ns``; None without at least 5 of them spread over half the window."""
        window_ns = self.config.sonar_vz_window_s * 1e9
        ts, hs = [], []
        for t, h in reversed(self.heights):
            if t > t_ns:
                continue
            if t_ns - t > window_ns:
                break
            ts.append(t)
            hs.append(h)
        if len(ts) < 5 or (ts[0] - ts[-1]) < window_ns / 2:
            return None
        t_s = (np.asarray(ts, dtype=float) - ts[0]) / 1e9
        h_m = np.asarray(hs)
        tc = t_s - t_s.mean()
        return float(tc @ (h_m - h_m.mean()) / (tc @ tc))
