"""The start of a flight: the first state's pose from a static alignment on the floor or an alignment in the air.

* **On the floor** (the first navdata sample's sonar below its range, ``static_alignment_s`` > 0): the first
  state waits ``static_alignment_s`` for IMU samples; at rest the accelerometer sees gravity, which gives the
  tilt, and the AHRS's angles (relative to the AR.Drone's flat trim) start as its bias from that.
* **In the air**: the first state is made at once (the front-end needs its pose) with a loose height;
  ``static_alignment_s`` later the mean navdata altitude of the interval gives it its height and the output
  starts with its pose (the poses before were provisional: the front-end's prediction only).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from typing import Any

import gtsam
import numpy as np

from fgslam.backend.climb import G_MPS2
from fgslam.backend.plugins.base import PluginBase
from fgslam.backend.smoother.state import NavSample
from fgslam.factors.altitude import altitude_factor
from fgslam.factors.keys import X
from fgslam.geometry import rot_from_euler
from fgslam.types import Measurement, PoseEstimate, Sensor

log = logging.getLogger(__name__)

# the first state's height prior while the alignment in the air runs: a start only (its sonar sample and then the
# interval's mean navdata altitude give the height)
AIR_ALIGN_START_HEIGHT_SIGMA_M = 0.5


class Alignment(PluginBase):
    """IMU samples give the tilt at rest and feed the take-off climb (the sonar plug-in's); see the module."""

    name = "alignment"
    sensors = frozenset({Sensor.IMU})
    config_keys = ("static_alignment_s",)

    def bind(self, core: Any) -> None:
        super().bind(core)
        self.first_nav_t: int | None = None
        self.imu_rest: deque[tuple[int, np.ndarray]] = deque(maxlen=400)
        self.air_until: int | None = None  # the alignment in the air ends at the first navdata sample from here
        self.samples = 0  # navdata samples the alignment (on the floor or in the air) consumed without an output

    def accept(self, m: Measurement) -> None:
        """IMU samples (not preintegrated here) for the tilt at rest and the take-off climb; the specific force
        is rotated to world z with the newest navdata roll/pitch."""
        core = self.core
        climb = core.sonar.climb
        aligning = not core.states and self.config.static_alignment_s > 0
        if not aligning and (climb is None or climb.phase == "done"):
            return
        f = np.array(m.data[3:6], dtype=float)
        if not np.all(np.isfinite(f)):
            core.skip("imu", f"non-finite value at t_ns={m.t_ns}")
            return
        if aligning:
            self.imu_rest.append((int(m.t_ns), f))
        if climb is not None and climb.phase != "done":
            nav = core.nav.samples
            roll, pitch = (nav[-1].rpy[:2] if nav else (0.0, 0.0))
            climb.add(int(m.t_ns), float(rot_from_euler(roll, pitch, 0.0)[2] @ f))

    def waiting_on_floor(self, s: NavSample) -> bool:
        """The first state waits ``static_alignment_s`` for IMU samples when the first navdata sample finds the
        drone on the floor (the sonar below its range)."""
        cfg = self.config
        if self.first_nav_t is None:
            self.first_nav_t = s.t_ns
        return (cfg.static_alignment_s > 0 and self.core.T_world_body0 is None
                and self.core.nav.samples[0].altitude_m < cfg.sonar_min_range_m
                and (s.t_ns - self.first_nav_t) < cfg.static_alignment_s * 1e9)

    def first_pose(self, s: NavSample) -> tuple[np.ndarray, np.ndarray | None, float]:
        """The first state's pose, its AHRS bias (or None) and the sigma of its height prior; starts the
        alignment in the air where it applies."""
        cfg, core = self.config, self.core
        ahrs_bias0 = None
        if core.T_world_body0 is not None:
            T0 = np.asarray(core.T_world_body0, dtype=float)
        else:
            T0 = np.eye(4)
            rpy = s.rpy
            tilt = self.accel_tilt(s.t_ns) if cfg.static_alignment_s > 0 else None
            if tilt is not None:
                att = core.attitude.attitude_at(s.t_ns)
                ahrs_bias0 = (att[:2] if att is not None else s.rpy[:2]) - tilt
                rpy = np.array([tilt[0], tilt[1], s.rpy[2]])
                log.info("static alignment: tilt from the accelerometer (%.2f, %.2f) deg, AHRS bias (%.2f, %.2f) deg",
                         *np.degrees(tilt), *np.degrees(ahrs_bias0))
            T0[:3, :3] = rot_from_euler(*rpy)
            T0[2, 3] = s.altitude_m
        height_sigma_m = cfg.prior_height_sigma_m if cfg.prior_height_sigma_m > 0 else cfg.prior_position_sigma_m
        if (core.T_world_body0 is None and cfg.static_alignment_s > 0 and cfg.prior_height_sigma_m > 0
                and s.altitude_m >= cfg.sonar_min_range_m):
            self.air_until = s.t_ns + int(cfg.static_alignment_s * 1e9)
            height_sigma_m = AIR_ALIGN_START_HEIGHT_SIGMA_M
        return T0, ahrs_bias0, height_sigma_m

    def accel_tilt(self, t_ns: int) -> np.ndarray | None:
        """Roll/pitch (rad) of gravity in the mean specific force of the IMU samples of the alignment, if there are
        at least 10 and they show rest (each axis' spread < 0.3 m/s^2, |f| within 15 % of g: this AR.Drone's
        accelerometer reads 9.03-9.12 m/s^2 at rest)."""
        lo = t_ns - int((self.config.static_alignment_s + 0.05) * 1e9)
        f = np.array([v for t, v in self.imu_rest if lo <= t <= t_ns])
        if len(f) < 10 or f.std(axis=0).max() > 0.3:
            return None
        m = f.mean(axis=0)
        if not 0.85 * G_MPS2 < np.linalg.norm(m) < 1.15 * G_MPS2:
            return None
        return np.array([math.atan2(m[1], m[2]), math.atan2(-m[0], math.hypot(m[1], m[2]))])

    def aligned_height_m(self, t0_ns: int, t1_ns: int) -> tuple[float, int]:
        """Height at ``t0_ns`` from the navdata altitudes of [t0, t1], each moved back by the navdata's own vertical
        motion since t0 (none where vz is unreported), and how many samples gave it."""
        samples = [s for s in self.core.nav.samples if t0_ns <= s.t_ns <= t1_ns]
        z_rel, t_prev, heights = 0.0, samples[0].t_ns, []
        for s in samples:
            if s.vz_known:
                z_rel += float(rot_from_euler(*s.rpy)[2] @ s.v) * (s.t_ns - t_prev) / 1e9
            t_prev = s.t_ns
            heights.append(s.altitude_m - z_rel)
        return float(np.mean(heights)), len(heights)

    def finish_in_air(self, t_ns: int) -> PoseEstimate:
        """The end of the alignment in the air (at navdata sample ``t_ns``): the first state's height factor from
        the mean navdata altitude of the interval (and its attitude factor, if still due), one update, and the
        output starts. Its first pose is the first state's estimate, at that state's time: the origin of the
        estimate's own frame, so a pilot's zero (and the anchored ATE's) carries no error of the interval."""
        core = self.core
        self.air_until = None
        st0 = core.states[0]
        z_m, n = self.aligned_height_m(st0.t_ns, t_ns)
        in_graph = core.estimate.exists(X(st0.index))  # (not a smoother restarted since on a later state)
        if in_graph:
            core.add(altitude_factor(X(st0.index), z_m, self.config.prior_height_sigma_m, kernel=None),
                     (st0.index,))
            core.attitude.attach_now(st0)
            try:
                core.update(gtsam.Values())
            except core.Unsolvable as exc:
                core.skip("alignment", f"the first state's aligned height was not fused: {exc}")
        log.info("aligned in the air over %.2f s: first height %.3f m from %d navdata altitudes",
                 (t_ns - st0.t_ns) / 1e9, z_m, n)
        first = st0 if in_graph else core.states[-1]
        T0 = core.estimate.atPose3(X(first.index)).matrix()
        core.output.restart(first.t_ns, T0)
        core.reanchor()
        core.output.unpublished = True
        return PoseEstimate(first.t_ns, T0)
