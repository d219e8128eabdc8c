"""The IMU smoother (``isam2-imu``) against ground truth and against ``isam2`` (issue #4).

    python benchmarks/imu_fusion.py [--logs DIR] [--datasets ../shared/datasets] [--json OUT]

1. Simulated flights with an IMU (``fgslam simulate --imu``, seed 0; written to ``--logs`` unless there):
   ``translate-y-2m`` and ``square-loop-4m``. Runs ``isam2`` (navdata odometry + vision + sonar + attitude),
   ``isam2-imu`` (CombinedImuFactor + vision + sonar + attitude, navdata unused), ``isam2-imu+navdata`` (both
   odometries) and ``isam2-imu-novision`` (IMU + sonar + attitude only). ATE of the fused output (anchored and
   SE(3)-aligned), final error, keyframe ATE, update ms.
2. EuRoC V1_01 micro (``fgslam convert``-ed into ``--logs``): IMU (145 s) + 95 camera frames (the first 4.7 s,
   when the MAV sits still), no ground truth used by the estimator; scored with SE(3) alignment over the span
   that has camera frames and over the whole IMU span, with vision and without.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from fgslam.backend.config import Isam2Config
from fgslam.backend.imu_fusion import ImuFusionConfig, ImuIsam2Fusion
from fgslam.backend.isam2 import Isam2Fusion
from fgslam.backend.smart import run_estimator_with
from fgslam.eval.metrics import trajectory_metrics
from fgslam.io.logformat import LogReader
from fgslam.types import Sensor, Trajectory


def ensure_sim(logs: Path, scenario: str) -> Path:
    out = logs / f"{scenario}-imu-0"
    if not (out / "meta.yaml").exists():
        import subprocess

        subprocess.run(["fgslam", "simulate", "--scenario", scenario, "--seed", "0", "--imu", "--out", str(out),
                        "--quiet"], check=True)
    return out


def ensure_euroc(logs: Path, datasets: Path) -> Path:
    out = logs / "euroc-v101-micro"
    if not (out / "meta.yaml").exists():
        import subprocess

        subprocess.run(["fgslam", "convert", str(datasets / "euroc_v101_micro"), "--out", str(out)], check=True)
    return out


def crop(traj: Trajectory, t0: int, t1: int) -> Trajectory:
    m = (traj.t_ns >= t0) & (traj.t_ns <= t1)
    return Trajectory(traj.t_ns[m], traj.positions_m[m], traj.quats_wxyz[m], name=traj.name)


def score(est, gt: Trajectory, wall_s: float, t_span: tuple[int, int] | None = None) -> dict[str, object]:
    out_traj, kf_traj = est.trajectory(), est.keyframes()
    if t_span is not None:
        out_traj, kf_traj = crop(out_traj, *t_span), crop(kf_traj, *t_span)
    m = trajectory_metrics(out_traj, gt)
    k = trajectory_metrics(kf_traj, gt) if len(kf_traj) > 2 else {}
    st = est.stats()
    return {"ate_rmse_m": m["ate_rmse_m"], "ate_rmse_se3_m": m["ate_rmse_se3_m"],
            "final_position_error_m": m["final_position_error_m"], "path_length_m": m.get("path_length_m"),
            "keyframes_ate_rmse_m": k.get("ate_rmse_m"), "keyframes_ate_rmse_se3_m": k.get("ate_rmse_se3_m"),
            "update_ms_p50": st["update_ms_p50"], "update_ms_p99": st["update_ms_p99"],
            "keyframes": st["keyframes"], "landmarks": st["landmarks"], "recoveries": st["recoveries"],
            "wall_s": wall_s}


def run(log: Path, kind: str, backend: Isam2Config | None = None, init_static_s: float = 0.2) -> tuple[object, float]:
    reader = LogReader(log)
    if kind == "isam2":
        return run_estimator_with(reader, Isam2Fusion, backend)
    imu = ImuFusionConfig(use_navdata=kind == "isam2-imu+navdata", init_static_s=init_static_s)

    def factory(K, T, b, T0=None):  # noqa: ANN001, ANN202
        return ImuIsam2Fusion(K, T, b, T0, imu=imu)

    return run_estimator_with(reader, factory, backend, use_camera=kind != "isam2-imu-novision")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=Path, default=Path("runs/imu_fusion"))
    ap.add_argument("--datasets", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "datasets")
    ap.add_argument("--scenario", action="append", default=None)
    ap.add_argument("--skip-euroc", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    results: dict[str, object] = {"simulated": {}, "euroc_v101_micro": {}}
    for name in args.scenario or ["translate-y-2m", "square-loop-4m"]:
        log = ensure_sim(args.logs, name)
        gt = LogReader(log).ground_truth()
        res = {}
        for kind in ("isam2", "isam2-imu", "isam2-imu+navdata", "isam2-imu-novision"):
            est, wall_s = run(log, kind)
            res[kind] = score(est, gt, wall_s)
            print(name, kind, json.dumps(res[kind]), file=sys.stderr, flush=True)
        results["simulated"][name] = res  # type: ignore[index]
    if not args.skip_euroc:
        log = ensure_euroc(args.logs, args.datasets)
        reader = LogReader(log)
        gt = reader.ground_truth()
        cam_t = reader.times(Sensor.CAMERA)
        span = (max(int(cam_t[0]), int(gt.t_ns[0])), int(cam_t[-1]))
        # no sonar on EuRoC: landmarks get no floor prior
        backend = dataclasses.replace(Isam2Config(), landmark_floor_sigma_m=0.0)
        eu: dict[str, object] = {"camera_frames": len(cam_t), "camera_span_s": (cam_t[-1] - cam_t[0]) / 1e9,
                                 "scored_camera_span_s": (span[1] - span[0]) / 1e9}
        for kind in ("isam2-imu", "isam2-imu-novision"):
            # the MAV sits still for the first ~5 s: a 1 s static start (gyro bias, gravity)
            est, wall_s = run(log, kind, backend, init_static_s=1.0)
            eu[kind] = {"camera_span": score(est, gt, wall_s, span), "whole": score(est, gt, wall_s)}
            print("euroc", kind, json.dumps(eu[kind]), file=sys.stderr, flush=True)
        results["euroc_v101_micro"] = eu
    print(json.dumps(results, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
