"""The published high-rate output: the last optimized state plus the motion integrated since, one pose per sample.

A re-anchoring (after an update, or on a tracking frame's refinement) moves the output; with ``output_blend_s``
the step from the old output to the new one is blended out over that time instead of published at once.
"""

from __future__ import annotations

import bisect
from array import array
from typing import Any

import gtsam
import numpy as np

from fgslam.factors.navdata import NavdataIntegrator
from fgslam.types import Trajectory


class PoseLog:
    """Append-only list of 4x4 rigid transforms kept as chunks of (N, 3, 4) float64 (96 bytes a pose)."""

    CHUNK = 4096

    def __init__(self) -> None:
        self._chunks: list[np.ndarray] = []
        self._n = 0

    def append(self, T: np.ndarray) -> None:
        k = self._n % self.CHUNK
        if k == 0:
            self._chunks.append(np.empty((self.CHUNK, 3, 4)))
        self._chunks[-1][k] = np.asarray(T)[:3, :4]
        self._n += 1

    def extend(self, Ts: Any) -> None:
        for T in Ts:
            self.append(T)

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> np.ndarray:
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError(i)
        T = np.eye(4)
        T[:3] = self._chunks[i // self.CHUNK][i % self.CHUNK]
        return T

    def matrices(self) -> np.ndarray:
        """All poses as an (N, 4, 4) array."""
        out = np.zeros((self._n, 4, 4))
        out[:, 3, 3] = 1.0
        if self._n:
            out[:, :3] = np.concatenate(self._chunks)[: self._n]
        return out


def to_trajectory(ts: Any, Ts: Any, name: str) -> Trajectory:
    """A :class:`Trajectory` from times (ns) and 4x4 poses (a list or a :class:`PoseLog`)."""
    from fgslam.geometry import quat_wxyz_from_rot

    if not len(ts):
        return Trajectory(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4)), name=name)
    T = Ts.matrices() if isinstance(Ts, PoseLog) else np.asarray(Ts)
    return Trajectory(np.asarray(ts, np.int64), T[:, :3, 3], quat_wxyz_from_rot(T[:, :3, :3]), name=name)


class Output:
    """The anchor (a pose), the motion integrated since it (a :class:`NavdataIntegrator`), the blend, the log."""

    def __init__(self, navdata_config: Any, blend_s: float) -> None:
        self.blend_s = blend_s
        self.pred = NavdataIntegrator(navdata_config)
        self.anchor = np.eye(4)
        # output offset being blended out: world position (m), rotation vector (rad), start time
        self._blend: tuple[np.ndarray, np.ndarray, int] | None = None
        # one output per navdata sample for the whole flight, stored compactly (8 + 96 bytes per sample)
        self.t_ns: array[int] = array("q")
        self.T = PoseLog()
        # from the end of the alignment in the air to the next output: the prediction from the first state was
        # never published, so a re-anchoring then has no step to blend out
        self.unpublished = False

    def pose_now(self, t_ns: int) -> np.ndarray:
        """The output at ``t_ns`` (the prediction's time): anchor + motion since, plus the blend left."""
        T = self.anchor @ self.pred.delta().matrix()
        if self._blend is None:
            return T
        dp_m, drot_rad, t0_ns = self._blend
        w = 1.0 - (t_ns - t0_ns) / (self.blend_s * 1e9)
        if w <= 0.0:
            self._blend = None
            return T
        T[:3, 3] += w * dp_m
        T[:3, :3] = gtsam.Rot3.Expmap(w * drot_rad).matrix() @ T[:3, :3]
        return T

    def set_anchor(self, T_anchor: np.ndarray, pred: NavdataIntegrator) -> None:
        """Re-anchor on ``T_anchor`` with ``pred`` integrated since; the step is blended out (``blend_s``)."""
        old = (self.pose_now(pred.t_last_ns)
               if self.blend_s > 0 and self.T and not self.unpublished else None)
        self.anchor = T_anchor
        self.pred = pred
        if old is None:
            return
        new = T_anchor @ pred.delta().matrix()
        drot_rad = gtsam.Rot3.Logmap(gtsam.Rot3(old[:3, :3] @ new[:3, :3].T))
        self._blend = (old[:3, 3] - new[:3, 3], drot_rad, pred.t_last_ns)

    def publish(self, t_ns: int, T: np.ndarray) -> None:
        self.t_ns.append(int(t_ns))
        self.T.append(T)
        self.unpublished = False

    def restart(self, t_ns: int, T: np.ndarray) -> None:
        """The log starts again with this one pose (the end of the alignment in the air), no blend."""
        self.t_ns = array("q", [int(t_ns)])
        self.T = PoseLog()
        self.T.append(T)
        self._blend = None

    def at(self, t_ns: int) -> tuple[np.ndarray, bool] | None:
        """The published pose at (or just before) ``t_ns``, and whether it is the newest one."""
        if not self.T:
            return None
        i = bisect.bisect_right(self.t_ns, int(t_ns)) - 1
        return self.T[max(i, 0)], i == len(self.t_ns) - 1

    def trajectory(self, name: str) -> Trajectory:
        return to_trajectory(self.t_ns, self.T, name)
