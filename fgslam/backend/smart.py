"""iSAM2 with smart projection factors instead of explicit landmarks (the measured alternative of issue #4).

:class:`SmartIsam2Fusion` takes exactly the inputs of :class:`~fgslam.backend.isam2.Isam2Fusion` (navdata
odometry, sonar, attitude, the front-end's landmark observations) and differs only in the visual factors: each
landmark is one ``SmartProjectionPoseFactorCal3_S2`` (``body_P_sensor = T_body_cam``) over the poses that saw it;
the landmark is triangulated inside the factor and eliminated (Schur complement), so it is never a variable.

* A landmark's factor is created once it has ``min_landmark_observations`` views, and *grown in place* with each
  later view; iSAM2 is told which factor gained which key through ``ISAM2UpdateParams.newAffectedKeys`` and
  ``ISAM2Params.cacheLinearizedFactors`` is off (with the cache on, a grown factor keeps its stale
  linearization: GTSAM_NOTES.md, pitfall 4).
* **No robust kernel**: GTSAM's smart factors take a plain Gaussian noise model only. The nearest thing is
  ``SmartProjectionParams.setDynamicOutlierRejectionThreshold`` (a landmark whose triangulation reprojects
  worse than it is dropped whole: ``smart_outlier_px``).
* **No floor prior**: the landmark is not a variable, so the explicit back-end's robust ``z = floor`` prior has
  nothing to act on; metric scale comes from the sonar and navdata only.
* The fixed-lag variant (``window_s > 0``) is not supported (its rebase would have to cut smart factors), nor is
  the base class's motion-only refinement of tracking frames (it needs landmark variables).
"""

from __future__ import annotations

import logging
from typing import Any

import gtsam
import numpy as np

from fgslam.backend.config import Isam2Config
from fgslam.backend.smoother.core import Smoother
from fgslam.errors import ConfigError
from fgslam.factors.keys import X

log = logging.getLogger(__name__)

LINEARIZATION_MODES = {"hessian": gtsam.LinearizationMode.HESSIAN,
                       "implicit_schur": gtsam.LinearizationMode.IMPLICIT_SCHUR,
                       "jacobian_q": gtsam.LinearizationMode.JACOBIAN_Q,
                       "jacobian_svd": gtsam.LinearizationMode.JACOBIAN_SVD}
DEGENERACY_MODES = {"ignore": gtsam.DegeneracyMode.IGNORE_DEGENERACY,
                    "zero": gtsam.DegeneracyMode.ZERO_ON_DEGENERACY,
                    "infinity": gtsam.DegeneracyMode.HANDLE_INFINITY}


def smart_params(linearization: str = "hessian", degeneracy: str = "zero", outlier_px: float = 10.0,
                 landmark_distance_m: float = 20.0, rank_tolerance: float = 1.0) -> gtsam.SmartProjectionParams:
    """``SmartProjectionParams`` by name (``linearization`` in :data:`LINEARIZATION_MODES`, ``degeneracy`` in
    :data:`DEGENERACY_MODES`); ``outlier_px`` <= 0 turns the dynamic outlier rejection off."""
    if linearization not in LINEARIZATION_MODES:
        raise ConfigError(f"smart linearization: must be one of {', '.join(LINEARIZATION_MODES)}, "
                          f"got {linearization!r}")
    if degeneracy not in DEGENERACY_MODES:
        raise ConfigError(f"smart degeneracy: must be one of {', '.join(DEGENERACY_MODES)}, got {degeneracy!r}")
    p = gtsam.SmartProjectionParams()
    p.setLinearizationMode(LINEARIZATION_MODES[linearization])
    p.setDegeneracyMode(DEGENERACY_MODES[degeneracy])
    p.setRankTolerance(rank_tolerance)
    p.setLandmarkDistanceThreshold(landmark_distance_m)
    if outlier_px > 0:
        p.setDynamicOutlierRejectionThreshold(outlier_px)
    return p


def smart_factor(K: gtsam.Cal3_S2, T_body_cam: np.ndarray, sigma_px: float,
                 params: gtsam.SmartProjectionParams) -> gtsam.SmartProjectionPoseFactorCal3_S2:
    """An empty smart projection factor of the body-mounted camera (add views with ``f.add(uv, pose_key)``)."""
    return gtsam.SmartProjectionPoseFactorCal3_S2(gtsam.noiseModel.Isotropic.Sigma(2, sigma_px), K,
                                                  gtsam.Pose3(np.asarray(T_body_cam, dtype=float)), params)


class SmartFactors:
    """Vision strategy: one smart projection factor per landmark, grown in place (see the module docstring)."""

    name = "smart"
    iterate = False  # (an empty update() would relinearize grown factors with the stale affected keys)

    def __init__(self, linearization: str = "hessian", degeneracy: str = "zero", outlier_px: float = 10.0) -> None:
        self._smart_params = smart_params(linearization, degeneracy, outlier_px)
        self.smart: dict[int, gtsam.SmartProjectionPoseFactorCal3_S2] = {}
        self.smart_index: dict[int, int] = {}  # landmark id -> factor index in iSAM2
        self._new_smart: list[int] = []  # landmark ids whose factor is pending
        self._grown: dict[int, set[int]] = {}  # landmark id -> pose keys added this update
        self._updating: tuple[list[int], dict[int, set[int]]] = ([], {})
        self.smart_views = 0

    def bind(self, vision: Any) -> None:
        self.vision = vision

    def add_observations(self, st: Any, fr: Any, values: gtsam.Values) -> None:
        v, cfg = self.vision, self.vision.config
        ids_all = np.asarray(fr.obs_ids)
        uv_all = np.asarray(fr.obs_uv_px, dtype=float).reshape(-1, 2)
        is_keyframe = bool(getattr(fr, "is_keyframe", True))
        if not is_keyframe and len(ids_all):
            # a non-keyframe state (a bootstrap state) observes known landmarks only
            known = np.array([j in self.smart or j in v.pending for j in ids_all.tolist()])
            ids_all, uv_all = ids_all[known], uv_all[known]
        cap = cfg.max_observations_per_keyframe if is_keyframe else cfg.frame_state_max_observations
        keep = v.select_observations(ids_all, uv_all, cap) if len(ids_all) else np.zeros(0, int)
        for j, uv in zip(ids_all[keep].tolist(), uv_all[keep], strict=True):
            f = self.smart.get(j)
            if f is not None:
                if X(st.index) in f.keys():
                    continue
                f.add(gtsam.Point2(*uv), X(st.index))
                self.smart_views += 1
                v.n_obs[j] = v.n_obs.get(j, 0) + 1
                if j in self.smart_index:
                    self._grown.setdefault(j, set()).add(X(st.index))
                continue
            obs = v.pending.setdefault(j, [])
            if any(i == st.index for i, _ in obs):
                continue
            obs.append((st.index, uv))
            if len(obs) < cfg.min_landmark_observations:
                continue
            f = smart_factor(v.K, v.T_body_cam, cfg.pixel_sigma_px, self._smart_params)
            for idx, uv_k in obs:
                f.add(gtsam.Point2(*uv_k), X(idx))
            self.smart_views += len(obs)
            self.smart[j] = f
            v.core.add(f)
            self._new_smart.append(j)
            v.in_graph.add(j)
            v.n_obs[j] = len(obs)
            del v.pending[j]

    def update_params(self) -> gtsam.ISAM2UpdateParams:
        """The factors grown since the last update, as ``newAffectedKeys``."""
        new_smart, self._new_smart = self._new_smart, []
        grown, self._grown = self._grown, {}
        self._updating = (new_smart, grown)
        up = gtsam.ISAM2UpdateParams()
        if grown:
            up.newAffectedKeys = {self.smart_index[j]: keys for j, keys in grown.items()}
        return up

    def after_update(self, result: Any, graph: gtsam.NonlinearFactorGraph) -> None:
        new_smart = self._updating[0]
        if not new_smart:
            return
        idx = list(result.getNewFactorsIndices())
        # new factors get indices in the order of ``graph``; the smart ones are found by identity
        pos = {id(graph.at(i)): i for i in range(graph.size())}
        for j in new_smart:
            k = pos.get(id(self.smart[j]))
            if k is None:
                self.reindex()
                break
            self.smart_index[j] = int(idx[k])

    def after_rebuild(self) -> None:
        """After a recovery: the cache stays off (it may have switched to fresh QR parameters), indices anew."""
        core = self.vision.core
        if core.params.cacheLinearizedFactors:
            core.params.cacheLinearizedFactors = False
            core.isam = gtsam.ISAM2(core.params)
            core.isam.update(core.all_factors, gtsam.Values(core.estimate))
            core.estimate = core.isam.calculateEstimate()
        self.reindex()

    def reindex(self) -> None:
        """Factor index of every smart factor, from iSAM2's own factor list (after a rebuild)."""
        v = self.vision
        by_sig: dict[tuple[Any, ...], int] = {}
        factors = v.core.isam.getFactorsUnsafe()
        for i in range(factors.size()):
            f = factors.at(i)
            if isinstance(f, gtsam.SmartProjectionPoseFactorCal3_S2):
                by_sig[tuple(f.keys())[:2] + (i,)] = i
        self.smart_index = {}
        lookup: dict[tuple[int, ...], list[int]] = {}
        for sig, i in by_sig.items():
            lookup.setdefault(sig[:-1], []).append(i)
        for j, f in self.smart.items():
            cands = lookup.get(tuple(f.keys())[:2], [])
            for i in cands:
                g = factors.at(i)
                if tuple(g.keys()) == tuple(f.keys()) and g.equals(f, 1e-9):
                    self.smart_index[j] = i
                    cands.remove(i)
                    break
            else:
                # not in iSAM2 any more (dropped by a recovery): stop growing it
                v.in_graph.discard(j)
        self.smart = {j: f for j, f in self.smart.items() if j in self.smart_index}

    def landmarks(self) -> dict[int, np.ndarray]:
        """Landmark positions triangulated by their smart factors at the current estimate."""
        out: dict[int, np.ndarray] = {}
        for j, f in self.smart.items():
            res = f.point(self.vision.core.estimate)
            if res.valid():
                out[j] = np.asarray(res.get(), dtype=float)
        return out

    def stats(self) -> dict[str, Any]:
        return {"smart_factors": len(self.smart), "smart_views": self.smart_views}


class SmartIsam2Fusion(Smoother):
    """The smoother with the :class:`SmartFactors` vision strategy (a configuration, no overrides)."""

    name = "isam2-smart"

    def __init__(self, K_px: np.ndarray | None, T_body_cam: np.ndarray | None, config: Isam2Config | None = None,
                 T_world_body0: np.ndarray | None = None, linearization: str = "hessian",
                 degeneracy: str = "zero", outlier_px: float = 10.0) -> None:
        if config is not None and config.window_s > 0:
            raise ConfigError("backend.window_s: the smart-factor back-end has no fixed-lag variant (use 0)")
        super().__init__(K_px, T_body_cam, config, T_world_body0,
                         vision_strategy=SmartFactors(linearization, degeneracy, outlier_px))
        self.name = "isam2-smart"
        self.params.cacheLinearizedFactors = False
        self.isam = gtsam.ISAM2(self.params)


def run_estimator_with(reader: Any, fusion_factory: Any, backend: Isam2Config | None = None,
                       frontend: Any = None, use_camera: bool = True) -> tuple[Any, float]:
    """:func:`~fgslam.backend.estimator.run_estimator` with another smoother configuration:
    ``fusion_factory(K_px, T_body_cam, backend, T_world_body0)`` builds it (e.g. ``SmartIsam2Fusion``)."""
    from fgslam.backend.estimator import run_estimator

    return run_estimator(reader, backend, frontend, use_camera=use_camera, fusion_factory=fusion_factory)
