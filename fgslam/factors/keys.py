"""Variable keys, written once: ``X(i)`` pose of state i, ``V(i)`` velocity, ``B(i)`` IMU bias, ``L(j)`` landmark."""

from __future__ import annotations

from gtsam.symbol_shorthand import B, L, V, X

__all__ = ["B", "L", "V", "X"]
