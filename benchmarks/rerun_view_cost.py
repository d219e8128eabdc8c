"""Cost of the live rerun view on a simulated flight: ms of logging per camera frame and the .rrd size.

Replays a log (default: translate-y-2m, simulated into a temporary folder) through the estimator with a
:class:`~fgslam.viz.rerun_view.RerunView` in save mode as its viewer, for a few view settings, and prints the
view's own time (wall and CPU time of the estimator thread inside the view's calls, per processed frame), the
size of the recording and the estimator's wall time without a view for reference.

    python benchmarks/rerun_view_cost.py [--log LOG] [--json] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

SETTINGS: dict[str, dict[str, Any]] = {
    "default (image every 2nd frame, tracks as points)": {},
    "every image": {"image_every": 1},
    "overlay drawn into the image (draw_tracks)": {"overlay": True},
}


def measure(log: Path, folder: Path) -> dict[str, Any]:
    from fgslam.backend.estimator import run_estimator
    from fgslam.io.logformat import LogReader
    from fgslam.viz.rerun_view import RerunView

    out: dict[str, Any] = {"log": str(log)}
    t0 = time.perf_counter()
    est, _ = run_estimator(LogReader(log))
    out["estimator_only_wall_s"] = time.perf_counter() - t0
    out["frames"] = len(est.frame_results)
    for i, (name, options) in enumerate(SETTINGS.items()):
        path = folder / f"view{i}.rrd"
        view = RerunView("save", path, **options)
        t0 = time.perf_counter()
        run_estimator(LogReader(log), viewer=view)
        view.close()
        wall = time.perf_counter() - t0
        s = view.stats()
        out[name] = {"view_ms_per_frame": s["view_ms_per_frame"], "view_cpu_ms_per_frame": s["view_cpu_ms_per_frame"],
                     "frame_call_ms_p50": s["view_frame_call_ms_p50"], "frame_call_ms_p95": s["view_frame_call_ms_p95"],
                     "rrd_mb": path.stat().st_size / 1e6, "estimator_with_view_wall_s": wall, **options}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, default=None, help="a log folder (default: simulate translate-y-2m)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        log = a.log
        if log is None:
            from fgslam.sim.scenarios import get_scenario
            from fgslam.sim.simulate import simulate

            log = Path(tmp) / "translate-y-2m"
            simulate(get_scenario("translate-y-2m"), log, seed=0)
        res = measure(log, Path(tmp))
    text = json.dumps(res, indent=2)
    if a.out is not None:
        a.out.write_text(text + "\n")
    if a.json:
        print(text)
    else:
        print(f"{res['log']}: {res['frames']} frames, estimator alone {res['estimator_only_wall_s']:.1f} s")
        for name in SETTINGS:
            r = res[name]
            print(f"  {name}: {r['view_ms_per_frame']:.2f} ms/frame wall ({r['view_cpu_ms_per_frame']:.2f} CPU), "
                  f"frame call p50 {r['frame_call_ms_p50']:.2f} / p95 {r['frame_call_ms_p95']:.2f} ms, "
                  f"{r['rrd_mb']:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
