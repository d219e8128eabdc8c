"""Dead reckoning from navdata: what the drone believes when nothing corrects it (the thesis's red curve)."""

from __future__ import annotations

import numpy as np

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

