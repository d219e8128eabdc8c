"""Trajectory metrics: evo's APE/RPE and Umeyama alignment, plus the anchored figures fgslam reports.

Pure computation, no I/O. The estimate is first associated with the ground truth by time
(:func:`associate`: the ground truth interpolated at the estimate's stamps, or evo's nearest-stamp
matching within ``max_diff_s``). Then :func:`trajectory_metrics` gives

* ``ate_rmse_m``: position RMSE after *anchoring* (the estimate expressed relative to its first pose and
  put on the ground truth's first pose; no fitting), the figure a pilot sees;
* ``ate_rmse_posyaw_m``: the same anchored on the first position and yaw only (both worlds are z-up, so these
  are the gauge; the first estimate's roll and pitch error is then not spread over the whole flight), and its
  horizontal and vertical parts ``ate_rmse_posyaw_xy_m``, ``ate_rmse_posyaw_z_m`` (a height sensor's error is
  common to every method that uses it: the vertical part tells it from the fusion's);
* ``tilt_rmse_deg``: RMS of the angle between the estimated and the true gravity direction in the body (roll and
  pitch error together, blind to yaw and to the worlds' yaw offset);
* ``ate_rmse_se3_m``: position RMSE after an SE(3) Umeyama alignment (evo);
* ``final_position_error_m``, ``path_length_m`` (of the ground truth), ``drift_percent`` (final error
  over path length, x 100), and their horizontal parts ``final_position_error_xy_m``, ``drift_xy_percent``;
* ``max_jump_m``: the largest ``|Δest - Δgt|`` between consecutive outputs (sawtooth of a fusion);
* ``rpe_trans_rmse_m``: evo's RPE, translation part, between consecutive outputs, unaligned.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from fgslam.errors import FgslamError
from fgslam.types import NS_PER_S, Trajectory

ALIGNMENTS = ("none", "se3", "sim3")


def _evo_traj(traj: Trajectory) -> Any:
    from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(positions_xyz=np.array(traj.positions_m, dtype=float),
                            orientations_quat_wxyz=np.array(traj.quats_wxyz, dtype=float),
                            timestamps=traj.t_ns / NS_PER_S)


def _subset(traj: Trajectory, mask_or_idx: np.ndarray) -> Trajectory:
    return Trajectory(traj.t_ns[mask_or_idx], traj.positions_m[mask_or_idx], traj.quats_wxyz[mask_or_idx],
                      name=traj.name)


def interpolate(traj: Trajectory, t_ns: np.ndarray) -> Trajectory:
    """``traj`` at the stamps ``t_ns`` (inside its span): positions linearly, rotations by slerp."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if len(traj) == 0:
        raise FgslamError("cannot interpolate an empty trajectory")
    if np.any(t_ns < traj.t_ns[0]) or np.any(t_ns > traj.t_ns[-1]):
        raise FgslamError("interpolation stamps outside the trajectory's time span")
    t0 = traj.t_ns[0]
    ts = (traj.t_ns - t0).astype(float)
    tq = (t_ns - t0).astype(float)
    pos = np.column_stack([np.interp(tq, ts, traj.positions_m[:, k]) for k in range(3)])
    if len(traj) == 1:
        quats = np.repeat(traj.quats_wxyz[:1], len(t_ns), axis=0)
    else:
        rot = Rotation.from_quat(traj.quats_wxyz, scalar_first=True)
        quats = Slerp(ts, rot)(tq).as_quat(scalar_first=True)
    return Trajectory(t_ns, pos, quats, name=traj.name)


def associate(est: Trajectory, gt: Trajectory, max_diff_s: float | None = None) -> tuple[Trajectory, Trajectory]:
    """Pairs of poses at common times: ``(est', gt')`` of equal length.

    With ``max_diff_s=None`` the ground truth is interpolated at every estimate stamp inside its span
    (estimate stamps outside it are dropped). Otherwise evo's nearest-stamp association is used, pairs
    further apart than ``max_diff_s`` being dropped (as ``evo_ape --t_max_diff``).
    """
    if len(est) == 0 or len(gt) == 0:
        raise FgslamError(f"cannot associate: estimate has {len(est)} poses, ground truth {len(gt)}")
    if max_diff_s is None:
        inside = (est.t_ns >= gt.t_ns[0]) & (est.t_ns <= gt.t_ns[-1])
        if not np.any(inside):
            raise FgslamError("the estimate and the ground truth do not overlap in time")
        e = _subset(est, inside)
        return e, interpolate(gt, e.t_ns)
    from evo.core import sync

    try:
        g_evo, e_evo = sync.associate_trajectories(_evo_traj(gt), _evo_traj(est), max_diff=max_diff_s)
    except sync.SyncException as exc:
        raise FgslamError(f"cannot associate the trajectories: {exc}") from exc
    idx_e = np.searchsorted(est.t_s, e_evo.timestamps)
    idx_g = np.searchsorted(gt.t_s, g_evo.timestamps)
    idx_e = np.clip(idx_e, 0, len(est) - 1)
    idx_g = np.clip(idx_g, 0, len(gt) - 1)
    return _subset(est, idx_e), _subset(gt, idx_g)


def _matrices(traj: Trajectory) -> np.ndarray:
    T = np.tile(np.eye(4), (len(traj), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(traj.quats_wxyz, scalar_first=True).as_matrix()
    T[:, :3, 3] = traj.positions_m
    return T


def anchor_to_first(est: Trajectory, gt: Trajectory, full_pose: bool = True) -> np.ndarray:
    """Positions of ``est`` re-expressed relative to its first pose and placed on ``gt``'s first pose (without
    ``full_pose``: moved so that its first position and yaw are ``gt``'s, its tilt left as estimated)."""
    T_e0 = _matrices(_subset(est, np.array([0])))[0]
    T_g0 = _matrices(_subset(gt, np.array([0])))[0]
    if full_pose:
        R = T_g0[:3, :3] @ T_e0[:3, :3].T
    else:
        dyaw = _yaw(T_g0[:3, :3]) - _yaw(T_e0[:3, :3])
        R = np.array([[np.cos(dyaw), -np.sin(dyaw), 0.0], [np.sin(dyaw), np.cos(dyaw), 0.0], [0.0, 0.0, 1.0]])
    t = T_g0[:3, 3] - R @ T_e0[:3, 3]
    return est.positions_m @ R.T + t


def tilt_rmse_deg(est: Trajectory, gt: Trajectory) -> float:
    """RMS angle (deg) between the world's up axis seen in the estimated and in the true body frame, over
    associated poses: the roll/pitch error, whatever the yaw and the two worlds' yaw offset (both z-up)."""
    up_e = Rotation.from_quat(est.quats_wxyz, scalar_first=True).inv().apply([0.0, 0.0, 1.0])
    up_g = Rotation.from_quat(gt.quats_wxyz, scalar_first=True).inv().apply([0.0, 0.0, 1.0])
    cosang = np.clip(np.sum(up_e * up_g, axis=1), -1.0, 1.0)
    return float(np.degrees(np.sqrt(np.mean(np.arccos(cosang) ** 2))))


def _yaw(R: np.ndarray) -> float:
    """Heading of a rotation (ZYX Euler yaw): the direction its x axis points to in the horizontal plane."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


def _kabsch_umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """``R, t, s`` minimising ``|y - (s R x + t)|`` (Umeyama 1991) for (N, 3) points, also when degenerate."""
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    U, d, Vt = np.linalg.svd(yc.T @ xc / len(x))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_x = float(np.mean(np.sum(xc**2, axis=1)))
    s = float(np.trace(np.diag(d) @ S) / var_x) if with_scale and var_x > 0 else 1.0
    return R, my - s * R @ mx, s


def ape_statistics(est: Trajectory, gt: Trajectory, align: str = "se3") -> dict[str, float]:
    """evo's APE (translation part) of already-associated trajectories, ``align`` none | se3 | sim3.

    Returns ``rmse, mean, median, std, min, max, sse`` (m) and, for sim3, the ``scale``.
    """
    from evo.core import metrics

    if align not in ALIGNMENTS:
        raise FgslamError(f"unknown alignment {align!r} (known: {', '.join(ALIGNMENTS)})")
    e = _evo_traj(est)
    g = _evo_traj(gt)
    out: dict[str, float] = {}
    if align != "none":
        from evo.core.geometry import GeometryException

        if len(est) < 3:
            raise FgslamError(f"{align} alignment needs at least 3 associated poses, got {len(est)}")
        try:
            _, _, scale = e.align(g, correct_scale=(align == "sim3"))
        except GeometryException:
            # a straight or still path: evo refuses; every rotation about the line is then optimal
            R, t, scale = _kabsch_umeyama(est.positions_m, gt.positions_m, with_scale=(align == "sim3"))
            e = _evo_traj(Trajectory(est.t_ns, scale * (R @ est.positions_m.T).T + t, est.quats_wxyz))
            out["degenerate"] = 1.0
        if align == "sim3":
            out["scale"] = float(scale)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((g, e))
    stats = ape.get_all_statistics()
    out.update({k: float(v) for k, v in stats.items()})
    return out


def rpe_statistics(est: Trajectory, gt: Trajectory, delta: float = 1.0, unit: str = "frames",
                   all_pairs: bool = False) -> dict[str, float]:
    """evo's RPE (translation part, unaligned) of associated trajectories; ``unit`` frames | meters."""
    from evo.core import metrics
    from evo.core.units import Unit

    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=delta, delta_unit=Unit[unit],
                      all_pairs=all_pairs)
    try:
        rpe.process_data((_evo_traj(gt), _evo_traj(est)))
    except metrics.MetricsException as exc:
        raise FgslamError(f"RPE: {exc}") from exc
    return {k: float(v) for k, v in rpe.get_all_statistics().items()}


def trajectory_metrics(est: Trajectory, gt: Trajectory, max_diff_s: float | None = None) -> dict[str, Any]:
    """The figures every fgslam run reports for an estimate against ground truth (see the module doc).

    ``max_diff_s=None`` interpolates the ground truth at the estimate's stamps; a number uses evo's
    nearest-stamp association within it. ``path_length_m`` is measured on the ground truth's own samples
    over the associated time span.
    """
    e, g = associate(est, gt, max_diff_s)
    n = len(e)
    out: dict[str, Any] = {"poses_compared": n}
    # anchored: no fitting
    p_e = anchor_to_first(e, g)
    err = np.linalg.norm(p_e - g.positions_m, axis=1)
    out["ate_rmse_m"] = float(np.sqrt(np.mean(err**2)))
    out["ate_max_m"] = float(err.max())
    d_posyaw = anchor_to_first(e, g, full_pose=False) - g.positions_m
    out["ate_rmse_posyaw_m"] = float(np.sqrt(np.mean(np.sum(d_posyaw**2, axis=1))))
    out["ate_rmse_posyaw_xy_m"] = float(np.sqrt(np.mean(np.sum(d_posyaw[:, :2] ** 2, axis=1))))
    out["ate_rmse_posyaw_z_m"] = float(np.sqrt(np.mean(d_posyaw[:, 2] ** 2)))
    out["tilt_rmse_deg"] = tilt_rmse_deg(e, g)
    out["final_position_error_m"] = float(err[-1])
    span = (gt.t_ns >= e.t_ns[0]) & (gt.t_ns <= e.t_ns[-1])
    g_path = np.vstack([g.positions_m[:1], gt.positions_m[span], g.positions_m[-1:]])
    path = float(np.linalg.norm(np.diff(g_path, axis=0), axis=1).sum())
    out["path_length_m"] = path
    out["drift_percent"] = float(100.0 * err[-1] / path) if path > 0 else None
    # horizontal part (x, y): what the 2016 thesis measured on its rolling table
    err_xy = float(np.linalg.norm(p_e[-1, :2] - g.positions_m[-1, :2]))
    out["final_position_error_xy_m"] = err_xy
    out["drift_xy_percent"] = float(100.0 * err_xy / path) if path > 0 else None
    if n >= 2:
        jumps = np.linalg.norm(np.diff(p_e, axis=0) - np.diff(g.positions_m, axis=0), axis=1)
        out["max_jump_m"] = float(jumps.max())
        out["rpe_trans_rmse_m"] = rpe_statistics(e, g)["rmse"]
    else:
        out["max_jump_m"] = 0.0
        out["rpe_trans_rmse_m"] = None
    # SE(3) Umeyama via evo
    out["ate_rmse_se3_m"] = ape_statistics(e, g, "se3")["rmse"] if n >= 3 else None
    return out


__all__ = ["ALIGNMENTS", "anchor_to_first", "ape_statistics", "associate", "interpolate", "rpe_statistics",
           "tilt_rmse_deg", "trajectory_metrics"]
