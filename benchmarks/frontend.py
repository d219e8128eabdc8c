"""Front-end figures for the issue-3 report, printed as JSON.

ORB+KLT and SIFT+KLT time per frame on one core (translate-y-2m), tracking loss and recovery on texture-gap,
target masking and target position error on moving-target, tracks and time per frame on the EuRoC and KITTI
samples. Usage: ``python3 benchmarks/frontend.py [--logs DIR] [--datasets DIR] [--out results/frontend.json]``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fgslam.frontend import CameraModel, Frontend, FrontendConfig
from fgslam.frontend.target import points_in_polygon
from fgslam.frontend.track_log import TrackRun, iter_log_frames, make_predictor, run_log
from fgslam.geometry import inv_T
from fgslam.io.datasets import EurocCameraReader, KittiOdometryReader
from fgslam.io.logformat import LogReader
from fgslam.sim.scenarios import get_scenario
from fgslam.sim.simulate import simulate
from fgslam.sim.world import World

REPO = Path(__file__).resolve().parents[1]


def sim_log(root: Path, name: str, seed: int = 0) -> Path:
    out = root / f"{name}-{seed}"
    if not (out / "meta.yaml").exists():
        simulate(get_scenario(name), out, seed=seed, overwrite=True)
    return out


def ms_stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"ms_p50": round(float(np.median(a)), 2), "ms_p95": round(float(np.percentile(a, 95)), 2),
            "ms_max": round(float(a.max()), 2), "ms_mean": round(float(a.mean()), 2)}


def pose_errors(run: TrackRun, log: Path) -> dict[str, Any]:
    gt = make_predictor(LogReader(log), "groundtruth")
    assert gt is not None
    err = [float(np.linalg.norm(r.pose.T_world_body[:3, 3] - gt(r.t_ns)[:3, 3])) for r in run.results if r.pose]
    return {"pnp_frames": len(err), "pnp_pos_err_median_m": round(float(np.median(err)), 4),
            "pnp_pos_err_final_m": round(err[-1], 4) if err else None}


def timing(log: Path, features: str) -> dict[str, Any]:
    run = run_log(log, FrontendConfig(features=features))
    s = run.summary()
    return {**ms_stats([r.ms for r in run.results]), "frames": s["frames"], "keyframes": s["keyframes"],
            "tracks_per_frame": round(s["tracks_mean"], 1), "landmarks": s["landmarks"], **pose_errors(run, log)}


def texture_gap(log: Path, prediction: str) -> dict[str, Any]:
    run = run_log(log, FrontendConfig(), prediction=prediction)
    states = [r.state.value for r in run.results]
    lost = [i for i, s in enumerate(states) if s == "lost"]
    rec = [i for i, s in enumerate(states) if s in ("relocalised", "reinitialised")]
    gt = make_predictor(LogReader(log), "groundtruth")
    out: dict[str, Any] = {"prediction": prediction, "states": run.summary()["states"],
                           "first_lost_frame": lost[0] if lost else None, "last_lost_frame": lost[-1] if lost else None,
                           "recovery": [{"frame": i, "state": states[i], "t_s": round(run.results[i].t_ns / 1e9, 3),
                                         "pnp_inliers": run.results[i].pose.n_inliers,  # type: ignore[union-attr]
                                         "pos_err_m": round(float(np.linalg.norm(
                                             run.results[i].pose.T_world_body[:3, 3]  # type: ignore[union-attr]
                                             - gt(run.results[i].t_ns)[:3, 3])), 4)} for i in rec],  # type: ignore[index]
                           **ms_stats([r.ms for r in run.results])}
    if lost:
        out["ms_while_lost"] = ms_stats([run.results[i].ms for i in lost])
        out["gt_x_m_at_loss"] = round(float(gt(run.results[lost[0]].t_ns)[0, 3]), 3)  # type: ignore[index]
        out["gt_x_m_at_recovery"] = (round(float(gt(run.results[rec[-1]].t_ns)[0, 3]), 3)  # type: ignore[index]
                                     if rec else None)
    after = [i for i in range(lost[-1] + 1, len(states))] if lost else []
    out["ok_after_recovery_fraction"] = (round(sum(states[i] in ("ok", "relocalised", "reinitialised")
                                                   for i in after) / len(after), 3) if after else None)
    out.update(pose_errors(run, log))
    return out


def moving_target(log: Path) -> dict[str, Any]:
    reader = LogReader(log)
    cam = CameraModel.from_intrinsics(reader.meta.camera)  # type: ignore[arg-type]
    gt = make_predictor(reader, "groundtruth")
    world = World(get_scenario("moving-target").world, 0, (-1.0, 1.0, -1.0, 1.0))
    tt, tv = reader.target_poses()  # type: ignore[misc]

    def on_target(results: list) -> tuple[int, list[np.ndarray]]:
        n = 0
        polys = []
        for r in results:
            T_cam_world = inv_T(gt(r.t_ns) @ reader.meta.T_body_cam)  # type: ignore[operator]
            c = world.target_corners_world(r.t_ns / 1e9)
            uv, _ = cam.project(c @ T_cam_world[:3, :3].T + T_cam_world[:3, 3])
            polys.append(uv)
            n += int(points_in_polygon(r.tracks_uv_px, uv, 0.0).sum())
        return n, polys

    masked = run_log(log, FrontendConfig())
    kept, polys = on_target(masked.results)
    # The same front-end without the target image: how many of its features sit on the target.
    reader2 = LogReader(log)
    fe = Frontend(cam, reader2.meta.T_body_cam, FrontendConfig())
    plain_results = [fe.track(t, img, gt(t), alt) for t, img, alt in iter_log_frames(reader2)]  # type: ignore[misc]
    unmasked, _ = on_target(plain_results)
    detected = [r for r in masked.results if r.target is not None]
    err = []
    for r in detected:
        if r.target.pose_floor is None:
            continue
        i = min(int(np.searchsorted(tt, r.t_ns)), len(tt) - 1)
        err.append(float(np.hypot(r.target.pose_floor[0] - tv[i, 0], r.target.pose_floor[1] - tv[i, 1])))
    return {
        "frames": len(masked.results),
        "frames_target_found": len(detected),
        "frames_target_by_descriptors": sum(not r.target.held for r in detected),
        "features_on_target_without_masking": unmasked,
        "features_on_target_with_masking": kept,
        "fraction_removed": round(1.0 - kept / unmasked, 4) if unmasked else None,
        "target_pos_err_median_m": round(float(np.median(err)), 4) if err else None,
        "target_pos_err_p95_m": round(float(np.percentile(err, 95)), 4) if err else None,
        **ms_stats([r.ms for r in masked.results]),
        **pose_errors(masked, log),
    }


def dataset_run(reader: EurocCameraReader | KittiOdometryReader, features: str = "orb") -> dict[str, Any]:
    fe = Frontend(reader.camera, reader.T_body_cam, FrontendConfig(features=features))
    res = [fe.track(m.t_ns, m.data.image) for m in reader.stream()]  # type: ignore[union-attr]
    tracks = [len(r.track_ids) for r in res[1:]]
    carried = [r.n_tracked for r in res[1:]]
    return {"frames": len(res), "size": [reader.camera.width, reader.camera.height],
            "tracks_per_frame_mean": round(float(np.mean(tracks)), 1), "tracks_per_frame_min": int(np.min(tracks)),
            "tracked_from_previous_mean": round(float(np.mean(carried)), 1),
            "redetections": sum(r.n_new > 0 for r in res[1:]), **ms_stats([r.ms for r in res[1:]])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--logs", type=Path, default=None, help="Folder to cache simulated logs in.")
    ap.add_argument("--datasets", type=Path, default=REPO.parent / "shared" / "datasets")
    ap.add_argument("--out", type=Path, default=None, help="Also write the JSON here.")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    root = args.logs or Path(tempfile.mkdtemp(prefix="fgslam-frontend-bench-"))
    root.mkdir(parents=True, exist_ok=True)
    ty = sim_log(root, "translate-y-2m")
    gap = sim_log(root, "texture-gap")
    tgt = sim_log(root, "moving-target")
    figures: dict[str, Any] = {
        "threads": 1,
        "translate-y-2m": {"orb_klt": timing(ty, "orb"), "sift_klt": timing(ty, "sift")},
        "texture-gap": {"groundtruth_prediction": texture_gap(gap, "groundtruth"),
                        "navdata_prediction": texture_gap(gap, "navdata")},
        "moving-target": moving_target(tgt),
        "euroc_v101_micro": dataset_run(EurocCameraReader(args.datasets / "euroc_v101_micro")),
        "kitti_sequence_1": dataset_run(KittiOdometryReader(args.datasets / "kitti_mono_snippets/KITTI_sequence_1")),
        "kitti_sequence_2": dataset_run(KittiOdometryReader(args.datasets / "kitti_mono_snippets/KITTI_sequence_2")),
    }
    text = json.dumps(figures, indent=2)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
