"""Pure IMU preintegration against ground truth on EuRoC V1_01 (the whole 145 s of IMU).

    python benchmarks/imu_preintegration.py [--datasets ../shared/datasets] [--window-s 1.0] [--json OUT]

For every window of ``--window-s`` seconds along the ground truth, the state at its start (pose from the
ground truth, velocity from its central difference) is propagated with GTSAM's preintegration of the raw IMU
(biases from the first, static second: gyro mean, accelerometer mean minus gravity) and compared with the ground
truth at its end. Prints the position error's median, p90 and max, and writes them as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import gtsam
import numpy as np

from fgslam.factors.imu import preintegrate, preintegration_params
from fgslam.geometry import rot_from_quat_wxyz
from fgslam.io.datasets import EurocReader
from fgslam.types import Sensor


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "datasets")
    ap.add_argument("--window-s", type=float, default=1.0)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--flu", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--static-accel-bias", action=argparse.BooleanOptionalAction, default=True)
    args = ap.parse_args()
    reader = EurocReader(args.datasets / "euroc_v101_micro", flu=args.flu)
    gt = reader.ground_truth()
    assert gt is not None
    t_imu = reader.times(Sensor.IMU)
    imu = reader.values(Sensor.IMU)
    # static initialisation on the first second of ground truth (the MAV sits still): the gyro reads its bias,
    # the accelerometer reads gravity rotated into the body plus its bias
    static = np.flatnonzero((t_imu >= gt.t_ns[0]) & (t_imu < gt.t_ns[0] + int(1e9)))
    R0 = rot_from_quat_wxyz(gt.quats_wxyz[0])
    acc_bias = imu[static, 3:6].mean(axis=0) - R0.T @ np.array([0.0, 0.0, 9.81])
    bias = gtsam.imuBias.ConstantBias(acc_bias if args.static_accel_bias else np.zeros(3),
                                      imu[static, 0:3].mean(axis=0))
    params = preintegration_params()
    step = int(args.window_s * 1e9)
    starts = np.arange(gt.t_ns[0] + int(0.05e9), gt.t_ns[-1] - step - int(0.05e9), step)

    def state(t: int) -> tuple[gtsam.Pose3, np.ndarray]:
        i = int(np.clip(np.searchsorted(gt.t_ns, t), 1, len(gt) - 2))
        T = np.eye(4)
        T[:3, :3] = rot_from_quat_wxyz(gt.quats_wxyz[i])
        T[:3, 3] = gt.positions_m[i]
        v = (gt.positions_m[i + 1] - gt.positions_m[i - 1]) / ((gt.t_ns[i + 1] - gt.t_ns[i - 1]) / 1e9)
        return gtsam.Pose3(T), v

    errors = []
    for t0 in starts.tolist():
        t1 = t0 + step
        T0, v0 = state(t0)
        T1, _ = state(t1)
        pim = preintegrate(t_imu, imu, t0, t1, params, bias)
        pred = pim.predict(gtsam.NavState(T0, v0), bias)
        errors.append(float(np.linalg.norm(pred.pose().translation() - T1.translation())))
    e = np.asarray(errors)
    out = {"windows": len(e), "window_s": args.window_s, "imu_samples": len(t_imu),
           "imu_span_s": float((t_imu[-1] - t_imu[0]) / 1e9),
           "position_error_median_m": float(np.median(e)), "position_error_p90_m": float(np.percentile(e, 90)),
           "position_error_max_m": float(e.max()), "gyro_bias_radps": bias.gyroscope().tolist(),
           "accel_bias_mps2": bias.accelerometer().tolist()}
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
