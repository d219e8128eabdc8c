"""What a fusion method returns (the ``replay`` registry's record, shared by every method's module)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from fgslam.types import Trajectory


@dataclass
class MethodOutput:
    """What a method returns: its trajectory (``T_world_body``) and its own figures for ``metrics.json``."""

    trajectory: Trajectory
    stats: dict[str, Any] = field(default_factory=dict)
    # more trajectories written beside trajectory.tum as <name>.tum (e.g. keyframes) and scored under <name>
    extra: dict[str, Trajectory] = field(default_factory=dict)
    # the optimized map (fgslam.io.mapformat.MapData), written to RUN/map/ when present
    map_data: Any = None
