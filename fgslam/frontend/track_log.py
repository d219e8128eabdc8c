"""Run the front-end alone over a log (what ``fgslam track`` and ``benchmarks/frontend.py`` do).

The front-end gets, as its *prediction* only, the log's ground truth (``prediction="groundtruth"``) or
navdata dead reckoning (``prediction="navdata"``, :func:`fgslam.backend.dead_reckoning.integrate_navdata` with the
navdata attitude), and the latest sonar altitude before each image.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from fgslam.errors import FrontendError
from fgslam.frontend.camera import CameraModel
from fgslam.frontend.config import FrontendConfig
from fgslam.frontend.frontend import FrameResult, Frontend
from fgslam.geometry import make_T, rot_from_euler, rot_from_quat_wxyz
from fgslam.io.logformat import LogReader
from fgslam.types import Sensor

ProgressFn = Callable[[int, int], None]


class PosePredictor:
    """``T_world_body`` at any time from a sampled trajectory (linear position, slerp rotation, held outside)."""

    def __init__(self, t_ns: np.ndarray, positions_m: np.ndarray, R_world_body: np.ndarray) -> None:
        self.t_ns = np.asarray(t_ns, dtype=np.int64)
        self.positions_m = np.asarray(positions_m, dtype=float)
        order_ok = len(self.t_ns) >= 2 and np.all(np.diff(self.t_ns) > 0)
        self._slerp = Slerp(self.t_ns.astype(float), Rotation.from_matrix(R_world_body)) if order_ok else None
        self._R = np.asarray(R_world_body)

    def __call__(self, t_ns: int) -> np.ndarray | None:
        if len(self.t_ns) == 0:
            return None
        tq = float(np.clip(t_ns, self.t_ns[0], self.t_ns[-1]))
        p = np.array([np.interp(tq, self.t_ns, self.positions_m[:, k]) for k in range(3)])
        R = self._slerp(tq).as_matrix() if self._slerp is not None else self._R[0]
        return make_T(R, p)


def make_predictor(reader: LogReader, prediction: str) -> PosePredictor | None:
    """The prediction source of a log: ``groundtruth``, ``navdata`` or ``none``."""
    if prediction == "none":
        return None
    gt = reader.ground_truth()
    if prediction == "groundtruth":
        if gt is None or len(gt) == 0:
            raise FrontendError(f"{reader.path}: the log has no ground truth (use --prediction navdata)")
        return PosePredictor(gt.t_ns, gt.positions_m, rot_from_quat_wxyz(gt.quats_wxyz))
    if prediction == "navdata":
        from fgslam.backend.dead_reckoning import integrate_navdata

        t = reader.times(Sensor.NAVDATA)
        nav = reader.values(Sensor.NAVDATA)
        if len(t) < 2:
            raise FrontendError(f"{reader.path}: the log has no navdata to dead-reckon")
        p0 = gt.positions_m[0] if gt is not None and len(gt) else None
        yaw0 = None
        if gt is not None and len(gt):
            R0 = rot_from_quat_wxyz(gt.quats_wxyz[0])
            yaw0 = float(np.arctan2(R0[1, 0], R0[0, 0]))
        pos = integrate_navdata(t, nav, p0, yaw0)
        yaw = nav[:, 5] + ((yaw0 - nav[0, 5]) if yaw0 is not None else 0.0)
        return PosePredictor(t, pos, rot_from_euler(nav[:, 3], nav[:, 4], yaw))
    raise FrontendError(f"unknown prediction {prediction!r} (groundtruth, navdata or none)")


def target_image_for(reader: Any) -> np.ndarray | None:
    """The moving target's template a log names in ``meta.yaml`` (:meth:`LogReader.target_image`), else None.

    Any reader without that method (another driver) has no target.
    """
    target_image = getattr(reader, "target_image", None)
    return target_image() if target_image is not None else None


@dataclass
class TrackRun:
    """The per-frame results of a front-end run and the images' times."""

    results: list[FrameResult]
    frontend: Frontend

    def summary(self) -> dict[str, Any]:
        """``frames``, ``keyframes``, ``ms_p50``, ``ms_p95`` and a few more counts."""
        ms = np.array([r.ms for r in self.results]) if self.results else np.zeros(1)
        states: dict[str, int] = {}
        for r in self.results:
            states[r.state.value] = states.get(r.state.value, 0) + 1
        return {
            "frames": len(self.results),
            "keyframes": int(sum(r.is_keyframe for r in self.results)),
            "ms_p50": float(np.percentile(ms, 50)),
            "ms_p95": float(np.percentile(ms, 95)),
            "ms_max": float(ms.max()),
            "tracks_mean": float(np.mean([len(r.track_ids) for r in self.results])) if self.results else 0.0,
            "observations_mean": float(np.mean([len(r.obs_ids) for r in self.results])) if self.results else 0.0,
            "landmarks": len(self.frontend.landmarks),
            "states": states,
        }

    def to_json(self) -> dict[str, Any]:
        """The ``frontend.json`` document: ``frames`` (per-frame stats) and ``summary``."""
        frames = [{"t_ns": r.t_ns, "n_tracked": r.n_tracked, "n_new": r.n_new, "is_keyframe": r.is_keyframe,
                   "ms": round(r.ms, 3), "state": r.state.value, "n_observations": len(r.obs_ids),
                   "pnp_inliers": r.pose.n_inliers if r.pose is not None else 0} for r in self.results]
        return {"frames": frames, "summary": self.summary()}

    def write_json(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1))


def iter_log_frames(reader: LogReader) -> Iterator[tuple[int, np.ndarray, float | None]]:
    """(t_ns, image, latest sonar altitude or None) for each image of a log."""
    t_alt = reader.times(Sensor.ALTITUDE)
    alt = reader.values(Sensor.ALTITUDE)
    for m in reader.stream((Sensor.CAMERA,)):
        k = int(np.searchsorted(t_alt, m.t_ns, side="right")) - 1
        a = float(alt[k, 0]) if k >= 0 and len(alt) else None
        yield m.t_ns, m.data.image, a  # type: ignore[union-attr]


def run_log(log: str | Path, config: FrontendConfig | None = None, prediction: str = "groundtruth",
            progress: ProgressFn | None = None, max_frames: int | None = None,
            on_frame: Callable[[np.ndarray, FrameResult], None] | None = None) -> TrackRun:
    """Run a :class:`Frontend` over every image of a log; ``on_frame(image, result)`` sees each frame."""
    reader = LogReader(log)
    if reader.meta.camera is None:
        raise FrontendError(f"{reader.path}: the log has no camera")
    fe = Frontend(CameraModel.from_intrinsics(reader.meta.camera), reader.meta.T_body_cam, config,
                  target_image=target_image_for(reader))
    predict = make_predictor(reader, prediction)
    n = len(reader.times(Sensor.CAMERA)) if max_frames is None else min(max_frames, len(reader.times(Sensor.CAMERA)))
    results: list[FrameResult] = []
    for k, (t_ns, img, alt) in enumerate(iter_log_frames(reader)):
        if k >= n:
            break
        res = fe.track(t_ns, img, predict(t_ns) if predict is not None else None, alt)
        results.append(res)
        if on_frame is not None:
            on_frame(img, res)
        if progress is not None:
            progress(k + 1, n)
    return TrackRun(results, fe)
