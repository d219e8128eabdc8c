"""The simulated world: a textured floor with posters, optional boxes, untextured patches and a moving target.

(Interface fixed by the integrator; the implementation is filled in by the world/renderer work.)
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class BoxSpec:
    """A box standing on the floor: centre (x, y) in the world, size (length x, width y, height z), yaw."""

    x_m: float
    y_m: float
    length_m: float
    width_m: float
    height_m: float
    yaw_rad: float = 0.0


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
    untextured_patches: tuple[tuple[float, float, float, float], ...] = ()
    target: TargetSpec | None = None
    extra: dict[str, float] = field(default_factory=dict)
