"""Loop closure on ``square-loop-4m``: old landmarks re-observed at the end of the loop (issue #4).

    python benchmarks/loop_closure.py [--logs DIR] [--scenario square-loop-4m] [--seed 0] [--json OUT]

The log is simulated into ``--logs`` unless already there. The front-end + iSAM2 back-end runs three times with
:class:`~fgslam.backend.loop.LoopIsam2Fusion`: ``off`` (re-observations of landmarks first seen > 5 s ago after
> 1 s unseen are re-keyed as new landmarks: no loop closure), ``verified`` (kept when PnP-RANSAC on the old
landmarks' smoothed positions supports them: >= 12 inliers within 3 px, pose within 0.3 m / 10 deg of the
prediction) and ``all`` (kept unchecked, which is what the default ``isam2`` method does). For each: ATE of the
fused output (anchored, SE(3)), final position error, the loop re-observations found and kept, the PnP checks,
and, at the first keyframe that kept a loop re-observation, the error of that keyframe's initial value (odometry,
or the front-end's PnP pose) and of its estimate after the closing update, and of the fused output just before
and just after it (the same instants are read from the ``off`` run too). JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from fgslam.backend.loop import LoopIsam2Fusion
from fgslam.backend.smart import run_estimator_with
from fgslam.eval.metrics import trajectory_metrics
from fgslam.io.logformat import LogReader
from fgslam.types import Trajectory


def ensure_log(logs: Path, scenario: str, seed: int) -> Path:
    out = logs / f"{scenario}-{seed}"
    if not (out / "meta.yaml").exists():
        from fgslam.sim.scenarios import get_scenario
        from fgslam.sim.simulate import simulate

        simulate(get_scenario(scenario), out, seed=seed)
    return out


def error_at(traj: Trajectory, gt: Trajectory, t_ns: int, after: bool) -> tuple[int, float]:
    """Position error of the output sample just before (``after=False``: last with t < t_ns) or just after
    (first with t > t_ns) ``t_ns``, against the ground truth interpolated there."""
    i = int(np.searchsorted(traj.t_ns, t_ns, side="right" if after else "left")) - (0 if after else 1)
    i = int(np.clip(i, 0, len(traj) - 1))
    t = int(traj.t_ns[i])
    g = np.array([np.interp(t, gt.t_ns, gt.positions_m[:, k]) for k in range(3)])
    return t, float(np.linalg.norm(traj.positions_m[i] - g))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=Path, default=Path("runs/loop_closure"))
    ap.add_argument("--scenario", default="square-loop-4m")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    log = ensure_log(args.logs, args.scenario, args.seed)
    reader = LogReader(log)
    gt = reader.ground_truth()
    runs = {}
    for mode in ("off", "verified", "all"):
        def factory(K, T, b, T0=None, mode=mode):  # noqa: ANN001, ANN202
            return LoopIsam2Fusion(K, T, b, T0, mode=mode)

        est, wall_s = run_estimator_with(LogReader(log), factory)
        runs[mode] = est
        print(f"{mode}: {est.stats()}", file=sys.stderr, flush=True)
    out: dict[str, object] = {"log": str(log), "scenario": args.scenario, "seed": args.seed, "modes": {}}
    off_traj = runs["off"].trajectory()
    frontend_loop_merged = runs["all"].frontend.loop_merged_tracks
    for mode, est in runs.items():
        f = est.fusion
        traj = f.trajectory()
        m = trajectory_metrics(traj, gt)
        kf = trajectory_metrics(f.keyframes(), gt)
        st = f.stats()
        res: dict[str, object] = {
            "ate_rmse_m": m["ate_rmse_m"], "ate_rmse_se3_m": m["ate_rmse_se3_m"],
            "final_position_error_m": m["final_position_error_m"], "drift_percent": m["drift_percent"],
            "keyframes_ate_rmse_m": kf["ate_rmse_m"], "keyframes_final_error_m": kf["final_position_error_m"],
            "update_ms_p50": st["update_ms_p50"], "update_ms_p99": st["update_ms_p99"],
            "loop_keyframes": st["loop_keyframes"], "loop_reobserved": st["loop_reobserved"],
            "loop_kept": st["loop_kept"], "rekeyed_landmarks": st["loop_rekeyed_landmarks"],
            "pnp_checks": [{k: v for k, v in e.items() if not k.startswith("T_")} for e in f.loop_events
                           if "verified" in e],
            "recoveries": st["recoveries"]}
        closures = [e for e in f.loop_events if e["kept"] > 0]
        if closures:
            t_c = int(closures[0]["t_ns"])
            tb, eb = error_at(traj, gt, t_c, after=False)
            ta, ea = error_at(traj, gt, t_c, after=True)
            g = np.array([np.interp(t_c, gt.t_ns, gt.positions_m[:, k]) for k in range(3)])
            kf_err = {f"keyframe_error_{w}_m": float(np.linalg.norm(closures[0][f"T_{w}"][:3, 3] - g))
                      for w in ("before", "after") if f"T_{w}" in closures[0]}
            res["first_closure"] = {"t_s": (t_c - int(traj.t_ns[0])) / 1e9, "kept": closures[0]["kept"], **kf_err,
                                    "error_before_m": eb, "error_after_m": ea,
                                    "off_error_before_m": error_at(off_traj, gt, t_c, after=False)[1],
                                    "off_error_after_m": error_at(off_traj, gt, t_c, after=True)[1],
                                    "before_t_s": (tb - int(traj.t_ns[0])) / 1e9,
                                    "after_t_s": (ta - int(traj.t_ns[0])) / 1e9}
        out["modes"][mode] = res  # type: ignore[index]
    out["frontend_loop_merged_tracks"] = frontend_loop_merged
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
