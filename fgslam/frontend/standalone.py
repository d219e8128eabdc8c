"""The new front-end alone over a log: its per-frame PnP poses, for ``replace-fe`` and ``ekf-fe``.

Why alone and not recorded from inside an ``isam2`` run: there the front-end's prediction is the smoother's pose and
its map's landmarks follow the graph's estimates after each update (``backend.sync_frontend_map``), so its PnP poses
would already carry the factor graph's gain, and ``replace-fe`` / ``ekf-fe`` would be fed by the very fusion they
are compared with. Here the :class:`~fgslam.frontend.frontend.Frontend` runs as ``fgslam track --prediction navdata``
does, with its own map and, as its prediction only, navdata dead reckoning
(:func:`~fgslam.backend.dead_reckoning.integrate_navdata`: x = y = 0 and the navdata yaw at the first sample, the
world frame of ``replace`` and ``ekf``; navdata attitude; the navdata altitude, also the floor distance). Unlike
``fgslam track --prediction navdata`` no ground truth places the start: nothing but the sensors a fusion has.

Each image whose frame has a PnP pose (``FrameResult.pose``) gives a
:class:`~fgslam.frontend.vo2016.VisualPose` ``(t_ns = capture time, T_world_body, n_inliers)``, the same type as the
2016 odometry's, and every frame's front-end wall time is kept (``FrameResult.ms``) for the ``measured`` latency
model (:func:`fgslam.backend.latency.arrival_times`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from fgslam.errors import FgslamError, FrontendError
from fgslam.frontend.camera import CameraModel
from fgslam.frontend.config import FrontendConfig
from fgslam.frontend.frontend import Frontend
from fgslam.frontend.track_log import PosePredictor, target_image_for
from fgslam.frontend.vo2016 import VisualPose
from fgslam.geometry import rot_from_euler
from fgslam.types import Sensor


@dataclass
class FrontendPoses:
    """The standalone front-end's output: ``poses`` (frames with a PnP pose) and, for *every* frame tracked,
    ``frame_t_ns`` and ``frame_s`` (its wall time); ``stats``; ``wall_s`` the whole run."""

    poses: list[VisualPose]
    frame_t_ns: list[int]
    frame_s: list[float]
    stats: dict[str, Any]
    wall_s: float

    def pose_wall_s(self) -> list[float]:
        """The wall time of each pose's frame (aligned with ``poses``)."""
        by_t = dict(zip(self.frame_t_ns, self.frame_s, strict=True))
        return [by_t[int(p.t_ns)] for p in self.poses]


def navdata_predictor(reader: Any) -> PosePredictor:
    """Navdata dead reckoning from x = y = 0 with the navdata yaw (no ground truth), as a pose predictor."""
    from fgslam.backend.dead_reckoning import integrate_navdata

    t = reader.times(Sensor.NAVDATA)
    nav = reader.values(Sensor.NAVDATA)
    if len(t) < 2:
        raise FgslamError(f"{reader.path}: the front-end's navdata prediction needs a navdata stream")
    return PosePredictor(t, integrate_navdata(t, nav), rot_from_euler(nav[:, 3], nav[:, 4], nav[:, 5]))


def run_frontend_poses(reader: Any, config: FrontendConfig | None = None) -> FrontendPoses:
    """Run the front-end alone over every image of ``reader`` (a LogReader); see the module docstring."""
    if reader.meta.camera is None or Sensor.CAMERA not in reader.streams:
        raise FgslamError(f"{reader.path}: the front-end's poses need a camera stream")
    predict = navdata_predictor(reader)
    t_nav0 = int(reader.times(Sensor.NAVDATA)[0])
    fe = Frontend(CameraModel.from_intrinsics(reader.meta.camera), reader.meta.T_body_cam, config,
                  target_image=target_image_for(reader))
    poses: list[VisualPose] = []
    frame_t: list[int] = []
    frame_s: list[float] = []
    rejected = before_nav = 0
    t0 = time.perf_counter()
    for m in reader.stream((Sensor.CAMERA,)):
        image = getattr(m.data, "image", None)
        if image is None:
            continue
        if int(m.t_ns) < t_nav0:  # nothing to place it yet (the estimator skips these too)
            before_nav += 1
            continue
        pred = predict(int(m.t_ns))
        assert pred is not None
        try:
            fr = fe.track(int(m.t_ns), image, pred, float(pred[2, 3]))
        except FrontendError:
            rejected += 1
            continue
        frame_t.append(int(m.t_ns))
        frame_s.append(fr.ms / 1e3)
        if fr.pose is not None:
            poses.append(VisualPose(int(m.t_ns), np.asarray(fr.pose.T_world_body, dtype=float), fr.pose.n_inliers))
    wall_s = time.perf_counter() - t0
    ms = np.asarray(frame_s) * 1e3
    stats = {"frames": len(frame_t), "visual_poses": len(poses), "frames_rejected": rejected,
             "frames_before_navdata": before_nav, "landmarks": len(fe.landmarks),
             "ms_per_frame_p50": float(np.percentile(ms, 50)) if len(ms) else None,
             "ms_per_frame_p95": float(np.percentile(ms, 95)) if len(ms) else None}
    fe.close()
    return FrontendPoses(poses, frame_t, frame_s, stats, wall_s)


__all__ = ["FrontendPoses", "navdata_predictor", "run_frontend_poses"]
