"""The sensor plug-in interface of the smoother (:class:`~fgslam.backend.smoother.core.Smoother`).

A plug-in says which measurements it accepts (``sensors``), buffers them itself (``accept``), and adds its
factors, and any variables of its own, when the core makes a state (``on_state``). ``config_keys`` names the
back-end settings it owns (each belongs to one part; tests/test_barometer_plugin.py checks it). The core calls
the plug-ins in the order it was given them, so the factors of one state enter the graph in that order. What a
plug-in adds to ``stats()`` is its own.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import gtsam

from fgslam.backend.smoother.state import State
from fgslam.types import Measurement, Sensor

# (the core is typed Any here: a plug-in module importing the core would make an import cycle)
Smoother = Any


@runtime_checkable
class SensorPlugin(Protocol):
    """One source of factors (see the module docstring)."""

    name: str
    sensors: frozenset[Sensor]
    config_keys: tuple[str, ...]  # the backend settings (Isam2Config fields) it owns

    def bind(self, core: Smoother) -> None:
        """Called once by the core before any measurement: the plug-in keeps the core to add factors."""

    def accept(self, m: Measurement) -> None:
        """Validate and buffer a measurement of one of ``sensors`` (a bad one: ``core.skip(...)``, no raise)."""

    def on_state(self, st: State, prev: State | None, values: gtsam.Values, frame: Any | None) -> None:
        """Add this source's factors (and variables, inserted into ``values``) for the new state ``st``."""

    def stats(self) -> dict[str, Any]:
        """This plug-in's figures for ``metrics.json``."""


class PluginBase:
    """Defaults for the optional parts of :class:`SensorPlugin`."""

    name = "plugin"
    sensors: frozenset[Sensor] = frozenset()
    config_keys: tuple[str, ...] = ()

    def bind(self, core: Smoother) -> None:
        self.core = core
        self.config = core.config

    def accept(self, m: Measurement) -> None:
        return None

    def on_state(self, st: State, prev: State | None, values: gtsam.Values, frame: Any | None) -> None:
        return None

    def stats(self) -> dict[str, Any]:
        return {}
