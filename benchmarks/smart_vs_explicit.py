"""Smart projection factors against explicit landmarks in the same iSAM2 back-end (issue #4).

    python benchmarks/smart_vs_explicit.py [--logs DIR] [--scenario translate-y-2m --scenario cluttered-y-2m]
        [--linearization hessian] [--json OUT]

Each scenario is simulated (seed 0) into ``--logs`` unless already there, then the real front-end + back-end runs
on it: :class:`~fgslam.backend.isam2.Isam2Fusion` (explicit landmarks, Huber reprojection, robust floor
prior) and :class:`~fgslam.backend.smart.SmartIsam2Fusion` (one smart factor per landmark, no kernel, no floor
prior). A third run, ``explicit-no-floor`` (explicit landmarks with the floor prior off), separates the cost of
losing the floor prior from the factor type. Printed as JSON per scenario and method: ATE of the fused output
(anchored and SE(3)-aligned), drift, final error, keyframe ATE, ``update_ms`` p50/p99 (update + estimate per
iSAM2 call) and wall time.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fgslam.backend.config import Isam2Config
from fgslam.backend.isam2 import Isam2Fusion
from fgslam.backend.smart import SmartIsam2Fusion, run_estimator_with
from fgslam.eval.metrics import trajectory_metrics
from fgslam.io.logformat import LogReader

KEYS = ("ate_rmse_m", "ate_rmse_se3_m", "drift_percent", "final_position_error_m")


def ensure_log(logs: Path, scenario: str, seed: int = 0) -> Path:
    out = logs / f"{scenario}-{seed}"
    if not (out / "meta.yaml").exists():
        from fgslam.sim.scenarios import get_scenario
        from fgslam.sim.simulate import simulate

        simulate(get_scenario(scenario), out, seed=seed)
    return out


def run_one(log: Path, method: str, linearization: str) -> dict[str, object]:
    reader = LogReader(log)
    gt = reader.ground_truth()
    if method == "smart":
        def factory(K, T, b, T0=None):  # noqa: ANN001, ANN202
            return SmartIsam2Fusion(K, T, b, T0, linearization=linearization)
    elif method == "explicit-no-floor":
        def factory(K, T, b, T0=None):  # noqa: ANN001, ANN202
            return Isam2Fusion(K, T, Isam2Config(landmark_floor_sigma_m=0.0), T0)
    else:
        factory = Isam2Fusion
    est, wall_s = run_estimator_with(reader, factory)
    fused = trajectory_metrics(est.trajectory(), gt)
    kf = trajectory_metrics(est.keyframes(), gt)
    st = est.stats()
    out: dict[str, object] = {k: fused[k] for k in KEYS}
    out.update({"keyframes_ate_rmse_m": kf["ate_rmse_m"], "keyframes_ate_rmse_se3_m": kf["ate_rmse_se3_m"],
                "update_ms_p50": st["update_ms_p50"], "update_ms_p99": st["update_ms_p99"],
                "keyframes": st["keyframes"], "landmarks": st["landmarks"], "recoveries": st["recoveries"],
                "wall_s": wall_s})
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=Path, default=Path("runs/smart_vs_explicit"))
    ap.add_argument("--scenario", action="append", default=None)
    ap.add_argument("--linearization", default="hessian")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    scenarios = args.scenario or ["translate-y-2m", "cluttered-y-2m"]
    results: dict[str, object] = {"linearization": args.linearization, "scenarios": {}}
    for name in scenarios:
        log = ensure_log(args.logs, name)
        res = {m: run_one(log, m, args.linearization) for m in ("explicit", "smart", "explicit-no-floor")}
        results["scenarios"][name] = res  # type: ignore[index]
        print(name, json.dumps(res), file=sys.stderr, flush=True)
    print(json.dumps(results, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
