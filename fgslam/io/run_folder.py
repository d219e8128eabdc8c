"""The RUN folder: the one writer of what ``fgslam run`` (the online pipeline) and ``fgslam replay`` leave behind.

```
RUN/trajectory.tum      the method's poses (TUM; ``evo_ape tum gt.tum RUN/trajectory.tum`` works)
RUN/<name>.tum          further trajectories: keyframes.tum (the smoothed states), keyframes_ba.tum (bundle-adjusted)
RUN/map/                the bundle-adjusted map (fgslam.io.mapformat, docs/map-format.md)
RUN/metrics.json        every figure of the run (the method's stats, latency, drops, ATE against ground truth)
RUN/config.yaml         the resolved configuration
RUN/log/                the recorded log (fgslam run only; written by its recorder thread, fgslam.online.recorder)
```
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from fgslam.errors import FgslamError
from fgslam.types import CameraIntrinsics, Trajectory

TRAJECTORY_FILE = "trajectory.tum"
METRICS_FILE = "metrics.json"
CONFIG_FILE = "config.yaml"
MAP_FOLDER = "map"
LOG_FOLDER = "log"


class RunFolder:
    """The RUN folder at ``path``. Refuses a path that is a file, and, unless ``overwrite``, a folder that already
    holds a run (a ``trajectory.tum``); ``hint`` ends that message (e.g. the command's option to overwrite)."""

    def __init__(self, path: str | Path, overwrite: bool = True, hint: str = "") -> None:
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise FgslamError(f"{self.path}: exists and is not a folder")
        if not overwrite and (self.path / TRAJECTORY_FILE).exists():
            raise FgslamError(f"{self.path}: a run already exists here{hint}")

    @property
    def log_dir(self) -> Path:
        """Where the recorded log goes (``RUN/log``)."""
        return self.path / LOG_FOLDER

    def write(self, trajectory: Trajectory, extra: Mapping[str, Trajectory], map_data: Any,
              metrics: dict[str, Any], config: Any, camera: CameraIntrinsics | None = None) -> None:
        """Every file of a finished run: ``trajectory.tum``, ``<name>.tum`` of each ``extra``, ``map/`` (when
        ``map_data``; its landmark count goes into ``metrics["map_landmarks"]``), ``metrics.json``, ``config.yaml``."""
        self.write_trajectory("trajectory", trajectory)
        for name, traj in extra.items():
            self.write_trajectory(name, traj)
        if map_data is not None:
            metrics["map_landmarks"] = self.write_map(map_data, camera)
        self.write_metrics(metrics)
        self.write_config(config)

    def write_trajectory(self, name: str, traj: Trajectory) -> Path:
        """``RUN/<name>.tum``."""
        from fgslam.io.tum import write_tum

        self.path.mkdir(parents=True, exist_ok=True)
        p = self.path / f"{name}.tum"
        write_tum(p, traj)
        return p

    def write_map(self, map_data: Any, camera: CameraIntrinsics | None = None) -> int:
        """``RUN/map/`` (a :class:`~fgslam.io.mapformat.MapData`; ``camera`` adds the image size to its camera);
        returns the number of landmarks written."""
        from fgslam.io.mapformat import write_map

        if camera is not None:
            map_data.camera.update({"width": camera.width, "height": camera.height})
        write_map(self.path / MAP_FOLDER, map_data)
        return int(len(map_data.landmark_ids))

    def write_metrics(self, metrics: Mapping[str, Any]) -> Path:
        """``RUN/metrics.json`` (indented; a value JSON cannot hold is written as its text)."""
        self.path.mkdir(parents=True, exist_ok=True)
        p = self.path / METRICS_FILE
        p.write_text(json.dumps(metrics, indent=2, default=str) + "\n")
        return p

    def write_config(self, config: Any) -> Path:
        """``RUN/config.yaml``: the resolved configuration."""
        from fgslam.config import dump_config

        self.path.mkdir(parents=True, exist_ok=True)
        p = self.path / CONFIG_FILE
        dump_config(config, p)
        return p


__all__ = ["CONFIG_FILE", "LOG_FOLDER", "MAP_FOLDER", "METRICS_FILE", "TRAJECTORY_FILE", "RunFolder"]
