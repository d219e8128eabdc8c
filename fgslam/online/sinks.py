"""Pose sinks of the online pipeline: where each fused pose goes (``write(pose)``, ``close()``)."""

from __future__ import annotations

from typing import Any, Protocol

from fgslam.types import PoseEstimate


class PoseSink(Protocol):
    """Where fused poses go, one call per navdata sample (``StepResult.pose``)."""

    def write(self, pose: PoseEstimate) -> None:
        """Take one fused pose."""
        ...

    def close(self) -> None:
        """Flush and release."""
        ...


class DriverPoseSink:
    """Sends every fused pose back through ``driver.send_pose`` (to the autopilot for MAVLink; a no-op for
    drivers without a vehicle to send to)."""

    def __init__(self, driver: Any) -> None:
        self.driver = driver

    def write(self, pose: PoseEstimate) -> None:
        self.driver.send_pose(pose.t_ns, pose.T_world_body)

    def close(self) -> None:
        """Nothing to release (the driver is closed by the pipeline)."""


__all__ = ["DriverPoseSink", "PoseSink"]
