"""Export an fgslam map (``RUN/map``, see :mod:`fgslam.io.mapformat`) to other tools' formats.

- ``ply`` / ``pcd``: the landmarks as a point cloud (open3d tensor API), RGB from the image intensity at each
  landmark's first observation (or, without the source log, a colour map of the observation count), and the
  observation count as an integer per-point property ``n_obs`` in the same file. Optional voxel downsampling
  (attributes averaged) and statistical outlier removal.
- ``colmap``: a COLMAP text model folder (``cameras.txt``, ``images.txt``, ``points3D.txt``). COLMAP's pixel
  convention puts the centre of the top-left pixel at (0.5, 0.5), so ``cx``, ``cy`` and every 2D point are the
  OpenCV values + 0.5. Image IDs are keyframe index + 1; POINT3D_IDs are the landmark ids.
- ``tum`` / ``kitti``: the keyframe poses ``T_world_body`` (KITTI also writes ``<name>.times.txt``).
- ``rrd``: a rerun recording with the landmarks, the keyframe trajectory and the keyframe camera frusta.

Heavy libraries (open3d, rerun, cv2) are imported inside the functions that need them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fgslam.errors import FgslamError, LogFormatError
from fgslam.geometry import inv_T, quat_wxyz_from_rot, rot_from_quat_wxyz
from fgslam.io.mapformat import MapData, read_map

FORMATS = ("ply", "pcd", "colmap", "tum", "kitti", "rrd")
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
        import cv2

        cam = self.reader.meta.camera if self.reader is not None else None
        if cam is None or not any(cam.distortion):
            return u, v
        K = camera_K(m)
        x = np.array([[(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0]])
        Kr = np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])
        uv, _ = cv2.projectPoints(x, np.zeros(3), np.zeros(3), Kr, np.asarray(cam.distortion, dtype=float))
        return float(uv[0, 0, 0]), float(uv[0, 0, 1])


def landmark_colours(m: MapData) -> tuple[np.ndarray, str]:
    """(N, 3) uint8 RGB per landmark and where it came from (``"image"`` or ``"n_obs colour map"``).

    The colour is the image intensity at the landmark's first observation, read from the log named in the
    map's ``source``. Without that log, every landmark gets the observation-count colour map; a landmark
    whose pixel cannot be read (no observation, image missing, outside the image) keeps that colour too.
    """
    colours = _count_colours(m.landmark_n_obs)
    images = _SourceImages(m.source)
    if not images.available:
        return colours, "n_obs colour map"
    first = _first_observations(m)
    t_of_kf = {int(i): int(t) for i, t in zip(m.keyframe_index.tolist(), m.keyframe_t_ns.tolist(), strict=True)}
    for row, j in enumerate(m.landmark_ids.tolist()):
        obs = first.get(int(j))
        if obs is None or obs[0] not in t_of_kf:
            continue
        img = images.image(t_of_kf[obs[0]])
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
    return names


def export_colmap(m: MapData, folder: str | Path) -> ExportResult:
    """Write a COLMAP text model (one PINHOLE camera, one image per keyframe, the landmarks) into ``folder``."""
    out = Path(folder)
    if out.exists() and not out.is_dir():
        raise FgslamError(f"{out}: exists and is not a folder (COLMAP writes a model folder)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FgslamError(f"{out}: cannot create the folder ({exc.strerror or exc})") from exc
    K = camera_K(m)
    c = m.camera
    width, height = int(c.get("width", 0)), int(c.get("height", 0))
    images = _SourceImages(m.source)
    names = _image_names(m, images)
    colours, colour_source = landmark_colours(m)
    lm_row = {int(j): r for r, j in enumerate(m.landmark_ids.tolist())}
    image_id = {int(k): r + 1 for r, k in enumerate(m.keyframe_index.tolist())}
    per_image: dict[int, list[tuple[float, float, int]]] = {i: [] for i in image_id.values()}
    tracks: dict[int, list[tuple[int, int]]] = {j: [] for j in lm_row}
    for j, k, u, v in m.observations.tolist():
        jj, kk = int(j), int(k)
        if jj not in lm_row or kk not in image_id:
            continue
        iid = image_id[kk]
        tracks[jj].append((iid, len(per_image[iid])))
        per_image[iid].append((float(u) + 0.5, float(v) + 0.5, jj))
    T_wb = keyframe_T_world_body(m)
    T_bc = np.asarray(m.T_body_cam, dtype=float)
    try:
        with (out / "cameras.txt").open("w") as f:
            f.write("# Camera list with one line of data per camera:\n")
            f.write("#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
            f.write("# Number of cameras: 1\n")
            params = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5)
            f.write(f"1 PINHOLE {width} {height} {' '.join(repr(v) for v in params)}\n")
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
                f.write(f"{j} {x!r} {y!r} {z!r} {rgb} 0 {track}".rstrip() + "\n")
    except OSError as exc:
        raise FgslamError(f"{out}: cannot write the COLMAP model ({exc.strerror or exc})") from exc
    return ExportResult(out, len(lm_row), len(image_id), colour_source,
                        (out / "cameras.txt", out / "images.txt", out / "points3D.txt"))


def export_trajectory(m: MapData, path: str | Path, fmt: str) -> ExportResult:
    """Write the keyframe poses ``T_world_body`` as TUM or KITTI (KITTI also ``<stem>.times.txt``)."""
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
    rec.log("world/trajectory", rr.LineStrips3D([T_wb[:, :3, 3].astype(np.float32)], colors=[(255, 160, 0)]),
            static=True)
    for r, k in enumerate(m.keyframe_index.tolist()):
        T_wc = T_wb[r] @ T_bc
        entity = f"world/keyframes/{int(k)}"
        rec.log(entity, rr.Transform3D(translation=T_wc[:3, 3], mat3x3=T_wc[:3, :3]), static=True)
        rec.log(entity, rr.Pinhole(image_from_camera=K, width=width, height=height,
                                   camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1), static=True)
    rec.flush()
    rec.disconnect()
    if not p.is_file() or p.stat().st_size == 0:
        raise FgslamError(f"{p}: the recording was not written")
    return ExportResult(p, len(m.landmark_ids), len(m.keyframe_index), colour_source)


def export_map(run: str | Path, fmt: str, out: str | Path, voxel_m: float | None = None,
               remove_outliers: bool = False) -> ExportResult:
    """Read ``RUN/map`` and write it as ``fmt`` (one of :data:`FORMATS`) to ``out``.

    ``voxel_m`` and ``remove_outliers`` apply to the point-cloud formats only. For ``ply``/``pcd`` the
    suffix of ``out`` is set to the format's when it has none.
    """
    f = fmt.lower()
    if f not in FORMATS:
        raise FgslamError(f"unknown export format {fmt!r} (known: {', '.join(FORMATS)})")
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

