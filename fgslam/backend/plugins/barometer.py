"""Barometer: the worked example of a sensor plug-in (docs/architecture.md, "Adding a sensor").

Each state gets GTSAM's native ``BarometricFactor`` (``z + bias = h(p)``, ``h`` the standard atmosphere's height
of the pressure) against a barometer bias ``P(i)`` of its own: the pressure of the day and the weather move the
height a barometer reads by metres, so the bias is a variable, a random walk between states, with a wide prior
on the first. Not supported: the fixed-lag window and the recovery's rebuild do not carry ``P(i)`` (they know
poses, landmarks and the AHRS bias), so use it with the full smoother.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import gtsam

from fgslam.backend.plugins.base import PluginBase
from fgslam.backend.plugins.sonar import nearest
from fgslam.backend.smoother.state import State
from fgslam.factors.keys import X
from fgslam.types import Measurement, Sensor


def P(i: int) -> int:
    """Key of state i's barometer bias (m)."""
    return gtsam.symbol("p", i)


class Barometer(PluginBase):
    """Barometric height with a per-state bias (see the module docstring).

    ``sigma_m``: one reading's height noise (MS5611 datasheet: 0.012 mbar RMS is ~0.1 m; 0.5 m leaves room for
    prop wash); ``bias_walk_m_per_sqrt_s``: the bias's drift (a baro at steady temperature drifts ~1 m in
    30 min: 0.02 x sqrt(1800 s) = 0.85 m); ``bias_prior_sigma_m``: the first bias is unknown (the field's
    height); ``max_dt_s``: a reading further than that from a state's time is not used for it.
    """

    name = "barometer"
    sensors = frozenset({Sensor.BAROMETER})

    def __init__(self, sigma_m: float = 0.5, bias_walk_m_per_sqrt_s: float = 0.02, bias_prior_sigma_m: float = 1e3,
                 max_dt_s: float = 0.1) -> None:
        self.sigma_m, self.walk = sigma_m, bias_walk_m_per_sqrt_s
        self.bias_prior_sigma_m, self.max_dt_s = bias_prior_sigma_m, max_dt_s
        self.samples: deque[tuple[int, float]] = deque(maxlen=200)  # (t_ns, pressure in kPa: GTSAM's unit)
        self.factors = 0
        self._last: State | None = None

    def accept(self, m: Measurement) -> None:
        p_pa = float(m.data.pressure_pa)
        if not math.isfinite(p_pa) or p_pa <= 0:
            self.core.skip("barometer", f"pressure {p_pa} Pa at t_ns={m.t_ns}")
            return
        self.samples.append((int(m.t_ns), p_pa / 1e3))

    def on_state(self, st: State, prev: State | None, values: gtsam.Values, frame: Any | None) -> None:
        p_kpa = nearest(self.samples, st.t_ns, self.max_dt_s)
        if p_kpa is None:
            return
        core, last = self.core, self._last
        if last is not None and core.estimate.exists(P(last.index)):
            values.insert(P(st.index), core.estimate.atDouble(P(last.index)))
            sigma = self.walk * math.sqrt(max((st.t_ns - last.t_ns) / 1e9, 1e-3))
            core.add(gtsam.BetweenFactorDouble(P(last.index), P(st.index), 0.0,
                                               gtsam.noiseModel.Isotropic.Sigma(1, sigma)), (last.index, st.index))
        else:
            factor = gtsam.BarometricFactor(X(st.index), P(st.index), p_kpa, gtsam.noiseModel.Isotropic.Sigma(1, 1))
            bias0 = factor.heightOut(p_kpa) - float(values.atPose3(X(st.index)).translation()[2])
            values.insert(P(st.index), bias0)
            core.add(gtsam.PriorFactorDouble(P(st.index), bias0,
                                             gtsam.noiseModel.Isotropic.Sigma(1, self.bias_prior_sigma_m)), (st.index,))
        core.add(gtsam.BarometricFactor(X(st.index), P(st.index), p_kpa,
                                        gtsam.noiseModel.Isotropic.Sigma(1, self.sigma_m)), (st.index, st.index))
        self._last = st
        self.factors += 1

    def stats(self) -> dict[str, Any]:
        last, est = self._last, self.core.estimate
        bias = est.atDouble(P(last.index)) if last is not None and est.exists(P(last.index)) else None
        return {"barometer_factors": self.factors, "barometer_bias_m": bias}
