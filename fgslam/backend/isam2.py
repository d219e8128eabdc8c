"""The iSAM2 smoother with the default plug-ins: navdata odometry, sonar altitude, AHRS attitude (+ bias) and
landmark observations in one graph.

``Isam2Fusion.process(m)`` takes measurements in any arrival order; a camera measurement carries the
front-end's :class:`~fgslam.frontend.frontend.FrameResult` (``Measurement(t_ns, Sensor.CAMERA, frame_result)``).

* **States** ``X(i)`` are created at keyframe capture times (and, without camera, every
  ``sensor_state_interval_s``). A keyframe whose image arrives late — after newer navdata — still lands on a
  state at its capture time: the odometry factor covers the navdata before it, and the prediction is
  re-integrated over the part after it.
* **Factors** per state (one plug-in each, :mod:`fgslam.backend.plugins`): navdata odometry from the previous
  state (``BetweenFactorPose3``, covariance growing with the interval), sonar height (robust, native
  ``PoseTranslationPrior3D``), AHRS roll/pitch (native ``AttitudeFactorPose3``; yaw free), and reprojection
  factors of landmarks ``L(j)`` once a landmark has been seen from ``min_landmark_observations`` keyframes.
* **Output**: for every navdata sample, the last optimized state plus the navdata integrated since — the
  high-rate fused pose, re-anchored after each update (and on each tracking frame's refinement), the step of a
  re-anchoring spread over ``output_blend_s``. ``marginal_covariance()`` gives the latest pose's.
* **Robustness**: non-finite, duplicate and out-of-order samples are logged and skipped; a failed iSAM2
  update is recovered from (:mod:`fgslam.backend.smoother.recovery`), never retried.

The core is :class:`fgslam.backend.smoother.core.Smoother`; this module names its default configuration.
"""

from __future__ import annotations

from fgslam.backend.smoother.core import Smoother

Isam2Fusion = Smoother

__all__ = ["Isam2Fusion"]
