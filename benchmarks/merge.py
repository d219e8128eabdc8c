"""Several flights, one map (issue #26): merge 3 overlapping simulated flights, reject a far one, relocalise a 4th.

    python benchmarks/merge.py [--work DIR] [--world-seed 0] [--set tuning|report] [--json OUT]

All flights fly over one world (``fgslam simulate --world-seed``) from starts the estimator is not told
(``--start X,Y,YAW``); their ground truth is in that world's frame. Each is replayed alone
(``fgslam replay --method isam2``, its own map in its own estimate frame), then

1. ``fgslam merge`` of the 3 overlapping flights and a far one (no overlap): which pairs verify, which map is not
   merged (exit code 3);
2. relative start poses: the first keyframe of each flight relative to the first flight's, merged map against
   ground truth (cm, deg);
3. the merged map's keyframes (all flights) against ground truth, one SE(3) alignment (Umeyama): RMSE;
4. ``fgslam merge`` of the first flight and the far one alone: nothing merged;
5. a 4th flight: ``fgslam replay --map MERGED``: when it relocalised, its ATE (SE(3)-aligned, as alone) and in the
   merged frame (the world placed on it by step 3's alignment, no alignment of its own), against its ATE alone and
   relocalised in the first flight's map alone;
6. the 4th flight with ``--update-map``: the grown map (4 flights) against ground truth, as in step 3.

Two sets of flights: ``tuning`` (the starts the verification's thresholds were chosen on) and ``report`` (other
starts, other sensor seeds): report figures on the one you did not tune on. Prints one JSON document.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

# (name, scenario, start x,y,yaw_deg, sensor seed); the last but one is the relocalised 4th flight, the last the far one
FLIGHT_SETS: dict[str, list[tuple[str, str, str, int]]] = {
    "tuning": [
        ("f1", "translate-x-2m", "0,0,0", 1),
        ("f2", "translate-x-2m", "1.3,0.35,25", 2),
        ("f3", "translate-y-2m", "1.0,-0.8,-20", 3),
        ("f4", "translate-x-2m", "0.4,0.25,10", 4),
        ("far", "translate-x-2m", "0,6,0", 5),
    ],
    "report": [
        ("g1", "translate-x-2m", "0.5,-0.2,10", 11),
        ("g2", "translate-y-2m", "1.6,-0.7,-30", 12),
        ("g3", "translate-x-2m", "0.9,0.6,-15", 13),
        ("g4", "translate-x-2m", "1.2,-0.1,40", 14),
        ("gfar", "translate-y-2m", "-5,-5,90", 15),
    ],
}


def fgslam(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "fgslam.cli", *args], capture_output=True, text=True, check=False)


def _T(p: np.ndarray) -> np.ndarray:
    from fgslam.geometry import make_T, rot_from_quat_wxyz

    return make_T(rot_from_quat_wxyz(p[3:7]), p[:3])


def ground_truth(log: Path):  # -> Trajectory
    from fgslam.types import Trajectory

    a = np.loadtxt(log / "groundtruth.csv", delimiter=",", skiprows=1)
    return Trajectory(a[:, 0].astype(np.int64), a[:, 1:4], a[:, 4:8])


def footprint_cells(log: Path, cell_m: float = 0.02) -> set[tuple[int, int]]:
    """Floor cells (``cell_m`` squares) the bottom camera saw along the flight's ground truth (every 10th sample):
    the pixel grid's rays from the true camera, cut with the floor z = 0."""
    import yaml

    from fgslam.geometry import make_T, rot_from_quat_wxyz

    meta = yaml.safe_load((log / "meta.yaml").read_text())
    cam = meta["camera"]
    T_bc = np.asarray(meta["T_body_cam"], dtype=float)
    u, v = np.meshgrid(np.linspace(0, cam["width"], 33), np.linspace(0, cam["height"], 19))
    rays = np.stack([(u.ravel() - cam["cx"]) / cam["fx"], (v.ravel() - cam["cy"]) / cam["fy"],
                     np.ones(u.size)], axis=1)
    a = np.loadtxt(log / "groundtruth.csv", delimiter=",", skiprows=1)[::10]
    cells: set[tuple[int, int]] = set()
    for row in a:
        T_wc = make_T(rot_from_quat_wxyz(row[4:8]), row[1:4]) @ T_bc
        d = rays @ T_wc[:3, :3].T
        s = -T_wc[2, 3] / d[:, 2]
        p = T_wc[:3, 3] + s[:, None] * d
        xs = np.arange(np.floor(p[:, 0].min() / cell_m), np.ceil(p[:, 0].max() / cell_m))
        ys = np.arange(np.floor(p[:, 1].min() / cell_m), np.ceil(p[:, 1].max() / cell_m))
        # the footprint is a convex quadrilateral: keep the grid cells inside its corners' hull
        import cv2

        hull = cv2.convexHull((p[:, :2] / cell_m).astype(np.float32))
        for x in xs:
            for y in ys:
                if cv2.pointPolygonTest(hull, (float(x + 0.5), float(y + 0.5)), False) >= 0:
                    cells.add((int(x), int(y)))
    return cells


def keyframe_rmse(m, gts) -> dict:  # noqa: ANN001 (MapData, {flight: Trajectory})
    """RMSE (cm) of a map's keyframe positions, all flights at once, after one SE(3) alignment (Umeyama) to the
    ground truth; per flight too; ``R``, ``t``: the alignment (merged frame -> world)."""
    from fgslam.eval.metrics import _kabsch_umeyama, interpolate

    flight_of = np.asarray(m.flight_of_keyframes())
    est_p, gt_p = [], []
    for n in m.flights():
        rows = np.flatnonzero(flight_of == n)
        est_p.append(m.keyframe_poses[rows, :3])
        gt_p.append(interpolate(gts[n], m.keyframe_t_ns[rows]).positions_m)
    ep, gp = np.concatenate(est_p), np.concatenate(gt_p)
    R, t, _ = _kabsch_umeyama(ep, gp, with_scale=False)
    res = np.linalg.norm(ep @ R.T + t - gp, axis=1)
    per, k = {}, 0
    for n, e in zip(m.flights(), est_p, strict=True):
        per[n] = 100 * float(np.sqrt(np.mean(res[k:k + len(e)] ** 2)))
        k += len(e)
    return {"n": len(ep), "rmse_cm": 100 * float(np.sqrt(np.mean(res ** 2))), "max_cm": 100 * float(res.max()),
            "rmse_cm_per_flight": per, "R": R, "t": t}


def rot_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path("runs/merge-bench"))
    ap.add_argument("--world-seed", type=int, default=0)
    ap.add_argument("--set", choices=sorted(FLIGHT_SETS), default="report")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    from fgslam.eval.metrics import interpolate
    from fgslam.io.mapformat import read_map
    from fgslam.io.tum import read_tum

    flights = FLIGHT_SETS[args.set]
    work = args.work / f"{args.set}-w{args.world_seed}"
    work.mkdir(parents=True, exist_ok=True)
    out: dict = {"set": args.set, "world_seed": args.world_seed, "load_avg_start": os.getloadavg(),
                 "flights": {f[0]: {"scenario": f[1], "start": f[2], "seed": f[3]} for f in flights}}
    # simulate and replay each flight alone
    for name, scenario, start, seed in flights:
        log, run = work / name, work / f"run-{name}"
        if not (log / "meta.yaml").exists():
            r = fgslam("simulate", "--scenario", scenario, "--start", start, "--seed", str(seed), "--world-seed",
                       str(args.world_seed), "--out", str(log), "-q")
            if r.returncode:
                sys.exit(r.stderr)
        if not (run / "map" / "meta.yaml").exists():
            r = fgslam("replay", str(log), "--method", "isam2", "--out", str(run), "-q")
            if r.returncode:
                sys.exit(r.stderr)
    merged_names = [f[0] for f in flights[:3]]
    f4, far = flights[3][0], flights[4][0]
    # overlap of the floor seen (ground truth): each flight's share of its floor that another flight saw too
    cells = {n: footprint_cells(work / n) for n, *_ in flights}
    out["overlap_percent"] = {}
    for n, *_ in flights:
        others = set().union(*(cells[o] for o in merged_names if o != n))
        out["overlap_percent"][n] = 100.0 * len(cells[n] & others) / len(cells[n])
    out["overlap_percent_pairs"] = {f"{a}-{b}": 100.0 * len(cells[a] & cells[b]) / min(len(cells[a]), len(cells[b]))
                                    for i, a in enumerate(merged_names) for b in merged_names[i + 1:]}
    merged = work / "merged"
    # 1. merge three overlapping flights and the far one
    t0 = time.perf_counter()
    r = fgslam("merge", *(str(work / f"run-{n}" / "map") for n in [*merged_names, far]), "--out", str(merged),
               "--overwrite", "--json", "-q")
    out["merge_wall_s"] = time.perf_counter() - t0
    out["merge_exit_code"] = r.returncode
    rep = json.loads(r.stdout)
    out["merge"] = {k: rep[k] for k in ("merged", "not_merged", "pairs", "fused_landmarks", "bundle_adjustment",
                                        "keyframes", "landmarks") if k in rep}
    m = read_map(merged)
    gts = {n: ground_truth(work / n) for n, *_ in flights}
    flight_of = np.asarray(m.flight_of_keyframes())
    # 2. relative start poses (first keyframe of each flight, relative to the first flight's)
    est_T, gt_T = {}, {}
    for n in m.flights():
        rows = np.flatnonzero(flight_of == n)
        first = rows[np.argmin(m.keyframe_t_ns[rows])]
        est_T[n] = _T(m.keyframe_poses[first])
        g = interpolate(gts[n], np.array([m.keyframe_t_ns[first]]))
        gt_T[n] = _T(np.concatenate([g.positions_m[0], g.quats_wxyz[0]]))
    ref = m.flights()[0]
    out["relative_start_error"] = {}
    for n in m.flights()[1:]:
        E = np.linalg.inv(est_T[ref]) @ est_T[n]
        G = np.linalg.inv(gt_T[ref]) @ gt_T[n]
        D = np.linalg.inv(G) @ E
        out["relative_start_error"][n] = {"cm": 100 * float(np.linalg.norm(E[:3, 3] - G[:3, 3])),
                                          "deg": rot_deg(D[:3, :3]),
                                          "true_start_relative_m": G[:3, 3].tolist(),
                                          "true_yaw_deg": math.degrees(math.atan2(G[1, 0], G[0, 0]))}
    # 3. merged keyframes against ground truth: one SE(3) alignment for all flights
    score = keyframe_rmse(m, gts)
    R, t = score.pop("R"), score.pop("t")
    out["merged_keyframes"] = score
    # 4. the far flight alone with the first: nothing merged
    r = fgslam("merge", str(work / f"run-{merged_names[0]}" / "map"), str(work / f"run-{far}" / "map"), "--out",
               str(work / "merged-far"), "--overwrite", "--json", "-q")
    rep = json.loads(r.stdout)
    out["non_overlap"] = {"exit_code": r.returncode, "written": rep["out"], "not_merged": rep["not_merged"],
                          "reason": rep["pairs"][0]["reason"]}
    # 5. the 4th flight relocalised in the merged map
    run4 = work / f"run-{f4}-in-merged"
    if run4.exists():
        import shutil

        shutil.rmtree(run4)
    t0 = time.perf_counter()
    r = fgslam("replay", str(work / f4), "--method", "isam2", "--map", str(merged), "--out", str(run4), "-q")
    if r.returncode:
        sys.exit(r.stderr)
    wall = time.perf_counter() - t0
    met = json.loads((run4 / "metrics.json").read_text())
    alone = json.loads((work / f"run-{f4}" / "metrics.json").read_text())
    traj = read_tum(run4 / "trajectory.tum")
    gt4 = gts[f4]
    inside = (traj.t_ns >= gt4.t_ns[0]) & (traj.t_ns <= gt4.t_ns[-1])
    g = interpolate(gt4, traj.t_ns[inside])
    d = np.linalg.norm(traj.positions_m[inside] @ R.T + t - g.positions_m, axis=1)
    out["fourth_flight"] = {
        "relocalised": met.get("relocalised"), "relocalised_at_s": met.get("relocalised_at_s"),
        "relocalise_inliers": met.get("relocalise_inliers"), "map_landmarks_seen": met.get("map_landmarks_seen"),
        "ate_rmse_cm_in_merged_se3": 100 * met["keyframes"]["ate_rmse_se3_m"],
        "ate_rmse_cm_alone_se3": 100 * alone["keyframes"]["ate_rmse_se3_m"],
        "ate_rmse_cm_in_merged_anchored": 100 * met["keyframes"]["ate_rmse_m"],
        "ate_rmse_cm_alone_anchored": 100 * alone["keyframes"]["ate_rmse_m"],
        "output_rmse_cm_in_merged_frame": 100 * float(np.sqrt(np.mean(d ** 2))),
        "replay_wall_s": wall}
    # the same flight relocalised in the first flight's map alone (the single-map relocalisation, for comparison)
    run4s = work / f"run-{f4}-in-{merged_names[0]}"
    if not (run4s / "metrics.json").exists():
        r = fgslam("replay", str(work / f4), "--method", "isam2", "--map", str(work / f"run-{merged_names[0]}" / "map"),
                   "--out", str(run4s), "-q")
        if r.returncode:
            sys.exit(r.stderr)
    single = json.loads((run4s / "metrics.json").read_text())
    out["fourth_flight"].update(
        ate_rmse_cm_in_single_map_se3=100 * single["keyframes"]["ate_rmse_se3_m"],
        ate_rmse_cm_in_single_map_anchored=100 * single["keyframes"]["ate_rmse_m"],
        relocalised_at_s_in_single_map=single.get("relocalised_at_s"))
    # 6. the 4th flight grows the merged map (--update-map): the grown map's keyframes against ground truth
    run4g = work / f"run-{f4}-grown"
    if run4g.exists():
        import shutil

        shutil.rmtree(run4g)
    r = fgslam("replay", str(work / f4), "--method", "isam2", "--map", str(merged), "--update-map", "--out",
               str(run4g), "-q")
    if r.returncode:
        sys.exit(r.stderr)
    grown = read_map(run4g / "map")
    gmet = json.loads((run4g / "metrics.json").read_text())
    out["grown_map"] = {"flights": grown.flights(), "keyframes": int(len(grown.keyframe_index)),
                        "landmarks": int(len(grown.landmark_ids)), "shared_landmarks": gmet.get("map_shared_landmarks"),
                        **{k: v for k, v in keyframe_rmse(grown, gts).items() if k not in ("R", "t")}}
    out["load_avg_end"] = os.getloadavg()
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
