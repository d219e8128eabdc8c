"""The smoother's sensor plug-ins: one module per source (see :mod:`fgslam.backend.plugins.base`)."""

from fgslam.backend.plugins.attitude import AhrsBias, Attitude
from fgslam.backend.plugins.base import PluginBase, SensorPlugin
from fgslam.backend.plugins.odometry import NavdataOdometry
from fgslam.backend.plugins.sonar import Sonar
from fgslam.backend.plugins.vision import ExplicitLandmarks, Vision

__all__ = ["AhrsBias", "Attitude", "ExplicitLandmarks", "NavdataOdometry", "PluginBase", "SensorPlugin", "Sonar",
           "Vision"]
