"""What the estimator did with one measurement: the record that the pipeline, the viewer and the sinks consume.

``Estimator.step(m)`` returns a :class:`StepResult`; nothing outside the estimator reads its attributes. The
estimate itself (trajectory, keyframes, landmarks, covariance) is read through the estimator's query methods
(:class:`EstimateQueries`), which a viewer may call when a step says the graph changed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from fgslam.types import PoseEstimate, Sensor, Trajectory

if TYPE_CHECKING:
    from fgslam.frontend.frontend import FrameResult


@dataclass(frozen=True)
class EstimatorStatus:
    """The estimator's state after a step, for a status line."""

    keyframes: int
    landmarks: int
    tracking: str  # the front-end's tracking state of the newest frame ("no frames" before one)
    relocalising: bool = False
    relocalise_attempts: int = 0


@dataclass(frozen=True)
class StepResult:
    """One measurement's outcome.

    ``pose``: the fused pose published at this measurement (navdata samples, once initialised); ``frame``: the
    front-end's result of a camera image, with ``T_world_body_frame`` the pose it was placed at (the fused
    prediction at its capture time); ``keyframe``: a new graph state was made; ``updated``: the graph's estimate
    changed (an iSAM2 update ran); ``skipped``: the measurement was rejected (bad value, corrupt image), with
    the reason. ``frame_image``: the image ``frame`` was tracked on; with ``frontend.process`` the frame of a
    camera step is the previous image's (``frame.t_ns`` its time), not ``m``'s.
    """

    t_ns: int
    sensor: Sensor
    pose: PoseEstimate | None = None
    frame: FrameResult | None = None
    T_world_body_frame: np.ndarray | None = None
    keyframe: bool = False
    updated: bool = False
    skipped: str | None = None
    status: EstimatorStatus | None = None
    frame_image: np.ndarray | None = None


class EstimateQueries(Protocol):
    """The estimate as the estimator exposes it (methods, no attributes)."""

    def trajectory(self) -> Trajectory: ...

    def keyframes(self) -> Trajectory: ...

    def landmarks(self) -> dict[int, np.ndarray]: ...

    def marginal_covariance(self) -> np.ndarray | None: ...

    def pose_at(self, t_ns: int) -> np.ndarray | None: ...

    def camera_mount(self) -> tuple[Any, np.ndarray] | None: ...

    def stats(self) -> dict[str, Any]: ...
