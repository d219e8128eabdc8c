"""Figures of the foundation issue: simulator timing, log rates, renderer geometry, navdata drift.

    python benchmarks/foundation.py --out results/foundation.json [--seed 0] [--scenarios all]

For each scenario: the time to simulate it. On ``translate-y-2m``: the ground-truth path length, the image
count and navdata rate against the declared rates, and the renderer's geometry — the floor homography between
frame pairs computed from ground-truth poses, intrinsics and ``T_body_cam`` against the one estimated from the
images (ORB + RANSAC), as the mean transfer error over a pixel grid. On ``translate-y-2m`` and ``fixed-81cm``:
the drift of integrated navdata from ground truth.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from fgslam.backend.dead_reckoning import integrate_navdata
from fgslam.config import SimConfig
from fgslam.geometry import euler_from_rot, image_to_image_floor_homography, rot_from_quat_wxyz
from fgslam.io.logformat import LogReader
from fgslam.sim.scenarios import SCENARIOS, get_scenario
from fgslam.sim.simulate import simulate
from fgslam.types import Sensor


def gt_pose_at(reader: LogReader, t_ns: int) -> np.ndarray:
    """Ground-truth ``T_world_body`` interpolated (linear position, nearest-sample attitude) at ``t_ns``."""
    gt = reader.ground_truth()
    assert gt is not None
    i = int(np.clip(np.searchsorted(gt.t_ns, t_ns), 1, len(gt) - 1))
    t0, t1 = gt.t_ns[i - 1], gt.t_ns[i]
    a = (t_ns - t0) / (t1 - t0)
    p = (1 - a) * gt.positions_m[i - 1] + a * gt.positions_m[i]
    q = gt.quats_wxyz[i - 1] if a < 0.5 else gt.quats_wxyz[i]
    T = np.eye(4)
    T[:3, :3] = rot_from_quat_wxyz(q)
    T[:3, 3] = p
    return T


def homography_error_px(reader: LogReader, i: int, j: int) -> dict[str, float]:
    """Mean/max transfer error (px) between the ground-truth and the ORB+RANSAC homography of frames i, j."""
    cam = reader.meta.camera
    assert cam is not None
    files = reader.image_files()
    t = reader.times(Sensor.CAMERA)
    img1 = reader.read_image(files[i])
    img2 = reader.read_image(files[j])
    T_bc = reader.meta.T_body_cam
    H_gt = image_to_image_floor_homography(cam.K, gt_pose_at(reader, int(t[i])) @ T_bc,
                                           gt_pose_at(reader, int(t[j])) @ T_bc)
    orb = cv2.ORB_create(nfeatures=2000)
    k1, d1 = orb.detectAndCompute(img1, None)
    k2, d2 = orb.detectAndCompute(img2, None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d1, d2)
    p1 = np.float32([k1[m.queryIdx].pt for m in matches])
    p2 = np.float32([k2[m.trainIdx].pt for m in matches])
    H_est, inl = cv2.findHomography(p1, p2, cv2.RANSAC, 2.0)
    # transfer error over a grid of the first image's pixels that land inside the second image
    u, v = np.meshgrid(np.linspace(0, cam.width - 1, 33), np.linspace(0, cam.height - 1, 19))
    pts = np.column_stack([u.ravel(), v.ravel(), np.ones(u.size)])
    a = pts @ H_gt.T
    a = a[:, :2] / a[:, 2:]
    b = pts @ H_est.T
    b = b[:, :2] / b[:, 2:]
    inside = (a[:, 0] >= 0) & (a[:, 0] < cam.width) & (a[:, 1] >= 0) & (a[:, 1] < cam.height)
    err = np.linalg.norm(a[inside] - b[inside], axis=1)
    # sub-pixel check: corners of image 1 tracked by LK into image 2, against where H_gt puts them
    c1 = cv2.goodFeaturesToTrack(img1, 800, 0.01, 8).reshape(-1, 2).astype(np.float32)
    c2_gt = cv2.perspectiveTransform(c1[None], H_gt)[0].astype(np.float32)
    c2, st, _ = cv2.calcOpticalFlowPyrLK(img1, img2, c1, c2_gt.copy(), winSize=(21, 21),
                                         flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    ok = st.ravel() == 1
    klt = np.linalg.norm(c2[ok] - c2_gt[ok], axis=1)
    return {"frames": [i, j], "matches": len(matches), "inliers": int(inl.sum()),
            "overlap_points": int(inside.sum()), "mean_px": float(err.mean()), "max_px": float(err.max()),
            "klt_tracked": int(ok.sum()), "klt_residual_median_px": float(np.median(klt))}


def navdata_drift(reader: LogReader) -> dict[str, float]:
    """Integrate navdata from the true start pose and compare to ground truth at the navdata times."""
    gt = reader.ground_truth()
    assert gt is not None
    t = reader.times(Sensor.NAVDATA)
    nav = reader.values(Sensor.NAVDATA)
    T0 = gt_pose_at(reader, int(t[0]))
    yaw0 = float(euler_from_rot(T0[:3, :3])[2])
    est = integrate_navdata(t, nav, p0_m=T0[:3, 3], yaw0_rad=yaw0)
    true = np.array([gt_pose_at(reader, int(tk))[:3, 3] for tk in t])
    err_xy = np.linalg.norm(est[:, :2] - true[:, :2], axis=1)
    return {"final_xy_error_m": float(err_xy[-1]), "max_xy_error_m": float(err_xy.max()),
            "duration_s": float((t[-1] - t[0]) / 1e9)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results/foundation.json"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenarios", default="all", help="comma-separated names, or 'all'")
    ap.add_argument("--keep", type=Path, default=None, help="keep the simulated logs in this folder")
    args = ap.parse_args()
    names = list(SCENARIOS) if args.scenarios == "all" else args.scenarios.split(",")
    tmp = Path(tempfile.mkdtemp(prefix="fgslam-bench-")) if args.keep is None else args.keep
    results: dict[str, object] = {"seed": args.seed, "scenarios": {}}
    for name in names:
        sc = get_scenario(name)
        out = tmp / name
        t0 = time.perf_counter()
        res = simulate(sc, out, seed=args.seed, config=SimConfig(), overwrite=True)
        wall = time.perf_counter() - t0
        reader = LogReader(out)
        summary = reader.summary()
        entry: dict[str, object] = {
            "duration_s": res.duration_s, "simulate_s": wall, "frames": res.frames,
            "render_ms_mean": res.render_ms_mean,
            "streams": {k: {"count": v["count"], "rate_hz": v["rate_hz"], "declared_rate_hz": v["declared_rate_hz"]}
                        for k, v in summary["streams"].items()},
            "groundtruth_path_length_m": summary.get("groundtruth_path_length_m"),
        }
        if name in ("translate-y-2m", "fixed-81cm", "translate-x-2m", "back-and-forth-y-2m", "hover-60s"):
            entry["navdata_drift"] = navdata_drift(reader)
        if name == "translate-y-2m":
            n = len(reader.image_files())
            pairs = [(0, 5), (n // 3, n // 3 + 6), (n // 2, n // 2 + 4), (n - 12, n - 6)]
            entry["homography"] = [homography_error_px(reader, i, j) for i, j in pairs]
            cam_rate = reader.meta.rates_hz["cam0"]
            entry["expected_frames"] = int(np.floor(res.duration_s * cam_rate + 1e-9)) + 1
        results["scenarios"][name] = entry  # type: ignore[index]
        drift = entry.get("navdata_drift", {})
        print(f"{name:22s} {res.duration_s:5.1f} s flight  simulate {wall:6.2f} s  frames {res.frames:4d}  "
              f"render {res.render_ms_mean:5.1f} ms"
              + (f"  navdata drift final {drift['final_xy_error_m']*100:5.1f} cm" if drift else ""), flush=True)
    ty = results["scenarios"].get("translate-y-2m")  # type: ignore[attr-defined]
    if ty:
        print(f"translate-y-2m: path {ty['groundtruth_path_length_m']:.4f} m, frames {ty['frames']} "
              f"(expected {ty['expected_frames']}), navdata {ty['streams']['navdata']['rate_hz']:.2f} Hz")
        for h in ty["homography"]:
            print(f"  homography frames {h['frames']}: mean {h['mean_px']:.3f} px, max {h['max_px']:.3f} px, "
                  f"{h['inliers']}/{h['matches']} inliers; KLT residual median {h['klt_residual_median_px']:.3f} px")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
