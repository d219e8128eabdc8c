"""Visualisation: the rerun live and recorded view (:mod:`fgslam.viz.rerun_view`).

Nothing heavy is imported here (the CLI imports :class:`RerunMode` to declare ``--rerun``); rerun itself loads
only when a view is opened.
"""

from __future__ import annotations

from enum import StrEnum

# the file a ``--rerun save`` writes in the RUN (or compare) folder
RECORDING_FILE = "recording.rrd"


class RerunMode(StrEnum):
    """``save``: write ``recording.rrd``; ``spawn``: start a rerun viewer and stream to it; ``serve``: a gRPC
    server (and web viewer) that viewers connect to."""

    save = "save"
    spawn = "spawn"
    serve = "serve"


__all__ = ["RECORDING_FILE", "RerunMode"]
