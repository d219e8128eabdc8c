"""The fgslam map: a run's optimized keyframes, landmarks and observations, as plain files (no pickle).

``RUN/map/``::

    meta.yaml         format: fgslam-map, version: 1, camera (undistorted pinhole: width, height, fx, fy, cx, cy),
                      T_body_cam (4x4 row-major), source (the log), frames (world z up, body FLU, camera OpenCV)
    keyframes.csv     index,t_ns,px_m,py_m,pz_m,qw,qx,qy,qz          T_world_body of each keyframe
    landmarks.csv     id,x_m,y_m,z_m,n_obs                           world positions, observation counts
    observations.csv  landmark_id,keyframe_index,u_px,v_px           undistorted pixels

Written by ``fgslam replay --method isam2`` from the batch bundle adjustment; read with :func:`read_map`.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from fgslam.errors import LogFormatError

MAP_FORMAT = "fgslam-map"
MAP_VERSION = 1


@dataclass
class MapData:
    """Keyframes (index, t_ns, 7-vector pose), landmarks (id -> xyz, n_obs), observations (N, 4)."""

    keyframe_index: np.ndarray
    keyframe_t_ns: np.ndarray
    keyframe_poses: np.ndarray  # (K, 7) px, py, pz, qw, qx, qy, qz
    landmark_ids: np.ndarray
    landmark_xyz_m: np.ndarray
    landmark_n_obs: np.ndarray
    observations: np.ndarray  # (N, 4) landmark_id, keyframe_index, u_px, v_px
    camera: dict[str, Any] = field(default_factory=dict)
    T_body_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    source: str = ""


def write_map(path: str | Path, m: MapData) -> Path:
    """Write ``m`` into the folder ``path`` (created)."""
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    meta = {"format": MAP_FORMAT, "version": MAP_VERSION, "camera": m.camera,
            "T_body_cam": [[float(v) for v in row] for row in np.asarray(m.T_body_cam)], "source": m.source,
            "frames": "world z up, body x forward y left z up (FLU), camera OpenCV (x right, y down, z forward)"}
    (p / "meta.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    with (p / "keyframes.csv").open("w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(("index", "t_ns", "px_m", "py_m", "pz_m", "qw", "qx", "qy", "qz"))
        for i, t, pose in zip(m.keyframe_index.tolist(), m.keyframe_t_ns.tolist(), m.keyframe_poses.tolist(),
                              strict=True):
            w.writerow((i, t, *(repr(float(v)) for v in pose)))
    with (p / "landmarks.csv").open("w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(("id", "x_m", "y_m", "z_m", "n_obs"))
        for j, xyz, n in zip(m.landmark_ids.tolist(), m.landmark_xyz_m.tolist(), m.landmark_n_obs.tolist(),
                             strict=True):
            w.writerow((j, *(repr(float(v)) for v in xyz), n))
    with (p / "observations.csv").open("w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(("landmark_id", "keyframe_index", "u_px", "v_px"))
        for j, k, u, v in m.observations.tolist():
            w.writerow((int(j), int(k), repr(float(u)), repr(float(v))))
    return p


def _read_csv(path: Path, header: tuple[str, ...]) -> np.ndarray:
    if not path.is_file():
        raise LogFormatError(path, "missing file")
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows or tuple(rows[0]) != header:
        raise LogFormatError(path, f"header must be {','.join(header)}", 1)
    try:
        return np.asarray([[float(c) for c in r] for r in rows[1:] if r], dtype=float).reshape(-1, len(header))
    except ValueError as exc:
        raise LogFormatError(path, f"non-numeric value ({exc})") from exc


def read_map(path: str | Path) -> MapData:
    """Read a map folder written by :func:`write_map`; a missing or malformed file raises LogFormatError."""
    p = Path(path)
    meta_path = p / "meta.yaml"
    if not meta_path.is_file():
        raise LogFormatError(meta_path, "missing file (is this an fgslam map?)")
    meta = yaml.safe_load(meta_path.read_text()) or {}
    if meta.get("format") != MAP_FORMAT or meta.get("version") != MAP_VERSION:
        raise LogFormatError(meta_path, f"not an {MAP_FORMAT} version {MAP_VERSION}")
    kf = _read_csv(p / "keyframes.csv", ("index", "t_ns", "px_m", "py_m", "pz_m", "qw", "qx", "qy", "qz"))
    lm = _read_csv(p / "landmarks.csv", ("id", "x_m", "y_m", "z_m", "n_obs"))
    obs = _read_csv(p / "observations.csv", ("landmark_id", "keyframe_index", "u_px", "v_px"))
    with (p / "keyframes.csv").open() as f:  # t_ns exactly (floats lose ns)
        t_ns = np.asarray([int(r.split(",")[1]) for r in f.read().splitlines()[1:] if r], dtype=np.int64)
    return MapData(kf[:, 0].astype(np.int64), t_ns, kf[:, 2:9], lm[:, 0].astype(np.int64), lm[:, 1:4],
                   lm[:, 4].astype(np.int64), obs, meta.get("camera") or {},
                   np.asarray(meta.get("T_body_cam", np.eye(4).tolist()), dtype=float), str(meta.get("source", "")))
