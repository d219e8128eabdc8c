"""Geometric verification of a place-recognition candidate between two maps: is map B's place really map A's?

:func:`verify_maps` finds the pose ``T_a_b`` of map B's frame in map A's frame, or rejects the pair:

1. Descriptor matches of B's landmarks to A's (:class:`~fgslam.maps.index.PlaceIndex`, ratio test), kept only
   when mutual (A's landmark matches back to the same B landmark).
2. Place recognition: each keyframe of B queries A's index; the B keyframes with the most votes are tried.
3. PnP RANSAC (``cv2.solvePnPRansac``, P3P samples, 3 px) of a B keyframe's observations of matched landmarks
   against A's 3-D landmarks gives B's camera in A, hence ``T_a_b`` through the keyframe's pose in B. The best
   keyframe (most inliers) is kept; fewer than ``min_pnp_inliers`` rejects the candidate.
4. 3-D-3-D RANSAC over every mutual landmark match (open3d ``registration_ransac_based_on_correspondence``,
   point-to-point, 3 points per sample) checks that the landmark clouds agree; its estimate must lie within
   ``max_disagreement_m`` / ``max_disagreement_rad`` of the PnP one, and it must have ``min_3d_inliers``.
5. open3d ICP (point-to-point, correspondences within ``icp_max_distance_m``) refines it on the two landmark
   clouds, from the RANSAC estimate; the final inliers are the mutual matches closer than
   ``inlier_distance_m`` after it.

A look-alike place (the same texture, a different layout, or a few chance matches) fails step 3, 4 or the
agreement test and is rejected with the reason. A place that repeats with its layout (identical floor mats) would
pass them at the wrong pose: a map that matches itself shifted (:func:`self_similarity`: descriptor twins within
the map that one rigid shift explains) is refused first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from fgslam.geometry import inv_T, make_T
from fgslam.io.mapformat import MapData
from fgslam.maps.index import RATIO, PlaceIndex, keyframe_landmarks


@dataclass(frozen=True)
class VerifyConfig:
    """Thresholds of the verification (tuned on the world-seed 0 flights, see docs/decisions.md)."""

    candidate_keyframes: int = 6  # B keyframes tried, by place-recognition votes
    min_votes: int = 12  # a B keyframe needs this many votes for its best A keyframe
    pnp_reprojection_px: float = 3.0
    min_pnp_inliers: int = 20
    ransac_distance_m: float = 0.03
    min_3d_inliers: int = 25
    max_disagreement_m: float = 0.05
    max_disagreement_rad: float = math.radians(2.0)
    icp_max_distance_m: float = 0.01
    inlier_distance_m: float = 0.02
    ransac_iterations: int = 20000
    # self-similarity (a floor that repeats, e.g. identical mats): landmark twins within one map at least this far
    # apart, at most this many bits apart, that one shift explains for at least min_3d_inliers of them
    repeat_min_shift_m: float = 0.15
    repeat_max_hamming: int = 12


@dataclass
class Verification:
    """The outcome for one ordered pair of maps: accepted or not (``reason``), ``T_a_b`` (map B's frame in map
    A's), the inlier counts, the inlier landmark pairs ``(id in A, id in B)`` and their RMS distance."""

    accepted: bool
    reason: str
    T_a_b: np.ndarray = field(default_factory=lambda: np.eye(4))
    mutual_matches: int = 0
    pnp_inliers: int = 0
    pnp_keyframe_b: int = -1
    place_keyframe_a: int = -1
    ransac_inliers: int = 0
    inliers: int = 0
    rms_m: float = float("nan")
    pairs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))


def _identity_correspondences(o3d, n: int):
    """open3d correspondences (k, k) for k < n, as the int32 pairs Vector2iVector holds."""
    k = np.arange(n, dtype=np.int32)
    return o3d.utility.Vector2iVector(np.stack([k, k], axis=1))


def mutual_matches(a: MapData, b: MapData, index_a: PlaceIndex | None = None) -> np.ndarray:
    """Mutual nearest-neighbour descriptor matches between the landmarks of ``a`` and ``b``: (N, 2) ids (a, b)."""
    ia = index_a or PlaceIndex(a)
    ib = PlaceIndex(b)
    ab = ib.match(np.asarray(a.descriptors))  # a's rows -> b ids
    ba = ia.match(np.asarray(b.descriptors))  # b's rows -> a ids
    b_to_a = {int(b.landmark_ids[r]): int(j) for r, j in zip(ba.query_rows.tolist(), ba.landmark_ids.tolist(),
                                                               strict=True)}
    out = []
    for r, j in zip(ab.query_rows.tolist(), ab.landmark_ids.tolist(), strict=True):
        j_a = int(a.landmark_ids[r])
        if b_to_a.get(int(j)) == j_a:
            out.append((j_a, int(j)))
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def self_similarity(m: MapData, cfg: VerifyConfig | None = None) -> tuple[int, float]:
    """Does the map look like itself somewhere else? Each landmark's nearest other landmark of the same map by
    descriptor (within ``repeat_max_hamming`` bits for ORB; the ratio test cannot apply: it is the twin we look for)
    at least ``repeat_min_shift_m`` away; 3-D RANSAC over those twin pairs: the inliers of the best rigid motion
    and their median displacement (m). Many inliers (``>= min_3d_inliers``) mean the texture and its layout
    repeat: a place in another map could then match several places of this one, and no merge with it can be
    trusted."""
    import open3d as o3d

    cfg = cfg or VerifyConfig()
    d = np.asarray(m.descriptors)
    if len(d) < 3:
        return 0, 0.0
    index = PlaceIndex(m)
    if m.features == "orb":
        dist, nn = index._index.search(np.ascontiguousarray(d.astype(np.uint8)), 2)
        close = dist[:, 1] <= cfg.repeat_max_hamming
    else:
        d2, nn = index._index.search(np.ascontiguousarray(d.astype(np.float32)), 2)
        close = np.sqrt(np.maximum(d2[:, 1], 0.0)) < RATIO * np.sqrt(np.maximum(np.median(d2[:, 1]), 0.0))
    xyz = np.asarray(m.landmark_xyz_m, dtype=float)
    i = np.flatnonzero(close & (nn[:, 1] >= 0))
    j = nn[i, 1]
    far = np.linalg.norm(xyz[j] - xyz[i], axis=1) >= cfg.repeat_min_shift_m
    i, j = i[far], j[far]
    if len(i) < cfg.min_3d_inliers:
        return int(len(i)), 0.0
    src, dst = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    src.points, dst.points = o3d.utility.Vector3dVector(xyz[i]), o3d.utility.Vector3dVector(xyz[j])
    corr = _identity_correspondences(o3d, len(i))
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(0)
    rr = reg.registration_ransac_based_on_correspondence(
        src, dst, corr, cfg.ransac_distance_m, reg.TransformationEstimationPointToPoint(False), 3, [],
        reg.RANSACConvergenceCriteria(min(cfg.ransac_iterations, 2000), 0.999))  # a repeat is no subtle fit
    inl = np.asarray(rr.correspondence_set)[:, 0] if len(np.asarray(rr.correspondence_set)) else np.zeros(0, int)
    shift_m = float(np.median(np.linalg.norm(xyz[j[inl]] - xyz[i[inl]], axis=1))) if len(inl) else 0.0
    return int(len(inl)), shift_m


def _K(m: MapData) -> np.ndarray:
    c = m.camera
    return np.array([[float(c["fx"]), 0.0, float(c["cx"])], [0.0, float(c["fy"]), float(c["cy"])], [0, 0, 1.0]])


def _pose_T(p: np.ndarray) -> np.ndarray:
    from fgslam.geometry import rot_from_quat_wxyz

    return make_T(rot_from_quat_wxyz(np.asarray(p[3:7])), p[:3])


def keyframe_T(m: MapData) -> dict[int, np.ndarray]:
    """``T_world_body`` of each keyframe of ``m`` by keyframe index."""
    return {int(k): _pose_T(p) for k, p in zip(m.keyframe_index.tolist(), np.asarray(m.keyframe_poses), strict=True)}


def _pnp(a: MapData, b: MapData, kf_b: int, pairs: dict[int, int], cfg: VerifyConfig,
         T_b: dict[int, np.ndarray]) -> tuple[int, np.ndarray | None]:
    """PnP of keyframe ``kf_b``'s observations of matched landmarks against a's landmarks: (inliers, T_a_b)."""
    obs = np.asarray(b.observations)
    sel = obs[(obs[:, 1].astype(np.int64) == kf_b)]
    a_row = {int(j): i for i, j in enumerate(a.landmark_ids.tolist())}
    pts3, pts2 = [], []
    for j_b, u, v in zip(sel[:, 0].astype(np.int64).tolist(), sel[:, 2].tolist(), sel[:, 3].tolist(), strict=True):
        j_a = pairs.get(int(j_b))
        if j_a is not None:
            pts3.append(a.landmark_xyz_m[a_row[j_a]])
            pts2.append((u, v))
    if len(pts3) < max(6, cfg.min_pnp_inliers):
        return len(pts3), None
    p3 = np.asarray(pts3, dtype=np.float64)
    p2 = np.asarray(pts2, dtype=np.float64)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(p3, p2, _K(a), None, iterationsCount=500,
                                             reprojectionError=cfg.pnp_reprojection_px, confidence=0.999,
                                             flags=cv2.SOLVEPNP_AP3P)
    if not ok or inl is None or len(inl) < 6:
        return 0 if inl is None else len(inl), None
    idx = np.asarray(inl, dtype=np.int64).reshape(-1)
    rvec, tvec = cv2.solvePnPRefineLM(p3[idx], p2[idx], _K(a), None, rvec, tvec)
    T_cam_a = make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
    T_a_body = inv_T(T_cam_a) @ inv_T(np.asarray(a.T_body_cam))
    return len(idx), T_a_body @ inv_T(T_b[kf_b])


def _disagreement(T1: np.ndarray, T2: np.ndarray) -> tuple[float, float]:
    D = inv_T(T1) @ T2
    ang = math.acos(max(-1.0, min(1.0, (np.trace(D[:3, :3]) - 1.0) / 2.0)))
    return float(np.linalg.norm(D[:3, 3])), ang


def verify_maps(a: MapData, b: MapData, cfg: VerifyConfig | None = None, index_a: PlaceIndex | None = None,
                repeats: dict[str, tuple[int, float]] | None = None) -> Verification:
    """Find map ``b``'s pose in map ``a``'s frame (see the module docstring), or say why not. ``repeats``: the
    maps' :func:`self_similarity` (``{"first": ..., "second": ...}``) when already known."""
    import open3d as o3d

    cfg = cfg or VerifyConfig()
    ia = index_a or PlaceIndex(a)
    mm = mutual_matches(a, b, ia)
    res = Verification(False, "", mutual_matches=len(mm))
    for which, m in (("first", a), ("second", b)):
        n_rep, shift_m = (repeats or {}).get(which) or self_similarity(m, cfg)
        if n_rep >= cfg.min_3d_inliers:
            res.reason = (f"the {which} map repeats itself ({n_rep} landmarks look alike {shift_m:.2f} m apart): "
                          "a look-alike place cannot be told apart")
            return res
    if len(mm) < cfg.min_3d_inliers:
        res.reason = f"{len(mm)} mutual descriptor matches (< {cfg.min_3d_inliers})"
        return res
    b_to_a = {int(jb): int(ja) for ja, jb in mm.tolist()}
    # place recognition: B keyframes ranked by their best A keyframe's votes
    per_kf_b = keyframe_landmarks(b)
    b_row = {int(j): i for i, j in enumerate(b.landmark_ids.tolist())}
    ranked = []
    for k, ids in per_kf_b.items():
        if len(ids) == 0:
            continue
        cands = ia.query(np.asarray(b.descriptors)[[b_row[int(j)] for j in ids.tolist()]], top_k=1)
        if cands and cands[0].votes >= cfg.min_votes:
            ranked.append((cands[0].votes, k, cands[0].keyframe_index))
    ranked.sort(reverse=True)
    if not ranked:
        res.reason = f"no keyframe of the second map has {cfg.min_votes} place-recognition votes in the first"
        return res
    # PnP on the best candidates
    T_b = keyframe_T(b)
    best: tuple[int, np.ndarray | None, int, int] = (0, None, -1, -1)
    most_matched = 0  # the most matched observations (or RANSAC inliers) of a candidate keyframe PnP could not use
    for _, k_b, k_a in ranked[:cfg.candidate_keyframes]:
        if k_b not in T_b:  # observations of a keyframe the map has no pose of (an inconsistent map): no PnP
            continue
        n, T = _pnp(a, b, k_b, b_to_a, cfg, T_b)
        if T is None:
            most_matched = max(most_matched, n)
        elif n > best[0]:
            best = (n, T, k_b, k_a)
    res.pnp_inliers, res.pnp_keyframe_b, res.place_keyframe_a = best[0], best[2], best[3]
    if best[1] is None and most_matched < cfg.min_pnp_inliers:
        res.reason = (f"PnP: at best {most_matched} matched observations (or inliers) in a candidate keyframe "
                      f"(< {cfg.min_pnp_inliers})")
        return res
    if best[1] is None or best[0] < cfg.min_pnp_inliers:
        res.reason = f"PnP: {best[0]} inliers at best (< {cfg.min_pnp_inliers})"
        return res
    T_pnp = best[1]
    # 3-D-3-D RANSAC on all mutual matches
    a_row = {int(j): i for i, j in enumerate(a.landmark_ids.tolist())}
    pa = np.asarray([a.landmark_xyz_m[a_row[ja]] for ja, _ in mm.tolist()])
    pb = np.asarray([b.landmark_xyz_m[b_row[jb]] for _, jb in mm.tolist()])
    src, dst = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    src.points, dst.points = o3d.utility.Vector3dVector(pb), o3d.utility.Vector3dVector(pa)
    corr = _identity_correspondences(o3d, len(mm))
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(0)
    rr = reg.registration_ransac_based_on_correspondence(
        src, dst, corr, cfg.ransac_distance_m, reg.TransformationEstimationPointToPoint(False), 3, [],
        reg.RANSACConvergenceCriteria(cfg.ransac_iterations, 0.999))
    T_ransac = np.asarray(rr.transformation)
    res.ransac_inliers = int(len(np.asarray(rr.correspondence_set)))
    if res.ransac_inliers < cfg.min_3d_inliers:
        res.reason = f"3-D RANSAC: {res.ransac_inliers} inliers (< {cfg.min_3d_inliers})"
        return res
    d_m, d_rad = _disagreement(T_pnp, T_ransac)
    if d_m > cfg.max_disagreement_m or d_rad > cfg.max_disagreement_rad:
        res.reason = (f"PnP and 3-D RANSAC disagree by {100 * d_m:.1f} cm, {math.degrees(d_rad):.2f} deg "
                      f"(> {100 * cfg.max_disagreement_m:.0f} cm or {math.degrees(cfg.max_disagreement_rad):.1f} deg)")
        return res
    # ICP refinement on the landmark clouds (only near-coincident points pair up)
    cloud_a, cloud_b = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    cloud_a.points = o3d.utility.Vector3dVector(np.asarray(a.landmark_xyz_m, dtype=float))
    cloud_b.points = o3d.utility.Vector3dVector(np.asarray(b.landmark_xyz_m, dtype=float))
    icp = reg.registration_icp(cloud_b, cloud_a, cfg.icp_max_distance_m, T_ransac,
                               reg.TransformationEstimationPointToPoint(False),
                               reg.ICPConvergenceCriteria(max_iteration=50))
    T = np.asarray(icp.transformation) if len(np.asarray(icp.correspondence_set)) >= cfg.min_3d_inliers \
        else T_ransac
    d = np.linalg.norm(pb @ T[:3, :3].T + T[:3, 3] - pa, axis=1)
    keep = d < cfg.inlier_distance_m
    res.inliers = int(keep.sum())
    if res.inliers < cfg.min_3d_inliers:
        res.reason = f"{res.inliers} landmarks within {100 * cfg.inlier_distance_m:.0f} cm after ICP " \
                     f"(< {cfg.min_3d_inliers})"
        return res
    res.accepted, res.reason, res.T_a_b = True, "verified", T
    res.rms_m = float(np.sqrt(np.mean(d[keep] ** 2)))
    res.pairs = mm[keep]
    return res
