"""Camera renderer for the simulated :class:`~fgslam.sim.world.World`: exact perspective, fast, gray 8-bit.

Every surface of the world is planar (floor, target, box faces), so the image of each is a homography of its
texture: ``H = K' [R | t] A`` with ``[R | t]`` the world->camera transform, ``A`` the surface's texture->world
mapping (see ``world.py``) and ``K'`` the intrinsics of the ideal pinhole canvas. Surfaces are drawn with
``cv2.warpPerspective`` from the pyramid level that matches their ground sampling distance, in painter's
order: floor (rays that do not hit the floor, i.e. above the horizon, show ``background_dn``; the floor is
split into tiles when the needed pyramid level varies across the image), target, then boxes far-to-near,
each face back-face culled, clipped to the near plane (Sutherland-Hodgman), warped only inside its bounding
ROI and composited through its polygon mask.

A floor that is not the plane z = 0 (``WorldSpec.floor`` ``ramp``, ``steps`` or ``uneven``: a height field
``h(x, y)`` with the texture projected vertically onto it) is drawn per pixel instead: the ray of each canvas
pixel is written ``p(z) = c + (z - c_z) g`` (``g`` = ray direction / its z component) and its hit height found
by the fixed-point iteration ``z <- h(p_xy(z))`` (it contracts by ``|grad h| |g_xy|``, < 0.3 for the bottom
camera over these floors), first on every ``HEIGHT_FIELD_COARSE``-th pixel, whose result, resized, starts the
full-resolution iteration (at most ``HEIGHT_FIELD_FP_ITERS`` steps, until no pixel moves more than
``HEIGHT_FIELD_TOL_M`` = 0.1 mm, or at most 5 % do); the pixels still moving (rays that hit a step's riser,
where no terrace height is a fixed point, or grazing rays) are bisected on ``[min h, max h]``
(``HEIGHT_FIELD_BISECT_ITERS`` halvings, ~0.01 mm). The texture is
then read at the hit ``(x, y)`` with ``cv2.remap`` from the pyramid level chosen per tile as on a flat floor
(the homography Jacobian of the plane at the tile centre's hit height). Risers show the texture of their top
edge stretched down them; rays that point up, or a camera below the floor, see ``background_dn``. Flat floors
(``flat``, ``checkerboard``) keep the homography path.

With lens distortion the ideal pinhole image is rendered on a canvas large enough to cover the distorted
field of view and then remapped (maps precomputed once with ``cv2.undistortPoints``, iterated to
convergence). Photometry follows: vignetting, rolling-shutter flicker bands, exposure gain, auto-exposure
steps, Gaussian noise, clipping to uint8.

Effects that break the estimator's sharp, global-shutter, constant-exposure camera model (all off by default;
with them off :meth:`Renderer.render_frame` is exactly :meth:`Renderer.render` at the stamp):

* **motion blur** (``exposure_ms``): the frame integrates the scene over ``[t - exposure/2, t + exposure/2]``
  around its stamp ``t`` (the stamp is mid-exposure): the mean of sub-frames rendered at the true poses of
  equally spaced times in that interval, one sub-frame per pixel of image motion over the exposure (estimated
  from a 3 x 3 grid of floor points), at most :data:`MAX_BLUR_SUBFRAMES`; noise and photometry are applied once.
* **rolling shutter** (``rolling_shutter_ms``): row ``r`` of ``H`` is read at ``t + r * rolling_shutter / H``
  (the stamp is the first row's, as for the flicker bands, which then use this row time instead of
  ``row_readout_s``); rows are rendered in bands, each at the pose of its middle row's time, one band per pixel
  of image motion over the readout, at most :data:`MAX_SHUTTER_BANDS`. With blur too, each sub-frame is a rolling
  shutter image, and the sub-frames are cut so that bands x sub-frames <= :data:`MAX_RENDERS_PER_FRAME`.
* **auto-exposure** (``auto_exposure``): a gain that steps by +-``auto_exposure_step``/2 to +-``auto_exposure_step``
  at seeded random times (one per ``auto_exposure_interval_s`` slot, uniform in it) and decays back exponentially
  in 0.5-1.5 x ``auto_exposure_settle_s`` (to 5 %), like a camera's auto-exposure converging after a scene change.
  It is a function of ``(seed, t)`` only, so frames can be rendered in any order.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from fgslam.geometry import inv_T
from fgslam.sim.world import FLOOR_BORDER_DN, PlanarTexture, World
from fgslam.types import CameraIntrinsics, s_to_ns

NEAR_PLANE_M = 0.01
FLOOR_TILES = (4, 4)
MAX_CANVAS_SCALE = 2.0
NOISE_BANK_FRAMES = 3
HEIGHT_FIELD_FP_ITERS = 8
HEIGHT_FIELD_TOL_M = 1e-4
HEIGHT_FIELD_BISECT_ITERS = 14
HEIGHT_FIELD_COARSE = 4

# motion blur: at most this many sub-frames per frame (one per pixel of motion below it)
MAX_BLUR_SUBFRAMES = 16
# rolling shutter: at most this many row bands per frame (one per pixel of motion below it)
MAX_SHUTTER_BANDS = 16
# blur with rolling shutter: at most this many renders per frame (fewer sub-frames)
MAX_RENDERS_PER_FRAME = 64
# depth of the motion-estimate points whose rays miss the floor (m)
MOTION_FAR_DEPTH_M = 5.0

PoseFn = Callable[[float], np.ndarray]
"""``pose_at(t_s) -> T_world_body`` (4 x 4): the true body pose at any time of the frame's exposure."""


@dataclass(frozen=True)
class RenderConfig:
    """Sensor/photometric settings of the renderer.

    ``noise_sigma_dn``: Gaussian sensor noise (8-bit levels); ``flicker``: 100 Hz neon flicker seen through a
    rolling shutter (per-row gain ``1 - depth (1 + cos(2 pi f (t + row * row_readout_s))) / 2``);
    ``exposure_gain``: global gain; ``vignetting``: relative darkening at the image corners (quadratic in
    radius); ``background_dn``: what rays that miss the floor see (walls, sky). With ``rolling_shutter_ms`` set,
    the flicker's row time is ``rolling_shutter_ms / H`` instead of ``row_readout_s`` (one readout for both).
    ``exposure_ms``, ``rolling_shutter_ms`` and ``auto_exposure*``: the effects of the module docstring.
    """

    # Gaussian sensor noise std (8-bit grey levels; initial value)
    noise_sigma_dn: float = 2.0
    # neon flicker through the rolling shutter: off by default (the thesis tested neon light on tracking, 5.4)
    flicker: bool = False
    # flicker depth: the gain dips to 1 - depth (initial value)
    flicker_depth: float = 0.35
    # flicker frequency: twice the 50 Hz mains
    flicker_hz: float = 100.0
    # rolling-shutter readout time of one row: 360 rows in 11 ms (initial value)
    row_readout_s: float = 30e-6
    # global image gain: 1, no change
    exposure_gain: float = 1.0
    # relative darkening at the image corners, quadratic in radius (initial value)
    vignetting: float = 0.15
    # grey level of rays that miss the floor (walls, sky; initial value)
    background_dn: int = 90
    # motion blur: exposure time (ms), centred on the frame stamp; 0 = a sharp instantaneous frame
    exposure_ms: float = 0.0
    # rolling shutter: readout time of all rows (ms), the stamp being the first row's; 0 = global shutter
    rolling_shutter_ms: float = 0.0
    # auto-exposure steps in the image gain: off by default, the estimator assumes constant exposure
    auto_exposure: bool = False
    # mean time between auto-exposure steps (one per slot of this length, at a random time in it; initial value)
    auto_exposure_interval_s: float = 3.0
    # largest auto-exposure gain step (fraction); each is +- uniform in [step / 2, step] (initial value)
    auto_exposure_step: float = 0.4
    # typical time for a step to settle back to 5 %: each step's is 0.5-1.5 x this (initial value)
    auto_exposure_settle_s: float = 0.6

    def __post_init__(self) -> None:
        for name in ("exposure_ms", "rolling_shutter_ms", "auto_exposure_step"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a non-negative number, got {value!r}")
        for name in ("auto_exposure_interval_s", "auto_exposure_settle_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive, got {value!r}")
        if self.auto_exposure_step >= 1.0:
            raise ValueError(f"auto_exposure_step must be below 1 (a fraction of the gain), got "
                             f"{self.auto_exposure_step!r}")


def clip_polygon(poly: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon ``(N, D)`` to the half-space ``normal . p + offset >= 0``."""
    if len(poly) == 0:
        return poly
    d = poly @ normal + offset
    out: list[np.ndarray] = []
    n = len(poly)
    for k in range(n):
        p, q = poly[k], poly[(k + 1) % n]
        dp, dq = d[k], d[(k + 1) % n]
        if dp >= 0:
            out.append(p)
        if (dp >= 0) != (dq >= 0):
            out.append(p + (q - p) * (dp / (dp - dq)))
    return np.array(out).reshape(-1, poly.shape[1])


def _homography_jacobian_max_sv(H_src_from_img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Largest singular value of d(src)/d(img) of a homography at image points (src pixels per image pixel)."""
    w = H_src_from_img @ np.stack([u, v, np.ones_like(u)])
    w2 = w[2]
    J = np.empty((len(u), 2, 2))
    for r in range(2):
        for c in range(2):
            J[:, r, c] = (H_src_from_img[r, c] * w2 - w[r] * H_src_from_img[2, c]) / (w2 * w2)
    return np.linalg.svd(J, compute_uv=False)[:, 0]


def _level_scale(level: int) -> np.ndarray:
    s = float(2**level)
    return np.diag([s, s, 1.0])


class Renderer:
    """Renders gray images of a :class:`World` seen by a camera mounted on the body at ``T_body_cam``.

    ``render(T_world_body, t_s)`` returns a uint8 (H, W) image; the same ``(seed, t_s)`` and pose give the
    same image. Noise is taken from a bank of Gaussian samples drawn once from ``seed``, at an offset drawn
    from a Generator seeded by ``(seed, t_ns)`` (cheap, deterministic, white in space).
    """

    def __init__(
        self,
        world: World,
        camera: CameraIntrinsics,
        T_body_cam: np.ndarray,
        config: RenderConfig = RenderConfig(),  # noqa: B008 - frozen dataclass, immutable default
        seed: int = 0,
    ) -> None:
        self.world = world
        self.camera = camera
        self.T_body_cam = np.asarray(T_body_cam, dtype=float).copy()
        self.config = config
        self.seed = int(seed)
        W, H = camera.width, camera.height
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        self._rays_cam: tuple[np.ndarray, np.ndarray] | None = None  # canvas rays of a non-flat floor
        canvas_K = camera.K
        canvas_size = (W, H)
        if camera.has_distortion:
            canvas_K, canvas_size, self._maps = self._distortion_maps(camera)
        self.canvas_K = canvas_K
        self.canvas_size = canvas_size
        cw, ch = canvas_size
        self._canvas_u = np.arange(cw, dtype=np.float32)[None, :]
        self._canvas_v = np.arange(ch, dtype=np.float32)[:, None]
        uu, vv = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
        r2 = (uu - camera.cx) ** 2 + (vv - camera.cy) ** 2
        r2_corner = max((x - camera.cx) ** 2 + (y - camera.cy) ** 2 for x in (0, W - 1) for y in (0, H - 1))
        self._gain = (config.exposure_gain * (1.0 - config.vignetting * r2 / r2_corner)).astype(np.float32)
        self._rows = np.arange(H, dtype=np.float64)
        # time between the readout of two rows: the rolling shutter's when it is on, else the flicker's own
        self.row_time_s = config.rolling_shutter_ms * 1e-3 / H if config.rolling_shutter_ms > 0 else \
            config.row_readout_s
        self._noise_bank = np.empty(0, dtype=np.float32)
        if config.noise_sigma_dn > 0:
            bank_rng = np.random.default_rng([self.seed & 0xFFFFFFFF, 0x4015E])
            self._noise_bank = config.noise_sigma_dn * bank_rng.standard_normal(
                NOISE_BANK_FRAMES * W * H, dtype=np.float32
            )

    # ------------------------------------------------------------------ setup
    @staticmethod
    def _distortion_maps(
        camera: CameraIntrinsics,
    ) -> tuple[np.ndarray, tuple[int, int], tuple[np.ndarray, np.ndarray]]:
        """Ideal canvas intrinsics/size covering the distorted view, and the remap maps (fixed point)."""
        W, H = camera.width, camera.height
        uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-6)
        K = camera.K
        ideal = cv2.undistortPoints(pts, K, camera.dist, R=None, P=K, criteria=criteria).reshape(H, W, 2)
        umin = max(float(ideal[..., 0].min()), -0.5 * (MAX_CANVAS_SCALE - 1.0) * W) - 2.0
        vmin = max(float(ideal[..., 1].min()), -0.5 * (MAX_CANVAS_SCALE - 1.0) * H) - 2.0
        umax = min(float(ideal[..., 0].max()), W + 0.5 * (MAX_CANVAS_SCALE - 1.0) * W) + 2.0
        vmax = min(float(ideal[..., 1].max()), H + 0.5 * (MAX_CANVAS_SCALE - 1.0) * H) + 2.0
        ox, oy = math.floor(umin), math.floor(vmin)
        size = (math.ceil(umax) - ox + 1, math.ceil(vmax) - oy + 1)
        canvas_K = K.copy()
        canvas_K[0, 2] -= ox
        canvas_K[1, 2] -= oy
        mx = (ideal[..., 0] - ox).astype(np.float32)
        my = (ideal[..., 1] - oy).astype(np.float32)
        maps = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        return canvas_K, size, maps

    # ------------------------------------------------------------------ public
    def camera_pose(self, T_world_body: np.ndarray) -> np.ndarray:
        """``T_world_cam`` for a body pose."""
        return np.asarray(T_world_body, dtype=float) @ self.T_body_cam

    def render(self, T_world_body: np.ndarray, t_s: float) -> np.ndarray:
        """The camera image (uint8, H x W gray) at body pose ``T_world_body`` and time ``t_s`` (instantaneous,
        global shutter: ``exposure_ms`` and ``rolling_shutter_ms`` need the motion, see :meth:`render_frame`)."""
        return self._photometry(self._render_geometry(T_world_body, t_s), t_s)

    @property
    def has_motion_effects(self) -> bool:
        """Whether frames need the motion around their stamp (motion blur or rolling shutter)."""
        return self.config.exposure_ms > 0.0 or self.config.rolling_shutter_ms > 0.0

    def render_frame(self, pose_at: PoseFn, t_s: float) -> np.ndarray:
        """The frame stamped ``t_s`` of a camera on a body moving as ``pose_at``, with motion blur and rolling
        shutter (see the module docstring); without them exactly ``render(pose_at(t_s), t_s)``."""
        if not self.has_motion_effects:
            return self.render(pose_at(t_s), t_s)
        n_sub, n_bands = self.frame_renders(pose_at, t_s)
        exposure_s = self.config.exposure_ms * 1e-3
        offsets = exposure_s * ((np.arange(n_sub) + 0.5) / n_sub - 0.5)
        H = self.camera.height
        edges = np.linspace(0, H, n_bands + 1).round().astype(int)
        acc: np.ndarray | None = None
        img: np.ndarray | None = None
        for off in offsets.tolist():
            if self.config.rolling_shutter_ms > 0.0:
                img = np.empty((H, self.camera.width), dtype=np.uint8)
                for r0, r1 in zip(edges[:-1].tolist(), edges[1:].tolist(), strict=True):
                    tb = t_s + 0.5 * (r0 + r1 - 1) * self.row_time_s + off
                    img[r0:r1] = self._render_geometry(pose_at(tb), tb)[r0:r1]
            else:
                img = self._render_geometry(pose_at(t_s + off), t_s + off)
            if n_sub > 1:
                acc = img.astype(np.float32) if acc is None else acc + img
        assert img is not None
        return self._photometry(img if acc is None else acc / np.float32(n_sub), t_s)

    def frame_renders(self, pose_at: PoseFn, t_s: float) -> tuple[int, int]:
        """``(sub-frames, row bands)`` that :meth:`render_frame` uses for the frame stamped ``t_s``."""
        cfg = self.config
        n_sub = n_bands = 1
        if cfg.exposure_ms > 0.0:
            half = 0.5e-3 * cfg.exposure_ms
            px = self.motion_px(pose_at(t_s - half), pose_at(t_s + half))
            n_sub = int(np.clip(math.ceil(px), 1, MAX_BLUR_SUBFRAMES))
        if cfg.rolling_shutter_ms > 0.0:
            px = self.motion_px(pose_at(t_s), pose_at(t_s + (self.camera.height - 1) * self.row_time_s))
            n_bands = int(np.clip(math.ceil(px), 1, MAX_SHUTTER_BANDS))
            n_sub = max(1, min(n_sub, MAX_RENDERS_PER_FRAME // n_bands))
        return n_sub, n_bands

    def motion_px(self, T_world_body_a: np.ndarray, T_world_body_b: np.ndarray) -> float:
        """Largest image motion (pinhole pixels) of a 3 x 3 grid of scene points seen from body pose a to b.

        The points are where the grid pixels' rays from a meet the floor plane z = 0 (at
        :data:`MOTION_FAR_DEPTH_M` when they miss it); a point behind camera b counts as infinite motion.
        """
        cam = self.camera
        Ta, Tb = self.camera_pose(T_world_body_a), self.camera_pose(T_world_body_b)
        u, v = np.meshgrid(np.linspace(0.0, cam.width - 1.0, 3), np.linspace(0.0, cam.height - 1.0, 3))
        uv1 = np.stack([u.ravel(), v.ravel(), np.ones(9)])
        d = Ta[:3, :3] @ (np.linalg.inv(cam.K) @ uv1)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where(d[2] < -1e-9, -Ta[2, 3] / d[2], MOTION_FAR_DEPTH_M)
        depth = np.clip(np.nan_to_num(depth, nan=MOTION_FAR_DEPTH_M), 0.05, 50.0 * MOTION_FAR_DEPTH_M)
        X = Ta[:3, 3:4] + depth * d
        Xb = Tb[:3, :3].T @ (X - Tb[:3, 3:4])
        if float(Xb[2].min()) <= 1e-3:
            return math.inf
        uvb = (cam.K @ Xb)[:2] / Xb[2]
        return float(np.max(np.hypot(*(uvb - uv1[:2]))))

    def _render_geometry(self, T_world_body: np.ndarray, t_s: float) -> np.ndarray:
        """The noise-free image (uint8, H x W) before photometry: the ideal canvas, remapped when distorted."""
        T_world_cam = self.camera_pose(T_world_body)
        canvas = self.render_ideal(T_world_cam, t_s)
        if self._maps is not None:
            return cv2.remap(canvas, self._maps[0], self._maps[1], cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=self.config.background_dn)
        return canvas

    def render_ideal(self, T_world_cam: np.ndarray, t_s: float) -> np.ndarray:
        """Noise-free pinhole image on the ideal canvas (``canvas_K``, ``canvas_size``) without photometry."""
        T_cam_world = inv_T(np.asarray(T_world_cam, dtype=float))
        P = self.canvas_K @ T_cam_world[:3, :]
        centre = np.asarray(T_world_cam, dtype=float)[:3, 3]
        cw, ch = self.canvas_size
        canvas = np.full((ch, cw), self.config.background_dn, dtype=np.uint8)
        self._draw_floor(canvas, P, T_world_cam)
        target = self.world.target_texture(t_s)
        if target is not None:
            self._draw_planar(canvas, P, T_cam_world, centre, target)
        boxes = sorted(self.world.boxes, key=lambda b: -float(np.linalg.norm(b.centre_world - centre)))
        for box in boxes:
            for face in box.faces:
                self._draw_planar(canvas, P, T_cam_world, centre, face)
        return canvas

    # ------------------------------------------------------------------ drawing
    def _draw_floor(self, canvas: np.ndarray, P: np.ndarray, T_world_cam: np.ndarray) -> None:
        """Warp the floor texture; mask out rays that do not reach the floor (horizon)."""
        if not self.world.floor_is_flat:
            self._draw_height_field(canvas, P, T_world_cam)
            return
        floor = self.world.floor
        cz = float(T_world_cam[2, 3])
        if cz <= 0.0:
            return
        ch, cw = canvas.shape
        # World z of the ray through pixel (u, v): a u + b v + c; the ray hits the floor where it is < 0.
        a, b, c = T_world_cam[2, :3] @ np.linalg.inv(self.canvas_K)
        corners_dz = [a * u + b * v + c for u in (0, cw - 1) for v in (0, ch - 1)]
        if max(corners_dz) >= 0.0 and min(corners_dz) >= 0.0:
            return
        H0 = P @ floor.tex_to_world
        H0_inv = np.linalg.inv(H0)
        n_levels = len(floor.levels)
        ty, tx = FLOOR_TILES
        xs = np.linspace(0, cw, tx + 1).round().astype(int)
        ys = np.linspace(0, ch, ty + 1).round().astype(int)
        uc, vc = np.meshgrid(0.5 * (xs[:-1] + xs[1:]) - 0.5, 0.5 * (ys[:-1] + ys[1:]) - 0.5)
        uc, vc = uc.ravel(), vc.ravel()
        hits = a * uc + b * vc + c < 0.0
        levels = np.full(len(uc), n_levels - 1)
        if hits.any():
            sv = _homography_jacobian_max_sv(H0_inv, uc[hits], vc[hits])
            levels[hits] = np.clip(np.round(np.log2(np.maximum(sv, 1e-12))), 0, n_levels - 1)
        if levels.min() == levels.max():
            lvl = int(levels[0])
            Hl = H0 @ _level_scale(lvl)
            canvas[:] = cv2.warpPerspective(floor.levels[lvl], Hl, (cw, ch), flags=cv2.INTER_LINEAR,
                                            borderMode=cv2.BORDER_CONSTANT, borderValue=FLOOR_BORDER_DN)
        else:
            for k, lvl in enumerate(levels.reshape(ty, tx).ravel()):
                i, j = divmod(k, tx)
                x0, x1, y0, y1 = xs[j], xs[j + 1], ys[i], ys[i + 1]
                shift = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]])
                Hl = shift @ H0 @ _level_scale(int(lvl))
                canvas[y0:y1, x0:x1] = cv2.warpPerspective(
                    floor.levels[int(lvl)], Hl, (int(x1 - x0), int(y1 - y0)), flags=cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=FLOOR_BORDER_DN)
        if max(corners_dz) >= 0.0:
            sky = (a * self._canvas_u + (b * self._canvas_v + c)) >= 0.0
            canvas[sky] = self.config.background_dn

    def _floor_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame rays ``K'^-1 (u, v, 1) = (ru[u], rv[v], 1)`` of the canvas: ``ru`` (1, W), ``rv`` (H, 1)."""
        rays = self._rays_cam
        if rays is None:
            cw, ch = self.canvas_size
            K = self.canvas_K
            rv = (np.arange(ch, dtype=np.float64) - K[1, 2]) / K[1, 1]
            ru = (np.arange(cw, dtype=np.float64) - K[0, 2] - K[0, 1] * rv[:, None]) / K[0, 0]
            if not np.allclose(ru, ru[:1]):
                raise ValueError("the height-field renderer needs a canvas without skew")
            rays = (ru[:1].astype(np.float32), rv[:, None].astype(np.float32))
            self._rays_cam = rays
        return rays

    def floor_hits(self, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Where each canvas pixel's ray meets the floor height field: ``(x, y, z, hit)`` (H, W) float32 arrays and
        the bool mask of pixels whose ray reaches the floor (elsewhere x, y, z are meaningless)."""
        world = self.world
        T = np.asarray(T_world_cam, dtype=float)
        cx, cy, cz = (float(v) for v in T[:3, 3])
        hmin, hmax = world.floor_height_range_m
        ru, rv = self._floor_rays()
        ch, cw = rv.shape[0], ru.shape[1]
        R = T[:3, :3].astype(np.float32)
        d = [R[i, 0] * ru + (R[i, 1] * rv + R[i, 2]) for i in range(3)]  # world ray directions, (H, W) each
        h_below = float(world.floor_height(np.array([cx]), np.array([cy]))[0])
        hit = d[2] < np.float32(-1e-6)
        if cz <= h_below:
            hit[:] = False
        # metres of x / y per metre of z along each ray (0 where the ray misses: such pixels converge at once)
        if hit.all():
            inv_dz = np.float32(1.0) / d[2]
            gx, gy = d[0] * inv_dz, d[1] * inv_dz
        else:
            inv_dz = np.float32(1.0) / np.where(hit, d[2], np.float32(-1.0))
            gx, gy = d[0] * inv_dz, d[1] * inv_dz
            gx[~hit] = 0.0
            gy[~hit] = 0.0
        x0, y0 = np.float32(cx), np.float32(cy)
        zc = np.float32(cz)
        lo_z, hi_z = np.float32(hmin), np.float32(min(hmax, cz))
        tol = np.float32(HEIGHT_FIELD_TOL_M)

        def height(z: np.ndarray, ax: np.ndarray, ay: np.ndarray) -> np.ndarray:
            s = z - zc
            return np.clip(world.floor_height_f32(x0 + s * ax, y0 + s * ay), lo_z, hi_z)

        def fixed_point(z: np.ndarray, ax: np.ndarray, ay: np.ndarray, give_up: float) -> tuple[np.ndarray, np.ndarray]:
            """Iterate z <- h(p_xy(z)); stop when all moved less than tol or at most ``give_up`` of them still move."""
            step = np.zeros_like(z)
            for k in range(HEIGHT_FIELD_FP_ITERS):
                zn = height(z, ax, ay)
                step = np.abs(zn - z)
                z = zn
                n_moving = int(np.count_nonzero(step > tol))
                if n_moving == 0 or (k >= 1 and n_moving <= give_up * z.size):
                    break
            return z, step > tol

        # a solve on every HEIGHT_FIELD_COARSE-th pixel gives each pixel a start within ~1 mm of its hit
        z_start = np.full((ch, cw), np.float32(np.clip(h_below, hmin, min(hmax, cz))), dtype=np.float32)
        k = HEIGHT_FIELD_COARSE
        if min(ch, cw) >= 8 * k:
            gxc, gyc = np.ascontiguousarray(gx[::k, ::k]), np.ascontiguousarray(gy[::k, ::k])
            zc_coarse, _ = fixed_point(z_start[::k, ::k].copy(), gxc, gyc, 0.0)
            z_start = cv2.resize(zc_coarse, (cw, ch), interpolation=cv2.INTER_LINEAR)
        z, moving = fixed_point(z_start, gx, gy, 0.05)
        if moving.any():
            bad = np.nonzero(moving)
            # rays with no fixed point (a riser) or a slow one: bisection of h(p_xy(z)) - z on [min h, max h]
            bx, by = gx[bad], gy[bad]
            lo = np.full(len(bad[0]), lo_z)
            hi = np.full(len(bad[0]), hi_z)
            for _ in range(HEIGHT_FIELD_BISECT_ITERS):
                mid = np.float32(0.5) * (lo + hi)
                below = height(mid, bx, by) > mid  # the ray at mid is under the floor: the hit is higher
                lo = np.where(below, mid, lo)
                hi = np.where(below, hi, mid)
            z[bad] = np.float32(0.5) * (lo + hi)
        x = x0 + (z - zc) * gx
        y = y0 + (z - zc) * gy
        return x, y, z, hit

    def _draw_height_field(self, canvas: np.ndarray, P: np.ndarray, T_world_cam: np.ndarray) -> None:
        """Draw a non-planar floor: per-pixel ray / height-field hits, then ``cv2.remap`` of the texture."""
        floor = self.world.floor
        ch, cw = canvas.shape
        x, y, z, hit = self.floor_hits(T_world_cam)
        if not hit.any():
            return
        A = floor.tex_to_world
        M_inv = np.linalg.inv(A[:2, :2])
        ox, oy = A[0, 2], A[1, 2]
        dx, dy = x - np.float32(ox), y - np.float32(oy)
        mx = np.float32(M_inv[0, 0]) * dx + np.float32(M_inv[0, 1]) * dy
        my = np.float32(M_inv[1, 0]) * dx + np.float32(M_inv[1, 1]) * dy
        n_levels = len(floor.levels)
        ty, tx = FLOOR_TILES
        xs = np.linspace(0, cw, tx + 1).round().astype(int)
        ys = np.linspace(0, ch, ty + 1).round().astype(int)
        levels = np.full(ty * tx, n_levels - 1)
        for k in range(ty * tx):
            i, j = divmod(k, tx)
            u, v = (xs[j] + xs[j + 1]) // 2, (ys[i] + ys[i + 1]) // 2
            if hit[v, u]:
                Az = A.copy()
                Az[2, 2] += float(z[v, u])
                sv = _homography_jacobian_max_sv(np.linalg.inv(P @ Az), np.array([float(u)]), np.array([float(v)]))
                levels[k] = int(np.clip(np.round(np.log2(max(float(sv[0]), 1e-12))), 0, n_levels - 1))

        def remap(lvl: int, sl: tuple[slice, slice]) -> np.ndarray:
            s = np.float32(1.0 / 2**lvl)
            return cv2.remap(floor.levels[lvl], mx[sl] * s, my[sl] * s, cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=FLOOR_BORDER_DN)

        if levels.min() == levels.max():
            canvas[:] = remap(int(levels[0]), (slice(None), slice(None)))
        else:
            for k, lvl in enumerate(levels):
                i, j = divmod(k, tx)
                sl = (slice(ys[i], ys[i + 1]), slice(xs[j], xs[j + 1]))
                canvas[sl] = remap(int(lvl), sl)
        if not hit.all():
            canvas[~hit] = self.config.background_dn

    def _draw_planar(
        self, canvas: np.ndarray, P: np.ndarray, T_cam_world: np.ndarray, centre: np.ndarray, tex: PlanarTexture
    ) -> None:
        """Draw one textured planar rectangle (back-face culled, near-clipped, ROI-warped, polygon-masked)."""
        if float(tex.normal @ (centre - tex.corners_world[0])) <= 0.0:
            return
        pc = tex.corners_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        poly = clip_polygon(pc, np.array([0.0, 0.0, 1.0]), -NEAR_PLANE_M)
        if len(poly) < 3:
            return
        uvw = poly @ self.canvas_K.T
        pts = uvw[:, :2] / uvw[:, 2:3]
        ch, cw = canvas.shape
        for normal, offset in (((1.0, 0.0), 1.0), ((-1.0, 0.0), cw), ((0.0, 1.0), 1.0), ((0.0, -1.0), ch)):
            pts = clip_polygon(pts, np.array(normal), float(offset))
            if len(pts) < 3:
                return
        x0 = max(0, math.floor(pts[:, 0].min()))
        y0 = max(0, math.floor(pts[:, 1].min()))
        x1 = min(cw, math.ceil(pts[:, 0].max()) + 1)
        y1 = min(ch, math.ceil(pts[:, 1].max()) + 1)
        if x1 <= x0 or y1 <= y0:
            return
        H0 = P @ tex.tex_to_world
        centroid = pts.mean(axis=0)
        sv = _homography_jacobian_max_sv(np.linalg.inv(H0), centroid[:1], centroid[1:])
        lvl = int(np.clip(np.round(np.log2(max(float(sv[0]), 1e-12))), 0, len(tex.levels) - 1))
        shift = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]])
        Hl = shift @ H0 @ _level_scale(lvl)
        size = (x1 - x0, y1 - y0)
        warped = cv2.warpPerspective(tex.levels[lvl], Hl, size, flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE)
        mask = np.zeros((size[1], size[0]), dtype=np.uint8)
        local = np.round((pts - [x0, y0]) * 16.0).astype(np.int32)
        cv2.fillPoly(mask, [local], 255, cv2.LINE_8, shift=4)
        np.copyto(canvas[y0:y1, x0:x1], warped, where=mask.view(bool))

    # ------------------------------------------------------------------ photometry
    def flicker_gain(self, t_s: float) -> np.ndarray:
        """Per-row flicker gain (H,) at frame time ``t_s`` (ones when flicker is off)."""
        cfg = self.config
        if not cfg.flicker:
            return np.ones(self.camera.height)
        phase = 2.0 * math.pi * cfg.flicker_hz * (t_s + self._rows * self.row_time_s)
        return 1.0 - cfg.flicker_depth * 0.5 * (1.0 + np.cos(phase))

    def auto_exposure_gain(self, t_s: float) -> float:
        """The auto-exposure gain factor at ``t_s`` (1 when auto-exposure is off; see the module docstring)."""
        cfg = self.config
        if not cfg.auto_exposure:
            return 1.0
        period = cfg.auto_exposure_interval_s
        k_last = math.floor(t_s / period)
        k_first = math.floor((t_s - 5.0 * cfg.auto_exposure_settle_s) / period)  # 10 time constants back at most
        gain = 1.0
        for k in range(k_first, k_last + 1):
            rng = np.random.default_rng([self.seed & 0xFFFFFFFF, 0xAE, k % (1 << 63)])
            t_k = (k + rng.random()) * period
            size = cfg.auto_exposure_step * (0.5 + 0.5 * rng.random()) * (1.0 if rng.random() < 0.5 else -1.0)
            tau = cfg.auto_exposure_settle_s * (0.5 + rng.random()) / 3.0  # settles to 5 % in 3 tau
            if t_s >= t_k:
                gain += size * math.exp(-(t_s - t_k) / tau)
        return max(gain, 0.05)

    def _photometry(self, img: np.ndarray, t_s: float) -> np.ndarray:
        cfg = self.config
        plain = cfg.vignetting == 0.0 and cfg.exposure_gain == 1.0 and not cfg.flicker and not cfg.auto_exposure
        if plain and cfg.noise_sigma_dn <= 0 and img.dtype == np.uint8:
            return np.ascontiguousarray(img)
        out = img.astype(np.float32)
        if not plain:
            gain = self._gain
            if cfg.flicker:
                gain = gain * self.flicker_gain(t_s).astype(np.float32)[:, None]
            if cfg.auto_exposure:
                gain = gain * np.float32(self.auto_exposure_gain(t_s))
            out *= gain
        if cfg.noise_sigma_dn > 0:
            n = out.size
            rng = np.random.default_rng([self.seed & 0xFFFFFFFF, s_to_ns(t_s) & ((1 << 64) - 1)])
            offset = int(rng.integers(0, len(self._noise_bank) - n + 1))
            out += self._noise_bank[offset : offset + n].reshape(out.shape)
        out += 0.5
        np.clip(out, 0.0, 255.0, out=out)
        return out.astype(np.uint8)


def project_points(
    camera: CameraIntrinsics, T_world_cam: np.ndarray, points_world: Sequence[Sequence[float]] | np.ndarray
) -> np.ndarray:
    """Pixel positions (N, 2) of world points (with the camera's distortion), via cv2.projectPoints."""
    T_cam_world = inv_T(np.asarray(T_world_cam, dtype=float))
    rvec, _ = cv2.Rodrigues(T_cam_world[:3, :3])
    pts, _ = cv2.projectPoints(np.asarray(points_world, dtype=np.float64).reshape(-1, 1, 3), rvec,
                               T_cam_world[:3, 3], camera.K, camera.dist)
    return pts.reshape(-1, 2)
