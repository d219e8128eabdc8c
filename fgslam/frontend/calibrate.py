"""Camera calibration from checkerboard views (``fgslam calibrate``): detection, view selection, OpenCV's solvers.

1. **Frames** (:func:`iter_frames`): a folder of images (natural order: ``test334`` before ``test1000``), a glob
   pattern, a video file (PyAV) or an fgslam log (its ``cam0`` images, through
   :class:`~fgslam.io.logformat.LogReader`); every ``every``-th frame is searched. Unreadable or corrupt images (and
   undecodable video packets) are skipped and counted.
2. **Detection** (:func:`detect_board`): ``cv2.findChessboardCornersSB`` (sub-pixel accurate by itself), else
   ``cv2.findChessboardCorners`` + ``cornerSubPix``; ``larger=True`` lets SB return a board bigger than ``--board``
   (a checkerboard floor). A found grid whose corners are not locally regular (the second difference along a row
   or column above :data:`MAX_GRID_BEND` of the spacing: a grid that jumped across a seam) is dropped.
3. **Selection** (:func:`select_views`): greedy farthest-point sampling over (board centre in the image, apparent
   size, the perspective foreshortening of its outer edges, i.e. tilt), so the views kept are spread over the image
   and in tilt, not consecutive near-duplicates; at most ``max_frames``.
4. **Solve** (:func:`calibrate_views`): ``cv2.calibrateCameraExtended`` (plumb_bob ``[k1, k2, p1, p2, k3]``, with
   the standard deviations of the intrinsics) or ``cv2.fisheye.calibrate`` (equidistant ``[k1, k2, k3, k4]``; OpenCV
   gives no standard deviations there). Views whose RMS is above ``max(OUTLIER_FACTOR x median, OUTLIER_MIN_PX)``
   are rejected and the camera solved again (once).

RMS here is ``sqrt(mean |reprojection error|^2)`` over the corners (px), what ``cv2.calibrateCamera`` returns.
"""

from __future__ import annotations

import glob
import heapq
import logging
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from fgslam.errors import CalibrationError, LogFormatError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v", ".h264", ".mjpeg", ".mpg", ".mpeg")
MODELS = {"radtan": "plumb_bob", "fisheye": "equidistant"}
# a detected grid whose second difference along a row or column exceeds this fraction of its spacing is not a grid
MAX_GRID_BEND = 0.35
# a view is an outlier when its RMS exceeds max(OUTLIER_FACTOR x the median view RMS, OUTLIER_MIN_PX)
OUTLIER_FACTOR = 3.0
OUTLIER_MIN_PX = 0.5
# the image-coverage grid (cells across, down)
COVERAGE_GRID = (8, 6)
# frames whose image is kept in memory while searching (the candidates for undistorted.png)
KEEP_IMAGES = 16
_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)


def parse_board(text: str) -> tuple[int, int]:
    """``"9x6"`` -> (9, 6) inner corners (columns, rows), each at least 2."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX*]\s*(\d+)\s*", str(text))
    if m is None or int(m.group(1)) < 2 or int(m.group(2)) < 2:
        raise CalibrationError(f"--board: expected COLSxROWS inner corners, each at least 2 (e.g. 9x6), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def board_points(cols: int, rows: int, square_m: float) -> np.ndarray:
    """The (cols * rows, 3) inner corners on the board plane, row by row (OpenCV's order)."""
    j, i = np.mgrid[0:rows, 0:cols]
    return np.column_stack([i.ravel() * square_m, j.ravel() * square_m, np.zeros(cols * rows)]).astype(np.float64)


# -- frames ----------------------------------------------------------------------------------------------------
@dataclass
class FrameStats:
    """What :func:`iter_frames` saw: frames read, unreadable ones skipped, and the kind of input."""

    kind: str = ""
    read: int = 0
    unreadable: int = 0
    unreadable_names: list[str] = field(default_factory=list)

    def bad(self, name: str) -> None:
        self.unreadable += 1
        if len(self.unreadable_names) < 20:
            self.unreadable_names.append(name)


def _natural_key(p: Path) -> list[Any]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def _to_gray(img: np.ndarray) -> np.ndarray:
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:  # 16-bit PNGs: scale to 8 bits
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return img


def _image_files(path: Path) -> list[Path]:
    return sorted((p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key)


def iter_frames(source: str | Path, every: int, stats: FrameStats) -> Iterator[tuple[str, np.ndarray]]:
    """(name, 8-bit gray image) of every ``every``-th frame of a folder, glob, video or log; counts in ``stats``."""
    path = Path(source)
    if every < 1:
        raise CalibrationError(f"--every must be at least 1, got {every}")
    if path.is_dir() and (path / "meta.yaml").is_file():
        from fgslam.io.logformat import LogReader

        stats.kind = "log"
        reader = LogReader(path, strict=False)
        files = reader.image_files()
        if not files:
            raise CalibrationError(f"{path}: the log has no camera images")
        for k, f in enumerate(files):
            if k % every:
                continue
            try:
                img = reader.read_image(f)
            except LogFormatError:
                stats.bad(f.name)
                continue
            stats.read += 1
            yield f.name, _to_gray(img)
        return
    if path.is_dir() or (not path.exists() and glob.has_magic(str(source))):
        stats.kind = "images"
        files = _image_files(path) if path.is_dir() else sorted(
            (Path(p) for p in glob.glob(str(source)) if Path(p).suffix.lower() in IMAGE_SUFFIXES), key=_natural_key)
        if not files:
            raise CalibrationError(f"{source}: no images ({', '.join(IMAGE_SUFFIXES)})")
        for k, f in enumerate(files):
            if k % every:
                continue
            raw = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if raw is None or raw.size == 0:
                stats.bad(f.name)
                continue
            stats.read += 1
            yield f.name, _to_gray(raw)
        return
    if not path.exists():
        raise CalibrationError(f"{path}: no such file or folder")
    if path.suffix.lower() in IMAGE_SUFFIXES:
        stats.kind = "images"
        one = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if one is None:
            raise CalibrationError(f"{path}: corrupt or unreadable image")
        stats.read += 1
        yield path.name, _to_gray(one)
        return
    yield from _iter_video(path, every, stats)


def _iter_video(path: Path, every: int, stats: FrameStats) -> Iterator[tuple[str, np.ndarray]]:
    import av

    stats.kind = "video"
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError, ValueError) as exc:
        raise CalibrationError(f"{path}: not a readable video ({exc})") from exc
    try:
        if not container.streams.video:
            raise CalibrationError(f"{path}: no video stream")
        k = 0
        for packet in container.demux(video=0):
            try:
                decoded = packet.decode()
            except av.error.FFmpegError:
                stats.bad(f"packet {packet.pts}")
                continue
            for frame in decoded:
                if k % every == 0:
                    stats.read += 1
                    yield f"frame{k:06d}", frame.to_ndarray(format="gray")
                k += 1
    finally:
        container.close()


# -- detection ---------------------------------------------------------------------------------------------------
@dataclass
class View:
    """A frame where the board was found: its corners (N, 2) px and their board points (N, 3) m."""

    name: str
    corners_px: np.ndarray
    points_m: np.ndarray
    grid: tuple[int, int]  # (cols, rows) of the corners found
    image: np.ndarray | None = None  # kept for the undistorted.png of the chosen view only


def _regular(corners: np.ndarray, cols: int, rows: int) -> bool:
    """Whether corners laid out row by row form a locally regular grid (no jump across a seam or a fold)."""
    g = corners.reshape(rows, cols, 2).astype(float)
    for axis in (0, 1):
        if g.shape[axis] < 2:
            continue
        step = np.linalg.norm(np.diff(g, axis=axis), axis=2)
        if step.min() < 2.0:  # corners closer than 2 px: degenerate
            return False
        if g.shape[axis] >= 3:
            bend = np.linalg.norm(np.diff(g, n=2, axis=axis), axis=2)
            s = step[:-1] if axis == 0 else step[:, :-1]
            s2 = step[1:] if axis == 0 else step[:, 1:]
            if (bend > MAX_GRID_BEND * np.minimum(s, s2)).any():
                return False
    return True


def detect_board(gray: np.ndarray, board: tuple[int, int], larger: bool = False) -> tuple[np.ndarray, int, int] | None:
    """The inner corners (N, 2) px and the grid (cols, rows) they form, or None if no regular board is found."""
    cols, rows = board
    corners: np.ndarray | None = None
    if larger:
        flags = cv2.CALIB_CB_LARGER | cv2.CALIB_CB_NORMALIZE_IMAGE
        ok, c, meta = cv2.findChessboardCornersSBWithMeta(gray, board, flags)
        if ok:
            rows, cols = meta.shape[:2]  # the board found may be larger than asked; corners are row by row
            corners = c.reshape(-1, 2)
    else:
        ok, c = cv2.findChessboardCornersSB(gray, board, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        if ok:
            corners = c.reshape(-1, 2)
        else:
            flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
            ok, c = cv2.findChessboardCorners(gray, board, flags=flags)
            if ok:
                win = max(2, min(gray.shape) // 100)
                c = cv2.cornerSubPix(gray, c, (win, win), (-1, -1),
                                     (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 1e-3))
                corners = c.reshape(-1, 2)
    if corners is None or len(corners) != cols * rows or not _regular(corners, cols, rows):
        return None
    return corners.astype(np.float64), cols, rows


# -- selection ---------------------------------------------------------------------------------------------------
def view_features(v: View, width: int, height: int) -> np.ndarray:
    """(centre u/W, centre v/H, sqrt of area fraction, 3 |log| foreshortening of the two edge pairs)."""
    cols, rows = v.grid
    g = v.corners_px.reshape(rows, cols, 2)
    tl, tr, bl, br = g[0, 0], g[0, -1], g[-1, 0], g[-1, -1]
    top, bottom = float(np.linalg.norm(tr - tl)), float(np.linalg.norm(br - bl))
    left, right = float(np.linalg.norm(bl - tl)), float(np.linalg.norm(br - tr))
    quad = np.array([tl, tr, br, bl], dtype=np.float32)
    area = abs(cv2.contourArea(quad)) / (width * height)
    centre = v.corners_px.mean(axis=0)
    # the sign of a tilt depends on which corner the detector called first: only its size is compared
    tilt = [3.0 * abs(np.log(max(top, 1e-6) / max(bottom, 1e-6))),
            3.0 * abs(np.log(max(left, 1e-6) / max(right, 1e-6)))]
    return np.array([centre[0] / width, centre[1] / height, np.sqrt(area), *tilt])


def select_views(views: list[View], width: int, height: int, max_frames: int,
                 min_distance: float = 0.02) -> list[int]:
    """Indices of at most ``max_frames`` views, greedy farthest-point in :func:`view_features` space (the first:
    the largest board); views closer than ``min_distance`` to a chosen one are near-duplicates, never chosen."""
    if not views:
        return []
    f = np.stack([view_features(v, width, height) for v in views])
    chosen = [int(np.argmax(f[:, 2]))]
    d = np.linalg.norm(f - f[chosen[0]], axis=1)
    while len(chosen) < max_frames:
        k = int(np.argmax(d))
        if d[k] < min_distance:
            break
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(f - f[k], axis=1))
    return sorted(chosen)


# -- solving -----------------------------------------------------------------------------------------------------
def camera_parameter_names(model: str) -> list[str]:
    """The distortion coefficients' names of ``model`` (fisheye: equidistant k1..k4; radtan: plumb_bob)."""
    return ["k1", "k2", "k3", "k4"] if model == "fisheye" else ["k1", "k2", "p1", "p2", "k3"]


def camera_parameters(model: str, K: np.ndarray, dist: np.ndarray) -> dict[str, Any]:
    """A solved camera's parameters for a report (px; the distortion by name)."""
    return {"fx_px": float(K[0, 0]), "fy_px": float(K[1, 1]), "cx_px": float(K[0, 2]), "cy_px": float(K[1, 2]),
            "distortion": dict(zip(camera_parameter_names(model), (float(v) for v in dist), strict=True))}


@dataclass
class Calibration:
    """A solved camera: ``model`` (radtan/fisheye), K, distortion, per-view RMS, std devs (radtan only)."""

    model: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    view_rms_px: list[float]
    rvecs: list[np.ndarray]
    tvecs: list[np.ndarray]
    std: dict[str, float] | None

    @property
    def distortion_model(self) -> str:
        return MODELS[self.model]

    def distortion_names(self) -> list[str]:
        return camera_parameter_names(self.model)

    def parameters(self) -> dict[str, Any]:
        return camera_parameters(self.model, self.K, self.dist)


def _project(model: str, pts: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, K: np.ndarray,
             dist: np.ndarray) -> np.ndarray:
    if model == "fisheye":
        uv, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), rvec, tvec, K, dist)
    else:
        uv, _ = cv2.projectPoints(pts, rvec, tvec, K, dist)
    return uv.reshape(-1, 2)


def _solve(model: str, views: list[View], size: tuple[int, int]) -> Calibration:
    obj = [v.points_m.reshape(-1, 1, 3) for v in views]
    img = [v.corners_px.reshape(-1, 1, 2) for v in views]
    std: dict[str, float] | None = None
    try:
        if model == "fisheye":
            # (the top-level names: OpenCV 5.0 has no cv2.fisheye.CALIB_*; 5.1 has both, the same values)
            flags = cv2.CALIB_RECOMPUTE_EXTRINSIC | cv2.CALIB_FIX_SKEW
            # (each view as 1 x N points: OpenCV 5.0's fisheye.calibrate fails on N x 1, 5.1 takes both)
            _, K, D, rvecs, tvecs = cv2.fisheye.calibrate([o.reshape(1, -1, 3) for o in obj],
                                                          [i.reshape(1, -1, 2) for i in img], size, np.eye(3),
                                                          np.zeros((4, 1)), flags=flags, criteria=_CRITERIA)
        else:
            res = cv2.calibrateCameraExtended([o.astype(np.float32) for o in obj], [i.astype(np.float32) for i in img],
                                              size, np.eye(3), np.zeros(5), criteria=_CRITERIA)
            _, K, D, rvecs, tvecs, sd = res[:6]
            names = ["fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2", "p1", "p2", "k3"]
            std = {n: float(s) for n, s in zip(names, sd.ravel()[:9], strict=True)}
    except cv2.error as exc:
        msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else "cv2.error"
        raise CalibrationError(f"OpenCV could not solve the {model} camera from {len(views)} views ({msg})") from exc
    K = np.asarray(K, dtype=float)
    D = np.asarray(D, dtype=float).ravel()[: 4 if model == "fisheye" else 5]
    sq_sum, n_sum, per_view = 0.0, 0, []
    for v, r, t in zip(views, rvecs, tvecs, strict=True):
        e = _project(model, v.points_m, r, t, K, D) - v.corners_px
        s = float((e * e).sum())
        per_view.append(float(np.sqrt(s / len(e))))
        sq_sum, n_sum = sq_sum + s, n_sum + len(e)
    return Calibration(model, size[0], size[1], K, D, float(np.sqrt(sq_sum / n_sum)), per_view,
                       [np.asarray(r) for r in rvecs], [np.asarray(t) for t in tvecs], std)


def calibrate_views(views: list[View], size: tuple[int, int], model: str,
                    min_views: int) -> tuple[Calibration, list[int], list[int]]:
    """Solve, reject outlier views, solve again; returns (calibration, indices used, indices rejected)."""
    if model not in MODELS:
        raise CalibrationError(f"--model: unknown model {model!r} (known: {', '.join(MODELS)})")
    if len(views) < min_views:
        raise CalibrationError(f"only {len(views)} good views of the board, need at least {min_views}")
    used = list(range(len(views)))
    cal = _solve(model, views, size)
    limit = max(OUTLIER_FACTOR * float(np.median(cal.view_rms_px)), OUTLIER_MIN_PX)
    rejected = [i for i, e in zip(used, cal.view_rms_px, strict=True) if e > limit]
    if rejected and len(views) - len(rejected) >= min_views:
        used = [i for i in used if i not in rejected]
        cal = _solve(model, [views[i] for i in used], size)
    else:
        rejected = []
    return cal, used, rejected


def coverage(views: list[View], width: int, height: int, grid: tuple[int, int] = COVERAGE_GRID) -> float:
    """The fraction of a ``grid`` of image cells that hold at least one corner of ``views``."""
    nx, ny = grid
    hit = np.zeros((ny, nx), dtype=bool)
    for v in views:
        ix = np.clip((v.corners_px[:, 0] / width * nx).astype(int), 0, nx - 1)
        iy = np.clip((v.corners_px[:, 1] / height * ny).astype(int), 0, ny - 1)
        hit[iy, ix] = True
    return float(hit.mean())


# -- outputs -----------------------------------------------------------------------------------------------------
def camera_info_dict(cal: Calibration, camera_name: str) -> dict[str, Any]:
    """A ROS ``camera_info`` (as camera_calibration writes it): R = I, P = [K | 0]."""
    K = [float(v) for v in cal.K.ravel()]
    P = np.hstack([cal.K, np.zeros((3, 1))])
    return {
        "image_width": int(cal.width), "image_height": int(cal.height), "camera_name": camera_name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": K},
        "distortion_model": cal.distortion_model,
        "distortion_coefficients": {"rows": 1, "cols": len(cal.dist), "data": [float(v) for v in cal.dist]},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": [float(v) for v in np.eye(3).ravel()]},
        "projection_matrix": {"rows": 3, "cols": 4, "data": [float(v) for v in P.ravel()]},
    }


def write_camera_info(cal: Calibration, path: Path, camera_name: str = "camera") -> None:
    text = yaml.safe_dump(camera_info_dict(cal, camera_name), sort_keys=False, default_flow_style=None, width=200)
    path.write_text(text)


def undistorted_side_by_side(cal: Calibration, view: View) -> np.ndarray:
    """BGR image: the raw view with its corners drawn, beside it undistorted (same K)."""
    assert view.image is not None
    raw = cv2.cvtColor(view.image, cv2.COLOR_GRAY2BGR)
    if cal.model == "fisheye":
        und = cv2.fisheye.undistortImage(raw, cal.K, cal.dist, Knew=cal.K)
    else:
        und = cv2.undistort(raw, cal.K, cal.dist)
    cols, rows = view.grid
    cv2.drawChessboardCorners(raw, (cols, rows), view.corners_px.astype(np.float32).reshape(-1, 1, 2), True)
    scale = max(0.4, cal.height / 480)
    for img, text in ((raw, "raw"), (und, f"undistorted ({cal.model})")):
        cv2.putText(img, text, (8, int(22 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, (0, 255, 255), 1,
                    cv2.LINE_AA)
    return np.hstack([raw, und])


# -- the whole command -------------------------------------------------------------------------------------------
@dataclass
class CalibrateResult:
    calibration: Calibration
    report: dict[str, Any]
    out: Path


def run_calibration(source: str | Path, out: str | Path, board: tuple[int, int], square_m: float = 1.0,
                    model: str = "radtan", every: int = 1, max_frames: int = 40, min_views: int = 5,
                    larger: bool = False, camera_name: str = "camera",
                    progress: Callable[[int], None] | None = None) -> CalibrateResult:
    """Detect, select, solve and write ``camera_info.yaml``, ``report.json`` and ``undistorted.png`` to ``out``."""
    import json

    if not square_m > 0:
        raise CalibrationError(f"--square-m must be positive, got {square_m}")
    if max_frames < min_views:
        raise CalibrationError(f"--max-frames ({max_frames}) is below --min-views ({min_views})")
    if model not in MODELS:
        raise CalibrationError(f"--model: unknown model {model!r} (known: {', '.join(MODELS)})")
    stats = FrameStats()
    views: list[View] = []
    centre = None
    kept: list[tuple[float, int]] = []  # (reach px, view index) of the views whose image is kept, a min-heap
    size: tuple[int, int] | None = None
    other_size = 0
    for name, gray in iter_frames(source, every, stats):
        if progress is not None:
            progress(stats.read)
        h, w = gray.shape[:2]
        if size is None:
            size = (w, h)
        elif size != (w, h):
            other_size += 1  # a frame of another size cannot share one calibration
            continue
        found = detect_board(gray, board, larger)
        if found is None:
            continue
        corners, cols, rows = found
        views.append(View(name, corners, board_points(cols, rows, square_m), (cols, rows), gray))
        # only the KEEP_IMAGES views reaching farthest from the centre keep their image (for undistorted.png)
        centre = np.array([w / 2, h / 2])
        heapq.heappush(kept, (float(np.linalg.norm(corners - centre, axis=1).max()), len(views) - 1))
        if len(kept) > KEEP_IMAGES:
            views[heapq.heappop(kept)[1]].image = None
    if stats.read == 0 or size is None:
        raise CalibrationError(f"{source}: no readable frames ({stats.unreadable} unreadable)")
    if not views:
        raise CalibrationError(f"no {board[0]}x{board[1]} board found in any of the {stats.read} frames of {source}")
    chosen = select_views(views, size[0], size[1], max_frames)
    cand = [views[i] for i in chosen]
    cal, used, rejected = calibrate_views(cand, size, model, min_views)
    used_views = [cand[i] for i in used]
    # the view shown in undistorted.png: the used one whose corners reach farthest from the centre (most
    # distortion) among those with an image kept, else the farthest-reaching view found
    with_image = [v for v in used_views if v.image is not None] or [views[i] for _, i in kept]
    show = max(with_image, key=lambda v: float(np.linalg.norm(v.corners_px - centre, axis=1).max()))
    out_dir = Path(out)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        write_camera_info(cal, out_dir / "camera_info.yaml", camera_name)
        cv2.imwrite(str(out_dir / "undistorted.png"), undistorted_side_by_side(cal, show))
    except OSError as exc:
        raise CalibrationError(f"{out_dir}: cannot write ({exc.strerror or exc})") from exc
    rms_by_used = dict(zip(used, cal.view_rms_px, strict=True))
    report: dict[str, Any] = {
        "source": str(source), "input": stats.kind, "model": model, "distortion_model": cal.distortion_model,
        "image_width": size[0], "image_height": size[1], "board": f"{board[0]}x{board[1]}", "larger": larger,
        "square_m": square_m, "every": every,
        "frames": {"read": stats.read, "unreadable": stats.unreadable, "unreadable_names": stats.unreadable_names,
                   "other_size": other_size, "board_found": len(views),
                   "selected": len(cand), "near_duplicates_or_over_max": len(views) - len(cand),
                   "used": len(used), "rejected_outliers": len(rejected)},
        "rms_px": cal.rms_px,
        "views": [{"frame": v.name, "corners": len(v.corners_px), "grid": f"{v.grid[0]}x{v.grid[1]}",
                   "used": i in rms_by_used, "rms_px": rms_by_used.get(i)} for i, v in enumerate(cand)],
        "coverage": {"grid": list(COVERAGE_GRID), "fraction": coverage(used_views, size[0], size[1])},
        "parameters": cal.parameters(),
        "std": cal.std,
        "std_note": None if cal.std is not None else "cv2.fisheye.calibrate gives no standard deviations",
        "rms_definition": "sqrt(mean squared reprojection error) over the corners, px",
        "undistorted_view": show.name,
        "files": {"camera_info": "camera_info.yaml", "report": "report.json", "undistorted": "undistorted.png"},
    }
    # the rejected views' RMS in the first solve is not kept: they are listed with used = false
    (out_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    return CalibrateResult(cal, report, out_dir)


__all__ = ["COVERAGE_GRID", "MODELS", "CalibrateResult", "Calibration", "FrameStats", "View", "board_points",
           "calibrate_views", "camera_info_dict", "coverage", "detect_board", "iter_frames", "parse_board",
           "run_calibration", "select_views", "view_features", "write_camera_info"]
