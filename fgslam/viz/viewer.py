"""The viewer protocol: what the online pipeline and a replay call after every measurement.

A viewer gets each measurement with the estimator's :class:`~fgslam.backend.step.StepResult` for it, and the
estimator's query methods (:class:`ViewerQueries`) to read the estimate when the step says it changed; it never
reads the estimator's attributes. The callers always have one: :class:`NullViewer` (does nothing) by default,
:class:`~fgslam.viz.rerun_view.RerunView` for ``--rerun``. Nothing heavy is imported here.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

from fgslam.backend.step import EstimateQueries

if TYPE_CHECKING:
    import numpy as np

    from fgslam.backend.step import StepResult
    from fgslam.frontend.camera import CameraModel
    from fgslam.types import Measurement


class ViewerQueries(EstimateQueries, Protocol):
    """The estimate queries a viewer reads, plus the camera: its model and ``T_body_cam`` (None without one)."""

    def camera_mount(self) -> tuple[CameraModel, np.ndarray] | None: ...


class Viewer(Protocol):
    """Shows a run as it goes: ``step`` after every measurement the estimator processed, ``close`` at the end."""

    def step(self, m: Measurement, step: StepResult, estimate: ViewerQueries) -> None:
        """``m`` (its raw data: the navdata values, the image) and what the estimator made of it."""
        ...

    def close(self) -> None:
        """Flush and release."""
        ...


class NullViewer:
    """The viewer of a run without a view: does nothing."""

    def step(self, m: Measurement, step: StepResult, estimate: ViewerQueries) -> None:
        """Nothing to show."""

    def close(self) -> None:
        """Nothing to release."""


# the default viewer of the estimator loops (stateless: one instance serves every run)
NULL_VIEWER = NullViewer()

__all__ = ["NULL_VIEWER", "NullViewer", "Viewer", "ViewerQueries"]
