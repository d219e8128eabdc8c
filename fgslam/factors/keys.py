"""Variable keys, written once: ``X(i)`` pose of state i, ``V(i)`` velocity, ``B(i)`` IMU bias, ``A(i)`` AHRS
roll/pitch bias, ``O(i)`` sonar bias, ``N(i)`` navdata velocity calibration, ``L(j)`` landmark."""

from __future__ import annotations

from gtsam.symbol_shorthand import A, B, L, N, O, V, X

__all__ = ["A", "B", "L", "N", "O", "V", "X"]
