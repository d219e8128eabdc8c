"""CLI commands of the replay part (registered by fgslam.cli)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add this part's commands to the fgslam app."""
