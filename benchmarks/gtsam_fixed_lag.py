"""GTSAM's own fixed-lag smoothers on the synthetic problem of ``backend_scaling.py`` (issue #4).

    python benchmarks/gtsam_fixed_lag.py --smoother incremental --keyframes 2000 --lag-s 10 --json OUT
    python benchmarks/gtsam_fixed_lag.py --smoother batch --keyframes 2000 --lag-s 10 --json OUT
    python benchmarks/gtsam_fixed_lag.py --smoother ours --keyframes 2000 --lag-s 10 --json OUT

The flight, the floor landmarks, the sensor rates and noise are those of ``benchmarks/backend_scaling.py`` (same
seed: the same landmarks and path; the sensor noise is drawn in the same way): a Lissajous path at 1 m, navdata
at 200 Hz with a (0.01, 0.06) m/s velocity bias, sonar at
25 Hz, attitude at 50 Hz, a keyframe every 0.25 s observing the landmarks in the bottom camera's view (0.5 px
noise), at most 100 observations per keyframe (landmarks already in the graph first). The factors are those of
:class:`~fgslam.backend.isam2.Isam2Fusion` (navdata ``BetweenFactorPose3`` from
:class:`~fgslam.factors.navdata.NavdataIntegrator`, sonar ``PoseTranslationPrior3D``, ``AttitudeFactorPose3``,
Huber reprojection factors of explicit landmarks from their 2nd view, robust floor prior on every landmark) but
they go to ``gtsam.IncrementalFixedLagSmoother`` (iSAM2 inside, CHOLESKY by default, ``--qr`` for QR) or
``gtsam.BatchFixedLagSmoother`` (LM) with a ``--lag-s`` window. Landmark timestamps are refreshed at each view
(so a landmark is marginalised only ``lag`` after its last view).

Reported per checkpoint: update ms p50/p99 over the last 100 keyframes (update + calculateEstimate), RSS, and
failures: exceptions (with the message; the run goes on with a fresh smoother from the last estimate, counted),
"re-observed after marginalisation" (a landmark seen again after its key left the smoother: its new views get a
new key, the known limitation of marginalising landmarks), and the final keyframe position error. JSON.

``--smoother ours`` runs ``backend_scaling.py`` itself with the fixed-lag ``Isam2Fusion`` (``window_s = lag``)
and times each keyframe including the rebase (iSAM2 restarted on the window every 20 states), which
``Isam2Fusion.update_ms`` leaves out.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import gtsam
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from backend_scaling import observe, path_at, rss_mb  # noqa: E402

from fgslam.backend.config import Isam2Config  # noqa: E402
from fgslam.factors.altitude import altitude_factor  # noqa: E402
from fgslam.factors.attitude import attitude_factor  # noqa: E402
from fgslam.factors.keys import L, X  # noqa: E402
from fgslam.factors.navdata import NavdataIntegrator  # noqa: E402
from fgslam.factors.noise import diagonal, pose_sigmas, robust  # noqa: E402
from fgslam.factors.projection import calibration, projection_factor  # noqa: E402
from fgslam.geometry import T_BODY_CAM_BOTTOM  # noqa: E402
from fgslam.types import UCL_DRONE_BOTTOM  # noqa: E402

# a re-observed, already marginalised landmark j gets the key L(j + generation * REKEY)
REKEY = 10_000_000


def make_smoother(kind: str, lag_s: float, qr: bool) -> gtsam.FixedLagSmoother:
    if kind == "incremental":
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(0.01)
        p.relinearizeSkip = 1
        p.setFactorization("QR" if qr else "CHOLESKY")
        return gtsam.IncrementalFixedLagSmoother(lag_s, p)
    return gtsam.BatchFixedLagSmoother(lag_s, gtsam.LevenbergMarquardtParams())


def run_ours(keyframes: int, lag_s: float, json_out: Path | None) -> int:
    """Our rebase fixed-lag (``Isam2Fusion`` with ``window_s``) on ``backend_scaling.py``'s own loop, timed per
    keyframe *including* the rebase (``update_ms`` of ``Isam2Fusion`` leaves the rebase out)."""
    import backend_scaling

    from fgslam.backend.isam2 import Isam2Fusion

    made: list[Isam2Fusion] = []

    class Timed(Isam2Fusion):
        def __init__(self, *a: object, **k: object) -> None:
            super().__init__(*a, **k)  # type: ignore[arg-type]
            self.keyframe_ms: list[float] = []
            self.rebase_ms: list[float] = []
            made.append(self)

        def _add_state(self, t_ns: int, frame: object) -> None:
            t0 = time.perf_counter()
            super()._add_state(t_ns, frame)
            if frame is not None:
                self.keyframe_ms.append(1e3 * (time.perf_counter() - t0))

        def _rebase(self) -> None:
            t0 = time.perf_counter()
            super()._rebase()
            self.rebase_ms.append(1e3 * (time.perf_counter() - t0))

    backend_scaling.Isam2Fusion = Timed  # type: ignore[misc]
    sys.argv = ["backend_scaling.py", "--keyframes", str(keyframes), "--backend", json.dumps({"window_s": lag_s})]
    backend_scaling.main()
    f = made[0]
    ms = np.asarray(f.keyframe_ms)
    res = {"smoother": "ours (iSAM2 restarted on the window every 20 states)", "lag_s": lag_s,
           "keyframes": keyframes, "rss_mb": rss_mb(), "rebases": f.rebases, "recoveries": f.recoveries,
           "keyframe_ms_p50_last100": float(np.percentile(ms[-100:], 50)),
           "keyframe_ms_p99_last100": float(np.percentile(ms[-100:], 99)),
           "keyframe_ms_p50_all": float(np.percentile(ms, 50)), "keyframe_ms_p99_all": float(np.percentile(ms, 99)),
           "keyframe_ms_max": float(ms.max()),
           "rebase_ms_p50": float(np.percentile(f.rebase_ms, 50)) if f.rebase_ms else None,
           "rebase_ms_max": float(max(f.rebase_ms)) if f.rebase_ms else None}
    print(json.dumps(res, indent=2))
    if json_out:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(res, indent=2))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoother", choices=("incremental", "batch", "ours"), default="incremental")
    ap.add_argument("--keyframes", type=int, default=2000)
    ap.add_argument("--keyframe-interval-s", type=float, default=0.25)
    ap.add_argument("--landmarks-per-m2", type=float, default=250.0)
    ap.add_argument("--lag-s", type=float, default=10.0)
    ap.add_argument("--qr", action="store_true")
    ap.add_argument("--max-obs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if args.smoother == "ours":
        return run_ours(args.keyframes, args.lag_s, args.json)
    cfg = Isam2Config()
    rng = np.random.default_rng(args.seed)
    cam = UCL_DRONE_BOTTOM
    Kmat = cam.K
    K = calibration(Kmat[0, 0], Kmat[1, 1], Kmat[0, 2], Kmat[1, 2])
    area = (-10.0, 10.0, -7.0, 7.0)
    n_lm = int(args.landmarks_per_m2 * (area[1] - area[0]) * (area[3] - area[2]))
    lms = np.column_stack([rng.uniform(area[0], area[1], n_lm), rng.uniform(area[2], area[3], n_lm), np.zeros(n_lm)])
    smoother = make_smoother(args.smoother, args.lag_s, args.qr)
    floor_prec = np.array([0.0, 0.0, 1.0 / cfg.landmark_floor_sigma_m**2])
    floor_model = robust(gtsam.noiseModel.Diagonal.Precisions(floor_prec), cfg.landmark_floor_kernel,
                         cfg.landmark_floor_k)
    duration_s = args.keyframes * args.keyframe_interval_s
    nav_dt = 0.005
    bias = np.array([0.01, 0.06, 0.0])
    checkpoints = sorted({c for c in (250, 500, 1000, 2000, args.keyframes) if c <= args.keyframes})
    results: dict[str, object] = {"smoother": args.smoother, "lag_s": args.lag_s, "factorization":
                                  ("QR" if args.qr else "CHOLESKY") if args.smoother == "incremental" else "LM",
                                  "keyframes": args.keyframes, "landmarks_total": n_lm, "checkpoints": {}}
    integ = NavdataIntegrator(cfg.navdata)
    live: dict[int, int] = {}  # landmark id -> its current key (present in the smoother)
    generation: dict[int, int] = {}
    seen: dict[int, list[tuple[int, np.ndarray]]] = {}  # landmark id -> views before it enters the graph
    estimate = gtsam.Values()
    update_ms: list[float] = []
    failures: list[str] = []
    reobserved_after_marg = 0
    last_sonar = last_att = None
    next_kf_t = 0.0
    kf = -1
    n_obs: list[int] = []
    t0 = time.perf_counter()
    t = 0.0
    for k in range(int(duration_s / nav_dt) + 1):
        t = k * nav_dt
        t_ns = int(round(t * 1e9))
        p, v = path_at(np.array([t]))
        p, v = p[0], v[0]
        vel = v + bias + rng.normal(0, 0.02, 3)
        if kf >= 0:
            integ.add(t_ns, *vel, 0.0, 0.0, 0.0)
        if k % 8 == 0:
            last_sonar = p[2] + rng.normal(0, 0.01)
        if k % 4 == 0:
            last_att = rng.normal(0, 0.002, 2)
        if t + 1e-9 < next_kf_t:
            continue
        next_kf_t += args.keyframe_interval_s
        kf += 1
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps: dict[int, float] = {X(kf): t}
        if kf == 0:
            T0 = gtsam.Pose3(gtsam.Rot3(), p)
            values.insert(X(0), T0)
            graph.add(gtsam.PriorFactorPose3(X(0), T0, diagonal(pose_sigmas(0.001, 0.001))))
        else:
            integ.extend_to(t_ns)
            graph.add(integ.factor(X(kf - 1), X(kf)))
            values.insert(X(kf), estimate.atPose3(X(kf - 1)).compose(integ.delta()))
        integ.reset(t_ns, 0.0, 0.0, 0.0)
        graph.add(altitude_factor(X(kf), float(last_sonar), cfg.sonar_sigma_m, cfg.sonar_kernel, cfg.sonar_k))
        graph.add(attitude_factor(X(kf), float(last_att[0]), float(last_att[1]), cfg.attitude_sigma_rad))
        # observations (as backend_scaling.py draws them)
        ids, obs = observe(lms, p, Kmat, cam, rng)
        init = lms[ids] + rng.normal(0, 0.02, (len(ids), 3))
        # a landmark whose key the smoother has marginalised is gone: a later view needs a new key
        for j in list(live):
            if not estimate.exists(live[j]) and kf > 0:
                del live[j]
                generation[j] = generation.get(j, 0) + 1
                seen.pop(j, None)
        cls = np.array([0 if j in live else 1 if j in seen else 2 for j in ids.tolist()])
        order = np.argsort(cls + rng.uniform(0, 0.5, len(ids)), kind="stable")[: args.max_obs]
        for a in order.tolist():
            j = int(ids[a])
            if j in live:
                graph.add(projection_factor(X(kf), live[j], obs[a], K, T_BODY_CAM_BOTTOM, cfg.pixel_sigma_px,
                                            cfg.pixel_kernel, cfg.pixel_k))
                stamps[live[j]] = t
                continue
            views = seen.setdefault(j, [])
            views.append((kf, obs[a]))
            if len(views) < cfg.min_landmark_observations:
                continue
            if generation.get(j, 0):
                reobserved_after_marg += 1
            key = L(j + generation.get(j, 0) * REKEY)
            values.insert(key, gtsam.Point3(init[a]))
            graph.add(gtsam.PriorFactorPoint3(key, gtsam.Point3(0.0, 0.0, 0.0), floor_model))
            for i_kf, uv_k in views:
                graph.add(projection_factor(X(i_kf), key, uv_k, K, T_BODY_CAM_BOTTOM, cfg.pixel_sigma_px,
                                            cfg.pixel_kernel, cfg.pixel_k))
            live[j] = key
            stamps[key] = t
            del seen[j]
        # a view older than the lag would tie a landmark to a marginalised pose: keep only views inside the lag
        for j in list(seen):
            seen[j] = [vw for vw in seen[j] if (kf - vw[0]) * args.keyframe_interval_s < 0.9 * args.lag_s]
            if not seen[j]:
                del seen[j]
        tu = time.perf_counter()
        try:
            smoother.update(graph, values, stamps)
            estimate = smoother.calculateEstimate()
        except RuntimeError as exc:
            msg = " ".join(str(exc).split())[:200]
            failures.append(f"keyframe {kf}: {msg}")
            print(f"FAILURE at keyframe {kf}: {msg}", file=sys.stderr, flush=True)
            # restart a smoother on the last estimate of the window (poses only; landmarks start again)
            last = estimate.atPose3(X(kf - 1)) if estimate.exists(X(kf - 1)) else gtsam.Pose3(gtsam.Rot3(), p)
            smoother = make_smoother(args.smoother, args.lag_s, args.qr)
            g2 = gtsam.NonlinearFactorGraph()
            v2 = gtsam.Values()
            v2.insert(X(kf), last)
            g2.add(gtsam.PriorFactorPose3(X(kf), last, diagonal(pose_sigmas(0.01, 0.05))))
            live.clear()
            seen.clear()
            smoother.update(g2, v2, {X(kf): t})
            estimate = smoother.calculateEstimate()
        update_ms.append(1e3 * (time.perf_counter() - tu))
        n_obs.append(len(order))
        count = kf + 1
        if count in checkpoints:
            ms = np.asarray(update_ms[-100:])
            gt_p = p
            cp = {"update_ms_p50": float(np.percentile(ms, 50)), "update_ms_p99": float(np.percentile(ms, 99)),
                  "rss_mb": rss_mb(), "variables": int(estimate.size()), "failures": len(failures),
                  "reobserved_after_marginalisation": reobserved_after_marg,
                  "position_error_m": float(np.linalg.norm(estimate.atPose3(X(kf)).translation() - gt_p)),
                  "obs_per_keyframe": float(np.mean(n_obs[-100:])), "wall_s": time.perf_counter() - t0}
            results["checkpoints"][str(count)] = cp  # type: ignore[index]
            print(f"{count:5d} keyframes: update p50 {cp['update_ms_p50']:.1f} ms, "
                  f"p99 {cp['update_ms_p99']:.1f} ms, RSS {cp['rss_mb']:.0f} MB, {cp['variables']} variables, "
                  f"{len(failures)} failures, "
                  f"{reobserved_after_marg} re-observed after marginalisation, error "
                  f"{cp['position_error_m'] * 100:.1f} cm, {cp['wall_s']:.0f} s", file=sys.stderr, flush=True)
        if count >= args.keyframes:
            break
    gt_final, _ = path_at(np.array([t]))
    results["final_position_error_m"] = float(np.linalg.norm(estimate.atPose3(X(kf)).translation() - gt_final[0]))
    results["failures"] = failures
    results["reobserved_after_marginalisation"] = reobserved_after_marg
    results["update_ms_p50_all"] = float(np.percentile(update_ms, 50))
    results["update_ms_p99_all"] = float(np.percentile(update_ms, 99))
    print(json.dumps(results, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
