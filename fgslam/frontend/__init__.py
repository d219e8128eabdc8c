"""Visual front-end: camera model, features, tracking, keyframes, PnP, triangulation, target masking.

The entry point is :class:`Frontend` (``Frontend(camera, T_body_cam, config).track(...) -> FrameResult``).
"""

from __future__ import annotations

from fgslam.frontend.camera import CameraModel
from fgslam.frontend.config import FrontendConfig
from fgslam.frontend.frontend import (
    FrameResult,
    Frontend,
    LoopCandidate,
    NewLandmark,
    PnpPose,
    TrackingState,
)
from fgslam.frontend.target import TargetDetection

__all__ = ["CameraModel", "FrameResult", "Frontend", "FrontendConfig", "LoopCandidate", "NewLandmark", "PnpPose",
           "TargetDetection", "TrackingState"]
