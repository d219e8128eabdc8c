"""Visual-inertial estimation on a window that starts in motion: EuRoC moving-90 with its real IMU (issue 22).

    python benchmarks/euroc_vi.py [--dataset ../shared/datasets/euroc_v101_moving_90] [--frames 90] [--out FILE]

fgslam's structure from motion on the frames (``fgslam.frontend.sfm``, up to scale), the linear visual-inertial
alignment (gyro bias, scale, gravity, velocities: ``fgslam.backend.vi_window.vi_align``) and the joint adjustment
of poses, velocities, biases and points with GTSAM's ``CombinedImuFactor`` (``vi_bundle_adjust``). Nothing comes
from the ground truth but the score: the body positions at the frame times against it, SE(3)-aligned (the metric
figure) and Sim(3)-aligned (its scale says how far the IMU's metric scale is off).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATASET = ROOT.parent / "shared" / "datasets" / "euroc_v101_moving_90"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    ap.add_argument("--frames", type=int, default=0, help="the first N frames only (0: all)")
    ap.add_argument("--init-frames", type=int, default=30,
                    help="the visual-inertial alignment uses the first N frames (0: all); the adjustment all")
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    a = ap.parse_args(argv)

    from fgslam.backend.vi_window import extend_window, scale_points, vi_align, vi_bundle_adjust
    from fgslam.drivers import guess_driver, open_driver
    from fgslam.eval.metrics import ape_statistics, interpolate
    from fgslam.frontend.camera import CameraModel
    from fgslam.frontend.sfm import incremental_sfm
    from fgslam.geometry import quat_wxyz_from_rot
    from fgslam.types import Sensor, Trajectory

    r = open_driver(guess_driver(a.dataset), a.dataset)
    frames = [(m.t_ns, m.data.image) for m in r.stream((Sensor.CAMERA,))]
    if a.frames:
        frames = frames[:a.frames]
    t = np.array([f[0] for f in frames], dtype=np.int64)
    cam = CameraModel.from_intrinsics(r.camera)
    imu_t, imu = r.times(Sensor.IMU), r.values(Sensor.IMU)
    gt = interpolate(r.ground_truth(), t)

    def score(poses: list[np.ndarray]) -> dict[str, float]:
        est = Trajectory(t, np.array([T[:3, 3] for T in poses]),
                         np.array([quat_wxyz_from_rot(T[:3, :3]) for T in poses]))
        se3, sim3 = ape_statistics(est, gt, "se3"), ape_statistics(est, gt, "sim3")
        return {"ate_rmse_se3_m": se3["rmse"], "ate_max_se3_m": se3["max"], "ate_rmse_sim3_m": sim3["rmse"],
                "sim3_scale": sim3["scale"]}

    t0 = time.perf_counter()
    sfm = incremental_sfm([f[1] for f in frames], cam)
    t1 = time.perf_counter()
    k = a.init_frames or len(t)
    win = extend_window(vi_align(t[:k], sfm.T_world_cam[:k], r.T_body_cam, imu_t, imu), t, sfm.T_world_cam,
                        r.T_body_cam)
    t2 = time.perf_counter()
    aligned = score(win.T_world_body)
    win.points_m = scale_points(sfm.points_m, sfm.T_world_cam[0], win, r.T_body_cam)
    ba = vi_bundle_adjust(win, sfm.tracks, cam, r.T_body_cam, imu_t, imu)
    t3 = time.perf_counter()
    adjusted = score(ba.T_world_body)
    path = float(np.linalg.norm(np.diff(gt.positions_m, axis=0), axis=1).sum())
    out = {"dataset": a.dataset.name, "frames": len(frames), "init_frames": k, "registered": sfm.registered,
           "path_m": path,
           "points": len(sfm.points_m), "alignment": aligned, "adjusted": adjusted,
           "gyro_bias_radps": [float(v) for v in ba.gyro_bias_radps],
           "accel_bias_mps2": [float(v) for v in ba.accel_bias_mps2],
           "sfm_s": t1 - t0, "align_s": t2 - t1, "adjust_s": t3 - t2, "wall_s": t3 - t0}
    print(f"{a.dataset.name}: {len(frames)} frames ({sfm.registered} registered, {len(sfm.points_m)} points), "
          f"{path:.2f} m of ground-truth path; alignment on the first {k} frames, scale {win.scale:.4g}")
    for name, s in ((f"linear alignment ({k} frames)", aligned), ("visual-inertial adjustment", adjusted)):
        print(f"  {name:28s} SE(3) ATE {100 * s['ate_rmse_se3_m']:.2f} cm (max {100 * s['ate_max_se3_m']:.2f}), "
              f"Sim(3) {100 * s['ate_rmse_sim3_m']:.2f} cm at scale {s['sim3_scale']:.4f}")
    print(f"  biases: gyro {np.round(ba.gyro_bias_radps, 4)} rad/s, accel {np.round(ba.accel_bias_mps2, 3)} m/s^2")
    print(f"  wall: sfm {t1 - t0:.1f} s, alignment {t2 - t1:.2f} s, adjustment {t3 - t2:.1f} s")
    if a.out:
        a.out.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
