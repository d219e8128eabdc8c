"""Loop closure as re-observation of old landmarks, verified by PnP (issue #4), and a switch to turn it off.

The front-end re-acquires map landmarks by descriptor (``Frontend._reacquire``): a feature found near the
projection of an untracked landmark with a matching descriptor keeps that landmark's id. When the drone comes
back over ground it mapped long ago, those re-observations are the loop closures: the new keyframe is tied to the
old landmarks (and through them to the old keyframes) instead of only to its recent neighbours.

:class:`LoopIsam2Fusion` classifies each keyframe observation of landmark ``j`` as a **loop re-observation** when
``j`` was first seen more than ``min_age_s`` ago and not seen for ``min_gap_s`` (a re-acquisition, not a track
that went on). Then, by ``mode``:

* ``"all"``: every re-observation is kept (what :class:`~fgslam.backend.isam2.Isam2Fusion` does);
* ``"verified"``: the keyframe's re-observations are checked together by PnP-RANSAC against the smoothed
  positions of the old landmarks: at least ``min_inliers`` inliers within ``reproj_px`` and a PnP pose within
  ``max_shift_m`` / ``max_turn_deg`` of the keyframe's predicted pose. Inliers are kept (loop closures); the
  rest, and all of them if the check fails, are re-keyed (below);
* ``"off"``: every re-observation is re-keyed: the landmark's views from then on go to a fresh landmark id, so
  the graph sees a new point (visual odometry continues, the link to the old map is cut).

``loop_events`` lists, per keyframe with re-observations, its time, how many there were, how many were kept, and
the keyframe's initial value (odometry or the front-end's PnP pose, ``T_before``) and after (``T_after``) that update.
"""

from __future__ import annotations

import copy
import logging
import math
from typing import Any

import gtsam
import numpy as np

from fgslam.backend.config import Isam2Config
from fgslam.backend.plugins.vision import ExplicitLandmarks
from fgslam.backend.smoother.core import Smoother
from fgslam.errors import ConfigError
from fgslam.factors.keys import L, X
from fgslam.frontend.multiview import solve_pnp
from fgslam.geometry import inv_T

log = logging.getLogger(__name__)

LOOP_MODES = ("all", "verified", "off")
# re-keyed landmark ids start here (front-end ids are small integers)
REKEY_BASE = 1 << 40


class LoopObservations(ExplicitLandmarks):
    """Vision strategy: explicit landmarks with loop re-observations kept, PnP-verified or cut (module docstring)."""

    def __init__(self, mode: str = "verified", min_age_s: float = 5.0, min_gap_s: float = 1.0, min_inliers: int = 12,
                 reproj_px: float = 3.0, max_shift_m: float = 0.3, max_turn_deg: float = 10.0) -> None:
        if mode not in LOOP_MODES:
            raise ConfigError(f"loop mode: must be one of {', '.join(LOOP_MODES)}, got {mode!r}")
        self.name = f"loop-{mode}"
        self.mode = mode
        self.min_age_s, self.min_gap_s = min_age_s, min_gap_s
        self.min_inliers, self.reproj_px = min_inliers, reproj_px
        self.max_shift_m, self.max_turn_deg = max_shift_m, max_turn_deg
        self._first_t: dict[int, int] = {}
        self._last_t: dict[int, int] = {}
        self._alias: dict[int, int] = {}
        self._next_alias = REKEY_BASE
        self.loop_events: list[dict[str, Any]] = []
        self._event_open: dict[str, Any] | None = None

    def add_observations(self, st: Any, fr: Any, values: gtsam.Values) -> None:
        ids = np.asarray(fr.obs_ids, dtype=np.int64).copy()
        uv = np.asarray(fr.obs_uv_px, dtype=float).reshape(-1, 2)
        t = int(st.t_ns)
        loop = np.array([j in self._first_t and j not in self._alias
                         and (t - self._first_t[j]) > self.min_age_s * 1e9
                         and (t - self._last_t[j]) > self.min_gap_s * 1e9 for j in ids.tolist()], bool)
        for j in ids.tolist():
            self._first_t.setdefault(j, t)
            self._last_t[j] = t
        if loop.any():
            keep = loop.copy() if self.mode == "all" else np.zeros(len(ids), bool)
            info: dict[str, Any] = {"t_ns": t, "state": st.index, "reobserved": int(loop.sum())}
            if self.mode == "verified":
                keep[np.flatnonzero(loop)] = self._verify(ids[loop], uv[loop], st, values, info)
            for i in np.flatnonzero(loop & ~keep).tolist():
                self._alias[int(ids[i])] = self._next_alias
                self._next_alias += 1
            info["kept"] = int(keep.sum())
            if values.exists(X(st.index)):
                # the state's initial value: odometry, or the front-end's PnP pose when it agrees with it
                info["T_before"] = values.atPose3(X(st.index)).matrix()
            self.loop_events.append(info)
            self._event_open = info
        # views of re-keyed landmarks go to their new id (from the keyframe that re-keyed them on)
        for i, j in enumerate(ids.tolist()):
            if j in self._alias:
                ids[i] = self._alias[j]
        fr2 = copy.copy(fr)
        fr2.obs_ids = ids
        fr2.obs_uv_px = uv
        super().add_observations(st, fr2, values)

    def _verify(self, ids: np.ndarray, uv: np.ndarray, st: Any, values: gtsam.Values,
                info: dict[str, Any]) -> np.ndarray:
        """Mask of the re-observations that PnP against the old landmarks' smoothed positions supports."""
        v = self.vision
        est = v.core.estimate
        ok = np.zeros(len(ids), bool)
        pos = []
        for j in ids.tolist():
            if j in v.in_graph and est.exists(L(j)):
                pos.append(est.atPoint3(L(j)))
            elif j in v.init_positions:
                pos.append(v.init_positions[j])
            else:
                pos.append(np.full(3, np.nan))
        P = np.asarray(pos, dtype=float).reshape(-1, 3)
        good = np.all(np.isfinite(P), axis=1)
        info["pnp_inliers"] = 0
        if good.sum() < self.min_inliers:
            info["verified"] = False
            return ok
        Kmat = v.K.K()
        xy = (uv[good] - Kmat[:2, 2]) / np.array([Kmat[0, 0], Kmat[1, 1]])
        res = solve_pnp(P[good], xy, float(Kmat[0, 0]), self.reproj_px, self.min_inliers, 200, rng_seed=st.index)
        if res is None:
            info["verified"] = False
            return ok
        T_body = res.T_world_cam @ inv_T(v.T_body_cam)
        T_pred = values.atPose3(X(st.index)).matrix() if values.exists(X(st.index)) else \
            est.atPose3(X(st.index)).matrix()
        shift = float(np.linalg.norm(T_body[:3, 3] - T_pred[:3, 3]))
        dR = T_pred[:3, :3].T @ T_body[:3, :3]
        turn = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(dR) - 1) / 2))))
        info.update({"pnp_inliers": int(len(res.inliers)), "pnp_shift_m": shift, "pnp_turn_deg": turn})
        if shift > self.max_shift_m or turn > self.max_turn_deg:
            info["verified"] = False
            return ok
        info["verified"] = True
        ok[np.flatnonzero(good)[res.inliers]] = True
        return ok

    def after_update(self, result: Any, graph: gtsam.NonlinearFactorGraph) -> None:
        info, self._event_open = self._event_open, None
        est = self.vision.core.estimate
        if info is not None and est.exists(X(info["state"])):
            info["T_after"] = est.atPose3(X(info["state"])).matrix()  # after the closing update

    def after_rebuild(self) -> None:
        self.after_update(None, gtsam.NonlinearFactorGraph())

    def stats(self) -> dict[str, Any]:
        return {"loop_keyframes": len(self.loop_events),
                "loop_reobserved": int(sum(e["reobserved"] for e in self.loop_events)),
                "loop_kept": int(sum(e["kept"] for e in self.loop_events)),
                "loop_rekeyed_landmarks": len(self._alias)}


class LoopIsam2Fusion(Smoother):
    """The smoother with the :class:`LoopObservations` vision strategy (a configuration, no overrides)."""

    def __init__(self, K_px: np.ndarray | None, T_body_cam: np.ndarray | None, config: Isam2Config | None = None,
                 T_world_body0: np.ndarray | None = None, mode: str = "verified", min_age_s: float = 5.0,
                 min_gap_s: float = 1.0, min_inliers: int = 12, reproj_px: float = 3.0, max_shift_m: float = 0.3,
                 max_turn_deg: float = 10.0) -> None:
        strategy = LoopObservations(mode, min_age_s, min_gap_s, min_inliers, reproj_px, max_shift_m, max_turn_deg)
        super().__init__(K_px, T_body_cam, config, T_world_body0, vision_strategy=strategy)
        self.name = f"isam2-loop-{mode}"
        self.mode = mode

    @property
    def loop_events(self) -> list[dict[str, Any]]:
        return self.vision.strategy.loop_events
