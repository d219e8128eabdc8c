"""COLMAP as a peer on real images: pycolmap's incremental SfM and fgslam on the same EuRoC frames (issue 22).

    python benchmarks/colmap_peer.py --out runs/colmap-peer [--dataset ../shared/datasets/euroc_v101_moving_90]
        [--matcher sequential|exhaustive] [--method isam2-imu]

COLMAP side (pycolmap): SIFT features on the CPU with the dataset's own camera (``OPENCV`` model, the
``sensor.yaml`` intrinsics and radtan coefficients, held fixed in the bundle adjustment), sequential (or exhaustive)
matching, incremental mapping; the largest model is scored. fgslam side: its bundle adjustment on the frames alone
(``fgslam.frontend.sfm``: KLT tracks, a two-view start, PnP, GTSAM), and ``fgslam replay LOG --method METHOD`` on
the recording read as it is. Both are scored on the *camera centres* at the image times against
the ground truth's (body poses moved by ``T_body_cam``), Sim(3)-aligned (a monocular model has no scale of its
own), with evo's Umeyama alignment; printed side by side with the wall times, written to ``OUT/colmap_peer.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATASET = ROOT.parent / "shared" / "datasets" / "euroc_v101_moving_90"


def camera_poses(gt: Any, t_ns: np.ndarray, T_body_cam: np.ndarray) -> Any:
    """The camera poses of the body trajectory ``gt`` at ``t_ns`` (inside its span): body pose times ``T_body_cam``."""
    from fgslam.eval.metrics import interpolate
    from fgslam.geometry import quat_wxyz_from_rot, rot_from_quat_wxyz
    from fgslam.types import Trajectory

    g = interpolate(gt, t_ns)
    pos, quats = [], []
    for p, q in zip(g.positions_m, g.quats_wxyz, strict=True):
        R = rot_from_quat_wxyz(q)
        pos.append(p + R @ T_body_cam[:3, 3])
        quats.append(quat_wxyz_from_rot(R @ T_body_cam[:3, :3]))
    return Trajectory(np.asarray(t_ns, dtype=np.int64), np.array(pos), np.array(quats), name="groundtruth camera")


def sim3_ate(est: Any, gt_cam: Any) -> dict[str, float]:
    """Sim(3)-aligned ATE (m) of camera centres against the truth's at the same stamps, and the fitted scale."""
    from fgslam.eval.metrics import ape_statistics

    s = ape_statistics(est, gt_cam, "sim3")
    return {"ate_rmse_sim3_m": s["rmse"], "ate_max_sim3_m": s["max"], "sim3_scale": s.get("scale")}


def run_colmap(images: list[tuple[int, Path]], camera: Any, work: Path, matcher: str) -> dict[str, Any]:
    """pycolmap SfM on ``images`` ((t_ns, png) pairs) with the camera fixed; the camera-centre trajectory."""
    import pycolmap

    from fgslam.geometry import quat_wxyz_from_rot
    from fgslam.types import Trajectory

    img_dir, db, sparse = work / "images", work / "database.db", work / "sparse"
    shutil.rmtree(work, ignore_errors=True)
    img_dir.mkdir(parents=True)
    sparse.mkdir()
    by_name = {}
    for t_ns, f in images:
        name = f"{t_ns}.png"
        shutil.copyfile(f, img_dir / name)
        by_name[name] = t_ns
    k = list(camera.distortion) + [0.0] * 4
    params = [camera.fx, camera.fy, camera.cx, camera.cy, k[0], k[1], k[2], k[3]]
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "OPENCV"
    reader.camera_params = ",".join(f"{v:.10g}" for v in params)
    t0 = time.perf_counter()
    pycolmap.extract_features(db, img_dir, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              device=pycolmap.Device.cpu)
    t1 = time.perf_counter()
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_sequential(db, device=pycolmap.Device.cpu)
    t2 = time.perf_counter()
    opts = pycolmap.IncrementalPipelineOptions()
    # the camera is calibrated: the bundle adjustment keeps it (as fgslam does)
    for name in ("ba_refine_focal_length", "ba_refine_principal_point", "ba_refine_extra_params"):
        if hasattr(opts, name):
            setattr(opts, name, False)
    models = pycolmap.incremental_mapping(db, img_dir, sparse, options=opts)
    t3 = time.perf_counter()
    out: dict[str, Any] = {"extract_s": t1 - t0, "match_s": t2 - t1, "map_s": t3 - t2, "wall_s": t3 - t0,
                           "models": len(models), "images": len(images)}
    if not models:
        out["registered"] = 0
        return out
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    rows = []
    for img in rec.images.values():
        if hasattr(img, "has_pose") and not img.has_pose:
            continue
        cfw = img.cam_from_world() if callable(img.cam_from_world) else img.cam_from_world
        wfc = cfw.inverse()
        R = np.asarray(wfc.rotation.matrix())
        rows.append((by_name[img.name], np.asarray(wfc.translation, dtype=float), quat_wxyz_from_rot(R)))
    rows.sort(key=lambda r: r[0])
    out["registered"] = len(rows)
    out["points"] = len(rec.points3D)
    out["mean_reprojection_error_px"] = float(rec.compute_mean_reprojection_error())
    out["trajectory"] = Trajectory(np.array([r[0] for r in rows], dtype=np.int64), np.array([r[1] for r in rows]),
                                   np.array([r[2] for r in rows]), name="colmap")
    return out


def run_fgslam(log: Path, work: Path, method: str) -> dict[str, Any]:
    """``fgslam replay`` of the converted log; its body trajectory (moved to the camera by the caller)."""
    from fgslam.backend.run import replay
    from fgslam.config import Config

    shutil.rmtree(work, ignore_errors=True)
    t0 = time.perf_counter()
    res = replay(log, method, work, Config())
    wall = time.perf_counter() - t0
    m = res.metrics
    return {"wall_s": wall, "frames": m.get("frames"), "frames_tracked": m.get("frames_tracked"),
            "landmarks": m.get("landmarks"), "ate_rmse_se3_body_m": m.get("ate_rmse_se3_m"),
            "trajectory": res.trajectory}


def run_fgslam_sfm(frames: list[tuple[int, Path]], camera: Any) -> dict[str, Any]:
    """fgslam's bundle adjustment on the frames alone (``fgslam.frontend.sfm``: KLT, two-view start, PnP, GTSAM)."""
    import cv2

    from fgslam.frontend.camera import CameraModel
    from fgslam.frontend.sfm import incremental_sfm
    from fgslam.geometry import quat_wxyz_from_rot
    from fgslam.types import Trajectory

    t0 = time.perf_counter()
    images = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for _, f in frames]
    res = incremental_sfm(images, CameraModel.from_intrinsics(camera))
    wall = time.perf_counter() - t0
    rows = [(t, T) for (t, _), T in zip(frames, res.T_world_cam, strict=True) if T is not None]
    traj = Trajectory(np.array([t for t, _ in rows], dtype=np.int64), np.array([T[:3, 3] for _, T in rows]),
                      np.array([quat_wxyz_from_rot(T[:3, :3]) for _, T in rows]), name="fgslam sfm")
    return {"wall_s": wall, "images": len(frames), "registered": res.registered, "points": len(res.points_m),
            "observations": res.observations, "rms_px_before_ba": res.rms_px_before,
            "rms_px_after_ba": res.rms_px_after, "init_pair": list(res.init_pair), "trajectory": traj}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--matcher", choices=("sequential", "exhaustive"), default="sequential")
    ap.add_argument("--method", default="isam2-imu", help="fgslam's method (fgslam replay --method)")
    a = ap.parse_args(argv)

    from fgslam.eval.metrics import interpolate
    from fgslam.io.convert import convert
    from fgslam.io.logformat import LogReader
    from fgslam.types import Trajectory

    a.out.mkdir(parents=True, exist_ok=True)
    log = a.out / "log"
    convert(a.dataset, log, overwrite=True)  # the recording read as it is (fgslam convert)
    reader = LogReader(log)
    gt, camera, T_bc = reader.ground_truth(), reader.meta.camera, np.asarray(reader.meta.T_body_cam, dtype=float)
    if gt is None or camera is None:
        print(f"{a.dataset}: needs a camera and ground truth", file=sys.stderr)
        return 2
    frames = sorted((int(f.stem), f) for f in (log / "cam0" / "data").glob("*.png"))
    a.out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, Any]] = {}

    col = run_colmap(frames, camera, a.out / "colmap", a.matcher)
    sfm = run_fgslam_sfm(frames, camera)
    fg = run_fgslam(log, a.out / "fgslam", a.method)
    for name, r, is_body in (("colmap", col, False), ("fgslam sfm + BA", sfm, False),
                             (f"fgslam {a.method}", fg, True)):
        traj = r.pop("trajectory", None)
        row = dict(r)
        if traj is not None and len(traj) >= 2 and is_body:
            # fgslam's poses are the body's, at its output rate: the camera's at the frame times
            t = np.array([t for t, _ in frames if traj.t_ns[0] <= t <= traj.t_ns[-1]], dtype=np.int64)
            traj = camera_poses(interpolate(traj, t), t, T_bc) if len(t) else None
        if traj is not None and len(traj):
            inside = (traj.t_ns >= gt.t_ns[0]) & (traj.t_ns <= gt.t_ns[-1])
            if inside.sum() >= 3:
                est = Trajectory(traj.t_ns[inside], traj.positions_m[inside], traj.quats_wxyz[inside])
                row.update(sim3_ate(est, camera_poses(gt, est.t_ns, T_bc)))
                row["poses_scored"] = int(inside.sum())
        results[name] = row

    (a.out / "colmap_peer.json").write_text(json.dumps(results, indent=2, default=float))
    print(f"{a.dataset.name}: {len(frames)} frames, Sim(3)-aligned ATE of the camera centres")
    print(f"{'':24s} {'ATE (m)':>9s} {'scale':>7s} {'scored':>7s} {'wall (s)':>9s}")
    for name, r in results.items():
        ate = r.get("ate_rmse_sim3_m")
        sc = r.get("sim3_scale")
        ate_s = f"{ate:.4f}" if ate is not None else "-"
        sc_s = f"{sc:.3f}" if sc is not None else "-"
        print(f"{name:24s} {ate_s:>9s} {sc_s:>7s} {r.get('poses_scored', 0):>7d} {r['wall_s']:>9.1f}")
    print(f"wrote {a.out / 'colmap_peer.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
