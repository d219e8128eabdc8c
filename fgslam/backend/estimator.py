"""The online estimator: the visual front-end feeding a fusion method, one measurement at a time (no I/O).

``Estimator.process(m)``: camera images go through :class:`~fgslam.frontend.frontend.Frontend` (with the
fusion's current pose as the prediction and its height as the floor distance), and the resulting
``FrameResult`` goes to the fusion as ``Measurement(t_ns, Sensor.CAMERA, frame_result)``; every other
measurement goes to the fusion directly. A frame the front-end rejects (wrong size, corrupt) is logged and
skipped; the estimator keeps running.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from fgslam.backend.config import Isam2Config
from fgslam.backend.isam2 import Isam2Fusion
from fgslam.errors import FrontendError
from fgslam.frontend.camera import CameraModel
from fgslam.frontend.config import FrontendConfig
from fgslam.frontend.frontend import FrameResult, Frontend
from fgslam.types import CameraFrame, Measurement, PoseEstimate, Sensor

log = logging.getLogger(__name__)


class Estimator:
    """Front-end + iSAM2 fusion behind one ``process`` call."""

    def __init__(self, camera: CameraModel | None, T_body_cam: np.ndarray | None,
                 backend: Isam2Config | None = None, frontend: FrontendConfig | None = None,
                 target_image: np.ndarray | None = None, T_world_body0: np.ndarray | None = None) -> None:
        self.camera = camera
        self.frontend = (Frontend(camera, T_body_cam, frontend, target_image=target_image)
                         if camera is not None and T_body_cam is not None else None)
        self.fusion = Isam2Fusion(camera.K if camera is not None else None, T_body_cam, backend, T_world_body0)
        self.frame_results: list[FrameResult] = []
        self.frontend_ms: list[float] = []
        self.frames_rejected = 0
        self.frames_before_navdata = 0

    def process(self, m: Measurement) -> PoseEstimate | None:
        """Consume one measurement; returns the fused pose for navdata samples."""
        if m.sensor is Sensor.CAMERA and isinstance(m.data, CameraFrame):
            if self.frontend is None or m.data.image is None:
                return None
            pred = self.fusion.predict(m.t_ns)
            if pred is None:
                # no navdata yet: the map would start without a pose or a height; start it on the next frame
                self.frames_before_navdata += 1
                if self.frames_before_navdata == 1:
                    log.warning("frame at t_ns=%d skipped: no navdata yet to place it", m.t_ns)
                return None
            try:
                fr = self.frontend.track(m.t_ns, m.data.image, pred, None if pred is None else float(pred[2, 3]))
            except FrontendError as exc:
                self.frames_rejected += 1
                log.warning("frame at t_ns=%d skipped: %s", m.t_ns, exc)
                return None
            self.frontend_ms.append(fr.ms)
            self.frame_results.append(fr)
            return self.fusion.process(Measurement(m.t_ns, Sensor.CAMERA, fr))
        return self.fusion.process(m)

    def stats(self) -> dict[str, Any]:
        s = self.fusion.stats()
        if self.frontend_ms:
            s["frontend_ms_p50"] = float(np.percentile(self.frontend_ms, 50))
            s["frontend_ms_p95"] = float(np.percentile(self.frontend_ms, 95))
        s["frames_rejected"] = self.frames_rejected
        s["frames_before_navdata"] = self.frames_before_navdata
        return s


def run_estimator(reader: Any, backend: Isam2Config | None = None, frontend: FrontendConfig | None = None,
                  use_camera: bool = True, observer: Any = None) -> tuple[Estimator, float]:
    """Replay a log (any Driver with ``meta``) through an :class:`Estimator`; returns it and the wall time (s).
    ``observer(m, estimator, pose)`` is called after every measurement (``pose``: the fused pose it gave, or None)."""
    meta = getattr(reader, "meta", None)
    camera = CameraModel.from_intrinsics(meta.camera) if use_camera and meta is not None and meta.camera else None
    T_body_cam = meta.T_body_cam if meta is not None else None
    target = None
    if camera is not None and getattr(meta, "scenario", "") == "moving-target":
        from fgslam.frontend.pipeline import target_image_for

        target = target_image_for(reader)
    est = Estimator(camera, T_body_cam, backend, frontend, target_image=target)
    t0 = time.perf_counter()
    sensors = None if camera is not None else tuple(s for s in reader.streams
                                                    if s not in (Sensor.CAMERA, Sensor.GROUND_TRUTH))
    stream = reader.stream() if sensors is None else reader.stream(sensors=sensors)
    for m in stream:
        pose = est.process(m)
        if observer is not None:
            observer(m, est, pose)
    est.fusion.finish()
    return est, time.perf_counter() - t0
