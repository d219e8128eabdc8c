"""Export an fgslam map (``RUN/map``, see :mod:`fgslam.io.mapformat`) to other tools' formats.

- ``ply`` / ``pcd``: the landmarks as a point cloud (open3d tensor API), RGB from the image intensity at each
  landmark's first observation (or, without the source log, a colour map of the observation count), and the
  observation count as an integer per-point property ``n_obs`` in the same file. Optional voxel downsampling
  (attributes averaged) and statistical outlier removal.
- ``colmap``: a COLMAP text model folder (``cameras.txt``, ``images.txt``, ``points3D.txt``) naming the log's raw
  images. A distorted camera is written as ``OPENCV`` (``FULL_OPENCV`` when k3 != 0) with the log's
  coefficients and the observations moved back to raw (distorted) pixels, so the model matches the images as
  they are; an undistorted one as ``PINHOLE``. COLMAP's pixel convention puts the centre of the top-left pixel
  at (0.5, 0.5), so ``cx``, ``cy`` and every 2D point are the OpenCV values + 0.5. Image IDs are keyframe
  index + 1; POINT3D_IDs are the landmark ids.
- ``tum`` / ``kitti``: the keyframe poses ``T_world_body`` (KITTI also writes ``<name>.times.txt``).
- ``rrd``: a rerun recording with the landmarks, the keyframe trajectory and the keyframe camera frusta.
- ``rosbag2``: a ROS 2 bag of the whole run (fused odometry, TF, keyframe path, landmark cloud, optionally the
  log's images), see :mod:`fgslam.io.rosbag2_export`; it needs ``RUN/trajectory.tum``, the rest is optional.

Heavy libraries (open3d, rerun, cv2) are imported inside the functions that need them.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgslam.errors import FgslamError, LogFormatError
from fgslam.geometry import inv_T, quat_wxyz_from_rot, rot_from_quat_wxyz
from fgslam.io.mapformat import MapData, read_map
from fgslam.types import CameraIntrinsics

FORMATS = ("ply", "pcd", "colmap", "tum", "kitti", "rrd", "rosbag2")
# Neighbours and standard-deviation ratio of the statistical outlier removal.
OUTLIER_NEIGHBOURS = 20
OUTLIER_STD_RATIO = 2.0


@dataclass
class ExportResult:
    """What an export wrote: the path(s), how many points and keyframes, and where the colours came from."""

    path: Path
    n_points: int
    n_keyframes: int
    colour_source: str = ""
    extra_files: tuple[Path, ...] = ()
    messages: dict[str, int] = field(default_factory=dict)  # rosbag2: messages per topic
    note: str = ""  # one line on a choice made (the COLMAP camera model, the bag's storage)


def load_run_map(run: str | Path) -> MapData:
    """Read ``RUN/map`` (``run`` may also be the map folder itself); a missing map raises LogFormatError."""
    p = Path(run)
    if not p.exists():
        raise LogFormatError(p, "no such RUN folder")
    map_dir = p if (p / "meta.yaml").is_file() and (p / "landmarks.csv").is_file() else p / "map"
    if not map_dir.is_dir():
        raise LogFormatError(map_dir, "missing map folder (write one with 'fgslam replay LOG --method isam2')")
    return read_map(map_dir)


def keyframe_T_world_body(m: MapData) -> np.ndarray:
    """(K, 4, 4) ``T_world_body`` of the keyframes."""
    T = np.tile(np.eye(4), (len(m.keyframe_index), 1, 1))
    if len(T):
        T[:, :3, :3] = rot_from_quat_wxyz(m.keyframe_poses[:, 3:7])
        T[:, :3, 3] = m.keyframe_poses[:, :3]
    return T


def camera_K(m: MapData) -> np.ndarray:
    """3x3 intrinsic matrix of the map's (undistorted) pinhole camera."""
    c = m.camera
    try:
        return np.array([[float(c["fx"]), 0.0, float(c["cx"])], [0.0, float(c["fy"]), float(c["cy"])],
                         [0.0, 0.0, 1.0]])
    except KeyError as exc:
        raise FgslamError(f"map meta.yaml: camera has no {exc.args[0]!r}") from exc


def _first_observations(m: MapData) -> dict[int, tuple[int, float, float]]:
    """landmark id -> (keyframe index, u, v) of its observation from the earliest keyframe."""
    first: dict[int, tuple[int, float, float]] = {}
    for j, k, u, v in m.observations.tolist():
        jj, kk = int(j), int(k)
        if jj not in first or kk < first[jj][0]:
            first[jj] = (kk, float(u), float(v))
    return first


def _count_colours(n_obs: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 RGB of a viridis colour map over the observation counts."""
    import cv2

    n = np.asarray(n_obs, dtype=float).reshape(-1)
    if len(n) == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    span = float(n.max() - n.min())
    levels = np.zeros_like(n) if span == 0 else (n - n.min()) / span
    bgr = cv2.applyColorMap(np.round(levels * 255).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_VIRIDIS)
    return bgr.reshape(-1, 3)[:, ::-1].copy()


class _SourceImages:
    """The source log's images by keyframe time (nearest camera stamp), or None if the log is unusable."""

    def __init__(self, source: str) -> None:
        from fgslam.io.logformat import LogReader
        from fgslam.types import Sensor

        self.reader: LogReader | None = None
        self.names: dict[int, str] = {}
        self._cache: dict[int, np.ndarray | None] = {}
        if not source:
            return
        try:
            self.reader = LogReader(source, strict=False, load_images=False)
        except FgslamError:
            return
        self.times = np.asarray(self.reader.times(Sensor.CAMERA), dtype=np.int64)
        self.files = self.reader.image_files()
        if len(self.files) != len(self.times) or len(self.files) == 0:
            self.reader = None

    @property
    def available(self) -> bool:
        return self.reader is not None

    @property
    def camera(self) -> CameraIntrinsics | None:
        """The log's camera (with its distortion), or None without a usable log."""
        return self.reader.meta.camera if self.reader is not None else None

    def file_for(self, t_ns: int) -> Path | None:
        """The image file whose stamp is nearest ``t_ns``."""
        if self.reader is None:
            return None
        i = int(np.argmin(np.abs(self.times - int(t_ns))))
        return self.files[i]

    def image(self, t_ns: int) -> np.ndarray | None:
        """The image nearest ``t_ns`` (None if it cannot be read)."""
        if t_ns not in self._cache:
            f = self.file_for(t_ns)
            img: np.ndarray | None = None
            if f is not None and self.reader is not None:
                try:
                    img = self.reader.read_image(f)
                except FgslamError:
                    img = None
            self._cache[t_ns] = img
        return self._cache[t_ns]

    def raw_pixel(self, m: MapData, u: float, v: float) -> tuple[float, float]:
        """The map's undistorted pixel (u, v) in the log's raw (possibly distorted) image."""
        uv = self.raw_pixels(m, np.array([[u, v]], dtype=float))
        return float(uv[0, 0]), float(uv[0, 1])

    def raw_pixels(self, m: MapData, uv: np.ndarray) -> np.ndarray:
        """(N, 2) undistorted map pixels -> the log's raw (distorted) pixels (unchanged without distortion)."""
        import cv2

        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        cam = self.camera
        if cam is None or not cam.has_distortion or len(uv) == 0:
            return uv.copy()
        K = camera_K(m)
        x = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))])
        out, _ = cv2.projectPoints(x, np.zeros(3), np.zeros(3), cam.K, cam.dist)
        return out.reshape(-1, 2)


def landmark_colours(m: MapData) -> tuple[np.ndarray, str]:
    """(N, 3) uint8 RGB per landmark and where it came from (``"image"`` or ``"n_obs colour map"``).

    The colour is the image intensity at the landmark's first observation, read from the log named in the
    map's ``source``. Without that log, every landmark gets the observation-count colour map; a landmark
    whose pixel cannot be read (no observation, image missing, outside the image) keeps that colour too.
    """
    colours = _count_colours(m.landmark_n_obs)
    # each flight's images from its own log (a merged map's flights have their own logs and stamps)
    per_flight = {f: _SourceImages(m.source_of(f)) for f in m.flights()}
    if not any(im.available for im in per_flight.values()):
        return colours, "n_obs colour map"
    first = _first_observations(m)
    t_of_kf = {int(i): (int(t), f) for i, t, f in zip(m.keyframe_index.tolist(), m.keyframe_t_ns.tolist(),
                                                      m.flight_of_keyframes(), strict=True)}
    for row, j in enumerate(m.landmark_ids.tolist()):
        obs = first.get(int(j))
        if obs is None or obs[0] not in t_of_kf:
            continue
        t_ns, flight = t_of_kf[obs[0]]
        images = per_flight[flight]
        if not images.available:
            continue
        img = images.image(t_ns)
        if img is None:
            continue
        u, v = images.raw_pixel(m, obs[1], obs[2])
        c, r = int(round(u)), int(round(v))
        if not (0 <= r < img.shape[0] and 0 <= c < img.shape[1]):
            continue
        px = img[r, c]
        colours[row] = px[::-1] if img.ndim == 3 else (px, px, px)
    return colours, "image"


def _check_writable(path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FgslamError(f"{path}: cannot create the folder ({exc.strerror or exc})") from exc


def export_point_cloud(m: MapData, path: str | Path, voxel_m: float | None = None,
                       remove_outliers: bool = False) -> ExportResult:
    """Write the landmarks as a PLY or PCD (by ``path``'s suffix) with RGB and an int ``n_obs`` property."""
    import open3d as o3d

    p = Path(path)
    if p.suffix.lower() not in (".ply", ".pcd"):
        raise FgslamError(f"{p}: a point cloud path must end in .ply or .pcd")
    _check_writable(p)
    colours, colour_source = landmark_colours(m)
    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor(np.asarray(m.landmark_xyz_m, dtype=np.float64).reshape(-1, 3))
    pc.point.colors = o3d.core.Tensor(colours.astype(np.float32) / 255.0)
    pc.point.n_obs = o3d.core.Tensor(np.asarray(m.landmark_n_obs, dtype=np.float32).reshape(-1, 1))
    if voxel_m is not None:
        if voxel_m <= 0:
            raise FgslamError(f"--voxel-m must be > 0, got {voxel_m}")
        if len(m.landmark_ids):
            pc = pc.voxel_down_sample(float(voxel_m))
    if remove_outliers and pc.point.positions.shape[0] > OUTLIER_NEIGHBOURS:
        pc, _ = pc.remove_statistical_outliers(OUTLIER_NEIGHBOURS, OUTLIER_STD_RATIO)
    n = int(pc.point.positions.shape[0])
    out = o3d.t.geometry.PointCloud()
    out.point.positions = pc.point.positions
    out.point.colors = o3d.core.Tensor(np.clip(np.round(pc.point.colors.numpy().reshape(-1, 3) * 255), 0, 255)
                                       .astype(np.uint8))
    out.point.n_obs = o3d.core.Tensor(np.round(pc.point.n_obs.numpy()).astype(np.int32).reshape(-1, 1))
    if n == 0:
        raise FgslamError(f"{p}: no landmarks left to write")
    if not o3d.t.io.write_point_cloud(str(p), out):
        raise FgslamError(f"{p}: cannot write the point cloud")
    return ExportResult(p, n, len(m.keyframe_index), colour_source)


def _image_names(m: MapData, images: _SourceImages) -> list[str]:
    """The log's image file name of each keyframe (``<t_ns>.png``, the log format's naming, without the log)."""
    names = []
    for t in m.keyframe_t_ns.tolist():
        f = images.file_for(int(t))
        names.append(f.name if f is not None else f"{int(t)}.png")
    if m.keyframe_flight is not None:  # a merged map: the flights' stamps may coincide, each has its folder
        names = [f"{flight}/{n}" for flight, n in zip(m.keyframe_flight, names, strict=True)]
    return names


def colmap_camera(m: MapData, cam: CameraIntrinsics | None) -> tuple[str, int, int, tuple[float, ...], bool]:
    """COLMAP ``(model, width, height, params, raw_pixels)`` of the images the log holds.

    A distorted log camera: ``OPENCV`` (fx, fy, cx, cy, k1, k2, p1, p2), or ``FULL_OPENCV`` (k3 then k4-k6 = 0,
    the same Brown-Conrady model) when k3 != 0; ``raw_pixels`` is then True (the observations must be moved
    back to the raw image). Otherwise ``PINHOLE`` with the map's K. Principal points in COLMAP's convention.
    """
    if cam is not None and cam.has_distortion:
        k1, k2, p1, p2, k3 = (float(v) for v in cam.distortion)
        base = (float(cam.fx), float(cam.fy), float(cam.cx) + 0.5, float(cam.cy) + 0.5, k1, k2, p1, p2)
        if k3 == 0.0:
            return "OPENCV", cam.width, cam.height, base, True
        return "FULL_OPENCV", cam.width, cam.height, (*base, k3, 0.0, 0.0, 0.0), True
    K = camera_K(m)
    c = m.camera
    width, height = int(c.get("width", 0)), int(c.get("height", 0))
    return "PINHOLE", width, height, (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5), False


def _point_errors(m: MapData, obs: np.ndarray, uv: np.ndarray, cam: CameraIntrinsics | None) -> dict[int, float]:
    """landmark id -> mean reprojection error (px) of its observations ``uv`` (N, 2) in the exported camera:
    the log's distorted camera ``cam``, or the map's pinhole K when ``cam`` is None (COLMAP's ERROR column)."""
    import cv2

    K, dist = (cam.K, cam.dist) if cam is not None else (camera_K(m), np.zeros(5))
    lm_row = {int(j): r for r, j in enumerate(m.landmark_ids.tolist())}
    kf_row = {int(k): r for r, k in enumerate(m.keyframe_index.tolist())}
    T_wb = keyframe_T_world_body(m)
    T_bc = np.asarray(m.T_body_cam, dtype=float)
    sums: dict[int, list[float]] = {}
    for k, r in kf_row.items():
        sel = [i for i in np.flatnonzero(obs[:, 1].astype(np.int64) == k) if int(obs[i, 0]) in lm_row]
        if not sel:
            continue
        X = np.asarray(m.landmark_xyz_m, dtype=float)[[lm_row[int(obs[i, 0])] for i in sel]]
        T_cw = inv_T(T_wb[r] @ T_bc)
        rvec, _ = cv2.Rodrigues(T_cw[:3, :3])
        pred, _ = cv2.projectPoints(X, rvec, T_cw[:3, 3], K, dist)
        e = np.linalg.norm(pred.reshape(-1, 2) - uv[sel], axis=1)
        for i, ei in zip(sel, e.tolist(), strict=True):
            acc = sums.setdefault(int(obs[i, 0]), [0.0, 0.0])
            acc[0] += ei
            acc[1] += 1.0
    return {j: a / n for j, (a, n) in sums.items()}


def export_colmap(m: MapData, folder: str | Path) -> ExportResult:
    """Write a COLMAP text model (one camera matching the log's raw images, one image per keyframe, the
    landmarks) into ``folder``; see the module docstring for the camera model."""
    out = Path(folder)
    if out.exists() and not out.is_dir():
        raise FgslamError(f"{out}: exists and is not a folder (COLMAP writes a model folder)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FgslamError(f"{out}: cannot create the folder ({exc.strerror or exc})") from exc
    images = _SourceImages(m.source)
    model, width, height, params, raw = colmap_camera(m, images.camera)
    if raw:
        note = f"{model} camera with the log's distortion, raw pixels"
    elif images.available:
        note = "PINHOLE camera (the log's camera has no distortion)"
    else:
        note = (f"PINHOLE camera with undistorted pixels: the source log {m.source or '(none)'} was not found, "
                "so the images named may be distorted")
    names = _image_names(m, images)
    colours, colour_source = landmark_colours(m)
    lm_row = {int(j): r for r, j in enumerate(m.landmark_ids.tolist())}
    image_id = {int(k): r + 1 for r, k in enumerate(m.keyframe_index.tolist())}
    per_image: dict[int, list[tuple[float, float, int]]] = {i: [] for i in image_id.values()}
    tracks: dict[int, list[tuple[int, int]]] = {j: [] for j in lm_row}
    obs = np.asarray(m.observations, dtype=float).reshape(-1, 4)
    # the map holds undistorted pixels; the images named are the raw ones
    uv = images.raw_pixels(m, obs[:, 2:4]) if raw else obs[:, 2:4]
    for (j, k), (u, v) in zip(obs[:, :2].astype(np.int64).tolist(), uv.tolist(), strict=True):
        if j not in lm_row or k not in image_id:
            continue
        iid = image_id[k]
        tracks[j].append((iid, len(per_image[iid])))
        per_image[iid].append((float(u) + 0.5, float(v) + 0.5, j))
    T_wb = keyframe_T_world_body(m)
    T_bc = np.asarray(m.T_body_cam, dtype=float)
    errors = _point_errors(m, obs, uv, images.camera if raw else None)
    try:
        with (out / "cameras.txt").open("w") as f:
            f.write("# Camera list with one line of data per camera:\n")
            f.write("#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
            f.write("# Number of cameras: 1\n")
            f.write(f"1 {model} {width} {height} {' '.join(repr(v) for v in params)}\n")
        with (out / "images.txt").open("w") as f:
            f.write("# Image list with two lines of data per image:\n")
            f.write("#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n")
            f.write("#   POINTS2D[] as (X, Y, POINT3D_ID)\n")
            f.write(f"# Number of images: {len(image_id)}\n")
            for r, k in enumerate(m.keyframe_index.tolist()):
                T_cw = inv_T(T_wb[r] @ T_bc)
                q = quat_wxyz_from_rot(T_cw[:3, :3])
                t = T_cw[:3, 3]
                iid = image_id[int(k)]
                f.write(f"{iid} {' '.join(repr(float(x)) for x in (*q, *t))} 1 {names[r]}\n")
                f.write(" ".join(f"{u!r} {v!r} {j}" for u, v, j in per_image[iid]) + "\n")
        with (out / "points3D.txt").open("w") as f:
            f.write("# 3D point list with one line of data per point:\n")
            f.write("#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n")
            f.write(f"# Number of points: {len(lm_row)}\n")
            for j, r in lm_row.items():
                x, y, z = (float(a) for a in m.landmark_xyz_m[r])
                rgb = " ".join(str(int(a)) for a in colours[r])
                track = " ".join(f"{i} {idx}" for i, idx in tracks[j])
                err = errors.get(j, -1.0)  # COLMAP: -1 when unknown
                f.write(f"{j} {x!r} {y!r} {z!r} {rgb} {err!r} {track}".rstrip() + "\n")
    except OSError as exc:
        raise FgslamError(f"{out}: cannot write the COLMAP model ({exc.strerror or exc})") from exc
    return ExportResult(out, len(lm_row), len(image_id), colour_source,
                        (out / "cameras.txt", out / "images.txt", out / "points3D.txt"), note=note)


def export_trajectory(m: MapData, path: str | Path, fmt: str) -> ExportResult:
    """Write the keyframe poses ``T_world_body`` as TUM or KITTI (KITTI also ``<stem>.times.txt``).

    A merged map (``flights.csv``) is written per flight into the folder ``path``: ``<flight>.tum`` (or
    ``<flight>.txt`` and ``<flight>.times.txt``), each flight's keyframes in the merged frame with its own log's
    stamps."""
    if m.keyframe_flight is not None:
        return _export_trajectory_per_flight(m, Path(path), fmt)
    return _export_one_trajectory(m, path, fmt)


def _export_trajectory_per_flight(m: MapData, folder: Path, fmt: str) -> ExportResult:
    if folder.exists() and not folder.is_dir():
        raise FgslamError(f"{folder}: a merged map's {fmt} export is a folder (one file per flight); a file is there")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FgslamError(f"{folder}: cannot create the folder ({exc.strerror or exc})") from exc
    flight_of = np.asarray(m.flight_of_keyframes())
    files: list[Path] = []
    n = 0
    for flight in m.flights():
        rows = np.flatnonzero(flight_of == flight)
        rows = rows[np.argsort(m.keyframe_t_ns[rows], kind="stable")]
        sub = dataclasses.replace(m, keyframe_index=m.keyframe_index[rows], keyframe_t_ns=m.keyframe_t_ns[rows],
                                  keyframe_poses=m.keyframe_poses[rows], keyframe_flight=None)
        r = _export_one_trajectory(sub, folder / f"{flight}.{'tum' if fmt == 'tum' else 'txt'}", fmt)
        files += [r.path, *r.extra_files]
        n += r.n_keyframes
    return ExportResult(folder, 0, n, "", tuple(files), note=f"{len(m.flights())} flights: {', '.join(m.flights())}")


def _export_one_trajectory(m: MapData, path: str | Path, fmt: str) -> ExportResult:
    from fgslam.io.tum import trajectory_from_poses, write_kitti, write_tum

    p = Path(path)
    _check_writable(p)
    traj = trajectory_from_poses(m.keyframe_t_ns, keyframe_T_world_body(m), name="keyframes")
    extra: tuple[Path, ...] = ()
    try:
        if fmt == "tum":
            write_tum(p, traj)
        else:
            times = p.with_name(p.stem + ".times.txt")
            write_kitti(p, traj, times=times)
            extra = (times,)
    except OSError as exc:
        raise FgslamError(f"{p}: cannot write ({exc.strerror or exc})") from exc
    return ExportResult(p, 0, len(traj), "", extra)


def export_rrd(m: MapData, path: str | Path) -> ExportResult:
    """Write a rerun recording: landmarks (Points3D), keyframe trajectory (LineStrips3D), camera frusta."""
    import rerun as rr

    p = Path(path)
    _check_writable(p)
    colours, colour_source = landmark_colours(m)
    K = camera_K(m)
    width, height = int(m.camera.get("width", 2 * K[0, 2])), int(m.camera.get("height", 2 * K[1, 2]))
    T_wb = keyframe_T_world_body(m)
    T_bc = np.asarray(m.T_body_cam, dtype=float)
    rec = rr.RecordingStream("fgslam")
    try:
        rec.save(str(p))
    except Exception as exc:  # rerun raises its own error types for an unwritable sink
        raise FgslamError(f"{p}: cannot write the recording ({exc})") from exc
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/landmarks", rr.Points3D(np.asarray(m.landmark_xyz_m, dtype=np.float32), colors=colours,
                                           radii=0.01), static=True)
    flight_of = np.asarray(m.flight_of_keyframes())
    labelled = m.keyframe_flight is not None  # a merged map: one trajectory and keyframe folder per flight
    for flight in m.flights():
        rows = np.flatnonzero(flight_of == flight)
        rows = rows[np.argsort(m.keyframe_t_ns[rows], kind="stable")]
        rec.log(f"world/trajectory/{flight}" if labelled else "world/trajectory",
                rr.LineStrips3D([T_wb[rows, :3, 3].astype(np.float32)], colors=[(255, 160, 0)]), static=True)
    for r, k in enumerate(m.keyframe_index.tolist()):
        T_wc = T_wb[r] @ T_bc
        entity = f"world/keyframes/{flight_of[r]}/{int(k)}" if labelled else f"world/keyframes/{int(k)}"
        rec.log(entity, rr.Transform3D(translation=T_wc[:3, 3], mat3x3=T_wc[:3, :3]), static=True)
        rec.log(entity, rr.Pinhole(image_from_camera=K, width=width, height=height,
                                   camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1), static=True)
    rec.flush()
    rec.disconnect()
    if not p.is_file() or p.stat().st_size == 0:
        raise FgslamError(f"{p}: the recording was not written")
    return ExportResult(p, len(m.landmark_ids), len(m.keyframe_index), colour_source)


def _run_log(run: Path, m: MapData | None, log: str | Path | None) -> Path | None:
    """The run's log folder: ``log`` if given (it must be one), else the first log folder among the map's
    ``source``, ``RUN/log`` (what ``fgslam run`` records) and ``metrics.json``'s ``log``; None if none is."""
    if log is not None:
        lp = Path(log)
        if not (lp / "meta.yaml").is_file():
            raise LogFormatError(lp, "not a log folder (no meta.yaml)")
        return lp
    candidates = [m.source] if m is not None and m.source else []
    candidates.append(str(run / "log"))
    metrics = run / "metrics.json"
    if metrics.is_file():
        try:
            doc = json.loads(metrics.read_text())
        except (OSError, ValueError):
            doc = {}
        if isinstance(doc, dict) and isinstance(doc.get("log"), str):
            candidates.append(doc["log"])
    return next((Path(c) for c in candidates if (Path(c) / "meta.yaml").is_file()), None)


def export_rosbag2(run: str | Path, out: str | Path, storage: str = "sqlite3", images: bool = False,
                   overwrite: bool = False, log: str | Path | None = None) -> ExportResult:
    """Write a run as a ROS 2 bag (:class:`~fgslam.io.rosbag2_export.Rosbag2Sink`): every pose of
    ``RUN/trajectory.tum`` (odometry + TF), then, stamped at the run's last time, the keyframes
    (``keyframes_ba.tum``, else ``keyframes.tum``) as a path and the map's landmarks as a cloud (rgb when the
    log's images coloured them); with ``images`` the log's camera frames, in time order with the poses.

    Only ``trajectory.tum`` is required. A missing RUN, a missing log with ``images``, an existing ``out``
    without ``overwrite`` raise :class:`FgslamError`; a bag cut short by an error is removed.
    """
    from fgslam.io.logformat import LogReader
    from fgslam.io.rosbag2_export import Rosbag2Sink
    from fgslam.io.tum import read_tum
    from fgslam.types import Sensor

    rp = Path(run)
    if not rp.is_dir():
        raise LogFormatError(rp, "no such RUN folder")
    traj_path = rp / "trajectory.tum"
    if not traj_path.is_file():
        raise LogFormatError(traj_path, "missing file (write a run with 'fgslam replay LOG --method isam2 --out RUN')")
    traj = read_tum(traj_path)
    kf_path = next((rp / n for n in ("keyframes_ba.tum", "keyframes.tum") if (rp / n).is_file()), None)
    keyframes = read_tum(kf_path) if kf_path is not None else None
    m = load_run_map(rp) if (rp / "map").is_dir() else None
    log_dir = _run_log(rp, m, log)
    if images and log_dir is None:
        raise FgslamError(f"{rp}: --images needs the run's log, which was not found (map/meta.yaml source, "
                          "metrics.json log); give it with --log LOG")
    reader = LogReader(log_dir, load_images=False) if log_dir is not None else None
    T_body_cam = reader.meta.T_body_cam if reader is not None else (m.T_body_cam if m is not None else None)
    camera = reader.meta.camera if reader is not None else None
    cam_t = reader.times(Sensor.CAMERA) if images and reader is not None else np.zeros(0, dtype=np.int64)
    files = reader.image_files() if len(cam_t) and reader is not None else []
    if len(files) != len(cam_t):
        raise FgslamError(f"{log_dir}: {len(cam_t)} camera rows but {len(files)} image files")
    colours, colour_source = (landmark_colours(m) if m is not None and len(m.landmark_ids)
                              else (np.zeros((0, 3), np.uint8), ""))
    ends = [int(traj.t_ns[-1]) if len(traj) else 0, int(cam_t[-1]) if len(cam_t) else 0]
    if keyframes is not None and len(keyframes):
        ends.append(int(keyframes.t_ns[-1]))
    t_end = max(ends)
    sink = Rosbag2Sink(out, storage, overwrite=overwrite, T_body_cam=T_body_cam, camera=camera)
    try:
        i = j = 0
        while i < len(traj) or j < len(cam_t):
            # poses and images merged by time (a pose first on a tie)
            if j >= len(cam_t) or (i < len(traj) and traj.t_ns[i] <= cam_t[j]):
                sink.write_pose(int(traj.t_ns[i]), traj.positions_m[i], traj.quats_wxyz[i])
                i += 1
            else:
                assert reader is not None
                sink.write_image(int(cam_t[j]), reader.read_image(files[j]))
                j += 1
        if keyframes is not None and len(keyframes):
            sink.write_path(t_end, keyframes)
        if m is not None and len(m.landmark_ids):
            sink.write_cloud(t_end, m.landmark_xyz_m, colours if colour_source == "image" else None)
    except BaseException:
        sink.abort()
        raise
    sink.close()
    return ExportResult(Path(out), len(m.landmark_ids) if m is not None else 0,
                        len(keyframes) if keyframes is not None else 0, colour_source if colour_source == "image"
                        else "", messages=dict(sink.counts), note=f"{sink.storage} storage")


def export_map(run: str | Path, fmt: str, out: str | Path, voxel_m: float | None = None,
               remove_outliers: bool = False, *, storage: str = "sqlite3", images: bool = False,
               overwrite: bool = False, log: str | Path | None = None) -> ExportResult:
    """Read ``RUN/map`` and write it as ``fmt`` (one of :data:`FORMATS`) to ``out``.

    ``voxel_m`` and ``remove_outliers`` apply to the point-cloud formats only; ``storage``, ``images``,
    ``overwrite`` and ``log`` to ``rosbag2`` only (:func:`export_rosbag2`, which reads the whole RUN folder).
    For ``ply``/``pcd`` the suffix of ``out`` is set to the format's when it has none.
    """
    f = fmt.lower()
    if f not in FORMATS:
        raise FgslamError(f"unknown export format {fmt!r} (known: {', '.join(FORMATS)})")
    if f == "rosbag2":
        return export_rosbag2(run, out, storage=storage, images=images, overwrite=overwrite, log=log)
    m = load_run_map(run)
    o = Path(out)
    writers: dict[str, Callable[[], ExportResult]] = {
        "ply": lambda: export_point_cloud(m, o if o.suffix else o.with_suffix(".ply"), voxel_m, remove_outliers),
        "pcd": lambda: export_point_cloud(m, o if o.suffix else o.with_suffix(".pcd"), voxel_m, remove_outliers),
        "colmap": lambda: export_colmap(m, o),
        "tum": lambda: export_trajectory(m, o, "tum"),
        "kitti": lambda: export_trajectory(m, o, "kitti"),
        "rrd": lambda: export_rrd(m, o),
    }
    return writers[f]()
