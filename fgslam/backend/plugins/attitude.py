"""AHRS attitude: a roll/pitch factor per state (yaw free), optionally against an AHRS bias variable per state.

``Attitude`` attaches the AHRS sample nearest the state's time, or (``attitude_average_s``) the mean of the
samples around it once they have arrived; without an attitude stream the navdata angles are the AHRS.
``AhrsBias`` (``estimate_ahrs_bias``) gives each state a roll/pitch bias ``A(i)``, a random walk between states
(the AR.Drone's angles are relative to its flat trim, not to gravity).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import gtsam
import numpy as np

from fgslam.backend.plugins.base import PluginBase
from fgslam.backend.plugins.sonar import nearest
from fgslam.backend.smoother.state import State
from fgslam.factors.attitude import ahrs_bias_prior, ahrs_bias_walk, attitude_factor, biased_attitude_factor
from fgslam.factors.keys import A, X
from fgslam.types import Measurement, Sensor


class AhrsBias(PluginBase):
    name = "ahrs-bias"
    config_keys = ("estimate_ahrs_bias", "ahrs_bias_prior_sigma_rad", "ahrs_bias_walk_rad_per_sqrt_s",
                   "bias_step_kernel", "bias_step_k", "bias_step_walks")

    def bind(self, core: Any) -> None:
        super().bind(core)
        # the first state's bias (the static alignment sets it from the accelerometer at rest)
        self.bias0: np.ndarray | None = None

    def on_state(self, st: State, prev: State | None, values: gtsam.Values, frame: Any | None) -> None:
        """The state's AHRS bias variable: a random walk from ``prev``'s, or a prior (at ``bias0``, else 0)."""
        cfg, est = self.config, self.core.estimate
        if not cfg.estimate_ahrs_bias:
            return
        if prev is not None and prev.has_ahrs_bias and est.exists(A(prev.index)):
            values.insert(A(st.index), est.atPoint2(A(prev.index)))
            self.core.add(ahrs_bias_walk(A(prev.index), A(st.index), cfg.ahrs_bias_walk_rad_per_sqrt_s,
                                         (st.t_ns - prev.t_ns) / 1e9, *cfg.bias_step("ahrs")),
                          (prev.index, st.index))
        else:
            b0 = np.zeros(2) if self.bias0 is None else np.asarray(self.bias0, dtype=float)
            values.insert(A(st.index), b0)
            self.core.add(ahrs_bias_prior(A(st.index), cfg.ahrs_bias_prior_sigma_rad, b0), (st.index,))
        st.has_ahrs_bias = True

    def bias_rad(self) -> np.ndarray | None:
        """The newest state's AHRS roll/pitch bias estimate (None without estimate_ahrs_bias)."""
        states, est = self.core.states, self.core.estimate
        st = states[-1] if states else None
        if st is None or not st.has_ahrs_bias or not est.exists(A(st.index)):
            return None
        return np.asarray(est.atPoint2(A(st.index)), dtype=float)

    def stats(self) -> dict[str, Any]:
        import math

        bias = self.bias_rad()
        return {"ahrs_bias_deg": None if bias is None else [round(math.degrees(float(b)), 4) for b in bias]}


class Attitude(PluginBase):
    name = "attitude"
    sensors = frozenset({Sensor.ATTITUDE})
    config_keys = ("attitude_sigma_rad", "attitude_max_dt_s", "attitude_average_s")

    def bind(self, core: Any) -> None:
        super().bind(core)
        self.samples: deque[tuple[int, np.ndarray]] = deque(maxlen=800)
        # states whose attitude factor waits for the AHRS samples after them (attitude_average_s)
        self.due: deque[State] = deque()

    def accept(self, m: Measurement) -> None:
        rpy = np.array(m.data[:3], dtype=float)
        if not np.all(np.isfinite(rpy)):
            self.core.skip("attitude", f"non-finite value at t_ns={m.t_ns}")
            return
        self.samples.append((int(m.t_ns), rpy))
        states = self.core.states
        if self.due:
            self.attach_due(int(m.t_ns))
        elif states and self.config.attitude_average_s <= 0:
            st = states[-1]
            if not st.has_attitude and abs(m.t_ns - st.t_ns) <= self.config.attitude_max_dt_s * 1e9:
                self.attach(st)

    def on_state(self, st: State, prev: State | None, values: gtsam.Values, frame: Any | None) -> None:
        self.attach(st)

    def on_navdata(self, t_ns: int) -> None:
        """Without an attitude stream the navdata angles are the AHRS: a navdata sample may complete a window."""
        if self.due and not self.samples:
            self.attach_due(t_ns)

    def attitude_at(self, t_ns: int) -> np.ndarray | None:
        """The AHRS sample within ``attitude_max_dt_s`` nearest ``t_ns``."""
        return nearest(self.samples, t_ns, self.config.attitude_max_dt_s)

    def attach_due(self, newest_t_ns: int) -> None:
        """Attitude factors of the states whose averaging window the AHRS samples now cover."""
        half_ns = self.config.attitude_average_s * 0.5e9
        recent = self.core.states[-8:]
        while self.due and self.due[0].t_ns + half_ns <= newest_t_ns:
            st = self.due.popleft()
            if any(s is st for s in recent) and not st.has_attitude:  # (not a state dropped since)
                self.attach(st, due=True)

    def mean_rp(self, t_ns: int) -> np.ndarray | None:
        """Mean roll/pitch of the AHRS samples within attitude_average_s / 2 of ``t_ns`` (the attitude stream, or
        the navdata angles without one); None if there are none."""
        half_ns = self.config.attitude_average_s * 0.5e9
        if self.samples:
            rp = [v[:2] for t, v in self.samples if abs(t - t_ns) <= half_ns]
        else:
            rp = [s.rpy[:2] for s in self.core.nav.samples if abs(s.t_ns - t_ns) <= half_ns]
        return np.mean(rp, axis=0) if rp else None

    def attach(self, st: State, due: bool = False) -> None:
        """The state's attitude factor: the AHRS sample nearest in time, or (attitude_average_s) the mean of the
        samples around it once they have arrived (the state waits in ``due`` until then)."""
        if self.config.attitude_average_s > 0:
            if not due:
                self.due.append(st)
                return
            rpy = self.mean_rp(st.t_ns)
        else:
            rpy = self.attitude_at(st.t_ns)
            if rpy is None:
                rpy = self.core.nav.rpy_at(st.t_ns)
        if rpy is None:
            return
        st.ahrs_rp_rad = np.asarray(rpy[:2], dtype=float)
        roll, pitch = float(st.ahrs_rp_rad[0]), float(st.ahrs_rp_rad[1])
        if st.has_ahrs_bias:
            self.core.add(biased_attitude_factor(X(st.index), A(st.index), roll, pitch,
                                                 self.config.attitude_sigma_rad), (st.index, st.index))
        else:
            self.core.add(attitude_factor(X(st.index), roll, pitch, self.config.attitude_sigma_rad), (st.index,))
        st.has_attitude = True

    def attach_now(self, st: State) -> None:
        """The state's attitude factor now if it still waits for its averaging window (end of an alignment)."""
        if not st.has_attitude and any(d is st for d in self.due):
            self.due = deque(d for d in self.due if d is not st)
            self.attach(st, due=True)

    def flush(self) -> None:
        """End of the stream: the states still inside their averaging window take the samples there are."""
        if self.due:
            self.attach_due(np.iinfo(np.int64).max // 2)
