"""Merge several maps (flights that started at unknown places) into one, in the first map's frame.

:func:`merge_maps`:

1. Verify every pair of maps (:func:`~fgslam.maps.verify.verify_maps`: place recognition, PnP, 3-D-3-D RANSAC,
   ICP). A verified pair gives the pose of one map's frame in the other's and its shared landmarks.
2. Chain the maps into the first map's frame along a maximum spanning tree of the verified pairs (weights: the
   inlier counts), grown from the first map. A map the tree does not reach is reported, not merged.
3. Fuse the shared landmarks: the inlier pairs of every verified pair between merged maps, joined transitively
   (union-find), become one landmark when they lie within ``fuse_distance_m`` of each other once chained.
4. One joint bundle adjustment (GTSAM Levenberg-Marquardt) over all keyframes and landmarks: a reprojection
   factor per observation (the map's camera K and ``T_body_cam``, Huber), each map's relative keyframe poses
   (the consecutive keyframes' ``BetweenFactorPose3``, from the map's own bundle adjustment with navdata and sonar:
   they keep its metric scale and its odometry), each keyframe's roll, pitch and height as its own map has them
   (gravity from the AHRS, height from the sonar: visual factors alone would let a map tilt or sink), and a tight
   prior on the first map's first keyframe (the gauge).
5. The merged :class:`~fgslam.io.mapformat.MapData`: keyframes renumbered in map order, the first map's landmark
   ids kept and the others' shifted above them, a fused landmark keeping the id (and descriptor) of its member
   in the earliest map, and every keyframe labelled with its flight (``flights.csv``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from fgslam.errors import MapMergeError
from fgslam.geometry import euler_from_rot, inv_T, quat_wxyz_from_rot
from fgslam.io.mapformat import MapData
from fgslam.maps.index import PlaceIndex
from fgslam.maps.verify import Verification, VerifyConfig, keyframe_T, self_similarity, verify_maps

ProgressFn = Callable[[str], None]


@dataclass(frozen=True)
class MergeConfig:
    """The merge's settings: the verification's thresholds and the joint bundle adjustment's noise models."""

    verify: VerifyConfig = field(default_factory=VerifyConfig)
    pixel_sigma_px: float = 1.0
    huber_k: float = 1.345
    odometry_sigma_m: float = 0.002  # consecutive keyframes of one map, per axis
    odometry_sigma_rad: float = 0.002
    gauge_sigma: float = 1e-4  # the first map's first keyframe (m and rad)
    tilt_sigma_rad: float = 0.005  # each keyframe's roll/pitch as its own map has it (AHRS: gravity)
    height_sigma_m: float = 0.01  # each keyframe's height as its own map has it (sonar), moved by the map's pose
    fuse_distance_m: float = 0.03
    max_iterations: int = 100


@dataclass
class PairReport:
    """The verification of maps ``first`` and ``second`` (indices into the inputs); ``T`` is the second's frame in
    the first's."""

    first: int
    second: int
    verification: Verification


@dataclass
class MergeResult:
    """What :func:`merge_maps` did: the merged map (None when nothing overlapped the first map), which inputs it
    holds and which it could not place, every pair's verification, each merged map's frame in the merged frame
    (after the bundle adjustment, through its first keyframe), and the bundle adjustment's figures."""

    merged: MapData | None
    names: list[str]
    merged_maps: list[int]
    unmerged: list[int]
    pairs: list[PairReport]
    T_merged_map: dict[int, np.ndarray]
    fused_landmarks: int = 0
    ba: dict[str, float] = field(default_factory=dict)


def _check_compatible(maps: list[MapData], names: list[str]) -> None:
    first = maps[0]
    for m, name in zip(maps, names, strict=True):
        if m.descriptors is None:
            raise MapMergeError(f"map {name} has no landmark descriptors (map format version 1): it cannot be "
                                "merged; re-create it with fgslam replay --method isam2")
        if m.features != first.features:
            raise MapMergeError(f"map {name} has {m.features} descriptors, map {names[0]} {first.features}: "
                                "maps of one front-end feature type only")
        if len(m.keyframe_index) == 0 or len(m.landmark_ids) == 0:
            raise MapMergeError(f"map {name} has no keyframes or no landmarks")
        same_cam = all(abs(float(m.camera.get(k, math.nan)) - float(first.camera.get(k, math.nan))) < 1e-6
                       for k in ("fx", "fy", "cx", "cy"))
        if not same_cam or not np.allclose(m.T_body_cam, first.T_body_cam, atol=1e-9):
            raise MapMergeError(f"map {name} has another camera (K or T_body_cam) than map {names[0]}: maps of one "
                                "camera only")


def _spanning_tree(n: int, pairs: list[PairReport]) -> dict[int, np.ndarray]:
    """Each map's frame in map 0's along a maximum spanning tree (Prim) of the accepted pairs."""
    edges: dict[int, list[tuple[int, int, np.ndarray]]] = {i: [] for i in range(n)}
    for p in pairs:
        v = p.verification
        if v.accepted:
            edges[p.first].append((v.inliers, p.second, v.T_a_b))
            edges[p.second].append((v.inliers, p.first, inv_T(v.T_a_b)))
    T = {0: np.eye(4)}
    while True:
        best: tuple[int, int, np.ndarray] | None = None
        for i in list(T):
            for w, j, T_ij in edges[i]:
                if j not in T and (best is None or w > best[0]):
                    best = (w, j, T[i] @ T_ij)
        if best is None:
            return T
        T[best[1]] = best[2]


class _UnionFind:
    def __init__(self) -> None:
        self.parent: dict[tuple[int, int], tuple[int, int]] = {}

    def find(self, x: tuple[int, int]) -> tuple[int, int]:
        self.parent.setdefault(x, x)
        while self.parent[x] != x:
            self.parent[x] = self.parent[self.parent[x]]
            x = self.parent[x]
        return x

    def union(self, a: tuple[int, int], b: tuple[int, int]) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)  # the earliest map's member is the root


def _pose7(T: np.ndarray) -> np.ndarray:
    return np.concatenate([T[:3, 3], quat_wxyz_from_rot(T[:3, :3])])


def merge_maps(maps: list[MapData], names: list[str] | None = None, config: MergeConfig | None = None,
               progress: ProgressFn | None = None) -> MergeResult:
    """Merge ``maps`` into the frame of ``maps[0]`` (see the module docstring). ``names`` label them in the
    report (default: their flights). MapMergeError when the maps cannot be merged at all (another camera, another
    descriptor type, no descriptors); maps that do not overlap are reported in the result, not forced."""
    cfg = config or MergeConfig()
    if len(maps) < 2:
        raise MapMergeError(f"merge needs at least two maps, got {len(maps)}")
    names = names or ["+".join(m.flights()) for m in maps]
    _check_compatible(maps, names)
    say = progress or (lambda _msg: None)

    # 1. verify every pair
    indices = [PlaceIndex(m) for m in maps]
    repeats = [self_similarity(m, cfg.verify) for m in maps]
    pairs: list[PairReport] = []
    for i in range(len(maps)):
        for j in range(i + 1, len(maps)):
            v = verify_maps(maps[i], maps[j], cfg.verify, indices[i],
                            repeats={"first": repeats[i], "second": repeats[j]})
            pairs.append(PairReport(i, j, v))
            say(f"{names[i]} - {names[j]}: " + (f"overlap, {v.inliers} shared landmarks ({v.pnp_inliers} PnP "
                                                 f"inliers)" if v.accepted else f"no overlap ({v.reason})"))
    # 2. chain the frames
    T0 = _spanning_tree(len(maps), pairs)
    merged_ids = sorted(T0)
    unmerged = [i for i in range(len(maps)) if i not in T0]
    if len(merged_ids) < 2:
        return MergeResult(None, names, merged_ids, unmerged, pairs, {0: np.eye(4)})
    # 3. fuse the shared landmarks
    xyz: dict[tuple[int, int], np.ndarray] = {}
    for i in merged_ids:
        m = maps[i]
        p = np.asarray(m.landmark_xyz_m) @ T0[i][:3, :3].T + T0[i][:3, 3]
        for j, x in zip(m.landmark_ids.tolist(), p, strict=True):
            xyz[(i, int(j))] = x
    uf = _UnionFind()
    for pr in pairs:
        if pr.verification.accepted and pr.first in T0 and pr.second in T0:
            for ja, jb in pr.verification.pairs.tolist():
                ka, kb = (pr.first, int(ja)), (pr.second, int(jb))
                if np.linalg.norm(xyz[ka] - xyz[kb]) < cfg.fuse_distance_m:
                    uf.union(ka, kb)
    merged, T_after, n_fused, ba = _combine(maps, merged_ids, T0, uf, cfg, say)
    return MergeResult(merged, names, merged_ids, unmerged, pairs, T_after, n_fused, ba)


def grow_map(prior: MapData, flight: MapData, config: MergeConfig | None = None,
             progress: ProgressFn | None = None) -> tuple[MapData, int, dict[str, float]]:
    """The map ``prior`` grown by a flight relocalised in it (``fgslam replay --map PRIOR --update-map``).

    ``flight`` is the flight's own map, already in ``prior``'s frame, whose landmarks of ``prior`` kept their ids:
    they are fused by id (when they lie within ``fuse_distance_m``), the flight's keyframes and new landmarks are
    added (labelled with its flight) and the whole is bundle-adjusted once, as :func:`merge_maps` does. Returns
    the grown map, the number of landmarks shared and the bundle adjustment's figures."""
    cfg = config or MergeConfig()
    _check_compatible([prior, flight], ["the map", "the flight's map"])
    T0 = {0: np.eye(4), 1: np.eye(4)}
    uf = _UnionFind()
    prior_xyz = {int(j): x for j, x in zip(prior.landmark_ids.tolist(), np.asarray(prior.landmark_xyz_m),
                                           strict=True)}
    for j, x in zip(flight.landmark_ids.tolist(), np.asarray(flight.landmark_xyz_m), strict=True):
        p = prior_xyz.get(int(j))
        if p is not None and np.linalg.norm(p - x) < cfg.fuse_distance_m:
            uf.union((0, int(j)), (1, int(j)))
    merged, _, n_fused, ba = _combine([prior, flight], [0, 1], T0, uf, cfg, progress or (lambda _msg: None))
    return merged, n_fused, ba


def _combine(maps: list[MapData], merged_ids: list[int], T0: dict[int, np.ndarray], uf: _UnionFind,
             cfg: MergeConfig, say: ProgressFn) -> tuple[MapData, dict[int, np.ndarray], int, dict[str, float]]:
    """Maps placed by ``T0`` with the landmarks ``uf`` joins: renumbered, bundle-adjusted, one MapData."""
    xyz: dict[tuple[int, int], np.ndarray] = {}
    for i in merged_ids:
        m = maps[i]
        p = np.asarray(m.landmark_xyz_m) @ T0[i][:3, :3].T + T0[i][:3, 3]
        for j, x in zip(m.landmark_ids.tolist(), p, strict=True):
            xyz[(i, int(j))] = x
    # landmark ids: map 0's kept, the others' shifted above every earlier id; a fused one keeps its root's
    new_id: dict[tuple[int, int], int] = {}
    offset = 0
    for i in merged_ids:
        ids = maps[i].landmark_ids
        shift = 0 if i == merged_ids[0] else offset - int(ids.min())
        for j in ids.tolist():
            new_id[(i, int(j))] = int(j) + shift
        offset = max(offset, int(ids.max()) + shift + 1)
    cluster = {k: new_id[uf.find(k)] for k in xyz}
    fused_members: dict[int, list[tuple[int, int]]] = {}
    for k, c in cluster.items():
        fused_members.setdefault(c, []).append(k)
    n_fused = sum(1 for v in fused_members.values() if len(v) > 1)
    say(f"{len(merged_ids)} maps in one frame; {n_fused} landmarks shared")

    # keyframes renumbered in map order
    kf_new: dict[tuple[int, int], int] = {}
    kf_init: dict[int, np.ndarray] = {}
    kf_t: list[int] = []
    kf_flight: list[str] = []
    used_names: set[str] = set()
    sources: dict[str, str] = {}
    for i in merged_ids:
        m = maps[i]
        Tm = keyframe_T(m)
        rename: dict[str, str] = {}
        for f in m.flights():
            name, n = f, 2
            while name in used_names:
                name, n = f"{f}-{n}", n + 1
            used_names.add(name)
            rename[f] = name
            sources[name] = m.source_of(f)
        for k, t, fl in zip(m.keyframe_index.tolist(), m.keyframe_t_ns.tolist(), m.flight_of_keyframes(),
                            strict=True):
            g = len(kf_new)
            kf_new[(i, int(k))] = g
            kf_init[g] = T0[i] @ Tm[int(k)]
            kf_t.append(int(t))
            kf_flight.append(rename[fl])
    # 4. joint bundle adjustment
    poses, points, ba = _bundle_adjust(maps, merged_ids, kf_new, kf_init, fused_members, cluster, cfg)
    say(f"bundle adjustment: {ba['reprojection_rms_px_before']:.2f} -> {ba['reprojection_rms_px_after']:.2f} px "
        f"RMS, {int(ba['iterations'])} iterations")
    # 5. the merged map
    first = maps[merged_ids[0]]
    lm_ids = sorted(fused_members)
    root_desc = {}
    for c, members in fused_members.items():
        i, j = min(members)
        m = maps[i]
        root_desc[c] = np.asarray(m.descriptors)[int(np.flatnonzero(m.landmark_ids == j)[0])]
    obs_rows: list[tuple[int, int, float, float]] = []
    seen: set[tuple[int, int]] = set()
    for i in merged_ids:
        for j, k, u, v in np.asarray(maps[i].observations).tolist():
            c, g = cluster[(i, int(j))], kf_new[(i, int(k))]
            if (c, g) not in seen:  # two members of one fused landmark seen in one keyframe: the first
                seen.add((c, g))
                obs_rows.append((c, g, u, v))
    obs = np.asarray(obs_rows, dtype=float).reshape(-1, 4)
    n_obs = dict(zip(*np.unique(obs[:, 0].astype(np.int64), return_counts=True), strict=True))
    merged = MapData(
        keyframe_index=np.arange(len(kf_new), dtype=np.int64), keyframe_t_ns=np.asarray(kf_t, dtype=np.int64),
        keyframe_poses=np.stack([_pose7(poses[g]) for g in range(len(kf_new))]),
        landmark_ids=np.asarray(lm_ids, dtype=np.int64),
        landmark_xyz_m=np.stack([points[c] for c in lm_ids]),
        landmark_n_obs=np.asarray([int(n_obs.get(c, 0)) for c in lm_ids], dtype=np.int64),
        observations=obs, camera=dict(first.camera), T_body_cam=np.asarray(first.T_body_cam), source=first.source,
        descriptors=np.stack([root_desc[c] for c in lm_ids]), features=first.features, keyframe_flight=kf_flight,
        flight_sources=sources)
    T_after = {}
    for i in merged_ids:
        k0 = int(maps[i].keyframe_index[0])
        T_after[i] = poses[kf_new[(i, k0)]] @ inv_T(keyframe_T(maps[i])[k0])
    return merged, T_after, n_fused, ba


def _bundle_adjust(maps: list[MapData], merged_ids: list[int], kf_new: dict[tuple[int, int], int],
                   kf_init: dict[int, np.ndarray], fused_members: dict[int, list[tuple[int, int]]],
                   cluster: dict[tuple[int, int], int], cfg: MergeConfig
                   ) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray], dict[str, float]]:
    """Levenberg-Marquardt over every keyframe and (fused) landmark; returns poses, points and figures."""
    import gtsam

    from fgslam.factors.altitude import altitude_factor
    from fgslam.factors.attitude import attitude_factor
    from fgslam.factors.keys import L, X
    from fgslam.factors.projection import ProjectionFactors, calibration

    first = maps[merged_ids[0]]
    c = first.camera
    K = calibration(float(c["fx"]), float(c["fy"]), float(c["cx"]), float(c["cy"]))
    make = ProjectionFactors(K, np.asarray(first.T_body_cam), cfg.pixel_sigma_px, "huber", cfg.huber_k)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for g, T in kf_init.items():
        values.insert(X(g), gtsam.Pose3(T))
    xyz0: dict[int, np.ndarray] = {}
    for cl, members in fused_members.items():
        pts = []
        for i, j in members:
            m = maps[i]
            T = _map_T(kf_init, kf_new, maps, i)
            pts.append(T[:3, :3] @ m.landmark_xyz_m[int(np.flatnonzero(m.landmark_ids == j)[0])] + T[:3, 3])
        xyz0[cl] = np.mean(pts, axis=0)
        values.insert(L(cl), gtsam.Point3(*xyz0[cl]))
    seen: set[tuple[int, int]] = set()
    n_proj = 0
    for i in merged_ids:
        for j, k, u, v in np.asarray(maps[i].observations).tolist():
            cl, g = cluster[(i, int(j))], kf_new[(i, int(k))]
            if (cl, g) in seen:
                continue
            seen.add((cl, g))
            graph.add(make(X(g), L(cl), np.array([u, v])))
            n_proj += 1
    odo = gtsam.noiseModel.Diagonal.Sigmas(np.array([cfg.odometry_sigma_rad] * 3 + [cfg.odometry_sigma_m] * 3))
    for i in merged_ids:
        m = maps[i]
        order = np.argsort(m.keyframe_t_ns, kind="stable")
        ks = m.keyframe_index[order].tolist()
        Tm = keyframe_T(m)
        for k1, k2 in zip(ks[:-1], ks[1:], strict=True):
            graph.add(gtsam.BetweenFactorPose3(X(kf_new[(i, k1)]), X(kf_new[(i, k2)]),
                                               gtsam.Pose3(inv_T(Tm[k1]) @ Tm[k2]), odo))
    # what each map knows absolutely: gravity (roll, pitch) and height, from its AHRS and sonar
    for i in merged_ids:
        for k, T in keyframe_T(maps[i]).items():
            g = kf_new[(i, k)]
            roll, pitch, _ = euler_from_rot(T[:3, :3])
            graph.add(attitude_factor(X(g), float(roll), float(pitch), cfg.tilt_sigma_rad))
            graph.add(altitude_factor(X(g), float(kf_init[g][2, 3]), cfg.height_sigma_m, kernel=None))
    g0 = kf_new[(merged_ids[0], int(first.keyframe_index[0]))]
    graph.add(gtsam.PriorFactorPose3(X(g0), gtsam.Pose3(kf_init[g0]),
                                     gtsam.noiseModel.Isotropic.Sigma(6, cfg.gauge_sigma)))

    def rms_px(vals: gtsam.Values) -> float:
        errs = []
        for f in range(graph.size()):
            fac = graph.at(f)
            if isinstance(fac, gtsam.GenericProjectionFactorCal3_S2):
                errs.append(fac.unwhitenedError(vals))
        e = np.asarray(errs).reshape(-1, 2)
        return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))) if len(e) else float("nan")

    before = rms_px(values)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.max_iterations)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = opt.optimize()
    poses = {g: result.atPose3(X(g)).matrix() for g in kf_init}
    points = {cl: np.asarray(result.atPoint3(L(cl))) for cl in fused_members}
    shift = [float(np.linalg.norm(points[cl] - xyz0[cl])) for cl in fused_members]
    ba = {"reprojection_rms_px_before": before, "reprojection_rms_px_after": rms_px(result),
          "iterations": float(opt.iterations()), "error_before": float(graph.error(values)),
          "error_after": float(graph.error(result)), "projection_factors": float(n_proj),
          "landmark_shift_m_max": max(shift) if shift else 0.0}
    return poses, points, ba


def _map_T(kf_init: dict[int, np.ndarray], kf_new: dict[tuple[int, int], int], maps: list[MapData],
           i: int) -> np.ndarray:
    """Map ``i``'s frame in the merged frame before the adjustment (through its first keyframe)."""
    k0 = int(maps[i].keyframe_index[0])
    return kf_init[kf_new[(i, k0)]] @ inv_T(keyframe_T(maps[i])[k0])
