"""Visual factors: explicit landmarks observed by the body-mounted camera.

``GenericProjectionFactorCal3_S2`` with ``body_P_sensor = T_body_cam`` projects landmark ``L(j)`` into the camera
of pose ``X(i)``; measurements are *undistorted* pixels (the front-end removes lens distortion), so the
calibration is the pinhole ``Cal3_S2``. Cheirality failures (a point behind the camera during an iteration)
are not thrown: the factor then contributes zero, which keeps an online update from failing.
"""

from __future__ import annotations

import gtsam
import numpy as np

from fgslam.factors.noise import robust


def calibration(fx: float, fy: float, cx: float, cy: float) -> gtsam.Cal3_S2:
    """Pinhole calibration (no skew)."""
    return gtsam.Cal3_S2(fx, fy, 0.0, cx, cy)


def projection_factor(pose_key: int, landmark_key: int, uv_px: np.ndarray, K: gtsam.Cal3_S2,
                      T_body_cam: np.ndarray, sigma_px: float, kernel: str | None = "huber",
                      k: float | None = 2.0) -> gtsam.NonlinearFactor:
    """Reprojection factor of landmark ``landmark_key`` seen at ``uv_px`` (undistorted) from pose ``pose_key``."""
    return ProjectionFactors(K, T_body_cam, sigma_px, kernel, k)(pose_key, landmark_key, uv_px)


class ProjectionFactors:
    """Makes the reprojection factors of one camera: the (robust) pixel noise model and the body-to-camera pose
    are built once and shared by every factor (GTSAM noise models are immutable): ~4 us a factor instead of ~18."""

    def __init__(self, K: gtsam.Cal3_S2, T_body_cam: np.ndarray, sigma_px: float, kernel: str | None = "huber",
                 k: float | None = 2.0) -> None:
        self.K = K
        self.model = robust(gtsam.noiseModel.Isotropic.Sigma(2, sigma_px), kernel, k)
        self.body_P_cam = gtsam.Pose3(np.asarray(T_body_cam, dtype=float))

    def __call__(self, pose_key: int, landmark_key: int, uv_px: np.ndarray) -> gtsam.NonlinearFactor:
        return gtsam.GenericProjectionFactorCal3_S2(np.asarray(uv_px, dtype=float).reshape(2), self.model, pose_key,
                                                    landmark_key, self.K, False, False, self.body_P_cam)
