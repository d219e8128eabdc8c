"""Accuracy of ``fgslam calibrate`` on the rendered checkerboard videos of known lenses; prints JSON.

For each lens (radtan: strong barrel distortion; fisheye: equidistant) a seeded video is rendered
(:func:`fgslam.sim.checkerboard.checkerboard_video`), written as PNGs into ``--work`` and calibrated through the
same code as the command; the error of fx, fy, cx, cy (% of the truth), the RMS (px) and the views used.

    python3 benchmarks/calibrate_sim.py [--work DIR] [--seed 0] [--key-poses 12] [--frames-between 3]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2

from fgslam.frontend.calibrate import run_calibration
from fgslam.sim.checkerboard import FISHEYE_CAMERA, RADTAN_CAMERA, checkerboard_video


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--key-poses", type=int, default=12)
    ap.add_argument("--frames-between", type=int, default=3)
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="fgslam-calib-"))
    out = {}
    for model, cam in (("radtan", RADTAN_CAMERA), ("fisheye", FISHEYE_CAMERA)):
        t0 = time.perf_counter()
        video = checkerboard_video(cam, key_poses=args.key_poses, frames_between=args.frames_between, seed=args.seed)
        folder = work / model / "frames"
        folder.mkdir(parents=True, exist_ok=True)
        for k, frame in enumerate(video.frames):
            cv2.imwrite(str(folder / f"frame{k:04d}.png"), frame)
        t1 = time.perf_counter()
        res = run_calibration(folder, work / model / "calib", video.board, video.square_m, model)
        t2 = time.perf_counter()
        p, i = res.report["parameters"], cam.intrinsics
        out[model] = {
            "error_pct": {k: 100.0 * (p[f"{k}_px"] - getattr(i, k)) / getattr(i, k) for k in ("fx", "fy", "cx", "cy")},
            "rms_px": res.report["rms_px"], "frames": res.report["frames"], "coverage": res.report["coverage"],
            "distortion_true": list(i.distortion[: 4 if model == "fisheye" else 5]), "distortion": p["distortion"],
            "std": res.report["std"], "render_s": t1 - t0, "calibrate_s": t2 - t1, "out": str(work / model / "calib"),
        }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
