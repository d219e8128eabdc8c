"""Benchmark of the 2016 visual odometry (``vo``) on the thesis's 2 m translations; prints JSON.

For each scenario (simulated once into ``--work``, seed ``--seed``) and each variant of the refinement, the
final position error as a percentage of the 2 m path (3-D and horizontal; the thesis measured the
horizontal error on a rolling table: 1.41 % along y, 9.71 % along x, 21.9 % cluttered along y), ATE,
keyframes and the per-frame cost.

    python3 benchmarks/vo2016.py [--work DIR] [--seed 0] [--variants default,epnp] [--json OUT]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
from pathlib import Path
from typing import Any

THESIS_PERCENT = {"translate-y-2m": 1.41, "translate-x-2m": 9.71, "cluttered-y-2m": 21.9}
VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "epnp": {"refine": "epnp", "subpixel_window_px": 0, "gate_altitude_m": 0.0, "gate_tilt_deg": 0.0},
    "lm": {"refine": "lm"},
    "sift": {"features": "sift"},
    "search": {"keyframe_search": True},
}


def run(work: Path, seed: int, variants: list[str]) -> dict[str, Any]:
    """Simulate (if needed) and evaluate every scenario x variant."""
    from fgslam.eval.metrics import trajectory_metrics
    from fgslam.frontend.vo2016 import Vo2016Config, run_vo2016
    from fgslam.io.logformat import LogReader
    from fgslam.io.tum import trajectory_from_poses
    from fgslam.sim.scenarios import get_scenario
    from fgslam.sim.simulate import simulate

    out: dict[str, Any] = {"python": platform.python_version(), "seed": seed, "thesis_percent": THESIS_PERCENT,
                           "results": {}}
    for name in THESIS_PERCENT:
        log = work / f"{name}-{seed}"
        if not (log / "meta.yaml").is_file():
            simulate(get_scenario(name), log, seed=seed, overwrite=True)
        reader = LogReader(log)
        gt = reader.ground_truth()
        assert gt is not None
        per: dict[str, Any] = {}
        for v in variants:
            cfg = dataclasses.replace(Vo2016Config(), **VARIANTS[v])
            r = run_vo2016(reader, cfg)
            est = trajectory_from_poses([p.t_ns for p in r.poses], [p.T_world_body for p in r.poses])
            m = trajectory_metrics(est, gt)
            per[v] = {
                "final_error_percent_of_2m": 100.0 * m["final_position_error_m"] / 2.0,
                "final_error_xy_percent_of_2m": 100.0 * m["final_position_error_xy_m"] / 2.0,
                "beats_thesis_3d": 100.0 * m["final_position_error_m"] / 2.0 < THESIS_PERCENT[name],
                "beats_thesis_xy": 100.0 * m["final_position_error_xy_m"] / 2.0 < THESIS_PERCENT[name],
                "final_position_error_m": m["final_position_error_m"],
                "ate_rmse_m": m["ate_rmse_m"],
                "ate_rmse_se3_m": m["ate_rmse_se3_m"],
                "max_jump_m": m["max_jump_m"],
                "path_length_m": m["path_length_m"],
                "frames": r.stats["frames"],
                "keyframes": r.stats["keyframes"],
                "tracking_lost_frames": r.stats["tracking_lost_frames"],
                "ms_per_frame_p50": r.stats["ms_per_frame_p50"],
                "ms_per_frame_p95": r.stats["ms_per_frame_p95"],
            }
            print(f"{name:16s} {v:8s} {per[v]['final_error_percent_of_2m']:7.3f} % (xy "
                  f"{per[v]['final_error_xy_percent_of_2m']:.3f} %) thesis {THESIS_PERCENT[name]} %  "
                  f"kf {r.stats['keyframes']}  {r.stats['ms_per_frame_p50']:.1f}/{r.stats['ms_per_frame_p95']:.1f} ms",
                  file=sys.stderr)
        out["results"][name] = per
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/fgslam-bench-vo2016"), help="Where logs are simulated.")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", default="default,epnp", help=f"Comma list of {', '.join(VARIANTS)}.")
    ap.add_argument("--json", type=Path, default=None, help="Also write the JSON here.")
    args = ap.parse_args()
    variants = [v for v in args.variants.split(",") if v]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    result = run(args.work, args.seed, variants)
    text = json.dumps(result, indent=2)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
