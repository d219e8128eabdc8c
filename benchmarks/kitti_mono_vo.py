"""Monocular visual odometry on the KITTI snippets, scored after a Sim(3) alignment (scale is unobservable).

    python benchmarks/kitti_mono_vo.py [--datasets ../shared/datasets] [--json OUT]

Frame to frame: the front-end's KLT tracks (GFTT corners re-detected below 500), the essential matrix with
RANSAC on undistorted points, ``recoverPose``; translations of unit length are chained in the camera frame.
The trajectory is compared with KITTI's poses by evo's APE after Sim(3) (Umeyama with scale) alignment.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from fgslam.eval.metrics import ape_statistics, associate
from fgslam.frontend.camera import CameraModel
from fgslam.frontend.tracking import KltTracker
from fgslam.geometry import inv_T
from fgslam.io.datasets import KittiReader
from fgslam.io.tum import trajectory_from_poses
from fgslam.types import Sensor


def mono_vo(reader: KittiReader) -> tuple[list[int], list[np.ndarray]]:
    """Chained two-view poses ``T_world_body`` (world = first body frame, unit steps)."""
    cam = CameraModel.from_intrinsics(reader.camera)
    T_bc = reader.T_body_cam
    klt = KltTracker(21, 3, 1.0)
    ts: list[int] = []
    poses: list[np.ndarray] = []
    T_w_c = np.eye(4)
    prev = None
    pts = np.zeros((0, 2), np.float32)
    for m in reader.stream(sensors=(Sensor.CAMERA,)):
        img = m.data.image if m.data.image.ndim == 2 else cv2.cvtColor(m.data.image, cv2.COLOR_BGR2GRAY)
        if prev is not None and len(pts) >= 8:
            nxt, good = klt.track(prev, img, pts)
            p0 = cam.undistort_points(pts[good])
            p1 = cam.undistort_points(nxt[good])
            if len(p0) >= 8:
                E, inl = cv2.findEssentialMat(p0, p1, np.eye(3), cv2.RANSAC, 0.999, 1.0 / cam.focal_px)
                if E is not None and E.shape == (3, 3):
                    _, R, t, _ = cv2.recoverPose(E, p0, p1, np.eye(3), mask=inl)
                    T_c1_c0 = np.eye(4)
                    T_c1_c0[:3, :3], T_c1_c0[:3, 3] = R, t.ravel()
                    T_w_c = T_w_c @ inv_T(T_c1_c0)
            pts = nxt[good].astype(np.float32)
        if len(pts) < 500:
            new = cv2.goodFeaturesToTrack(img, 1500, 0.01, 10)
            if new is not None:
                pts = np.vstack([pts, new.reshape(-1, 2)]).astype(np.float32)
        prev = img
        ts.append(m.t_ns)
        poses.append(T_bc @ T_w_c @ inv_T(T_bc))
    return ts, poses


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "datasets")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    out: dict[str, object] = {}
    for seq in sorted((args.datasets / "kitti_mono_snippets").glob("KITTI_sequence_*")):
        reader = KittiReader(seq)
        gt = reader.ground_truth()
        ts, poses = mono_vo(reader)
        est = trajectory_from_poses(ts, poses, name="mono-vo")
        res = {"frames": len(ts), "gt_path_length_m": gt.path_length_m() if gt is not None else None}
        if gt is not None:
            e, g = associate(est, gt)
            sim3 = ape_statistics(e, g, align="sim3")
            res["ate_rmse_sim3_m"] = sim3["rmse"]
            res["sim3_scale"] = sim3.get("scale")
        out[seq.name] = res
        print(seq.name, json.dumps(res), flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
