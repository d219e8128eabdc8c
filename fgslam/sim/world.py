"""The simulated world: a textured floor with posters, optional boxes, untextured patches and a moving target.

Everything here is a deterministic function of the world seed (and of world position); nothing depends on
global state. Conventions: world frame z up, metres, radians.

Floor (the plane z = 0)
    A multi-scale gray texture: value noise from an integer hash of ``(seed, octave, i, j)`` on a lattice
    per octave (cells from 6 mm to 0.8 m), interpolated with cv2 (bicubic) onto a texture grid whose
    pixel centres sit at global multiples of the texture resolution, so the texture at a world point does
    not depend on the extent asked for (``sample_floor`` reads it back at world points). The summed
    octaves go through a ``tanh`` so the result has sharp-edged, granite-like blobs that give ORB/FAST
    corners at every altitude from 0.5 m to 2 m. On top of it lie "printed posters": rectangles of 0.2-0.6 m with
    strong, feature-rich content (shapes, circles, checker/blocks, line art, blobs), placed with density
    ``posters_per_m2``; each 1 m tile draws its own posters from ``(seed, tile)``. ``untextured_patches``
    are painted uniform mid-gray (no features) last. ``texture=False`` gives a uniform mid-gray floor.
    Resolution is 2 mm/pixel (the bottom camera at 1 m sees ~1.9 mm/px); to keep memory bounded the
    resolution is coarsened so that the finest level never exceeds ``MAX_FLOOR_TEXTURE_PX`` (64 Mpx,
    i.e. extents beyond 16 m x 16 m get a coarser floor). A cv2 image pyramid (``cv2.pyrDown``) holds
    the mip levels. Outside the extent the floor is plain mid-gray (``FLOOR_BORDER_DN``).

Floor shape and pattern (``WorldSpec.floor``, one of ``FLOOR_KINDS``)
    ``flat`` (default): the plane z = 0 with the random texture above, i.e. exactly the estimator's floor prior.
    The other kinds break that model; the take-off area (within ``TAKEOFF_FLAT_RADIUS_M`` = 0.4 m of the
    origin) stays at z = 0 in every one, and their height changes lie along +y where the scenarios fly
    (back-and-forth-y-2m, translate-y-2m: x = 0, y 0..2 m; square-loop-4m: x, y in 0..1 m):

    ``ramp``: h = 0 for y <= 0.4 m, rising linearly by 0.15 m over 1.5 m of y (a 10 % slope, 5.7 deg) to a
    plateau at 0.15 m for y >= 1.9 m; constant along x. ``steps``: terraces along y with vertical risers of
    0.10 m at y = 0.6 m and y = 1.4 m (heights 0, 0.10, 0.20 m); the risers, seen from above, show the texture
    of their top edge stretched down them. ``uneven``: smooth bumps within +-0.10 m, a pure function of the
    world seed: two octaves of bicubic value noise (lattice cells 1.0 m and 0.5 m, weights 1 and 0.3) through
    ``0.10 tanh(0.6 n)`` (typically |h| ~ 4 cm, 9-10 cm at the peaks, slopes up to ~0.4), faded in by a
    smoothstep between 0.42 m and 0.85 m from the origin (exactly 0 within 0.4 m); it is tabulated on a 1 cm
    grid at global multiples of 1 cm (extent-independent) and read back bilinearly with cv2.remap (~0.1 mm of
    error). ``checkerboard``: flat (z = 0) but instead of the random texture a lab floor of identical 1 m mats
    aligned on the metre grid, each a 12 x 12 checkerboard of 8 cm black/white squares (DN 30 / 220) inside
    a faint 2 cm mid-gray border (DN 128); no posters: the pattern repeats every 16 cm inside a mat and every
    1 m across mats, which is what breaks descriptor matching. The non-flat kinds keep the random texture,
    projected vertically (the texture at world (x, y) lies at (x, y, h(x, y))). :meth:`World.floor_height`
    gives the floor alone, :meth:`World.height_at` the floor plus boxes (what the sonar sees). A box stands
    on the lowest floor point under its footprint (its top is that height plus its own height); the moving
    target assumes a flat floor (it lies at ``TARGET_Z_M``).

Texture <-> world mapping (all planar textures, floor, box faces and target, use the same convention)
    Texture pixel ``(c, r)`` of pyramid level ``l`` (integer = pixel centre, as in OpenCV) is the world point
    ``A @ diag(2**l, 2**l, 1) @ (c, r, 1)`` where ``A`` (4x3, homogeneous world) is the level-0 mapping;
    this is exact for ``cv2.pyrDown`` whose output pixel ``i`` is centred on input pixel ``2 i``.

Boxes
    ``spec.boxes`` plus ``spec.random_boxes`` drawn from the seed inside ``random_box_region_m`` (sizes
    0.2-0.6 m, heights 0.1-0.45 m, random yaw, non-overlapping by bounding circles; a box that cannot be
    placed after many attempts is skipped). Each has five textured faces (top + 4 sides, the bottom is on
    the floor), each with its own deterministic texture (or a flat gray if ``BoxSpec.flat_gray_dn`` is set).

Target
    ``spec.target`` (may be None): a procedural image (a pixel-art "space invader" in a black frame with
    orientation marks) lying on the floor at ``z = TARGET_Z_M`` at pose ``target_pose_at(t_s)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from fgslam.errors import ConfigError

FLOOR_RESOLUTION_M = 0.002
MAX_FLOOR_TEXTURE_PX = 64_000_000
FLOOR_MEAN_DN = 128
FLOOR_BORDER_DN = 128
UNTEXTURED_DN = 128
FACE_RESOLUTION_M = 0.002
TARGET_Z_M = 0.001
TARGET_WIDTH_PX = 256
POSTER_TILE_M = 1.0
POSTER_SIZE_RANGE_M = (0.2, 0.6)
NOISE_OCTAVE_CELLS_M = (0.006, 0.012, 0.024, 0.048, 0.096, 0.2, 0.4, 0.8)
NOISE_AMPLITUDE_DN = 70.0
NOISE_SHARPNESS = 1.3
MIN_PYRAMID_SIDE_PX = 16

FLOOR_KINDS = ("flat", "ramp", "steps", "uneven", "checkerboard")
TAKEOFF_FLAT_RADIUS_M = 0.4
RAMP_START_Y_M = 0.4
RAMP_LENGTH_M = 1.5
RAMP_RISE_M = 0.15
STEP_EDGES_Y_M = (0.6, 1.4)
STEP_RISE_M = 0.10
UNEVEN_AMPLITUDE_M = 0.10
UNEVEN_CELLS_M = (1.0, 0.5)
UNEVEN_OCTAVE_WEIGHTS = (1.0, 0.3)
UNEVEN_GAIN = 0.6
UNEVEN_FADE_M = (0.42, 0.85)  # from just beyond the take-off area (and one grid cell)
UNEVEN_GRID_M = 0.01
CHECKER_MAT_M = 1.0
CHECKER_BORDER_M = 0.02
CHECKER_SQUARE_M = 0.08
CHECKER_DARK_DN = 30
CHECKER_LIGHT_DN = 220
CHECKER_BORDER_DN = 128

_MASK64 = (1 << 64) - 1
_SPACE_INVADER = (
    "..X.....X..",
    "...X...X...",
    "..XXXXXXX..",
    ".XX.XXX.XX.",
    "XXXXXXXXXXX",
    "X.XXXXXXX.X",
    "X.X.....X.X",
    "...XX.XX...",
)


@dataclass(frozen=True)
class BoxSpec:
    """A box standing on the floor: centre (x, y) in the world, size (length x, width y, height z), yaw.

    ``flat_gray_dn``: if set, every face is that uniform gray level instead of a texture (for tests).
    """

    x_m: float
    y_m: float
    length_m: float
    width_m: float
    height_m: float
    yaw_rad: float = 0.0
    flat_gray_dn: int | None = None


@dataclass(frozen=True)
class TargetSpec:
    """A flat target image lying on the floor, moving along a piecewise-linear path.

    ``path`` is a tuple of ``(t_s, x_m, y_m, yaw_rad)`` waypoints (held constant outside them);
    ``size_m`` the (along x, along y) size of the target image on the floor.
    """

    path: tuple[tuple[float, float, float, float], ...] = ((0.0, 0.0, 0.0, 0.0),)
    size_m: tuple[float, float] = (0.30, 0.30)


@dataclass(frozen=True)
class WorldSpec:
    """What the world contains. Everything random in it is drawn from the world seed."""

    texture: bool = True
    texture_contrast: float = 1.0
    posters_per_m2: float = 0.5
    boxes: tuple[BoxSpec, ...] = ()
    random_boxes: int = 0
    random_box_region_m: tuple[float, float, float, float] = (-1.5, 1.5, -1.0, 3.0)
    # (x, y, radius): no random box within this distance of the take-off point
    box_keepout_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    untextured_patches: tuple[tuple[float, float, float, float], ...] = ()
    target: TargetSpec | None = None
    extra: dict[str, float] = field(default_factory=dict)
    # the floor's shape / pattern, one of FLOOR_KINDS (see the module docstring); "flat" is the plane z = 0
    floor: str = "flat"

    def __post_init__(self) -> None:
        check_floor_kind(self.floor, "world.floor")


def check_floor_kind(kind: object, key: str) -> None:
    """:class:`~fgslam.errors.ConfigError` (one line naming ``key``) unless ``kind`` is one of ``FLOOR_KINDS``."""
    if kind not in FLOOR_KINDS:
        raise ConfigError(f"{key}: must be one of {', '.join(FLOOR_KINDS)}, got {kind!r}")


@dataclass(frozen=True)
class PlanarTexture:
    """A textured planar rectangle in the world.

    ``levels``: image pyramid (level 0 finest, uint8 gray); ``tex_to_world``: 4x3 homogeneous mapping of
    level-0 pixel ``(c, r, 1)`` to world ``(x, y, z, 1)``; ``corners_world``: (4, 3) corners of the
    rectangle (texture order: top-left, top-right, bottom-right, bottom-left); ``normal``: unit outward
    normal (the side the texture is seen from).
    """

    levels: tuple[np.ndarray, ...]
    tex_to_world: np.ndarray
    corners_world: np.ndarray
    normal: np.ndarray


@dataclass(frozen=True)
class Box:
    """A placed box: its spec and its five visible faces (top first)."""

    spec: BoxSpec
    faces: tuple[PlanarTexture, ...]
    # height of the box's bottom: 0 on a flat floor, else the lowest floor point under it
    base_z_m: float = 0.0

    @property
    def centre_world(self) -> np.ndarray:
        """Centre of the box volume (m)."""
        return np.array([self.spec.x_m, self.spec.y_m, self.base_z_m + 0.5 * self.spec.height_m])


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser on a uint64 array (wrapping arithmetic)."""
    x = (x + np.uint64(0x9E3779B97F4A7C15)) & np.uint64(_MASK64)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def hash_uniform(seed: int, octave: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Uniform values in [-1, 1) (float32), a pure function of the integers ``(seed, octave, i, j)``."""
    h = _splitmix64(np.full(np.broadcast(i, j).shape, np.uint64(seed & _MASK64)))
    h = _splitmix64(h ^ np.uint64(octave & _MASK64))
    h = _splitmix64(h ^ (np.asarray(i, dtype=np.int64).astype(np.uint64)))
    h = _splitmix64(h ^ (np.asarray(j, dtype=np.int64).astype(np.uint64) * np.uint64(0x632BE59BD9B4E019)))
    return ((h >> np.uint64(40)).astype(np.float32) / np.float32(1 << 23)) - np.float32(1.0)


def _rng(*words: int) -> np.random.Generator:
    """A numpy Generator seeded by a tuple of (possibly negative) integers."""
    return np.random.default_rng([w & 0xFFFFFFFF for w in words] + [len(words)])


def build_pyramid(image: np.ndarray) -> tuple[np.ndarray, ...]:
    """cv2.pyrDown pyramid down to ~``MIN_PYRAMID_SIDE_PX`` pixels on the short side."""
    levels = [np.ascontiguousarray(image)]
    while min(levels[-1].shape[:2]) >= 2 * MIN_PYRAMID_SIDE_PX:
        levels.append(cv2.pyrDown(levels[-1]))
    return tuple(levels)


def plane_tex_to_world(
    corner_m: np.ndarray, e_col: np.ndarray, e_row: np.ndarray, px_col_m: float, px_row_m: float
) -> np.ndarray:
    """4x3 mapping texture pixel ``(c, r, 1)`` -> world homogeneous point.

    ``corner_m`` is the world position of the texture's outer corner (pixel coordinates (-0.5, -0.5));
    ``e_col`` / ``e_row`` unit world directions of increasing column / row; ``px_*_m`` pixel sizes.
    """
    A = np.zeros((4, 3))
    A[:3, 0] = px_col_m * np.asarray(e_col, dtype=float)
    A[:3, 1] = px_row_m * np.asarray(e_row, dtype=float)
    A[:3, 2] = np.asarray(corner_m, dtype=float) + 0.5 * (A[:3, 0] + A[:3, 1])
    A[3, 2] = 1.0
    return A


def _value_noise(
    seed: int, shape: tuple[int, int], origin_m: tuple[float, float], res_m: float, cells_m: tuple[float, ...]
) -> np.ndarray:
    """Multi-octave value noise (float32, zero mean, unit-ish std) sampled at pixel centres.

    Pixel ``(c, r)`` is at world ``origin_m + (c, r) * res_m``; octave ``k`` has lattice nodes at integer
    multiples of ``cells_m[k]``; nodes are hashed, then interpolated bicubically by ``cv2.warpAffine``.
    """
    h, w = shape
    total = np.zeros(shape, dtype=np.float32)
    weights = np.array([c**0.1 for c in cells_m])
    weights = weights / math.sqrt(float((weights**2).sum()))
    for octave, (cell, weight) in enumerate(zip(cells_m, weights, strict=True)):
        i0 = math.floor(origin_m[0] / cell) - 2
        j0 = math.floor(origin_m[1] / cell) - 2
        ni = math.ceil((origin_m[0] + w * res_m) / cell) + 3 - i0
        nj = math.ceil((origin_m[1] + h * res_m) / cell) + 3 - j0
        ii, jj = np.meshgrid(np.arange(i0, i0 + ni), np.arange(j0, j0 + nj))
        lattice = hash_uniform(seed, octave, ii, jj)
        step = res_m / cell
        M = np.array([[step, 0.0, origin_m[0] / cell - i0], [0.0, step, origin_m[1] / cell - j0]])
        layer = cv2.warpAffine(
            lattice, M, (w, h), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
        )
        total += np.float32(weight / 0.5) * layer
    return total


def draw_poster(rng: np.random.Generator, h_px: int, w_px: int) -> np.ndarray:
    """A feature-rich "printed poster" (uint8 gray): random shapes, circles, blocks, line art or blobs."""
    style = int(rng.integers(0, 5))
    light = bool(rng.random() < 0.5)
    img = np.full((h_px, w_px), 225 if light else 35, dtype=np.uint8)
    scale = min(h_px, w_px)

    def gray() -> int:
        return int(rng.integers(0, 256))

    def point() -> tuple[int, int]:
        return int(rng.integers(0, w_px)), int(rng.integers(0, h_px))

    if style in (0, 4):
        for _ in range(int(rng.integers(12, 30))):
            kind = int(rng.integers(0, 3))
            thick = -1 if rng.random() < 0.6 else int(rng.integers(2, 6))
            size = int(rng.integers(max(4, scale // 30), max(6, scale // 5)))
            cx, cy = point()
            if kind == 0:
                cv2.circle(img, (cx, cy), size, gray(), thick, cv2.LINE_AA)
            elif kind == 1:
                cv2.rectangle(img, (cx - size, cy - size // 2), (cx + size, cy + size), gray(), thick)
            else:
                pts = np.array([point() for _ in range(3)], dtype=np.int32)
                cv2.fillPoly(img, [pts], gray(), cv2.LINE_AA)
    if style == 1:
        n = int(rng.integers(4, 12))
        blocks = rng.integers(0, 256, size=(n, max(2, round(n * w_px / h_px)))).astype(np.uint8)
        img = cv2.resize(blocks, (w_px, h_px), interpolation=cv2.INTER_NEAREST)
    if style in (2, 4):
        for _ in range(int(rng.integers(10, 25))):
            pts = np.array([point() for _ in range(int(rng.integers(2, 5)))], dtype=np.int32)
            cv2.polylines(img, [pts], False, gray(), int(rng.integers(1, 5)), cv2.LINE_AA)
    if style == 3:
        cell = int(rng.integers(10, 30))
        coarse = rng.random((h_px // cell + 2, w_px // cell + 2)).astype(np.float32)
        smooth = cv2.resize(coarse, (w_px, h_px), interpolation=cv2.INTER_CUBIC)
        img = np.where(smooth > 0.5, 20, 235).astype(np.uint8)
        for _ in range(int(rng.integers(3, 8))):
            cv2.circle(img, point(), int(rng.integers(3, max(4, scale // 12))), gray(), -1, cv2.LINE_AA)
    frame = max(2, scale // 40)
    cv2.rectangle(img, (0, 0), (w_px - 1, h_px - 1), 0 if light else 255, frame)
    return img


def make_target_image(width_px: int = TARGET_WIDTH_PX, aspect: float = 1.0) -> np.ndarray:
    """The target: a black "space invader" on white, in a black frame, with asymmetric orientation marks.

    ``aspect`` is height / width. Deterministic (no randomness).
    """
    w = int(width_px)
    h = max(32, round(w * aspect))
    img = np.full((h, w), 255, dtype=np.uint8)
    frame = max(3, min(h, w) // 14)
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), 0, 2 * frame)
    sprite = np.array([[0 if ch == "X" else 255 for ch in row] for row in _SPACE_INVADER], dtype=np.uint8)
    cell = max(1, int(min((w - 6 * frame) / sprite.shape[1], (h - 6 * frame) / sprite.shape[0])))
    big = cv2.resize(sprite, (sprite.shape[1] * cell, sprite.shape[0] * cell), interpolation=cv2.INTER_NEAREST)
    y0 = (h - big.shape[0]) // 2
    x0 = (w - big.shape[1]) // 2
    img[y0 : y0 + big.shape[0], x0 : x0 + big.shape[1]] = big
    mark = max(3, frame)
    cv2.circle(img, (2 * frame + mark, 2 * frame + mark), mark, 0, -1, cv2.LINE_AA)
    sq = max(2, mark // 2)
    bx, by = w - 2 * frame - 4 * sq, h - 2 * frame - 4 * sq
    for k in range(4):
        for m in range(4):
            if (k + m) % 2 == 0:
                img[by + k * sq : by + (k + 1) * sq, bx + m * sq : bx + (m + 1) * sq] = 0
    return img


class World:
    """The simulated world built from a :class:`WorldSpec`, a seed and the extent to texture.

    ``World(spec, seed, extent_m=(xmin, xmax, ymin, ymax))``. See the module docstring for what it holds.

    Attributes: ``spec``, ``seed``, ``extent_m``; ``floor`` (:class:`PlanarTexture` of the floor, its
    ``levels`` being the mip pyramid), ``floor_resolution_m`` (level-0 pixel size), ``posters_m`` (list of
    poster rectangles ``(xmin, xmax, ymin, ymax)`` in the texture), ``boxes`` (tuple of :class:`Box`),
    ``target_image`` (uint8 gray, or None) and ``target_levels``.
    """

    def __init__(self, spec: WorldSpec, seed: int, extent_m: tuple[float, float, float, float]) -> None:
        xmin, xmax, ymin, ymax = (float(v) for v in extent_m)
        if not (xmax > xmin and ymax > ymin):
            raise ValueError(f"extent must have xmax > xmin and ymax > ymin, got {extent_m}")
        self.spec = spec
        self.seed = int(seed)
        self.extent_m = (xmin, xmax, ymin, ymax)
        area_m2 = (xmax - xmin) * (ymax - ymin)
        res = max(FLOOR_RESOLUTION_M, math.sqrt(area_m2 / MAX_FLOOR_TEXTURE_PX))
        res = FLOOR_RESOLUTION_M * 2.0 ** math.ceil(math.log2(res / FLOOR_RESOLUTION_M) - 1e-9)
        self.floor_resolution_m = res
        c0, c1 = math.floor(xmin / res), math.ceil(xmax / res)
        r0, r1 = math.floor(ymin / res), math.ceil(ymax / res)
        self._floor_origin_m = ((c0 + 0.5) * res, (r0 + 0.5) * res)
        shape = (r1 - r0, c1 - c0)
        self.posters_m: list[tuple[float, float, float, float]] = []
        self._uneven: np.ndarray | None = None
        self._uneven_origin_m = (0.0, 0.0)
        if spec.floor == "uneven":
            self._make_uneven()
        floor_img = self._make_floor(shape, (c0, r0))
        corner = np.array([c0 * res, r0 * res, 0.0])
        self.floor = PlanarTexture(
            levels=build_pyramid(floor_img),
            tex_to_world=plane_tex_to_world(corner, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), res, res),
            corners_world=np.array(
                [corner, corner + [shape[1] * res, 0, 0], corner + [shape[1] * res, shape[0] * res, 0],
                 corner + [0, shape[0] * res, 0]]
            ),
            normal=np.array([0.0, 0.0, 1.0]),
        )
        self.boxes = self._make_boxes()
        self.target_image: np.ndarray | None = None
        self.target_levels: tuple[np.ndarray, ...] = ()
        if spec.target is not None:
            sx, sy = spec.target.size_m
            self.target_image = make_target_image(TARGET_WIDTH_PX, sy / sx)
            self.target_levels = build_pyramid(self.target_image)

    # ------------------------------------------------------------------ floor
    def _make_floor(self, shape: tuple[int, int], first_px: tuple[int, int]) -> np.ndarray:
        spec, res = self.spec, self.floor_resolution_m
        if not spec.texture:
            return np.full(shape, FLOOR_MEAN_DN, dtype=np.uint8)
        if spec.floor == "checkerboard":
            img = self._checkerboard(shape)
            for pxmin, pxmax, pymin, pymax in spec.untextured_patches:
                a0, a1 = self._px_range(pxmin, pxmax, first_px[0], shape[1])
                b0, b1 = self._px_range(pymin, pymax, first_px[1], shape[0])
                img[b0:b1, a0:a1] = UNTEXTURED_DN
            return img
        noise = _value_noise(self.seed, shape, self._floor_origin_m, res, NOISE_OCTAVE_CELLS_M)
        contrast = np.float32(spec.texture_contrast)
        # tanh shaping turns the smooth value noise into sharper-edged blobs (corners for feature detectors).
        floor = np.float32(FLOOR_MEAN_DN) + np.float32(NOISE_AMPLITUDE_DN) * contrast * np.tanh(
            np.float32(NOISE_SHARPNESS) * noise
        )
        img = np.clip(floor, 0, 255).astype(np.uint8)
        self._paint_posters(img, first_px)
        for pxmin, pxmax, pymin, pymax in spec.untextured_patches:
            a0, a1 = self._px_range(pxmin, pxmax, first_px[0], shape[1])
            b0, b1 = self._px_range(pymin, pymax, first_px[1], shape[0])
            img[b0:b1, a0:a1] = UNTEXTURED_DN
        return img

    def _checkerboard(self, shape: tuple[int, int]) -> np.ndarray:
        """The ``checkerboard`` floor texture: identical 1 m mats on the metre grid (see the module docstring)."""
        res = self.floor_resolution_m

        def classes(origin_m: float, n: int) -> tuple[np.ndarray, np.ndarray]:
            u = np.mod(origin_m + res * np.arange(n), CHECKER_MAT_M)
            border = (u < CHECKER_BORDER_M) | (u >= CHECKER_MAT_M - CHECKER_BORDER_M)
            parity = np.floor((u - CHECKER_BORDER_M) / CHECKER_SQUARE_M).astype(np.int64) % 2
            return border, parity

        bx, px = classes(self._floor_origin_m[0], shape[1])
        by, py = classes(self._floor_origin_m[1], shape[0])
        squares = np.where((px[None, :] ^ py[:, None]) == 1, CHECKER_LIGHT_DN, CHECKER_DARK_DN).astype(np.uint8)
        return np.where(bx[None, :] | by[:, None], np.uint8(CHECKER_BORDER_DN), squares)

    def _make_uneven(self) -> None:
        """Tabulate the ``uneven`` floor height on a grid at global multiples of ``UNEVEN_GRID_M``."""
        g = UNEVEN_GRID_M
        xmin, xmax, ymin, ymax = self.extent_m
        margin = 1.0
        i0, i1 = math.floor((xmin - margin) / g), math.ceil((xmax + margin) / g)
        j0, j1 = math.floor((ymin - margin) / g), math.ceil((ymax + margin) / g)
        origin = (i0 * g, j0 * g)
        shape = (j1 - j0 + 1, i1 - i0 + 1)
        noise = np.zeros(shape, dtype=np.float64)
        for k, (cell, weight) in enumerate(zip(UNEVEN_CELLS_M, UNEVEN_OCTAVE_WEIGHTS, strict=True)):
            noise += weight * _value_noise(self.seed ^ (0x48E1 + k), shape, origin, g, (cell,))
        xs = origin[0] + g * np.arange(i1 - i0 + 1)
        ys = origin[1] + g * np.arange(j1 - j0 + 1)
        r = np.hypot(xs[None, :], ys[:, None])
        t = np.clip((r - UNEVEN_FADE_M[0]) / (UNEVEN_FADE_M[1] - UNEVEN_FADE_M[0]), 0.0, 1.0)
        fade = t * t * (3.0 - 2.0 * t)
        self._uneven = (UNEVEN_AMPLITUDE_M * np.tanh(UNEVEN_GAIN * noise) * fade).astype(np.float32)
        self._uneven_origin_m = origin

    @property
    def floor_is_flat(self) -> bool:
        """True when the floor is the plane z = 0 (``flat`` and ``checkerboard``)."""
        return self.spec.floor in ("flat", "checkerboard")

    @property
    def floor_height_range_m(self) -> tuple[float, float]:
        """Lower and upper bounds of :meth:`floor_height` anywhere."""
        kind = self.spec.floor
        if kind == "ramp":
            return 0.0, RAMP_RISE_M
        if kind == "steps":
            return 0.0, STEP_RISE_M * len(STEP_EDGES_Y_M)
        if kind == "uneven" and self._uneven is not None:
            return float(self._uneven.min()), float(self._uneven.max())
        return 0.0, 0.0

    def floor_height(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """Height (m) of the floor alone (no boxes) at world points; 0 everywhere on a flat floor."""
        x = np.asarray(x_m, dtype=float)
        y = np.asarray(y_m, dtype=float)
        shape = np.broadcast(x, y).shape
        kind = self.spec.floor
        if kind == "ramp":
            return np.broadcast_to(RAMP_RISE_M * np.clip((y - RAMP_START_Y_M) / RAMP_LENGTH_M, 0.0, 1.0), shape).copy()
        if kind == "steps":
            h = np.zeros(shape)
            for edge in STEP_EDGES_Y_M:
                h = h + np.where(y >= edge, STEP_RISE_M, 0.0)
            return h
        if kind == "uneven":
            xb, yb = np.broadcast_arrays(x, y)
            return self._sample_uneven(xb.astype(np.float32), yb.astype(np.float32)).astype(float)
        return np.zeros(shape)

    def floor_height_f32(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """:meth:`floor_height` for float32 arrays of one shape, in float32 (the renderer's per-pixel rays)."""
        kind = self.spec.floor
        if kind == "ramp":
            t = (y - np.float32(RAMP_START_Y_M)) * np.float32(1.0 / RAMP_LENGTH_M)
            return np.float32(RAMP_RISE_M) * np.clip(t, np.float32(0.0), np.float32(1.0))
        if kind == "steps":
            h = np.zeros(y.shape, dtype=np.float32)
            for edge in STEP_EDGES_Y_M:
                h += np.where(y >= np.float32(edge), np.float32(STEP_RISE_M), np.float32(0.0))
            return h
        if kind == "uneven":
            return self._sample_uneven(x, y)
        return np.zeros(y.shape, dtype=np.float32)

    def _sample_uneven(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear read of the uneven height grid (float32, any shape; replicated beyond the grid)."""
        assert self._uneven is not None
        g = np.float32(UNEVEN_GRID_M)
        mx = (x - np.float32(self._uneven_origin_m[0])) / g
        my = (y - np.float32(self._uneven_origin_m[1])) / g
        if mx.ndim == 2 and 0 < mx.shape[1] < 32000 and mx.shape[0] < 32000:
            return cv2.remap(self._uneven, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        n = mx.size
        cols = 1024
        rows = max(1, -(-n // cols))
        fx = np.zeros(rows * cols, dtype=np.float32)
        fy = np.zeros(rows * cols, dtype=np.float32)
        fx[:n], fy[:n] = mx.ravel(), my.ravel()
        out = cv2.remap(self._uneven, fx.reshape(rows, cols), fy.reshape(rows, cols), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        return out.ravel()[:n].reshape(mx.shape)

    def _px_range(self, lo_m: float, hi_m: float, first: int, n: int) -> tuple[int, int]:
        """Texture column/row index range whose pixel centres lie in [lo_m, hi_m]."""
        res = self.floor_resolution_m
        a = math.ceil(lo_m / res - 0.5) - first
        b = math.floor(hi_m / res - 0.5) - first + 1
        return max(0, min(n, a)), max(0, min(n, b))

    def _paint_posters(self, img: np.ndarray, first_px: tuple[int, int]) -> None:
        spec, res = self.spec, self.floor_resolution_m
        if spec.posters_per_m2 <= 0:
            return
        xmin, xmax, ymin, ymax = self.extent_m
        margin = POSTER_SIZE_RANGE_M[1]
        tiles_x = range(math.floor((xmin - margin) / POSTER_TILE_M), math.floor((xmax + margin) / POSTER_TILE_M) + 1)
        tiles_y = range(math.floor((ymin - margin) / POSTER_TILE_M), math.floor((ymax + margin) / POSTER_TILE_M) + 1)
        contrast = float(spec.texture_contrast)
        for ti in tiles_x:
            for tj in tiles_y:
                rng = _rng(self.seed, 0x5057, ti, tj)
                for _ in range(int(rng.poisson(spec.posters_per_m2 * POSTER_TILE_M**2))):
                    w_m, h_m = rng.uniform(*POSTER_SIZE_RANGE_M, size=2)
                    cx = (ti + rng.random()) * POSTER_TILE_M
                    cy = (tj + rng.random()) * POSTER_TILE_M
                    c_lo = math.ceil((cx - w_m / 2) / res - 0.5)
                    r_lo = math.ceil((cy - h_m / 2) / res - 0.5)
                    w_px = max(8, round(w_m / res))
                    h_px = max(8, round(h_m / res))
                    poster_rng = _rng(self.seed, 0x5058, ti, tj, c_lo, r_lo)
                    poster = draw_poster(poster_rng, h_px, w_px)
                    self.posters_m.append(
                        ((c_lo - 0.5) * res, (c_lo + w_px - 0.5) * res, (r_lo - 0.5) * res, (r_lo + h_px - 0.5) * res)
                    )
                    a0, b0 = c_lo - first_px[0], r_lo - first_px[1]
                    ca0, ca1 = max(0, a0), min(img.shape[1], a0 + w_px)
                    rb0, rb1 = max(0, b0), min(img.shape[0], b0 + h_px)
                    if ca1 <= ca0 or rb1 <= rb0:
                        continue
                    patch = poster[rb0 - b0 : rb1 - b0, ca0 - a0 : ca1 - a0]
                    if contrast != 1.0:
                        patch = np.clip(FLOOR_MEAN_DN + contrast * (patch.astype(np.float32) - FLOOR_MEAN_DN), 0, 255)
                    img[rb0:rb1, ca0:ca1] = patch.astype(np.uint8)

    @property
    def floor_texture(self) -> np.ndarray:
        """Level-0 floor texture (uint8, row index along +y, column index along +x)."""
        return self.floor.levels[0]

    def sample_floor(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """Bilinearly sampled floor texture gray level (float32) at world points (outside: border value)."""
        x = np.asarray(x_m, dtype=np.float32)
        y = np.asarray(y_m, dtype=np.float32)
        res = self.floor_resolution_m
        mx = ((x - self._floor_origin_m[0]) / res).astype(np.float32).reshape(1, -1)
        my = ((y - self._floor_origin_m[1]) / res).astype(np.float32).reshape(1, -1)
        out = cv2.remap(
            self.floor_texture.astype(np.float32), mx, my, cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT, borderValue=float(FLOOR_BORDER_DN),
        )
        return out.reshape(x.shape)

    # ------------------------------------------------------------------ boxes
    def _make_boxes(self) -> tuple[Box, ...]:
        specs = list(self.spec.boxes)
        rng = _rng(self.seed, 0xB0C5)
        bxmin, bxmax, bymin, bymax = self.spec.random_box_region_m
        placed = 0
        for _ in range(200 * max(1, self.spec.random_boxes)):
            if placed >= self.spec.random_boxes:
                break
            length, width = rng.uniform(0.2, 0.6, size=2)
            height = rng.uniform(0.1, 0.45)
            yaw = rng.uniform(-math.pi, math.pi)
            radius = 0.5 * math.hypot(length, width)
            if bxmax - bxmin < 2 * radius or bymax - bymin < 2 * radius:
                continue
            x = rng.uniform(bxmin + radius, bxmax - radius)
            y = rng.uniform(bymin + radius, bymax - radius)
            kx, ky, kr = self.spec.box_keepout_m
            if kr > 0 and math.hypot(x - kx, y - ky) < kr + radius:
                continue
            if all(
                math.hypot(x - b.x_m, y - b.y_m) > radius + 0.5 * math.hypot(b.length_m, b.width_m) + 0.05
                for b in specs
            ):
                specs.append(BoxSpec(float(x), float(y), float(length), float(width), float(height), float(yaw)))
                placed += 1
        return tuple(self._make_box(k, b) for k, b in enumerate(specs))

    def _make_box(self, index: int, b: BoxSpec) -> Box:
        c, s = math.cos(b.yaw_rad), math.sin(b.yaw_rad)
        ex, ey, ez = np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])
        hl, hw, h = 0.5 * b.length_m, 0.5 * b.width_m, b.height_m
        base_z = 0.0
        if not self.floor_is_flat:
            px = b.x_m + np.array([0.0, 1, 1, -1, -1]) * hl * c - np.array([0.0, 1, -1, 1, -1]) * hw * s
            py = b.y_m + np.array([0.0, 1, 1, -1, -1]) * hl * s + np.array([0.0, 1, -1, 1, -1]) * hw * c
            base_z = float(self.floor_height(px, py).min())
        base = np.array([b.x_m, b.y_m, base_z])
        # (outer corner, column direction, row direction, column length, row length, outward normal)
        geoms = [(base - hl * ex + hw * ey + h * ez, ex, -ey, b.length_m, b.width_m, ez)]
        for n, half_n, half_r in ((ex, hl, hw), (ey, hw, hl), (-ex, hl, hw), (-ey, hw, hl)):
            right = np.cross(-n, ez)
            geoms.append((base + half_n * n - half_r * right + h * ez, right, -ez, 2 * half_r, h, n))
        faces = []
        for f, (corner, e_col, e_row, len_col, len_row, normal) in enumerate(geoms):
            w_px = max(4, round(len_col / FACE_RESOLUTION_M))
            h_px = max(4, round(len_row / FACE_RESOLUTION_M))
            if b.flat_gray_dn is not None:
                tex = np.full((h_px, w_px), int(b.flat_gray_dn), dtype=np.uint8)
            else:
                tex = self._face_texture(_rng(self.seed, 0xFACE, index, f), h_px, w_px)
            faces.append(
                PlanarTexture(
                    levels=build_pyramid(tex),
                    tex_to_world=plane_tex_to_world(corner, e_col, e_row, len_col / w_px, len_row / h_px),
                    corners_world=np.array(
                        [corner, corner + len_col * e_col, corner + len_col * e_col + len_row * e_row,
                         corner + len_row * e_row]
                    ),
                    normal=normal.astype(float),
                )
            )
        return Box(spec=b, faces=tuple(faces), base_z_m=base_z)

    def _face_texture(self, rng: np.random.Generator, h_px: int, w_px: int) -> np.ndarray:
        """A box face: a tinted base with value noise and a few printed shapes (deterministic per face)."""
        base = float(rng.uniform(60, 200))
        face_seed = int(rng.integers(0, 2**31))
        noise = _value_noise(face_seed, (h_px, w_px), (0.0, 0.0), FACE_RESOLUTION_M, (0.01, 0.03, 0.08))
        img = np.clip(base + 30.0 * noise, 0, 255).astype(np.uint8)
        for _ in range(int(rng.integers(3, 8))):
            pw = int(rng.integers(max(4, w_px // 6), max(6, w_px // 2)))
            ph = int(rng.integers(max(4, h_px // 6), max(6, h_px // 2)))
            if pw >= w_px or ph >= h_px:
                continue
            x0 = int(rng.integers(0, w_px - pw))
            y0 = int(rng.integers(0, h_px - ph))
            img[y0 : y0 + ph, x0 : x0 + pw] = draw_poster(rng, ph, pw)
        return img

    def height_at(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """Height (m) of the top surface below each world point: the floor (:meth:`floor_height`, 0 on a flat
        floor), or the top of a box (its base plus its height) on a box."""
        x = np.asarray(x_m, dtype=float)
        y = np.asarray(y_m, dtype=float)
        height = np.zeros(np.broadcast(x, y).shape) if self.floor_is_flat else self.floor_height(x, y)
        for box in self.boxes:
            b = box.spec
            c, s = math.cos(b.yaw_rad), math.sin(b.yaw_rad)
            dx, dy = x - b.x_m, y - b.y_m
            inside = (np.abs(c * dx + s * dy) <= 0.5 * b.length_m) & (np.abs(-s * dx + c * dy) <= 0.5 * b.width_m)
            height = np.where(inside, np.maximum(height, box.base_z_m + b.height_m), height)
        return height

    # ------------------------------------------------------------------ target
    def target_pose_at(self, t_s: float) -> tuple[float, float, float]:
        """Target pose ``(x_m, y_m, yaw_rad)`` at time ``t_s``: piecewise-linear in the path, held outside."""
        if self.spec.target is None:
            raise ValueError("this world has no target")
        path = np.asarray(self.spec.target.path, dtype=float).reshape(-1, 4)
        order = np.argsort(path[:, 0], kind="stable")
        path = path[order]
        return tuple(float(np.interp(t_s, path[:, 0], path[:, k])) for k in (1, 2, 3))  # type: ignore[return-value]

    def target_texture(self, t_s: float) -> PlanarTexture | None:
        """The target as a planar texture at time ``t_s`` (None without a target).

        Image columns run along the target's +x axis, rows along its -y axis (it reads correctly seen from
        above with x right and y up), centred on the target position, at height ``TARGET_Z_M``.
        """
        if self.spec.target is None or self.target_image is None:
            return None
        x, y, yaw = self.target_pose_at(t_s)
        sx, sy = self.spec.target.size_m
        c, s = math.cos(yaw), math.sin(yaw)
        ex, ey = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
        corner = np.array([x, y, TARGET_Z_M]) - 0.5 * sx * ex + 0.5 * sy * ey
        h_px, w_px = self.target_image.shape
        return PlanarTexture(
            levels=self.target_levels,
            tex_to_world=plane_tex_to_world(corner, ex, -ey, sx / w_px, sy / h_px),
            corners_world=np.array([corner, corner + sx * ex, corner + sx * ex - sy * ey, corner - sy * ey]),
            normal=np.array([0.0, 0.0, 1.0]),
        )

    def target_corners_world(self, t_s: float) -> np.ndarray:
        """(4, 3) world corners of the target image at ``t_s`` (top-left, top-right, bottom-right, bottom-left)."""
        tex = self.target_texture(t_s)
        if tex is None:
            raise ValueError("this world has no target")
        return tex.corners_world.copy()
