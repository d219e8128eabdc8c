"""The rerun view: a simulated flight logged live (the estimator's and the pipeline's viewer), read back from the
.rrd."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from fgslam.backend.dead_reckoning import integrate_navdata
from fgslam.backend.estimator import Estimator
from fgslam.cli import app
from fgslam.config import Config
from fgslam.frontend.camera import CameraModel
from fgslam.io.logformat import LogReader
from fgslam.online import Pipeline
from fgslam.types import Sensor
from fgslam.viz.rerun_view import RerunView, ViewerError, covariance_ellipsoid, read_recording, recording_rows

T_END_NS = 2_500_000_000  # the first 2.5 s of translate-y-2m: keyframes, landmarks and covariance, in seconds


def _strip_points(rows: dict[str, list[tuple[int | None, dict[str, Any]]]], prefix: str) -> np.ndarray:
    """The points of a segmented path (``prefix/<k>``) in order, without the repeated joint of each segment."""
    keys = sorted((e for e in rows if e.startswith(prefix) and e[len(prefix):].isdigit()),
                  key=lambda e: int(e[len(prefix):]))
    pts = []
    for i, e in enumerate(keys):
        (_, comps), = rows[e]
        seg = np.asarray(comps["LineStrips3D:strips"][0] if "LineStrips3D:strips" in comps
                         else comps["Points3D:positions"], dtype=float)
        pts.append(seg if i == 0 else seg[1:])
    return np.vstack(pts)


@pytest.fixture(scope="module")
def live(simulated_log, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """translate-y-2m's first 2.5 s through the estimator with a RerunView in save mode."""
    log = simulated_log("translate-y-2m")
    reader = LogReader(log)
    est = Estimator(CameraModel.from_intrinsics(reader.meta.camera), reader.meta.T_body_cam, Config().backend,
                    Config().frontend)
    path = tmp_path_factory.mktemp("viz") / "recording.rrd"
    view = RerunView("save", path)
    nav_t, nav = [], []
    for m in reader.stream(sensors=tuple(s for s in reader.streams if s is not Sensor.GROUND_TRUTH)):
        if m.t_ns > T_END_NS:
            break
        view.step(m, est.step(m), est)
        if m.sensor is Sensor.NAVDATA:
            nav_t.append(m.t_ns)
            nav.append(list(m.data)[:7])
    view.close()
    return {"path": path, "est": est, "view": view, "nav_t": np.asarray(nav_t), "nav": np.asarray(nav),
            "rows": recording_rows(path)}


def test_live_view_writes_a_readable_recording(live: dict[str, Any]) -> None:
    path, est, rows = live["path"], live["est"], live["rows"]
    assert path.stat().st_size > 100_000
    assert path.read_bytes()[:4] == b"RRF2"  # rerun's file magic
    summary = read_recording(path)
    frames = len(est.frame_results)
    assert frames > 50
    assert summary["/world/camera"]["rows"] >= frames  # one camera pose per frame (+ the static pinhole)
    assert summary["/world/camera/image"]["rows"] == (frames + 1) // 2  # every 2nd frame's image
    assert summary["/plots/frontend/tracks"]["rows"] == frames
    assert summary["/world/camera/tracks"]["rows"] == summary["/world/camera/motion"]["rows"] == frames
    _, tr = rows["/world/camera/tracks"][-1]
    assert len(tr["Points2D:positions"]) == len(est.frame_results[-1].track_ids)
    t_all = [t for rs in rows.values() for t, _ in rs if t is not None]
    assert 0 <= min(t_all) and max(t_all) <= T_END_NS  # the measurement-time timeline, ns
    # the image is the frame with its tracks drawn (a 640x360 JPEG)
    _, comps = rows["/world/camera/image"][-1]
    img = cv2.imdecode(np.asarray(comps["EncodedImage:blob"][0], dtype=np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (360, 640, 3)
    assert comps["EncodedImage:media_type"] == ["image/jpeg"]


def test_live_view_paths_match_the_estimator(live: dict[str, Any]) -> None:
    rows, est = live["rows"], live["est"]
    fused = _strip_points(rows, "/world/fused/path/")
    traj = est.trajectory()
    np.testing.assert_allclose(fused, traj.positions_m, atol=1e-5)  # float32 in the recording
    navdata = _strip_points(rows, "/world/navdata/path/")
    np.testing.assert_allclose(navdata, integrate_navdata(live["nav_t"], live["nav"]), atol=1e-5)
    visual = _strip_points(rows, "/world/visual/")
    pnp = np.array([fr.pose.T_world_body[:3, 3] for fr in est.frame_results if fr.pose is not None])
    np.testing.assert_allclose(visual, pnp, atol=1e-5)
    ys = [c["Scalars:scalars"][0] for _, c in rows["/plots/y/fused"]]
    np.testing.assert_allclose(ys, traj.positions_m[:, 1], atol=1e-6)


def test_live_view_keyframes_landmarks_covariance(live: dict[str, Any]) -> None:
    rows, est = live["rows"], live["est"]
    kf_entities = [e for e in rows if e.startswith("/world/keyframes/") and e.rsplit("/", 1)[1].isdigit()]
    n_kf = sum(fr.is_keyframe for fr in est.frame_results)
    assert len(kf_entities) == n_kf >= 3
    comps = {k for _, c in rows[kf_entities[0]] for k in c}
    assert {"Transform3D:translation", "Pinhole:image_from_camera"} <= comps  # a frustum
    t_lm, lm = rows["/world/landmarks"][-1]
    assert len(lm["Points3D:positions"]) > 20
    # landmarks are re-logged at keyframes at most once a second
    times = [t for t, _ in rows["/world/landmarks"]]
    assert len(times) <= T_END_NS / 1e9 + 1 and all(b - a >= 1e9 for a, b in zip(times, times[1:], strict=False))
    assert np.allclose(np.asarray(lm["Points3D:positions"])[:, 2], 0.0, atol=0.1)  # the floor
    _, cov = rows["/world/covariance"][-1]
    half = np.asarray(cov["Ellipsoids3D:half_sizes"][0])
    assert np.all(half > 0) and np.all(half < 0.5)
    assert rows["/plots/sigma_m/x"]


def test_view_cost_is_reported(live: dict[str, Any]) -> None:
    s = live["view"].stats()
    assert s["view_frames"] == len(live["est"].frame_results)
    assert s["view_ms_per_frame"] > 0 and s["view_calls"] > s["view_frames"]


def test_covariance_ellipsoid_reproduces_the_world_covariance() -> None:
    rng = np.random.default_rng(1)
    A = rng.normal(size=(6, 6))
    cov6 = A @ A.T * 1e-4
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    half, q_xyzw, sigma = covariance_ellipsoid(R, cov6, n_sigma=3.0)
    from fgslam.geometry import rot_from_quat_wxyz

    V = rot_from_quat_wxyz(np.array([q_xyzw[3], *q_xyzw[:3]]))
    C = R @ cov6[3:, 3:] @ R.T
    np.testing.assert_allclose(V @ np.diag((half / 3) ** 2) @ V.T, C, atol=1e-12)
    np.testing.assert_allclose(sigma, np.sqrt(np.diag(C)))


def test_pipeline_calls_the_view(simulated_log, tmp_path: Path) -> None:
    """The online pipeline with the view as its viewer: every step (fused poses, frames) through view.step."""

    class FirstSeconds(LogReader):  # the log driver, ending at T_END_NS
        def stream(self, *args: Any, **kwargs: Any) -> Any:
            for m in super().stream(*args, **kwargs):
                if m.t_ns > T_END_NS:
                    return
                yield m

    view = RerunView("save", tmp_path / "run" / "recording.rrd")
    pipe = Pipeline(FirstSeconds(simulated_log("translate-y-2m")), Config(), tmp_path / "run", viewer=view)
    metrics = pipe.run()
    assert view.closed
    s = view.stats()
    assert s["view_frames"] == metrics["frames_processed"] > 0
    summary = read_recording(tmp_path / "run" / "recording.rrd")
    assert summary["/world/camera/image"]["rows"] > 0
    assert summary["/plots/x/fused"]["rows"] == metrics["outputs"]  # every fused pose, in the path's series
    assert any(e.startswith("/world/navdata/path/") for e in summary)


def test_cli_replay_and_compare_save_a_recording(simulated_log, tmp_path: Path) -> None:
    log = simulated_log("translate-y-2m")
    run = tmp_path / "run"
    res = CliRunner().invoke(app, ["replay", str(log), "--method", "navdata", "--out", str(run), "--rerun", "save",
                                   "--quiet"])
    assert res.exit_code == 0, res.output
    s = read_recording(run / "recording.rrd")
    assert s["/world/trajectories/navdata/position"]["rows"] == len(LogReader(log).times(Sensor.NAVDATA))
    assert s["/world/trajectories/groundtruth/path"]["static"]
    out = tmp_path / "cmp"
    res = CliRunner().invoke(app, ["compare", str(log), "-m", "navdata", "--out", str(out), "--no-plots",
                                   "--rerun", "save"])
    assert res.exit_code == 0, res.output
    s = read_recording(out / "recording.rrd")
    assert {"/world/trajectories/navdata/path", "/world/trajectories/groundtruth/path"} <= set(s)


def test_view_errors_are_typed_one_liners(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ViewerError, match="cannot write the recording"):
        RerunView("save", blocker / "recording.rrd")
    with pytest.raises(ViewerError, match="unknown rerun mode"):
        RerunView("show", tmp_path / "r.rrd")
    with pytest.raises(ViewerError, match="no such recording"):
        read_recording(tmp_path / "missing.rrd")
    not_rrd = tmp_path / "not.rrd"
    not_rrd.write_bytes(b"hello, not a recording")
    with pytest.raises(ViewerError, match="not a readable rerun recording"):
        read_recording(not_rrd)
    res = CliRunner().invoke(app, ["compare", str(tmp_path), "--out", str(tmp_path / "c"), "--rerun", "show"])
    assert res.exit_code != 0


def test_spawn_without_a_display_is_a_typed_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    with pytest.raises(ViewerError, match="no display"):
        RerunView("spawn")


def test_serve_gives_a_url() -> None:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    view = RerunView("serve", grpc_port=port, web=False)
    # rerun < 0.47 serves ".../proxy", 0.47 on ".../relay": the URL names the port, and the server listens on it
    assert view.url is not None and re.fullmatch(rf"rerun\+http://127\.0\.0\.1:{port}/(proxy|relay)", view.url)
    with socket.create_connection(("127.0.0.1", port), timeout=5):
        pass
    view.close()


def test_a_logging_error_never_stops_the_estimator(live: dict[str, Any], tmp_path: Path) -> None:
    """The view contains its own failures (a broken estimator object here): counted, logged, the run goes on."""
    from fgslam.backend.step import StepResult
    from fgslam.types import CameraFrame, Measurement

    view = RerunView("save", tmp_path / "r.rrd")
    est = live["est"]
    fr = est.frame_results[-1]

    class Broken:  # an estimator whose estimate is gone
        def camera_mount(self) -> Any:
            return est.camera_mount()

        def pose_at(self, t_ns: int) -> Any:
            raise RuntimeError("the estimate is gone")

    view.step(Measurement(fr.t_ns, Sensor.CAMERA, CameraFrame(np.zeros((360, 640), np.uint8))),
              StepResult(fr.t_ns, Sensor.CAMERA, frame=fr), Broken())  # type: ignore[arg-type]
    view.close()
    assert view.stats()["view_errors"] == 1


def test_cli_run_rerun_save(tmp_path: Path) -> None:
    """``fgslam run --rerun save`` on a short simulated log writes RUN/recording.rrd beside the run."""
    from fgslam.sim.scenarios import scenario_from_trajectory_file
    from fgslam.sim.simulate import simulate

    from .test_simulate import write_tum

    log = tmp_path / "sim"
    simulate(scenario_from_trajectory_file(write_tum(tmp_path / "t.tum", duration_s=1.5)), log, seed=0)
    run = tmp_path / "run"
    res = CliRunner().invoke(app, ["run", "--driver", "log", "--path", str(log), "--out", str(run), "--quiet",
                                   "--rerun", "save"])
    assert res.exit_code == 0, res.output
    assert (run / "trajectory.tum").is_file()
    s = read_recording(run / "recording.rrd")
    assert s["/world/camera/tracks"]["rows"] > 0 and s["/plots/x/fused"]["rows"] > 0
    bad = CliRunner().invoke(app, ["run", "--driver", "log", "--path", str(log), "--out", str(tmp_path / "r2"),
                                   "--quiet", "--rerun", "show"])
    assert bad.exit_code == 1 and "unknown rerun mode" in bad.output
