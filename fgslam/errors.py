"""Typed errors. Every error a user can cause by bad input derives from :class:`FgslamError`.

The CLI turns any ``FgslamError`` into one line on stderr and exit code 1, never a traceback.
"""

from __future__ import annotations

from pathlib import Path


class FgslamError(Exception):
    """Base class of every error caused by bad input, configuration or environment."""


class LogFormatError(FgslamError):
    """A log folder or one of its files is missing or malformed.

    ``path`` names the file, ``line`` the 1-based line number when the problem is in a row.
    """

    def __init__(self, path: str | Path, message: str, line: int | None = None) -> None:
        self.path = Path(path)
        self.line = line
        self.reason = message
        where = f"{self.path}:{line}" if line is not None else f"{self.path}"
        super().__init__(f"{where}: {message}")


class ConfigError(FgslamError):
    """A configuration file or value is invalid; the message names the bad key."""


class TrajectoryError(FgslamError):
    """A trajectory file (TUM/KITTI/...) is missing or malformed."""

    def __init__(self, path: str | Path, message: str, line: int | None = None) -> None:
        self.path = Path(path)
        self.line = line
        where = f"{self.path}:{line}" if line is not None else f"{self.path}"
        super().__init__(f"{where}: {message}")


class ScenarioError(FgslamError):
    """An unknown scenario name or an invalid scenario/trajectory request."""
