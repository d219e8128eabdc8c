"""The 2016 baseline, faithfully: ucl_drone's ``pose_estimation`` node ("replace on arrival", thesis 4.6).

* x, y and yaw are integrated from navdata: each navdata sample gives an increment (the body velocity
  rotated by the *fused* yaw and the navdata's roll/pitch, times the interval; the change of the navdata
  yaw), which is added to the fused pose and pushed, with its timestamp, on a queue of at most
  ``queue_size`` increments (``std::queue`` in the C++);
* a visual pose (the ``vo`` method's PnP pose, stamped with its image's capture time) reaches the node
  ``visual_delay_s`` after the capture (the thesis measured about 300 ms). On arrival the increments older
  than its image are flushed from the queue, and x, y, yaw are *replaced* by the visual pose plus the sum of
  the increments still queued (those since the capture). A visual pose older than ``max_visual_age_s`` on
  arrival is dropped;
* z, roll and pitch come straight from navdata (its altitude estimate and AHRS angles);
* the fused pose is published once per navdata sample.

``visual_rate_hz`` limits the visual poses used to that rate (0: every pose the front-end gives; the 2016
mapping node managed about 2.3 Hz). :class:`ReplaceOnArrival` is the algorithm (no I/O);
:func:`run_replace` runs it on a log and its visual poses. ``replace-fe`` (:func:`fgslam.backend.run.run_fusion_fe`)
is the same fusion fed the new front-end's PnP poses, arriving by the latency model of
:mod:`fgslam.backend.latency` (``arrival_ns``) instead of ``visual_delay_s``.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from fgslam.backend.baseline_config import ReplaceConfig
from fgslam.errors import FgslamError
from fgslam.geometry import make_T, rot_from_euler, wrap_angle
from fgslam.types import Navdata, PoseEstimate, Sensor

if TYPE_CHECKING:
    from fgslam.backend.method import MethodOutput
    from fgslam.config import Config
    from fgslam.frontend.vo2016 import VisualPose
    from fgslam.io.logformat import LogReader


class Increment(NamedTuple):
    """One navdata increment of the queue: stamp of the sample that ended it, dx, dy [m], dyaw [rad]."""

    t_ns: int
    dx_m: float
    dy_m: float
    dyaw_rad: float


def yaw_of(T_world_body: np.ndarray) -> float:
    """Yaw (ZYX) of a 4x4 ``T_world_body``."""
    return math.atan2(float(T_world_body[1, 0]), float(T_world_body[0, 0]))


class RateLimiter:
    """Keeps timestamps at most ``rate_hz`` on average (phase-locked slots); ``rate_hz=0`` keeps all."""

    def __init__(self, rate_hz: float) -> None:
        self.period_ns = int(round(1e9 / rate_hz)) if rate_hz > 0 else 0
        self._next_ns: int | None = None

    def keep(self, t_ns: int) -> bool:
        """Whether the sample at ``t_ns`` is kept (call in time order)."""
        if self.period_ns == 0:
            return True
        if self._next_ns is None:
            self._next_ns = t_ns + self.period_ns
            return True
        if t_ns < self._next_ns:
            return False
        while self._next_ns <= t_ns:
            self._next_ns += self.period_ns
        return True


class ReplaceOnArrival:
    """ucl_drone's ``pose_estimation`` fusion. Feed navdata and visual poses in arrival order.

    :meth:`process_navdata` integrates one sample and returns the published pose; :meth:`process_visual`
    applies one visual pose at its arrival time (returns whether it was used).
    """

    def __init__(self, config: ReplaceConfig | None = None) -> None:
        self.config = config or ReplaceConfig()
        self.queue: deque[Increment] = deque(maxlen=self.config.queue_size)
        self.x_m = 0.0
        self.y_m = 0.0
        self.yaw_rad = 0.0
        self._nav: Navdata | None = None
        self._nav_t_ns: int | None = None
        self.counts = {"visual_used": 0, "visual_dropped_old": 0, "visual_before_navdata": 0,
                       "queue_short": 0}

    def process_navdata(self, t_ns: int, nav: Navdata) -> PoseEstimate:
        """Integrate one navdata sample (x, y, yaw increments queued) and return the fused pose at ``t_ns``."""
        if self._nav is None or self._nav_t_ns is None:
            # first sample: the world frame starts at x = y = 0 with the navdata yaw (as the vo's first keyframe)
            self.yaw_rad = nav.yaw_rad
        else:
            dt_s = (t_ns - self._nav_t_ns) / 1e9
            R = rot_from_euler(nav.roll_rad, nav.pitch_rad, self.yaw_rad)
            v_world = R @ np.array([nav.vx_mps, nav.vy_mps, nav.vz_mps])
            inc = Increment(t_ns, float(v_world[0] * dt_s), float(v_world[1] * dt_s),
                            float(wrap_angle(nav.yaw_rad - self._nav.yaw_rad)))
            self.queue.append(inc)
            self.x_m += inc.dx_m
            self.y_m += inc.dy_m
            self.yaw_rad = float(wrap_angle(self.yaw_rad + inc.dyaw_rad))
        self._nav = nav
        self._nav_t_ns = t_ns
        return PoseEstimate(t_ns, self.pose())

    def process_visual(self, arrival_t_ns: int, t_image_ns: int, T_world_body: np.ndarray) -> bool:
        """Replace x, y, yaw by the visual pose of the image at ``t_image_ns`` plus the increments since."""
        if self._nav is None:
            self.counts["visual_before_navdata"] += 1
            return False
        if arrival_t_ns - t_image_ns > self.config.max_visual_age_s * 1e9:
            self.counts["visual_dropped_old"] += 1
            return False
        # flush the increments that happened before the image was taken
        if self.queue and self.queue[0].t_ns > t_image_ns and len(self.queue) == self.queue.maxlen:
            self.counts["queue_short"] += 1
        while self.queue and self.queue[0].t_ns <= t_image_ns:
            self.queue.popleft()
        # the visual pose plus what navdata measured since the capture
        self.x_m = float(T_world_body[0, 3]) + sum(i.dx_m for i in self.queue)
        self.y_m = float(T_world_body[1, 3]) + sum(i.dy_m for i in self.queue)
        self.yaw_rad = float(wrap_angle(yaw_of(T_world_body) + sum(i.dyaw_rad for i in self.queue)))
        self.counts["visual_used"] += 1
        return True

    def pose(self) -> np.ndarray:
        """The published ``T_world_body``: fused x, y, yaw; navdata z, roll, pitch."""
        if self._nav is None:
            raise FgslamError("replace: no navdata yet")
        n = self._nav
        return make_T(rot_from_euler(n.roll_rad, n.pitch_rad, self.yaw_rad), (self.x_m, self.y_m, n.altitude_m))


def fuse_replace(nav_t_ns: np.ndarray, navdata: np.ndarray, visual: Sequence[VisualPose],
                 config: ReplaceConfig | None = None, arrival_ns: Sequence[int] | None = None
                 ) -> tuple[list[PoseEstimate], dict[str, Any]]:
    """Run :class:`ReplaceOnArrival` on navdata rows (vx, vy, vz, roll, pitch, yaw, altitude) and visual poses.

    Each visual pose arrives ``visual_delay_s`` after its image, or at ``arrival_ns[k]`` when given (one per
    pose of ``visual``: the latency model of :mod:`fgslam.backend.latency`); events at the same time are handled
    navdata first. Returns the published poses (one per navdata sample) and counters.
    """
    cfg = config or ReplaceConfig()
    fusion = ReplaceOnArrival(cfg)
    limiter = RateLimiter(cfg.visual_rate_hz)
    delay_ns = int(round(cfg.visual_delay_s * 1e9))
    arrive = list(arrival_ns) if arrival_ns is not None else [int(v.t_ns) + delay_ns for v in visual]
    if len(arrive) != len(visual):
        raise FgslamError(f"replace: {len(arrive)} arrival times for {len(visual)} visual poses")
    order = sorted(range(len(visual)), key=lambda k: int(visual[k].t_ns))
    kept_k = [k for k in order if limiter.keep(int(visual[k].t_ns))]
    kept = [visual[k] for k in kept_k]
    arrivals = sorted(((int(arrive[k]), i) for i, k in enumerate(kept_k)))
    out: list[PoseEstimate] = []
    j = 0
    for t_ns, row in zip(np.asarray(nav_t_ns, dtype=np.int64).tolist(), np.asarray(navdata, dtype=float),
                         strict=True):
        # visual poses that arrived before this navdata sample
        while j < len(arrivals) and arrivals[j][0] < t_ns:
            v = kept[arrivals[j][1]]
            fusion.process_visual(arrivals[j][0], int(v.t_ns), v.T_world_body)
            j += 1
        nav = Navdata(*(float(x) for x in row[:7]))
        out.append(fusion.process_navdata(t_ns, nav))
    stats: dict[str, Any] = dict(fusion.counts)
    stats["visual_given"] = len(visual)
    stats["visual_rate_limited"] = len(visual) - len(kept)
    stats["visual_arrived_after_end"] = len(arrivals) - j
    return out, stats


def run_replace(reader: LogReader, config: Config, visual: Sequence[VisualPose] | None = None,
                arrival_ns: Sequence[int] | None = None, name: str = "replace") -> MethodOutput:
    """The ``replace`` method on a log: its visual poses (computed with ``config.vo`` unless given) and navdata;
    ``arrival_ns``: when each visual pose arrives (default: ``replace.visual_delay_s`` after its image)."""
    from fgslam.backend.method import MethodOutput
    from fgslam.frontend.vo2016 import visual_poses
    from fgslam.io.tum import trajectory_from_poses

    t_nav = reader.times(Sensor.NAVDATA)
    if len(t_nav) == 0:
        raise FgslamError(f"{reader.path}: the replace method needs a navdata stream")
    t0 = time.perf_counter()
    if visual is None:
        visual = visual_poses(reader, config.vo)
    t1 = time.perf_counter()
    poses, stats = fuse_replace(t_nav, reader.values(Sensor.NAVDATA), visual, config.replace, arrival_ns)
    stats["fusion_wall_s"] = time.perf_counter() - t1
    stats["frontend_wall_s"] = t1 - t0
    traj = trajectory_from_poses([p.t_ns for p in poses], [p.T_world_body for p in poses], name=name)
    return MethodOutput(traj, stats)


__all__ = ["Increment", "RateLimiter", "ReplaceConfig", "ReplaceOnArrival", "fuse_replace", "run_replace",
           "yaw_of"]
