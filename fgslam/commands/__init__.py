"""CLI command groups, one module per part; each module has ``register(app: typer.Typer) -> None``.

Modules must import only typer and the standard library at import time (heavy imports go inside commands),
so that ``fgslam --help`` stays fast. :data:`COMMAND_MODULES` lists them; ``fgslam.cli`` registers each.
"""

from __future__ import annotations

COMMAND_MODULES: tuple[str, ...] = (
    "fgslam.commands.frontend",
    "fgslam.commands.replay",
    "fgslam.commands.compare",
    "fgslam.commands.ardrone",
    "fgslam.commands.mavlink",
    "fgslam.commands.datasets",
    "fgslam.commands.export",
    "fgslam.commands.merge",
    "fgslam.commands.fleet",
    "fgslam.commands.run",
    "fgslam.commands.fly",
    "fgslam.commands.bench",
    "fgslam.commands.calibrate",
)
