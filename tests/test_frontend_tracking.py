"""Frontend behaviour: keyframe policy, tracking on a simulated log, loss and relocalisation, target masking,
bad input (black frame, wrong size/dtype, NaN prediction, corrupt image), the dataset readers, ``fgslam track``."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from fgslam.errors import FrontendError, LogFormatError
from fgslam.frontend import Frontend, FrontendConfig, TrackingState
from fgslam.frontend.camera import CameraModel
from fgslam.frontend.keyframes import KeyframePolicy
from fgslam.frontend.target import points_in_polygon
from fgslam.frontend.track_log import iter_log_frames, make_predictor
from fgslam.geometry import T_BODY_CAM_BOTTOM
from fgslam.io.datasets import EurocCameraReader, KittiOdometryReader
from fgslam.io.logformat import LogReader
from fgslam.sim.world import make_target_image
from fgslam.types import UCL_DRONE_BOTTOM

MS = 1_000_000


def test_keyframe_policy_rules() -> None:
    p = KeyframePolicy(FrontendConfig(kf_min_tracked_ratio=0.6, kf_parallax_px=40.0, kf_max_interval_s=1.0,
                                      kf_min_interval_s=0.1))
    assert p.decide(0, None, 0, 0, 0.0, False, 100) == "first"
    assert p.decide(0, None, 0, 0, 0.0, False, 0) is None
    assert p.decide(50 * MS, 0, 90, 100, 5.0, True, 100) == "recovered"
    assert p.decide(50 * MS, 0, 10, 100, 100.0, False, 100) is None  # too soon after the last keyframe
    assert p.decide(200 * MS, 0, 59, 100, 5.0, False, 100) == "tracked_ratio"
    assert p.decide(200 * MS, 0, 61, 100, 41.0, False, 100) == "parallax"
    assert p.decide(200 * MS, 0, 61, 100, 39.0, False, 100) is None
    assert p.decide(1000 * MS, 0, 100, 100, 0.0, False, 100) == "time"


def _frames(log):
    reader = LogReader(log)
    predict = make_predictor(reader, "groundtruth")
    return reader, predict, list(iter_log_frames(reader))


def test_tracking_translate_y_with_black_frames_then_relocalises(simulated_log) -> None:
    reader, predict, frames = _frames(simulated_log("translate-y-2m", 0))
    fe = Frontend(CameraModel.from_intrinsics(reader.meta.camera), reader.meta.T_body_cam, FrontendConfig())
    states = []
    for k, (t_ns, img, alt) in enumerate(frames[:100]):
        if 60 <= k < 64:
            img = np.zeros_like(img)
        res = fe.track(t_ns, img, predict(t_ns), alt)
        states.append(res.state)
        if res.pose is not None:
            assert np.linalg.norm(res.pose.T_world_body[:3, 3] - predict(t_ns)[:3, 3]) < 0.03
        assert len(res.obs_ids) == len(set(res.obs_ids.tolist()))
        if k == 5:
            assert res.state is TrackingState.OK and res.pose.n_inliers > 100 and res.n_tracked > 200
    assert states[0] is TrackingState.INITIALISING and states[1] is TrackingState.OK
    assert all(s is TrackingState.LOST for s in states[60:64])
    assert states[64] is TrackingState.RELOCALISED
    assert states[65] is TrackingState.OK
    kfs = fe.keyframes
    assert kfs[0].t_ns == frames[0][0] and len(kfs) >= 3


def test_black_first_frame_wrong_input_and_nan_prediction() -> None:
    cam = CameraModel.from_intrinsics(UCL_DRONE_BOTTOM)
    fe = Frontend(cam, T_BODY_CAM_BOTTOM)
    black = np.zeros((360, 640), np.uint8)
    res = fe.track(0, black, None, None)
    assert res.state is TrackingState.INITIALISING and len(res.track_ids) == 0 and not res.is_keyframe
    nan_pose = np.full((4, 4), np.nan)
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.integers(0, 256, (360, 640), dtype=np.uint8), (0, 0), 2.0)
    res = fe.track(33 * MS, tex, nan_pose, float("nan"))
    assert len(res.track_ids) > 100 and not res.prediction_used and not res.new_landmarks
    with pytest.raises(FrontendError):
        fe.track(66 * MS, np.zeros((100, 100), np.uint8))
    with pytest.raises(FrontendError):
        fe.track(66 * MS, np.zeros((360, 640), np.float32))
    with pytest.raises(FrontendError):
        fe.track(66 * MS, tex, np.eye(3))
    res = fe.track(66 * MS, cv2.cvtColor(tex, cv2.COLOR_GRAY2BGR))
    assert res.n_tracked > 100


def test_corrupt_image_file_raises_typed_error(tmp_path, datasets_dir) -> None:
    src = datasets_dir / "euroc_v101_micro/mav0/cam0"
    seq = tmp_path / "mav0" / "cam0"
    (seq / "data").mkdir(parents=True)
    (seq / "sensor.yaml").write_text((src / "sensor.yaml").read_text())
    (seq / "data.csv").write_text("#timestamp [ns],filename\n1,1.png\n")
    (seq / "data" / "1.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really a png")
    with pytest.raises(LogFormatError, match="corrupt"):
        list(EurocCameraReader(tmp_path).stream())
    lenient = EurocCameraReader(tmp_path, strict=False)
    assert list(lenient.stream()) == [] and len(lenient.problems) == 1


def _scene_with_target(rng: np.random.Generator, offset_px: int) -> tuple[np.ndarray, np.ndarray]:
    tex = cv2.GaussianBlur(rng.integers(0, 256, (360, 640), dtype=np.uint8), (0, 0), 1.5)
    target = cv2.resize(make_target_image(256), (150, 150), interpolation=cv2.INTER_AREA)
    x0, y0 = 200 + offset_px, 100
    img = tex.copy()
    img[y0 : y0 + 150, x0 : x0 + 150] = target
    corners = np.array([[x0, y0], [x0 + 150, y0], [x0 + 150, y0 + 150], [x0, y0 + 150]], float)
    return img, corners


def test_target_features_are_masked() -> None:
    cam = CameraModel.from_intrinsics(UCL_DRONE_BOTTOM)
    fe = Frontend(cam, T_BODY_CAM_BOTTOM, FrontendConfig(), target_image=make_target_image(256))
    base = np.random.default_rng(5)
    state = base.bit_generator.state
    for k in range(8):
        base.bit_generator.state = state  # the same floor, the target slides 4 px per frame
        img, corners = _scene_with_target(base, 4 * k)
        res = fe.track(k * 33 * MS, img)
        assert res.target is not None
        np.testing.assert_allclose(res.target.corners_px, corners, atol=3.0)
        assert not points_in_polygon(res.tracks_uv_px, corners, 0.0).any()
        assert len(res.track_ids) > 100


def test_dataset_readers(datasets_dir) -> None:
    e = EurocCameraReader(datasets_dir / "euroc_v101_micro",
                          datasets_dir / "euroc_v101_micro/groundtruth/V1_01_easy_groundtruth_tum.txt")
    assert len(e) == 95 and e.camera.width == 752
    first = next(iter(e.stream()))
    assert first.t_ns == 1403715273262142976 and first.data.image.shape == (480, 752)
    assert len(e.ground_truth()) > 1000
    k = KittiOdometryReader(datasets_dir / "kitti_mono_snippets/KITTI_sequence_1")
    assert len(k) == 51 and (k.camera.width, k.camera.height) == (1226, 370)
    assert k.camera.intrinsics.fx == pytest.approx(707.0912)
    assert len(k.ground_truth()) == 51
    fe = Frontend(k.camera, k.T_body_cam)
    results = [fe.track(m.t_ns, m.data.image) for _, m in zip(range(5), k.stream(), strict=False)]
    assert all(len(r.track_ids) > 50 for r in results[1:])


def test_track_command_writes_frontend_json(simulated_log, tmp_path) -> None:
    from fgslam.cli import app

    out = tmp_path / "track"
    res = CliRunner().invoke(app, ["track", str(simulated_log("translate-y-2m", 0)), "--out", str(out), "-q",
                                   "--video"])
    assert res.exit_code == 0, res.output
    d = json.loads((out / "frontend.json").read_text())
    assert set(d["summary"]) >= {"ms_p50", "ms_p95", "frames", "keyframes"}
    assert d["summary"]["frames"] == len(d["frames"]) > 200
    assert set(d["frames"][0]) >= {"t_ns", "n_tracked", "n_new", "is_keyframe", "ms"}
    assert (out / "tracks.mp4").exists() or (out / "tracks.png").exists()
    bad = CliRunner().invoke(app, ["track", str(tmp_path / "nope"), "--out", str(out)])
    assert bad.exit_code == 1


def _old_views(log, loop_merge: bool) -> tuple[Frontend, int, list[float], list[float]]:
    """Run the front-end over ``log`` on ground-truth predictions; returns it, the views of landmarks first seen
    over ``loop_min_age_s`` before (and not tracked since the previous frame), those views' reprojection errors
    (px) from the ground-truth pose, and the errors of the other views of the same frames."""
    reader, predict, frames = _frames(log)
    cfg = FrontendConfig(loop_merge=loop_merge)
    cam = CameraModel.from_intrinsics(reader.meta.camera)
    fe = Frontend(cam, reader.meta.T_body_cam, cfg)
    first: dict[int, int] = {}
    prev: set[int] = set()
    n_old, errs, others = 0, [], []
    for t_ns, img, alt in frames:
        res = fe.track(t_ns, img, predict(t_ns), alt)
        T_cam_world = np.linalg.inv(predict(t_ns) @ reader.meta.T_body_cam)
        frame_errs, old = [], []
        for j, uv in zip(res.obs_ids.tolist(), res.obs_uv_px, strict=True):
            first.setdefault(j, t_ns)
            q = T_cam_world[:3, :3] @ fe._landmarks[j].p_world_m + T_cam_world[:3, 3]
            frame_errs.append(float(np.linalg.norm(cam.K[:2, :2] @ (q[:2] / q[2]) + cam.K[:2, 2] - uv)))
            old.append(j not in prev and (t_ns - first[j]) / 1e9 > cfg.loop_min_age_s)
        if any(old):
            n_old += sum(old)
            errs += [e for e, o in zip(frame_errs, old, strict=True) if o]
            others += [e for e, o in zip(frame_errs, old, strict=True) if not o]
        prev = set(res.track_ids.tolist())
    return fe, n_old, errs, others


def test_loop_merge_reacquires_old_landmarks_while_tracking_is_fine(simulated_log) -> None:
    # back-and-forth-y-2m comes back over its start with tracking never lost: re-acquisition by re-detection
    # runs only when tracks run short, the loop merge re-finds more of the old map, and its views are right
    log = simulated_log("back-and-forth-y-2m", 0)
    on, n_on, errs, others = _old_views(log, True)
    off, n_off, _, _ = _old_views(log, False)
    assert off.loop_merged_tracks == 0
    assert on.loop_merged_tracks > 100 and n_on > n_off + 50
    # the re-acquired views fit the ground-truth pose as well as the tracked ones of the same frames (the
    # front-end's own map, not bundle-adjusted, is ~3 px off): right matches, not descriptor look-alikes
    assert np.median(errs) < np.median(others) + 0.5 and np.percentile(errs, 95) < np.percentile(others, 95) + 1.0


def test_klt_prewarp_by_the_rotation_homography_tracks_a_fast_turn() -> None:
    # a textured image turned by 3 deg about its centre (a yaw turn seen by a downward camera): LK with the
    # previous image pre-warped by the known rotation's homography lands on the true positions, plain LK is off
    from fgslam.frontend.tracking import KltTracker

    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur((rng.random((240, 320)) * 255).astype(np.uint8), (0, 0), 2.0)
    c = (160.0, 120.0)
    A = cv2.getRotationMatrix2D(c, 3.0, 1.0)
    nxt = cv2.warpAffine(img, A, (320, 240), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    nxt = np.clip(nxt + rng.normal(0.0, 2.0, nxt.shape), 0, 255).astype(np.uint8)  # sensor noise, as rendered
    pts = np.column_stack([rng.uniform(60, 260, 200), rng.uniform(50, 190, 200)]).astype(np.float32)
    truth = pts @ A[:, :2].T + A[:, 2]
    H = np.vstack([A, [0.0, 0.0, 1.0]])
    klt = KltTracker(21, 3, 1.0)
    plain, ok_plain = klt.track(img, nxt, pts)
    warped, ok_warped = klt.track(img, nxt, pts, H_prev_next=H)
    err_plain = np.linalg.norm(plain[ok_plain] - truth[ok_plain], axis=1)
    err_warped = np.linalg.norm(warped[ok_warped] - truth[ok_warped], axis=1)
    assert ok_warped.mean() > 0.8 and ok_plain.mean() > 0.8
    assert np.median(err_warped) < 0.5 * np.median(err_plain)


def test_klt_backward_levels_check_the_same_tracks() -> None:
    # a 12 px shift with some points made inconsistent: the backward track on fewer pyramid levels (it starts at
    # the forward track's start) keeps the true tracks and drops the broken ones, like the full pyramid
    from fgslam.errors import ConfigError
    from fgslam.frontend.tracking import KltTracker

    rng = np.random.default_rng(5)
    img = cv2.GaussianBlur((rng.random((240, 320)) * 255).astype(np.uint8), (0, 0), 2.0)
    nxt = np.roll(img, (5, 12), axis=(0, 1))
    nxt[100:140, 140:180] = rng.integers(0, 255, (40, 40))  # an occluded patch: its tracks cannot be right
    pts = np.column_stack([rng.uniform(40, 280, 300), rng.uniform(40, 200, 300)]).astype(np.float32)
    truth = pts + np.array([12.0, 5.0], np.float32)
    full, ok_full = KltTracker(21, 3, 1.0).track(img, nxt, pts)
    short, ok_short = KltTracker(21, 3, 1.0, backward_levels=1).track(img, nxt, pts)
    assert np.array_equal(full, short)  # the forward track is the same
    # points whose window (21 px) reaches into the patch see part of it
    near = (pts[:, 0] > 118) & (pts[:, 0] < 182) & (pts[:, 1] > 78) & (pts[:, 1] < 142)
    inside = (pts[:, 0] > 140) & (pts[:, 0] < 180) & (pts[:, 1] > 100) & (pts[:, 1] < 140)
    for pos, ok in ((full, ok_full), (short, ok_short)):
        clear = ok & ~near
        assert ok[~near].mean() > 0.95 and np.abs(pos[clear] - truth[clear]).max() < 0.5
        assert ok[inside].mean() < 0.5
    assert (ok_full != ok_short).mean() < 0.05
    with pytest.raises(ConfigError, match="klt_backward_levels"):
        FrontendConfig(klt_backward_levels=-2)


def test_parallax_keyframes_need_translation_not_rotation() -> None:
    # the same floor features seen again after a pure 6-degree tilt (more image motion than the 40 px rule) and
    # after a 50 px translation: only the translation is baseline
    from fgslam.frontend.frontend import _Landmark
    from fgslam.frontend.keyframes import Keyframe
    from fgslam.geometry import rot_from_euler

    cam = CameraModel.from_intrinsics(UCL_DRONE_BOTTOM)
    fx = float(cam.K[0, 0])
    rng = np.random.default_rng(0)
    p_w = np.column_stack([rng.uniform(-0.6, 0.6, 80), rng.uniform(-0.4, 0.4, 80), np.zeros(80)])
    ids = np.arange(80)

    def view(T_world_cam: np.ndarray) -> np.ndarray:
        T = np.linalg.inv(T_world_cam)
        p_c = p_w @ T[:3, :3].T + T[:3, 3]
        return p_c[:, :2] / p_c[:, 2:3]

    T_kf = np.eye(4)
    T_kf[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down from 1 m
    T_kf[2, 3] = 1.0
    turn = np.eye(4)
    turn[:3, :3] = rot_from_euler(np.radians(6.0), 0.0, 0.0)
    shift = np.eye(4)
    shift[0, 3] = 50.0 / fx  # 50 px of image motion at 1 m

    def reason(T_cur: np.ndarray, derotate: bool) -> str | None:
        fe = Frontend(cam, T_BODY_CAM_BOTTOM, FrontendConfig(kf_parallax_derotate=derotate))
        xy_kf = view(T_kf)
        fe._keyframes = [Keyframe(0, 0, T_kf, ids, cam.normalized_to_pixels(xy_kf), xy_kf, None)]
        fe._landmarks = {int(j): _Landmark(p_w[j], np.zeros(32, np.uint8), "floor", [], []) for j in ids}
        fe._ids = ids.copy()
        fe._uv = cam.normalized_to_pixels(view(T_cur)).astype(np.float32)
        return fe._keyframe_reason(int(0.3e9), False, T_cur)

    assert reason(T_kf @ turn, derotate=False) == "parallax"  # the pixels alone: the tilt looks like baseline
    assert reason(T_kf @ turn, derotate=True) is None
    assert reason(shift @ T_kf, derotate=True) == "parallax"


def test_deferred_loop_merge_gives_the_same_tracks_whenever_it_runs(simulated_log) -> None:
    # loop_merge_deferred (default): a keyframe's loop merge waits; run at once after the keyframe's result (as an
    # idle online caller does) or by the next track() (replay), the front-end gives the same tracks
    log = simulated_log("back-and-forth-y-2m", 0)
    reader, predict, frames = _frames(log)
    cam = CameraModel.from_intrinsics(reader.meta.camera)
    eager, lazy = Frontend(cam, reader.meta.T_body_cam), Frontend(cam, reader.meta.T_body_cam)
    pending_seen = 0
    for t_ns, img, alt in frames:
        a = eager.track(t_ns, img, predict(t_ns), alt)
        b = lazy.track(t_ns, img, predict(t_ns), alt)
        assert a.obs_ids.tolist() == b.obs_ids.tolist() and np.allclose(a.obs_uv_px, b.obs_uv_px)
        pending_seen += eager.has_pending
        eager.finish_pending()
        assert not eager.has_pending and eager.finish_pending() == 0
    lazy.finish_pending()
    assert pending_seen > 10 and eager.loop_merged_tracks == lazy.loop_merged_tracks > 100
    # a rejected frame's tracks are dropped with the merge that would have carried them on
    frames_iter = iter(frames)
    fe = Frontend(cam, reader.meta.T_body_cam)
    while not fe.has_pending:
        t_ns, img, alt = next(frames_iter)
        fe.track(t_ns, img, predict(t_ns), alt)
    fe.drop_tracks()
    assert not fe.has_pending and fe.finish_pending() == 0


def test_the_estimator_runs_a_keyframes_loop_merge_when_idle(simulated_log) -> None:
    # Estimator.idle_work (the online loop calls it when nothing waits): runs the pending merge, else says no
    from fgslam.backend.estimator import Estimator
    from fgslam.types import CameraFrame, Sensor

    reader = LogReader(simulated_log("back-and-forth-y-2m", 0))
    est = Estimator(CameraModel.from_intrinsics(reader.meta.camera), reader.meta.T_body_cam)
    ran = 0
    try:
        for m in reader.stream():
            est.step(m)
            pending = est.frontend.has_pending
            assert est.idle_work() is pending and not est.frontend.has_pending
            assert not est.idle_work()
            ran += pending and m.sensor is Sensor.CAMERA and isinstance(m.data, CameraFrame)
    finally:
        est.close()
    assert ran > 10 and est.stats()["loop_merged_tracks"] > 100
