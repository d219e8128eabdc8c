"""The ``replace`` baseline (ucl_drone's pose_estimation): queue semantics on hand-made sequences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgslam.backend.replace import RateLimiter, ReplaceConfig, ReplaceOnArrival, fuse_replace, yaw_of
from fgslam.errors import ConfigError
from fgslam.frontend.vo2016 import VisualPose
from fgslam.geometry import make_T, rot_from_euler
from fgslam.types import Navdata

DT_NS = 10_000_000  # navdata at 100 Hz
COS_PITCH = math.cos(0.02)  # the navdata's pitch tilts the body velocity


def _navdata(n: int, vx_mps: float = 0.1, yaw_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` samples of a constant forward velocity, level, at 0.9 m (navdata altitude)."""
    t = np.arange(n, dtype=np.int64) * DT_NS
    nav = np.tile([vx_mps, 0.0, 0.0, 0.01, -0.02, yaw_rad, 0.9], (n, 1))
    return t, nav


def _visual(t_ns: int, x_m: float, y_m: float, yaw_rad: float) -> VisualPose:
    return VisualPose(t_ns, make_T(rot_from_euler(0.0, 0.0, yaw_rad), (x_m, y_m, 1.0)), 100)


def test_late_visual_pose_plus_queued_increments():
    t, nav = _navdata(201)
    # image at 0.5 s says (1.0, 0.2, 0.1 rad); it arrives 0.3 s later, at 0.8 s (after that navdata sample)
    poses, stats = fuse_replace(t, nav, [_visual(500_000_000, 1.0, 0.2, 0.1)], ReplaceConfig(visual_delay_s=0.3))
    assert stats["visual_used"] == 1
    by_t = {p.t_ns: p.T_world_body for p in poses}
    # before the arrival: pure navdata integration, 0.1 m/s along x
    assert by_t[800_000_000][0, 3] == pytest.approx(0.08 * COS_PITCH)
    assert by_t[800_000_000][1, 3] == pytest.approx(0.0)
    # right after: the visual pose + the 30 increments queued since the image (0.51 .. 0.80 s), made along x
    # with the old yaw, + the first increment made with the replaced yaw
    T = by_t[810_000_000]
    assert T[0, 3] == pytest.approx(1.0 + COS_PITCH * (30 * 0.001 + 0.001 * math.cos(0.1)), abs=1e-12)
    assert T[1, 3] == pytest.approx(0.2 + COS_PITCH * 0.001 * math.sin(0.1), abs=1e-12)
    assert yaw_of(T) == pytest.approx(0.1, abs=1e-12)
    # z, roll, pitch straight from navdata
    assert T[2, 3] == pytest.approx(0.9)
    assert np.allclose(T[:3, :3], rot_from_euler(0.01, -0.02, 0.1))
    # one published pose per navdata sample
    assert [p.t_ns for p in poses] == t.tolist()


def test_increments_older_than_the_image_are_flushed():
    f = ReplaceOnArrival(ReplaceConfig())
    for k in range(101):
        f.process_navdata(k * DT_NS, Navdata(0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))
    assert len(f.queue) == 100
    assert f.process_visual(1_000_000_000, 600_000_000, make_T(np.eye(3), (0.0, 0.0, 1.0)))
    # increments stamped 0.61 .. 1.00 s remain: 40 of them
    assert len(f.queue) == 40
    assert f.x_m == pytest.approx(0.04)
    # a second visual pose uses only what is newer than its own image
    assert f.process_visual(1_000_000_000, 900_000_000, make_T(np.eye(3), (2.0, 0.0, 1.0)))
    assert len(f.queue) == 10
    assert f.x_m == pytest.approx(2.01)


def test_visual_poses_older_than_half_a_second_are_dropped():
    t, nav = _navdata(201)
    cfg = ReplaceConfig(visual_delay_s=0.6)
    poses, stats = fuse_replace(t, nav, [_visual(200_000_000, 5.0, 5.0, 1.0)], cfg)
    assert stats["visual_dropped_old"] == 1 and stats["visual_used"] == 0
    assert poses[-1].T_world_body[0, 3] == pytest.approx(0.2 * COS_PITCH)
    assert poses[-1].T_world_body[1, 3] == pytest.approx(0.0)


def test_queue_keeps_only_200_increments():
    f = ReplaceOnArrival(ReplaceConfig(max_visual_age_s=10.0))
    for k in range(301):
        f.process_navdata(k * DT_NS, Navdata(0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))
    assert len(f.queue) == 200
    # an image from 0.5 s: the increments 0.51 .. 1.00 s were lost from the queue; only the last 200 count
    f.process_visual(3_000_000_000, 500_000_000, make_T(np.eye(3), (0.0, 0.0, 1.0)))
    assert f.x_m == pytest.approx(0.2)
    assert f.counts["queue_short"] == 1


def test_rate_limiting():
    stamps = [round(k * 1e9 / 30) for k in range(300)]  # 10 s at 30 Hz
    lim = RateLimiter(2.3)
    kept = [t for t in stamps if lim.keep(t)]
    assert len(kept) == pytest.approx(23, abs=1)
    assert min(np.diff(kept)) >= 1e9 / 2.3 - 1e9 / 30
    assert all(RateLimiter(0.0).keep(t) for t in stamps)
    t, nav = _navdata(1001)
    vis = [_visual(s, 0.0, 0.0, 0.0) for s in stamps]
    _, stats = fuse_replace(t, nav, vis, ReplaceConfig(visual_rate_hz=2.3))
    assert stats["visual_rate_limited"] == len(stamps) - len(kept)
    assert stats["visual_used"] + stats["visual_arrived_after_end"] == len(kept)


def test_config_is_validated():
    with pytest.raises(ConfigError, match="replace.visual_delay_s"):
        ReplaceConfig(visual_delay_s=-1.0)
    with pytest.raises(ConfigError, match="replace.queue_size"):
        ReplaceConfig(queue_size=0)
