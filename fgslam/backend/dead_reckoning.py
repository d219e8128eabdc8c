"""Dead reckoning from navdata: what the drone believes when nothing corrects it (the thesis's red curve).

Also the navdata yaw's re-references removed (:class:`YawStepFilter`), which the AR.Drone readers apply: here,
without gtsam, so that reading a recording does not load it.
"""

from __future__ import annotations

import math

import numpy as np

from fgslam.backend.config import NavdataNoiseConfig
from fgslam.geometry import rot_from_euler


def integrate_navdata(t_ns: np.ndarray, navdata: np.ndarray, p0_m: np.ndarray | None = None,
                      yaw0_rad: float | None = None) -> np.ndarray:
    """Integrate body-frame (FLU) navdata velocities into world positions.

    ``navdata`` is (N, >=7): vx, vy, vz [m/s] in the body frame, roll, pitch, yaw [rad], altitude [m].
    The velocity of each interval is rotated by that sample's attitude (the navdata's own, drifting yaw,
    re-referenced so that the first yaw equals ``yaw0_rad`` when given) and integrated with the
    trapezoidal rule. x and y come from the integration; z is the navdata altitude, as the 2016 code did.
    Returns (N, 3) positions.
    """
    t_s = (np.asarray(t_ns, dtype=np.int64) - int(t_ns[0])) / 1e9
    nav = np.asarray(navdata, dtype=float)
    yaw = nav[:, 5].copy()
    if yaw0_rad is not None:
        yaw += yaw0_rad - yaw[0]
    R = rot_from_euler(nav[:, 3], nav[:, 4], yaw)
    v_world = np.einsum("nij,nj->ni", R, nav[:, 0:3])
    dt = np.diff(t_s)
    steps = 0.5 * (v_world[1:] + v_world[:-1]) * dt[:, None]
    p = np.zeros((len(t_s), 3))
    p[1:] = np.cumsum(steps, axis=0)
    if p0_m is not None:
        p += np.asarray(p0_m, dtype=float).reshape(1, 3)
    p[:, 2] = nav[:, 6]
    return p


# moved here from fgslam/factors/navdata.py (gtsam); its copy there goes once that module imports this one
class YawStepFilter:
    """Removes re-references of the navdata yaw: steps no rotation of the drone can explain.

    The AR.Drone re-references its heading at take-off (on the TU Delft flight the yaw steps by -143 deg between
    two samples 9 ms apart, the drone still on the ground). Integrated as it is, such a step turns every later
    odometry by the same angle. A change between consecutive samples larger than
    ``max(yaw_step_rad, max_yaw_rate_radps * dt)`` (wrapped to +-pi) is taken as a step: it is added to a
    running offset, so the corrected yaw holds its last value across the step and follows the changes after it.
    """

    def __init__(self, noise: NavdataNoiseConfig | None = None) -> None:
        self.noise = noise or NavdataNoiseConfig()
        self.offset_rad = 0.0
        self.steps = 0
        self._last: tuple[int, float] | None = None

    def __call__(self, t_ns: int, yaw_rad: float) -> float:
        """The corrected yaw of the sample at ``t_ns`` (samples in time order)."""
        n = self.noise
        if n.yaw_step_rad > 0 and self._last is not None:
            t_last, yaw_last = self._last
            d = math.remainder(yaw_rad - yaw_last, 2 * math.pi)
            dt_s = max(int(t_ns) - t_last, 0) / 1e9
            if abs(d) > max(n.yaw_step_rad, n.max_yaw_rate_radps * dt_s):
                self.offset_rad -= d
                self.steps += 1
        self._last = (int(t_ns), float(yaw_rad))
        return yaw_rad + self.offset_rad


def remove_yaw_steps(t_ns: np.ndarray, yaw_rad: np.ndarray, noise: NavdataNoiseConfig | None = None
                     ) -> tuple[np.ndarray, int]:
    """A recording's navdata yaw with its re-references removed (:class:`YawStepFilter` over the samples in time
    order) and how many there were: what the AR.Drone readers give every method."""
    f = YawStepFilter(noise)
    out = np.array([f(int(t), float(y)) for t, y in zip(np.asarray(t_ns).tolist(), np.asarray(yaw_rad).tolist(),
                                                       strict=True)])
    return out, f.steps


__all__ = ["YawStepFilter", "integrate_navdata", "remove_yaw_steps"]
