"""Helpers for the tests' synthetic keyframe streams (no images)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from fgslam.geometry import T_BODY_CAM_BOTTOM, inv_T
from fgslam.types import UCL_DRONE_BOTTOM, Attitude, Measurement, Navdata, Sensor, SonarAltitude


def visible_landmarks(lms: np.ndarray, T_world_body: np.ndarray, K: np.ndarray, width: int, height: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the landmarks ``lms`` (N, 3) in the bottom camera's view from ``T_world_body``, and their pixels."""
    T_cw = inv_T(T_world_body @ T_BODY_CAM_BOTTOM)
    pc = lms @ T_cw[:3, :3].T + T_cw[:3, 3]
    uv = pc @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    vis = (pc[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    return np.flatnonzero(vis), uv[vis]


def feed(fusion, lms: np.ndarray, path, seconds: float, rng: np.random.Generator,
         bias=(0.0, 0.0, 0.0), ahrs_bias_rad=(0.0, 0.0)) -> np.ndarray:
    """Fly ``path(t_s) -> (position, velocity)`` (level, yaw 0) over the floor landmarks ``lms``: navdata at 200 Hz
    (velocity + ``bias`` + 1 cm/s noise), sonar at 25 Hz, attitude at 50 Hz (roll/pitch = ``ahrs_bias_rad``, also in
    navdata), a keyframe every 0.25 s with 0.3 px pixel noise; returns the true final position."""
    roll, pitch = (float(a) for a in ahrs_bias_rad)
    cam = UCL_DRONE_BOTTOM
    p = np.zeros(3)
    for k in range(int(seconds / 0.005) + 1):
        t = k * 0.005
        t_ns = int(round(t * 1e9))
        p, v = path(t)
        v_meas = v + np.asarray(bias) + rng.normal(0, 0.01, 3)
        fusion.process(Measurement(t_ns, Sensor.NAVDATA, Navdata(*v_meas, roll, pitch, 0.0, p[2])))
        if k % 8 == 0:
            fusion.process(Measurement(t_ns, Sensor.ALTITUDE, SonarAltitude(p[2] + rng.normal(0, 0.005))))
        if k % 4 == 0:
            fusion.process(Measurement(t_ns, Sensor.ATTITUDE, Attitude(roll, pitch, 0.0)))
        if k % 50 == 0:
            T_wb = np.eye(4)
            T_wb[:3, 3] = p
            ids, uv = visible_landmarks(lms, T_wb, cam.K, cam.width, cam.height)
            new = [SimpleNamespace(landmark_id=int(j), p_world_m=lms[j]) for j in ids]
            fr = SimpleNamespace(t_ns=t_ns, is_keyframe=True, obs_ids=ids, new_landmarks=new, pose=None,
                                 obs_uv_px=uv + rng.normal(0, 0.3, (len(ids), 2)), updated_landmarks=[])
            fusion.process(Measurement(t_ns, Sensor.CAMERA, fr))
    fusion.finish()
    return p


def fly(fusion, seconds: float = 4.0, seed: int = 0, bias=(0.0, 0.0, 0.0), ahrs_bias_rad=(0.0, 0.0)) -> np.ndarray:
    """A straight flight along +y at 0.4 m/s, 1 m over random floor landmarks; returns the true final position."""
    rng = np.random.default_rng(seed)
    lms = np.column_stack([rng.uniform(-1.5, 1.5, 1500), rng.uniform(-1.5, 3.5, 1500), np.zeros(1500)])
    vel = np.array([0.0, 0.4, 0.0])
    return feed(fusion, lms, lambda t: (np.array([0.0, 0.0, 1.0]) + vel * t, vel), seconds, rng, bias,
                ahrs_bias_rad)


def outputs_after_alignment(n_navdata: int, stats: dict) -> int:
    """How many poses a run outputs for ``n_navdata`` navdata samples: one per sample from the end of the initial
    alignment on (``alignment_navdata_samples`` got none; the sample that ends it in the air gives the first
    state's pose)."""
    return n_navdata - int(stats["alignment_navdata_samples"])
