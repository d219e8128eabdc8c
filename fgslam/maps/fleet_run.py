"""``fgslam fleet``'s I/O: open the drones, run :func:`~fgslam.maps.fleet.run_fleet`, write the run folder, report.

``OUT/<drone>/trajectory.tum`` (every pose in the drone's own frame), ``OUT/<drone>/shared.tum`` (the poses published
in the shared frame: from the drone's merge on), ``OUT/map`` (the drones' final maps merged, when they overlap) and
``OUT/fleet.json``: per drone the poses, output rate (per second of stream and of wall time), the estimator's step
time per measurement (p50/p95/p99: the latency the loop adds to a published pose), when its frame was placed and,
for logs with ground truth, the RMSE of its shared-frame poses against the truth once the shared frame (the first
drone's) is placed in the world by the first drone's own poses (the mean of truth x estimate^-1).
"""

from __future__ import annotations

import json
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np

from fgslam.maps.fleet import FleetConfig, FleetPose, MergeEvent, run_fleet


def _drone_names(sources: list[str]) -> list[str]:
    from fgslam.io.mapformat import flight_name

    names: list[str] = []
    for s in sources:
        base = s.replace(":", "-") if s.startswith("ardrone:") else flight_name(s)
        name, n = base, 2
        while name in names:
            name, n = f"{base}-{n}", n + 1
        names.append(name)
    return names


def _trajectory(poses: list[FleetPose], shared: bool) -> Any:
    from fgslam.io.tum import trajectory_from_poses

    rows = [p for p in poses if not shared or p.T_shared_body is not None]
    return trajectory_from_poses([p.t_ns for p in rows],
                                 np.asarray([p.T_shared_body if shared else p.T_own_body for p in rows]).reshape(
                                     -1, 4, 4))


def _world_from_shared(est: Any, gt: Any) -> tuple[np.ndarray, np.ndarray]:
    """``R, t`` of the shared frame in the world: the mean of ``G(t) E(t)^-1`` over the first drone's poses (full
    poses: a straight flight's positions alone leave the rotation about its line free)."""
    from fgslam.eval.metrics import _matrices, associate

    e, g = associate(est, gt)
    D = _matrices(g) @ np.linalg.inv(_matrices(e))
    U, _, Vt = np.linalg.svd(D[:, :3, :3].sum(axis=0))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return R, D[:, :3, 3].mean(axis=0)


def fleet_command(specs: list[tuple[str, dict[str, Any]]], sources: list[str], out: Path, *,
                  camera_from: Path | None = None, merge_every_s: float = 1.0, duration_s: float | None = None,
                  say: Any = None) -> dict[str, Any]:
    """Run the drones ``specs`` (driver name, options) and write ``out``; returns the report (fleet.json)."""
    from fgslam.backend.estimator import Estimator
    from fgslam.drivers import open_driver
    from fgslam.errors import FgslamError
    from fgslam.frontend.camera import CameraModel
    from fgslam.geometry import T_BODY_CAM_BOTTOM
    from fgslam.io.logformat import LogReader
    from fgslam.io.mapformat import write_map
    from fgslam.io.tum import write_tum
    from fgslam.types import ARDRONE_BOTTOM_CALIB

    if len(specs) < 2:
        raise FgslamError(f"a fleet needs at least two drones, got {len(specs)}")
    if out.exists() and not out.is_dir():
        raise FgslamError(f"{out} exists and is not a folder")
    names = _drone_names(sources)
    cam_meta = LogReader(camera_from, load_images=False).meta if camera_from is not None else None

    def make_estimator(driver: Any) -> Any:
        meta = getattr(driver, "meta", None)
        if meta is not None and meta.camera is not None:
            cam, T = meta.camera, meta.T_body_cam
        elif cam_meta is not None and cam_meta.camera is not None:
            cam, T = cam_meta.camera, cam_meta.T_body_cam
        else:
            cam, T = ARDRONE_BOTTOM_CALIB, T_BODY_CAM_BOTTOM
        return Estimator(CameraModel.from_intrinsics(cam), np.asarray(T, dtype=float))

    def merged(ev: MergeEvent) -> None:
        if say is not None:
            v = ev.verification
            say(f"{ev.t_s:6.1f} s  {ev.drone} against {ev.against}: " +
                (f"placed ({v.inliers} shared landmarks)" if v.accepted else f"not yet ({v.reason})"))

    with ExitStack() as stack:
        drivers: dict[str, Any] = {}
        for name, (kind, opts) in zip(names, specs, strict=True):
            drv = LogReader(opts["path"]) if kind == "log" else open_driver(kind, **opts)
            enter = getattr(drv, "__enter__", None)
            drivers[name] = stack.enter_context(drv) if enter is not None else drv
        live = any(kind != "log" for kind, _ in specs)
        res = run_fleet(drivers, make_estimator, FleetConfig(merge_every_s=merge_every_s), on_merge=merged,
                        duration_s=duration_s, background=live)
        truths = {n: d.ground_truth() if hasattr(d, "ground_truth") else None for n, d in drivers.items()}
        driver_stats = {}
        for n, d in drivers.items():
            st = getattr(d, "stats", None)
            to_json = getattr(st, "to_json", None)
            if callable(to_json):
                driver_stats[n] = to_json()
    out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"drones": {}, "shared_frame": names[0], "wall_s": res.wall_s,
                              "stream_s": res.stream_s, "merge_every_s": merge_every_s}
    align = None
    first_gt = truths.get(names[0])
    own_first = [p for p in res.poses if p.drone == names[0]]
    if first_gt is not None and len(first_gt) > 1 and own_first:
        align = _world_from_shared(_trajectory(own_first, False), first_gt)
    for name in names:
        mine = [p for p in res.poses if p.drone == name]
        d = out / name
        d.mkdir(exist_ok=True)
        if mine:
            write_tum(d / "trajectory.tum", _trajectory(mine, False))
        shared = [p for p in mine if p.T_shared_body is not None]
        if shared:
            write_tum(d / "shared.tum", _trajectory(shared, True))
        ms = np.asarray(res.step_ms[name]) if res.step_ms[name] else np.zeros(1)
        info: dict[str, Any] = {
            "poses": len(mine), "shared_poses": len(shared),
            "output_rate_hz": len(mine) / res.stream_s if res.stream_s > 0 else 0.0,
            "output_rate_wall_hz": len(mine) / res.wall_s if res.wall_s > 0 else 0.0,
            "step_ms_p50": float(np.percentile(ms, 50)), "step_ms_p95": float(np.percentile(ms, 95)),
            "step_ms_p99": float(np.percentile(ms, 99)), "step_ms_max": float(ms.max()),
            "measurements": res.counts.get(name, {}),
            **({"driver_stats": driver_stats[name]} if name in driver_stats else {}),
            "keyframes": int(res.estimators[name].status().keyframes) if res.estimators[name].fusion is not None
            else 0,
            "merged_at_s": res.frame.merged_at_s.get(name),
            "T_shared_drone": res.frame.T[name].tolist() if name in res.frame.T else None,
            "merge_attempts": sum(1 for ev in res.frame.events if ev.drone == name),
            "merge_attempt_ms_max": max((ev.wall_ms for ev in res.frame.events if ev.drone == name), default=0.0)}
        gt = truths.get(name)
        if align is not None and gt is not None and shared:
            from fgslam.eval.metrics import associate

            e, g = associate(_trajectory(shared, True), gt)
            R, t = align
            err = np.linalg.norm(e.positions_m @ R.T + t - g.positions_m, axis=1)
            info["shared_rmse_m"] = float(np.sqrt(np.mean(err ** 2)))
        report["drones"][name] = info
    if len(res.final_maps) >= 2:
        from fgslam.maps.merge import merge_maps

        order = [n for n in names if n in res.final_maps]
        try:
            mr = merge_maps([res.final_maps[n] for n in order], order)
        except FgslamError as exc:
            report["map_error"] = str(exc)
        else:
            if mr.merged is not None:
                write_map(out / "map", mr.merged)
            report["map"] = {"merged": [order[i] for i in mr.merged_maps], "not_merged": [order[i] for i in
                                                                                           mr.unmerged]}
    (out / "fleet.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    return report


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def fleet_processes_command(specs: list[tuple[str, dict[str, Any]]], sources: list[str], out: Path, *,
                            settings: Any = None, merge_every_s: float = 1.0, print_poses: bool = False,
                            say: Any = None) -> dict[str, Any]:
    """One ``fgslam run`` process per drone and the merger (:mod:`fgslam.maps.fleet_proc`); write ``out``.

    ``OUT/<drone>/`` is each drone's RUN folder (as ``fgslam run`` writes it) plus ``shared.tum`` (its poses in the
    shared frame, from its placement on); ``OUT/shared_poses.jsonl`` every pose the merger published (drone, t_ns,
    position, quaternion wxyz, in the shared frame or ``null`` before the drone is placed; also on stdout with
    ``print_poses``); ``OUT/map`` the drones' final maps merged; ``OUT/fleet.json`` the report: per drone the
    pipeline's frames received/dropped/fused, output rate, latencies (frame arrival to pose, in the drone's
    process; and the hop to the merger), when it was placed (wall seconds since the start), the failures."""
    import sys

    from fgslam.errors import FgslamError
    from fgslam.geometry import quat_wxyz_from_rot
    from fgslam.io.logformat import LogReader
    from fgslam.io.mapformat import read_map, write_map
    from fgslam.io.tum import write_tum
    from fgslam.maps.fleet_proc import DroneSpec, FleetProcesses, RunSettings, SharedPose

    if out.exists() and not out.is_dir():
        raise FgslamError(f"{out} exists and is not a folder")
    names = _drone_names(sources)
    out.mkdir(parents=True, exist_ok=True)
    jsonl = (out / "shared_poses.jsonl").open("w")

    def on_pose(sp: SharedPose) -> None:
        p = sp.pose
        T = p.T_shared_body
        row = {"drone": p.drone, "t_ns": p.t_ns,
               "shared": None if T is None else {"xyz": [round(float(v), 5) for v in T[:3, 3]],
                                                 "q_wxyz": [round(float(v), 6) for v in quat_wxyz_from_rot(
                                                     T[:3, :3])]}}
        line = json.dumps(row)
        jsonl.write(line + "\n")
        if print_poses:
            sys.stdout.write(line + "\n")

    fleet = FleetProcesses([DroneSpec(n, kind, opts) for n, (kind, opts) in zip(names, specs, strict=True)], out,
                           settings or RunSettings(), FleetConfig(merge_every_s=merge_every_s), on_pose=on_pose,
                           say=say)
    import signal

    def on_signal(signum: int, frame: object) -> None:
        fleet.stop()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        res = fleet.run()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        jsonl.close()
    truths = {n: LogReader(opts["path"], load_images=False).ground_truth() if kind == "log" else None
              for n, (kind, opts) in zip(names, specs, strict=True)}
    report: dict[str, Any] = {"mode": "processes", "drones": {}, "shared_frame": names[0], "wall_s": res.wall_s,
                              "merge_every_s": merge_every_s,
                              "errors": [{"drone": e.drone, "error": str(e), "kind": e.kind, "exitcode": e.exitcode}
                                         for e in res.errors], "warnings": res.warnings}
    mine_all = {n: [sp for sp in res.poses if sp.pose.drone == n] for n in names}
    align = None
    first_gt = truths.get(names[0])
    if first_gt is not None and len(first_gt) > 1 and mine_all[names[0]]:
        align = _world_from_shared(_trajectory([sp.pose for sp in mine_all[names[0]]], False), first_gt)
    for name in names:
        mine = mine_all[name]
        shared = [sp.pose for sp in mine if sp.pose.T_shared_body is not None]
        d = out / name
        d.mkdir(exist_ok=True)
        if shared:
            write_tum(d / "shared.tum", _trajectory(shared, True))
        m = res.metrics.get(name, {})
        hop = [1e3 * (sp.t_merged - sp.t_published) for sp in mine]
        info: dict[str, Any] = {
            "ok": name in res.metrics, "end_reason": m.get("end_reason"), "poses": len(mine),
            "shared_poses": len(shared), "output_rate_hz": m.get("output_rate_hz"),
            "frames_received": m.get("frames_received"), "frames_processed": m.get("frames_processed"),
            "frames_dropped": m.get("frames_dropped"), "frames_dropped_in_driver": m.get("frames_dropped_in_driver"),
            "latency_ms_p50": m.get("latency_ms_p50"), "latency_ms_p95": m.get("latency_ms_p95"),
            "navdata_latency_ms_p50": m.get("navdata_latency_ms_p50"),
            "navdata_latency_ms_p95": m.get("navdata_latency_ms_p95"),
            "merger_hop_ms_p50": _pct(hop, 50), "merger_hop_ms_p95": _pct(hop, 95),
            "keyframes": m.get("keyframes"), "wall_s": m.get("wall_s"), "cpu_utilisation": m.get("cpu_utilisation"),
            "first_pose_s": res.first_pose_s.get(name), "snapshots": res.snapshots.get(name, 0),
            "snapshot_ms_max": m.get("snapshot_ms_max"),
            "merged_at_s": res.frame.merged_at_s.get(name),
            "T_shared_drone": res.frame.T[name].tolist() if name in res.frame.T else None,
            "merge_attempts": sum(1 for ev in res.frame.events if ev.drone == name),
            "merge_attempt_ms_max": max((ev.wall_ms for ev in res.frame.events if ev.drone == name), default=0.0),
            "merge_reasons": [f"{ev.t_s:.1f} s: {ev.verification.reason or 'placed'}" for ev in res.frame.events
                              if ev.drone == name],
            "error": next((str(e) for e in res.errors if e.drone == name), None)}
        gt = truths.get(name)
        if align is not None and gt is not None and shared:
            from fgslam.eval.metrics import associate

            e, g = associate(_trajectory(shared, True), gt)
            R, t = align
            err = np.linalg.norm(e.positions_m @ R.T + t - g.positions_m, axis=1)
            info["shared_rmse_m"] = float(np.sqrt(np.mean(err ** 2)))
        report["drones"][name] = info
    finals = {}
    for name in names:
        if (out / name / "map" / "meta.yaml").is_file() or (out / name / "map").is_dir():
            try:
                finals[name] = read_map(out / name / "map")
            except (FgslamError, OSError) as exc:
                report["warnings"].append(f"{name}: its map could not be read: {exc}")
    if len(finals) >= 2:
        from fgslam.maps.merge import merge_maps

        order = [n for n in names if n in finals]
        try:
            mr = merge_maps([finals[n] for n in order], order)
        except FgslamError as exc:
            report["map_error"] = str(exc)
        else:
            if mr.merged is not None:
                write_map(out / "map", mr.merged)
            report["map"] = {"merged": [order[i] for i in mr.merged_maps],
                             "not_merged": [order[i] for i in mr.unmerged]}
    (out / "fleet.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    return report
