"""fgslam: factor-graph state estimation for small drones."""

__version__ = "0.1.0"
