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
from fgslam.factors.altitude import altitude_factor, biased_altitude_factor, ground_floor_factor, sonar_height_m
from fgslam.factors.keys import L, O, X
from fgslam.factors.noise import robust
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


class Ground:
    """The ground under the drone need not be the floor plane (``terrain_walk_m_per_sqrt_m`` > 0).

    Where navdata measures vz, each state's ground height (minus its sonar bias ``O(i)``) may walk from the previous
    state's by ``terrain_walk_m_per_sqrt_m`` per sqrt(m) flown (robust: a step is an outlier of a walk), and a floor
    landmark lies on the ground under the state that first saw it, within the same walk over the distance between
    them (PX4's terrain estimator, with the navdata climb instead of a barometer as the independent height). That
    would give up what a flat floor tells, so each such loose factor is confirmed later, once
    ``terrain_window_s`` of flight after it shows no change of ground: the sonar's height change between states
    against the navdata climb, summed over the window, within ``terrain_detect_m``. A confirmation adds the factor
    that makes the pair as tight as on the plane (the bias walk; the floor prior's sigma) — on a flat floor the
    smoother then holds what it always held, ``terrain_window_s`` (floor landmarks ``terrain_hold_s``) later.
    Once the ground changed, a new floor landmark waits until a state flies within ``terrain_confirm_radius_m`` of
    it; then it lies on that state's ground: as tight as on the plane where no change is seen around the pass,
    else within the walk over their horizontal distance (the sonar measured the ground right there).
    """

    def __init__(self, sonar: Sonar) -> None:
        self.sonar = sonar
        self.config = sonar.config
        self.steps: deque[tuple[int, float]] = deque()  # (t_ns, navdata climb - sonar height change) per state
        self.beyond = 0  # states in a row with the summed difference beyond terrain_detect_m
        self.changes: deque[int] = deque()  # state times where the summed difference exceeded terrain_detect_m
        self.walks: deque[tuple[int, int, int, float, float]] = deque()  # (t_ns, a, b, tight, loose) to confirm
        self.floors: deque[tuple[int, int, int, float, float]] = deque()  # (t_ns of i0, landmark, i0, tight, loose)
        self.loose_states: set[int] = set()  # states whose ground walked loosely from the previous one's
        self.changed_states: set[int] = set()  # ... and it was not confirmed flat
        self.confirmed_walks = self.confirmed_floors = 0
        self.near_floors = 0  # landmarks tied to the ground of a state that flew near them, where it changes
        # floor landmarks left loose once the ground changed, until a state flies over them: (tight, loose)
        self.unconfirmed: dict[int, tuple[float, float]] = {}
        self.passes: deque[tuple[int, int, int, float, float]] = deque()  # (t_ns, landmark, state, tight, distance m)

    def walk(self, st: State, prev: State, tight: float, loose: float) -> None:
        self.loose_states.add(st.index)
        self.walks.append((st.t_ns, prev.index, st.index, tight, loose))

    def floor(self, t_ns: int, landmark: int, i0: int, tight: float, loose: float) -> None:
        """A floor landmark tied loosely to the ground under state ``i0`` (made at ``t_ns``): to be confirmed."""
        self.floors.append((t_ns, landmark, i0, tight, loose))

    def observe(self, t_ns: int, difference_m: float) -> None:
        cfg = self.config
        self.steps.append((t_ns, difference_m))
        while self.steps and t_ns - self.steps[0][0] > cfg.terrain_window_s * 1e9:
            self.steps.popleft()
        self.beyond = self.beyond + 1 if abs(sum(d for _, d in self.steps)) > cfg.terrain_detect_m else 0
        # a lasting difference (three states running): a box top under the drone passes in a fraction of a second
        if self.beyond >= 3:
            if not self.changes or t_ns - self.changes[-1] > cfg.terrain_hold_s * 1e9:
                log.info("the ground under the drone changes at t=%.2f s (sonar against the navdata climb): its "
                         "height is estimated there", t_ns / 1e9)
            self.changes.append(t_ns)

    def changed_between(self, t0_ns: int, t1_ns: int) -> bool:
        return any(t0_ns <= t <= t1_ns for t in self.changes)

    def confirm(self, now_ns: int) -> None:
        """Confirm (tighten) the loose factors whose time plus the window has passed without a change of ground."""
        cfg, core = self.config, self.sonar.core
        est = core.estimate
        window = int(cfg.terrain_window_s * 1e9)
        hold = int(cfg.terrain_hold_s * 1e9)
        while self.walks and self.walks[0][0] + window <= now_ns:
            t, a, b, tight, loose = self.walks.popleft()
            if self.changed_between(t, t + window):
                self.changed_states.add(b)
            elif est.exists(O(a)) and est.exists(O(b)):
                core.add(gtsam.BetweenFactorDouble(O(a), O(b), 0.0, gtsam.noiseModel.Isotropic.Sigma(
                    1, complement_sigma(tight, loose))), (a, b))
                self.confirmed_walks += 1
        vision = core.vision
        while self.floors and self.floors[0][0] + window + hold <= now_ns:
            t, j, i0, tight, loose = self.floors.popleft()
            if j not in vision.in_graph:
                continue
            if self.changes or self.changed_between(t - hold, t + window + hold):
                # the ground is not flat everywhere: a landmark is confirmed where the drone flies over it
                self.unconfirmed[j] = (tight, loose)
                continue
            if est.exists(O(i0)) and est.exists(L(j)):
                core.add(ground_floor_factor(L(j), O(i0), cfg.floor_z_m, complement_sigma(tight, loose),
                                             cfg.landmark_floor_kernel, cfg.landmark_floor_k), (i0,), (j,))
                self.confirmed_floors += 1
        self._flown_over(now_ns)
        while self.passes and self.passes[0][0] + window <= now_ns:
            t, j, k, tight, near = self.passes.popleft()
            if j not in vision.in_graph or not (est.exists(O(k)) and est.exists(L(j))):
                continue
            if self.changed_between(t - window, t + window):
                # the ground changes there: the landmark is still on the ground the sonar measured under state k,
                # within the walk over their horizontal distance (a steady slope or bump is not flat, but smooth)
                sigma = math.hypot(tight, cfg.terrain_walk_m_per_sqrt_m * math.sqrt(near))
                self.near_floors += 1
            else:
                sigma = tight  # on the ground the sonar measured under state k, which flew over it
                self.confirmed_floors += 1
            core.add(ground_floor_factor(L(j), O(k), cfg.floor_z_m, sigma, cfg.landmark_floor_kernel,
                                         cfg.landmark_floor_k), (k,), (j,))
        while self.changes and self.changes[0] < now_ns - 2 * (window + hold):
            self.changes.popleft()

    def _flown_over(self, now_ns: int) -> None:
        """The unconfirmed floor landmarks within ``terrain_confirm_radius_m`` of the newest state (horizontally)
        wait ``terrain_window_s`` for a confirmation against that state's ground."""
        if not self.unconfirmed:
            return
        core = self.sonar.core
        est = core.estimate
        # the newest state with an estimate (the state being added has none yet)
        st = next((s for s in reversed(core.states) if est.exists(X(s.index))), None)
        if st is None:
            return
        c = est.atPose3(X(st.index)).translation()
        in_graph = core.vision.in_graph
        for j in [j for j in self.unconfirmed if j not in in_graph]:
            del self.unconfirmed[j]  # left the graph (frozen or marginalized): nothing to confirm
        ids = [j for j in self.unconfirmed if est.exists(L(j))]
        if not ids:
            return
        pts = np.array([est.atPoint3(L(j)) for j in ids])
        d = np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1])
        for j, dj in zip(np.asarray(ids).tolist(), d.tolist(), strict=True):
            if dj <= self.config.terrain_confirm_radius_m:
                tight, _ = self.unconfirmed.pop(j)
                self.passes.append((now_ns, j, st.index, tight, dj))

    def stats(self) -> dict[str, Any]:
        return {"ground_loose_states": len(self.loose_states), "ground_changed_states": len(self.changed_states),
                "ground_confirmed_walks": self.confirmed_walks, "ground_confirmed_floors": self.confirmed_floors,
                "ground_near_floors": self.near_floors}


def complement_sigma(tight: float, loose: float) -> float:
    """Sigma of the factor that, beside one of ``loose``, gives the information of one of ``tight``."""
    info = 1.0 / tight**2 - 1.0 / loose**2
    return 1.0 / math.sqrt(info) if info > 1e-12 else 1e6 * loose


class Sonar(PluginBase):
    name = "sonar"
    sensors = frozenset({Sensor.ALTITUDE})
    config_keys = ("sonar_sigma_m", "sonar_kernel", "sonar_k", "sonar_max_dt_s", "sonar_gate_m", "sonar_reaccept_s",
                   "sonar_max_climb_mps", "sonar_min_range_m", "sonar_offset_m", "sonar_vz_window_s",
                   "takeoff_imu_threshold_mps2", "takeoff_imu_max_s", "sonar_bias_prior_sigma_m",
                   "sonar_bias_walk_m_per_sqrt_s", "sonar_bias_needs_vz", "terrain_walk_m_per_sqrt_m", "terrain_walk_k",
                   "terrain_window_s", "terrain_detect_m", "terrain_hold_s", "terrain_confirm_radius_m")

    def bind(self, core: Any) -> None:
        super().bind(core)
        cfg = self.config
        self.heights: deque[tuple[int, float]] = deque(maxlen=400)
        self.ground = Ground(self) if cfg.terrain_walk_m_per_sqrt_m > 0 else None
        self._new_bias = -1  # the state whose O(i) is being added (not in the estimate yet)
        self.bias_started = False  # a state has a bias / ground variable O(i) (the sonar is no world z then)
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

    @property
    def has_bias(self) -> bool:
        """States carry a sonar bias variable ``O(i)`` (estimated bias, or the ground's height under the drone)."""
        return self.config.sonar_bias_prior_sigma_m > 0 or self.config.terrain_walk_m_per_sqrt_m > 0

    def on_state(self, st: State, prev: State | None, values: gtsam.Values, frame: Any | None) -> None:
        self._new_bias = -1
        if self.has_bias:
            self._bias_variable(st, prev, values)
            if values.exists(O(st.index)):
                self._new_bias = st.index  # its sonar factor, attached now, is biased
        self.attach(st)

    def _bias_variable(self, st: State, prev: State | None, values: gtsam.Values) -> None:
        """The state's sonar bias ``O(i)``: a random walk from the previous state's, else a prior at 0. With the
        terrain walk, where navdata measures vz, the ground's height under the drone may walk too (see
        :class:`Ground`)."""
        cfg, core = self.config, self.core
        if core.nav.raw_vz_t_ns < 0 and (cfg.sonar_bias_prior_sigma_m <= 0 or cfg.sonar_bias_needs_vz):
            # no variable before navdata has measured a climb: the ground's height (terrain only) or the sonar's
            # bias is told from the sonar only by a climb measured without it (else it trades with the scale)
            return
        self.bias_started = True
        if prev is not None and core.estimate.exists(O(prev.index)):
            values.insert(O(st.index), core.estimate.atDouble(O(prev.index)))
            tight = cfg.sonar_bias_walk_m_per_sqrt_s * math.sqrt(max((st.t_ns - prev.t_ns) / 1e9, 1e-3))
            # the ground may walk only where navdata measured the climb itself (not the sonar's or IMU's stand-in)
            if self.ground is not None and core.nav.raw_vz_t_ns >= prev.t_ns and \
                    core.nav.integrate(prev.t_ns, st.t_ns)._vz_unknown_s == 0.0:
                p0 = core.estimate.atPose3(X(prev.index)).translation()
                p1 = values.atPose3(X(st.index)).translation() if values.exists(X(st.index)) else p0
                loose = math.hypot(tight, cfg.terrain_walk_m_per_sqrt_m * math.sqrt(
                    float(np.hypot(p1[0] - p0[0], p1[1] - p0[1]))))
                core.add(gtsam.BetweenFactorDouble(O(prev.index), O(st.index), 0.0, gtsam.noiseModel.Robust.Create(
                    gtsam.noiseModel.mEstimator.Huber.Create(cfg.terrain_walk_k),
                    gtsam.noiseModel.Isotropic.Sigma(1, loose))), (prev.index, st.index))
                self.ground.walk(st, prev, tight, loose)
                h0, h1 = self._median_height(prev.t_ns), self._median_height(st.t_ns)
                if h0 is not None and h1 is not None:
                    self.ground.observe(st.t_ns, core.nav.climb_m(prev.t_ns, st.t_ns) - (h1 - h0))
            else:
                core.add(gtsam.BetweenFactorDouble(O(prev.index), O(st.index), 0.0, robust(
                    gtsam.noiseModel.Isotropic.Sigma(1, tight), *cfg.bias_step("sonar"))),
                    (prev.index, st.index))
            if self.ground is not None:
                self.ground.confirm(st.t_ns)
        else:
            values.insert(O(st.index), 0.0)
            # the take-off point is on the floor: the ground there is floor_z_m (1 mm without an estimated bias)
            core.add(gtsam.PriorFactorDouble(O(st.index), 0.0, gtsam.noiseModel.Isotropic.Sigma(
                1, cfg.sonar_bias_prior_sigma_m if cfg.sonar_bias_prior_sigma_m > 0 else 1e-3)), (st.index,))

    def height_at(self, t_ns: int) -> float | None:
        """The world z the sonar gives a state at ``t_ns`` (its plausible height nearest in time, within
        ``sonar_max_dt_s``); None without one, or once a bias or ground variable makes it another quantity (until
        then, e.g. on an AR.Drone whose navdata reports no vz, the sonar is the world z as without them)."""
        if self.bias_started:
            return None
        return nearest(self.heights, t_ns, self.config.sonar_max_dt_s)

    def _median_height(self, t_ns: int) -> float | None:
        """Median of the plausible sonar heights within ``sonar_max_dt_s`` of ``t_ns`` (None without any): an echo
        inside the gate moves a mean of three by centimetres, not their median."""
        w = self.config.sonar_max_dt_s * 1e9
        hs = [h for t, h in self.heights if abs(t - t_ns) <= w]
        return float(np.median(hs)) if hs else None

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
        if self.has_bias and (self.core.estimate.exists(O(st.index)) or self._new_bias == st.index):
            self.core.add(biased_altitude_factor(X(st.index), O(st.index), h, cfg.sonar_sigma_m, cfg.sonar_kernel,
                                                 cfg.sonar_k), (st.index,))
        else:
            self.core.add(altitude_factor(X(st.index), h, cfg.sonar_sigma_m, cfg.sonar_kernel, cfg.sonar_k),
                          (st.index,))

    def stats(self) -> dict[str, Any]:
        b = self.bias_m()
        out = {} if b is None else {"sonar_bias_m": round(b, 5)}
        if self.ground is not None:
            out.update(self.ground.stats())
        return out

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
