"""The baselines as online fusions: ``replace``, ``ekf`` and ``navdata`` behind the interface of
:class:`~fgslam.backend.isam2.Isam2Fusion`, so that :class:`~fgslam.backend.estimator.Estimator` and the online
:class:`~fgslam.online.pipeline.Pipeline` run them in the loop exactly as they run isam2 (``fgslam fly --method``).

They are the ``replace-fe`` / ``ekf-fe`` fusions of :func:`fgslam.backend.run.run_fusion_fe` fed online: the visual
pose is the new front-end's PnP pose of each tracked frame (the same front-end isam2 uses, predicted from this
fusion's own pose), arriving when the front-end has tracked it (the host clock at that moment: the real latency,
not a model). ``navdata`` is :class:`~fgslam.backend.replace.ReplaceOnArrival` without any visual pose: dead
reckoning of the navdata velocities with the navdata yaw, z from the navdata altitude. Each publishes one pose per
navdata sample. They keep no keyframes, landmarks or graph (the pipeline's final bundle adjustment is skipped).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from fgslam.backend.baseline_config import EkfConfig, ReplaceConfig
from fgslam.types import Measurement, Navdata, PoseEstimate, Sensor, Trajectory

ONLINE_BASELINES = ("replace", "ekf", "navdata")


class _BaselineFusion:
    """What the Estimator and the Pipeline read of a fusion, for a fusion without a graph."""

    name = "baseline"

    def __init__(self) -> None:
        self.n_states = 0
        self.n_updates = 0
        self.n_skipped = 0
        self.n_landmarks = 0
        self.restarts = 0
        self._t: list[int] = []
        self._T: list[np.ndarray] = []
        self.visual_used = 0
        self.visual_offered = 0
        self.visual_age_ms: list[float] = []
        self.clock_ns = time.time_ns  # when a visual pose arrives: now, on the host clock the driver stamps with

    # --- the estimate ----------------------------------------------------------------------------------------
    def _publish(self, pose: PoseEstimate | None) -> PoseEstimate | None:
        if pose is not None:
            self._t.append(int(pose.t_ns))
            self._T.append(np.asarray(pose.T_world_body, dtype=float))
        return pose

    def predict(self, t_ns: int) -> np.ndarray | None:
        return self._T[-1].copy() if self._T else None

    def trajectory(self) -> Trajectory:
        from fgslam.io.tum import trajectory_from_poses

        if not self._t:
            return Trajectory(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4)), name=self.name)
        return trajectory_from_poses(self._t, self._T, name=self.name)

    def keyframes(self) -> Trajectory:
        return Trajectory(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4)), name="keyframes")

    def landmarks(self) -> dict[int, np.ndarray]:
        return {}

    def landmark_estimates(self) -> dict[int, np.ndarray]:
        return {}

    def pending_floor_points(self) -> dict[int, np.ndarray]:
        return {}

    def marginal_covariance(self) -> np.ndarray | None:
        return None

    def finish(self) -> None:
        return None

    def stats(self) -> dict[str, Any]:
        s: dict[str, Any] = {"fusion": self.name, "visual_offered": self.visual_offered,
                             "visual_used": self.visual_used}
        if self.visual_age_ms:
            s["visual_age_ms_p50"] = float(np.percentile(self.visual_age_ms, 50))
            s["visual_age_ms_p95"] = float(np.percentile(self.visual_age_ms, 95))
        return s

    # --- the input -------------------------------------------------------------------------------------------
    def process(self, m: Measurement) -> PoseEstimate | None:
        if m.sensor is Sensor.NAVDATA:
            return self._publish(self._navdata(int(m.t_ns), m.data))
        if m.sensor is Sensor.CAMERA:
            pose = getattr(m.data, "pose", None)
            if pose is not None:
                self.visual_offered += 1
                now_ns = self.clock_ns()
                self.visual_age_ms.append((now_ns - int(m.t_ns)) / 1e6)
                if self._visual(now_ns, int(m.t_ns), np.asarray(pose.T_world_body, dtype=float)):
                    self.visual_used += 1
            return None
        self._other(m)
        return None

    def _navdata(self, t_ns: int, nav: Navdata) -> PoseEstimate | None:
        raise NotImplementedError

    def _visual(self, arrival_ns: int, t_image_ns: int, T_world_body: np.ndarray) -> bool:
        return False

    def _other(self, m: Measurement) -> None:
        return None


class ReplaceFusion(_BaselineFusion):
    """ucl_drone's replace-on-arrival (:class:`~fgslam.backend.replace.ReplaceOnArrival`) fed the front-end's poses."""

    name = "replace"

    def __init__(self, config: ReplaceConfig | None = None, use_visual: bool = True) -> None:
        from fgslam.backend.replace import ReplaceOnArrival

        super().__init__()
        self.fusion = ReplaceOnArrival(config)
        self.use_visual = use_visual

    def _navdata(self, t_ns: int, nav: Navdata) -> PoseEstimate | None:
        return self.fusion.process_navdata(t_ns, nav)

    def _visual(self, arrival_ns: int, t_image_ns: int, T_world_body: np.ndarray) -> bool:
        return self.use_visual and self.fusion.process_visual(arrival_ns, t_image_ns, T_world_body)

    def stats(self) -> dict[str, Any]:
        return {**super().stats(), **self.fusion.counts}


class NavdataFusion(ReplaceFusion):
    """Navdata dead reckoning: replace-on-arrival that never gets a visual pose."""

    name = "navdata"

    def __init__(self, config: ReplaceConfig | None = None) -> None:
        super().__init__(config, use_visual=False)


class EkfFusion(_BaselineFusion):
    """The ``ekf`` baseline (:class:`~fgslam.backend.ekf.LaggedEkf`): navdata, attitude, sonar and the front-end's
    poses, each at its capture time (a late visual pose rewinds the filter)."""

    name = "ekf"

    def __init__(self, config: EkfConfig | None = None) -> None:
        from fgslam.backend.ekf import LaggedEkf

        super().__init__()
        self.filter = LaggedEkf(config)

    def _navdata(self, t_ns: int, nav: Navdata) -> PoseEstimate | None:
        from fgslam.backend.ekf import Event, NavInput

        return self.filter.process(Event(t_ns, NavInput(*(float(v) for v in nav[:7]))))

    def _visual(self, arrival_ns: int, t_image_ns: int, T_world_body: np.ndarray) -> bool:
        from fgslam.backend.ekf import Event, VisualMeasurement
        from fgslam.backend.replace import yaw_of

        T = T_world_body
        before = self.filter.ekf.counts.get("visual_used", 0) if hasattr(self.filter.ekf, "counts") else 0
        self.filter.process(Event(t_image_ns, VisualMeasurement(float(T[0, 3]), float(T[1, 3]), float(T[2, 3]),
                                                                yaw_of(T))))
        after = self.filter.ekf.counts.get("visual_used", 0) if hasattr(self.filter.ekf, "counts") else 1
        return after != before

    def _other(self, m: Measurement) -> None:
        from fgslam.backend.ekf import AttitudeInput, Event, SonarMeasurement

        if m.sensor is Sensor.ATTITUDE:
            self.filter.process(Event(int(m.t_ns), AttitudeInput(float(m.data[0]), float(m.data[1]))))
        elif m.sensor is Sensor.ALTITUDE and math.isfinite(float(m.data[0])) and float(m.data[0]) > 0:
            self.filter.process(Event(int(m.t_ns), SonarMeasurement(float(m.data[0]))))

    def stats(self) -> dict[str, Any]:
        f = self.filter
        return {**super().stats(), **dict(getattr(f.ekf, "counts", {})), "replays": f.replays,
                "measurements_too_old": f.too_old}


def baseline_factory(method: str, config: Any) -> Any:
    """A ``fusion_factory`` for :class:`~fgslam.backend.estimator.Estimator`: ``(K, T_body_cam, backend, T0)``."""
    if method not in ONLINE_BASELINES:
        raise ValueError(f"unknown baseline {method!r}")

    def make(K: Any, T_body_cam: Any, backend: Any, T_world_body0: Any) -> _BaselineFusion:
        if method == "replace":
            return ReplaceFusion(config.replace)
        if method == "navdata":
            return NavdataFusion(config.replace)
        return EkfFusion(config.ekf)

    return make


__all__ = ["ONLINE_BASELINES", "EkfFusion", "NavdataFusion", "ReplaceFusion", "baseline_factory"]
