"""Cost of the iSAM2 back-end as the graph grows (synthetic, seeded; no images).

    python benchmarks/backend_scaling.py --keyframes 2000 --json results/backend_scaling.json
    python benchmarks/backend_scaling.py --keyframes 2000 --method isam2   # the full smoother instead

``--method fixed-lag`` (the default: what a long flight runs, ``fgslam replay --method fixed-lag``, with its
default window (6 s) unless ``--backend`` sets ``window_s``) or ``isam2`` (the full smoother, whose cost grows
with the graph).

A drone flies a Lissajous path at 1 m over a floor strewn with landmarks (density ``--landmarks-per-m2``);
every ``--keyframe-interval-s`` a keyframe observes the landmarks in the bottom camera's view (pixel noise
0.5 px). Navdata (200 Hz, biased), sonar (25 Hz) and attitude (50 Hz) come with it. The real
:class:`~fgslam.backend.isam2.Isam2Fusion` consumes it all; the script reports ``update_ms_p50``,
``update_ms_p99`` (update + estimate, per keyframe, over the last 100 keyframes before each checkpoint), the same
in CPU time of the thread (``update_cpu_ms_*``: what a loaded machine does not inflate) and the process's
resident memory at each checkpoint. ``reference_ms_start`` / ``_end``: the time of a fixed GTSAM + Python
workload before and after, which tells a slow machine from slow code (on a shared VM the same run has taken
1.5-1.8x longer an hour later; the update times move with it).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import gtsam
import numpy as np

from fgslam.backend.config import Isam2Config
from fgslam.backend.isam2 import Isam2Fusion
from fgslam.backend.run import FIXED_LAG_DEFAULT_WINDOW_S
from fgslam.factors.keys import L, X
from fgslam.geometry import T_BODY_CAM_BOTTOM, inv_T
from fgslam.types import UCL_DRONE_BOTTOM, Attitude, Measurement, Navdata, Sensor, SonarAltitude


def observe(lms: np.ndarray, p: np.ndarray, K: np.ndarray, cam: Any, rng: np.random.Generator
            ) -> tuple[np.ndarray, np.ndarray]:
    """Ids and noisy (0.5 px) pixels of the floor landmarks the bottom camera sees from a level body at ``p``."""
    T_wb = np.eye(4)
    T_wb[:3, 3] = p
    T_cw = inv_T(T_wb @ T_BODY_CAM_BOTTOM)
    near = np.flatnonzero((np.abs(lms[:, 0] - p[0]) < 1.0) & (np.abs(lms[:, 1] - p[1]) < 1.0))
    pc = lms[near] @ T_cw[:3, :3].T + T_cw[:3, 3]
    uv = pc @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    vis = (pc[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0)
    vis &= uv[:, 1] < cam.height
    return near[vis], uv[vis] + rng.normal(0, 0.5, (int(vis.sum()), 2))


def rss_mb() -> float:
    """Resident set size of this process (MB), from /proc (falls back to the peak)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def record_cpu_ms(fusion: Isam2Fusion) -> list[float]:
    """CPU time (this thread) of every update of ``fusion``, the fixed-lag window's work added to its update as in
    ``update_ms`` (instance-level wrappers, the fusion's code is unchanged)."""
    cpu_ms: list[float] = []

    def wrap(fn: Any, new_entry: bool) -> Any:
        def timed(*args: Any, **kwargs: Any) -> Any:
            c0 = time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                ms = 1e3 * (time.thread_time() - c0)
                if new_entry or not cpu_ms:
                    cpu_ms.append(ms)
                else:
                    cpu_ms[-1] += ms
        return timed

    fusion._update = wrap(fusion._update, True)  # type: ignore[method-assign]
    fusion._window_step = wrap(fusion._window_step, False)  # type: ignore[method-assign]
    return cpu_ms


def reference_ms(repeats: int = 3) -> float:
    """Wall time (ms, best of ``repeats``) of a fixed workload: Levenberg-Marquardt on a seeded 30-pose,
    300-landmark bundle adjustment plus a pure-Python loop. The same work on every machine, so it tells a slow
    machine (or a slow phase of a shared one) from slow code: the update times scale with it."""
    rng = np.random.default_rng(0)
    K = gtsam.Cal3_S2(500.0, 500.0, 0.0, 320.0, 240.0)
    pixel = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    pts = np.column_stack([rng.uniform(-2.0, 2.0, (300, 2)), np.zeros(300)])
    step = gtsam.Pose3(gtsam.Rot3(), np.array([-0.1, 0.0, 0.0]))
    for i in range(30):
        T = gtsam.Pose3(gtsam.Rot3.RzRyRx(np.pi, 0.0, 0.0), np.array([0.1 * i, 0.0, 1.0]))
        values.insert(X(i), T)
        if i:
            graph.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), step, gtsam.noiseModel.Isotropic.Sigma(6, 0.01)))
        cam = gtsam.PinholeCameraCal3_S2(T, K)
        for j, pt in enumerate(pts):
            uv = cam.project(pt)
            if 0 <= uv[0] < 640 and 0 <= uv[1] < 480:
                graph.add(gtsam.GenericProjectionFactorCal3_S2(uv + rng.normal(0, 1, 2), pixel, X(i), L(j), K))
    for j, pt in enumerate(pts):
        values.insert(L(j), pt + 0.01)
        graph.add(gtsam.PriorFactorPoint3(L(j), pt, gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
        acc = 0
        for i in range(300_000):
            acc += i * i
        best = min(best, 1e3 * (time.perf_counter() - t0))
    return best


def path_at(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity of the synthetic Lissajous flight at 1 m (yaw 0)."""
    ax, ay, wx, wy = 8.0, 5.0, 0.03, 0.047
    p = np.column_stack([ax * np.sin(wx * t_s), ay * np.sin(wy * t_s), 1.0 + 0.1 * np.sin(0.2 * t_s)])
    v = np.column_stack([ax * wx * np.cos(wx * t_s), ay * wy * np.cos(wy * t_s), 0.02 * np.cos(0.2 * t_s)])
    return p, v


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--keyframes", type=int, default=2000)
    ap.add_argument("--keyframe-interval-s", type=float, default=0.25)
    ap.add_argument("--landmarks-per-m2", type=float, default=250.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--method", choices=("fixed-lag", "isam2"), default="fixed-lag")
    ap.add_argument("--backend", default="{}", help='backend settings as JSON, e.g. \'{"relinearize_skip": 10}\'')
    args = ap.parse_args()
    settings = json.loads(args.backend)
    if args.method == "isam2":
        settings["window_s"] = 0.0
    elif settings.get("window_s", 0.0) <= 0:
        settings["window_s"] = FIXED_LAG_DEFAULT_WINDOW_S
    rng = np.random.default_rng(args.seed)
    cam = UCL_DRONE_BOTTOM
    K = cam.K
    area = (-10.0, 10.0, -7.0, 7.0)
    n_lm = int(args.landmarks_per_m2 * (area[1] - area[0]) * (area[3] - area[2]))
    lms = np.column_stack([rng.uniform(area[0], area[1], n_lm), rng.uniform(area[2], area[3], n_lm), np.zeros(n_lm)])
    config = Isam2Config(**settings)
    fusion = Isam2Fusion(K, T_BODY_CAM_BOTTOM, config)
    cpu_ms = record_cpu_ms(fusion)
    duration_s = args.keyframes * args.keyframe_interval_s
    nav_dt = 0.005
    bias = np.array([0.01, 0.06, 0.0])
    checkpoints = sorted({c for c in (250, 500, 1000, 2000, args.keyframes) if c <= args.keyframes})
    results: dict[str, object] = {"keyframes": args.keyframes, "method": args.method, "window_s": config.window_s,
                                  "window_rebase_every": config.window_rebase_every, "landmarks_total": n_lm,
                                  "checkpoints": {}, "reference_ms_start": reference_ms()}
    print(f"{args.method} (window {config.window_s:g} s); machine reference workload "
          f"{results['reference_ms_start']:.0f} ms", flush=True)
    next_kf_t = 0.0
    kf_count = 0
    n_obs: list[int] = []
    t0 = time.perf_counter()
    for k in range(int(duration_s / nav_dt) + 1):
        t = k * nav_dt
        t_ns = int(round(t * 1e9))
        p, v = path_at(np.array([t]))
        p, v = p[0], v[0]
        vel = v + bias + rng.normal(0, 0.02, 3)
        fusion.process(Measurement(t_ns, Sensor.NAVDATA, Navdata(*vel, 0.0, 0.0, 0.0, p[2])))
        if k % 8 == 0:
            fusion.process(Measurement(t_ns, Sensor.ALTITUDE, SonarAltitude(p[2] + rng.normal(0, 0.01))))
        if k % 4 == 0:
            fusion.process(Measurement(t_ns, Sensor.ATTITUDE, Attitude(*rng.normal(0, 0.002, 2), 0.0)))
        if t + 1e-9 >= next_kf_t:
            next_kf_t += args.keyframe_interval_s
            ids, obs = observe(lms, p, K, cam, rng)
            new = [SimpleNamespace(landmark_id=int(j), p_world_m=lms[j] + rng.normal(0, 0.02, 3)) for j in ids]
            fr = SimpleNamespace(t_ns=t_ns, is_keyframe=True, obs_ids=ids, obs_uv_px=obs, new_landmarks=new,
                                 updated_landmarks=[], pose=None)
            fusion.process(Measurement(t_ns, Sensor.CAMERA, fr))
            kf_count += 1
            n_obs.append(len(ids))
            if kf_count in checkpoints:
                ms = np.asarray(fusion.update_ms[-100:])
                cpu = np.asarray(cpu_ms[-100:])
                cp = {"update_ms_p50": float(np.percentile(ms, 50)), "update_ms_p99": float(np.percentile(ms, 99)),
                      "update_cpu_ms_p50": float(np.percentile(cpu, 50)),
                      "update_cpu_ms_p99": float(np.percentile(cpu, 99)),
                      "rss_mb": rss_mb(), "landmarks_in_graph": len(fusion.landmarks()),
                      "obs_per_keyframe": float(np.mean(n_obs[-100:])), "wall_s": time.perf_counter() - t0,
                      "recoveries": fusion.recoveries, "rebases": fusion.rebases}
                results["checkpoints"][str(kf_count)] = cp  # type: ignore[index]
                print(f"{kf_count:5d} keyframes: update p50 {cp['update_ms_p50']:.1f} ms, p99 "
                      f"{cp['update_ms_p99']:.1f} ms (CPU {cp['update_cpu_ms_p50']:.1f} / "
                      f"{cp['update_cpu_ms_p99']:.1f} ms), RSS {cp['rss_mb']:.0f} MB, {cp['landmarks_in_graph']} "
                      f"landmarks, {cp['obs_per_keyframe']:.0f} obs/keyframe, {cp['wall_s']:.0f} s", flush=True)
            if kf_count >= args.keyframes:
                break
    gt_final, _ = path_at(np.array([t]))
    est_final = fusion.keyframes().positions_m[-1]
    results["final_position_error_m"] = float(np.linalg.norm(est_final - gt_final[0]))
    print(f"final keyframe position error {results['final_position_error_m'] * 100:.1f} cm")
    results["reference_ms_end"] = reference_ms()
    print(f"machine reference workload {results['reference_ms_end']:.0f} ms (at the start "
          f"{results['reference_ms_start']:.0f} ms)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
