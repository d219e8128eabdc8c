"""The iSAM2 smoother: accuracy on a simulated flight, delayed images, bad input, agreement with batch LM."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from fgslam.backend.config import Isam2Config, NavdataNoiseConfig
from fgslam.backend.estimator import run_estimator
from fgslam.backend.isam2 import Isam2Fusion
from fgslam.backend.smoother.recovery import culprit_landmark as _culprit_landmark
from fgslam.errors import ConfigError, FgslamError
from fgslam.eval.metrics import trajectory_metrics
from fgslam.factors.keys import X
from fgslam.frontend.config import FrontendConfig
from fgslam.io.logformat import LogReader
from fgslam.types import Measurement, Navdata, Sensor, SonarAltitude
from tests.synthetic import outputs_after_alignment


@pytest.fixture(scope="module")
def ty2_run(simulated_log):
    reader = LogReader(simulated_log("translate-y-2m"))
    est, _ = run_estimator(reader)
    return reader, est


def test_fuses_vision_sonar_navdata_on_translate_y(ty2_run):
    reader, est = ty2_run
    gt = reader.ground_truth()
    fused = trajectory_metrics(est.fusion.trajectory(), gt)
    kfs = trajectory_metrics(est.fusion.keyframes(), gt)
    # navdata alone drifts tens of cm here; the graph stays within a few mm per metre
    assert fused["drift_percent"] < 1.0 and kfs["ate_rmse_m"] < 0.01
    # output at every navdata sample
    assert len(est.fusion.trajectory()) == outputs_after_alignment(len(reader.times(Sensor.NAVDATA)), est.stats())
    assert est.fusion.stats()["landmarks"] > 100
    cov = est.fusion.marginal_covariance()
    assert cov is not None and cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) > 0)
    # between keyframes the output follows the tracking frames' refined poses: no sawtooth at keyframes
    assert est.fusion.stats()["frames_tracked"] > 100
    assert fused["max_jump_m"] < 0.008


def test_frontend_map_follows_the_graph(ty2_run):
    _, est = ty2_run
    graph = est.fusion.landmark_estimates()
    front = est.frontend.landmarks
    shared = [j for j in graph if j in front]
    assert len(shared) > 100
    # the last update moved the front-end's landmarks onto the graph's estimates (sync_frontend_map)
    assert max(float(np.linalg.norm(front[j] - graph[j])) for j in shared) < 1e-9


def test_without_tracking_frames_the_output_drifts_between_keyframes(ty2_run):
    reader, est = ty2_run
    cfg = Isam2Config(track_frames=False, bootstrap_state_interval_s=0.0)
    keyframes_only, _ = run_estimator(reader, cfg)
    gt = reader.ground_truth()
    tracked = trajectory_metrics(est.fusion.trajectory(), gt)
    untracked = trajectory_metrics(keyframes_only.fusion.trajectory(), gt)
    assert keyframes_only.fusion.stats()["frames_tracked"] == 0
    assert tracked["max_jump_m"] < untracked["max_jump_m"]
    assert tracked["ate_rmse_m"] < untracked["ate_rmse_m"]


def test_isam2_agrees_with_batch_levenberg_marquardt(ty2_run):
    _, est = ty2_run
    graph, values = est.fusion.factor_graph()
    batch = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    kf = est.fusion.keyframes()

    for s in est.fusion.states[:: max(1, len(est.fusion.states) // 6)]:
        d = np.linalg.norm(batch.atPose3(X(s.index)).translation() - values.atPose3(X(s.index)).translation())
        assert d < 0.005
    assert len(kf) == len(est.fusion.states)


def test_late_images_land_on_their_capture_time(simulated_log):
    """Images delivered 300 ms late (after newer navdata) give the same keyframe estimates as on time."""
    reader = LogReader(simulated_log("translate-y-2m"))
    # the derotated parallax reads the predicted rotation, which a late image's prediction takes from newer
    # navdata: a borderline keyframe may move by a frame; on pixels alone the keyframes are the same frames
    fe = FrontendConfig(kf_parallax_derotate=False)
    on_time, _ = run_estimator(reader, None, fe)

    class Delayed:
        meta = reader.meta
        streams = reader.streams

        def stream(self, sensors=None):
            held: list[Measurement] = []
            for m in reader.stream():
                if m.sensor is Sensor.CAMERA:
                    held.append(m)
                    continue
                while held and held[0].t_ns <= m.t_ns - 300_000_000:
                    yield held.pop(0)
                yield m
            yield from held

    late, _ = run_estimator(Delayed(), None, fe)
    a, b = on_time.fusion.keyframes(), late.fusion.keyframes()
    assert len(a) == len(b)
    np.testing.assert_allclose(a.t_ns, b.t_ns)
    assert np.max(np.linalg.norm(a.positions_m - b.positions_m, axis=1)) < 0.003


def test_early_images_wait_for_navdata_up_to_their_capture_time(simulated_log):
    """Images delivered 100 ms early (before the navdata of their capture time, as a live camera clock ahead of
    the navdata link gives): their keyframes wait for navdata, the estimator keeps running, same estimates."""
    reader = LogReader(simulated_log("translate-y-2m"))
    fe = FrontendConfig(kf_parallax_derotate=False)  # (as in test_late_images_land_on_their_capture_time)
    on_time, _ = run_estimator(reader, None, fe)

    class Early:
        meta = reader.meta
        streams = reader.streams

        def stream(self, sensors=None):
            items = list(reader.stream())
            shifted = [(m.t_ns - (100_000_000 if m.sensor is Sensor.CAMERA else 0), i, m) for i, m in enumerate(items)]
            for _, _, m in sorted(shifted, key=lambda x: (x[0], x[1])):
                yield m

    early, _ = run_estimator(Early(), None, fe)
    # the first image comes before any navdata: it is skipped and the map starts on the next one
    assert early.stats()["frames_before_navdata"] >= 1
    assert early.fusion.skipped.get("keyframe", 0) == 0
    gt = reader.ground_truth()
    ate_on_time = trajectory_metrics(on_time.fusion.keyframes(), gt)["ate_rmse_m"]
    ate_early = trajectory_metrics(early.fusion.keyframes(), gt)["ate_rmse_m"]
    # (the first state, at t = 0, has no image: a different first tilt, which the full-pose anchor amplifies)
    assert ate_early < ate_on_time + 0.0035
    assert len(early.fusion.trajectory()) == outputs_after_alignment(len(reader.times(Sensor.NAVDATA)),
                                                                     early.stats())


def _nav(t_ns: int, vx: float = 0.1, alt: float = 1.0) -> Measurement:
    return Measurement(t_ns, Sensor.NAVDATA, Navdata(vx, 0.0, 0.0, 0.0, 0.0, 0.0, alt))


def test_bad_input_is_logged_skipped_and_the_estimator_keeps_running():
    fu = Isam2Fusion(None, None, Isam2Config(sensor_state_interval_s=0.1))
    out = []
    t = 0
    for k in range(400):
        t = k * 5_000_000
        out.append(fu.process(_nav(t)))
        if k % 8 == 0:
            z = 1.0 if not 100 <= k < 140 else 0.3  # a burst of outlier sonar echoes
            fu.process(Measurement(t + 1, Sensor.ALTITUDE, SonarAltitude(z)))
        if k == 50:
            out.append(fu.process(_nav(t)))  # duplicate
            out.append(fu.process(_nav(t - 10_000_000)))  # out of order
            out.append(fu.process(Measurement(t + 2, Sensor.NAVDATA, Navdata(math.nan, 0, 0, 0, 0, 0, 1.0))))
            fu.process(Measurement(t + 3, Sensor.ALTITUDE, SonarAltitude(math.inf)))
    # the navdata stops for 2 s, then resumes
    for k in range(400, 500):
        t = 2_000_000_000 + k * 5_000_000
        out.append(fu.process(_nav(t)))
    skipped = fu.stats()["skipped"]
    assert skipped["navdata"] == 3 and skipped["altitude"] == 1 and skipped.get("altitude-gate", 0) >= 2
    poses = [p for p in out if p is not None]
    assert len(poses) == outputs_after_alignment(500, fu.stats())
    z = fu.keyframes().positions_m[:, 2]
    assert np.all(np.abs(z - 1.0) < 0.03)  # the outlier burst did not pull the height
    # constant 0.1 m/s forward for 2.0 s, across the 2 s gap for max_gap_s (0.1 s) only, then 0.5 s
    assert poses[-1].T_world_body[0, 3] == pytest.approx(0.1 * (1.995 + 0.1 + 0.495), abs=0.01)


def test_a_state_whose_update_cannot_be_recovered_is_dropped_and_the_estimator_goes_on(monkeypatch):
    """When even the rebuild fails (GTSAM gives up on a graph), the smoother returns to the graph before that
    state, the state is dropped (logged), and later states are added as usual: no missing-key failures after."""
    fu = Isam2Fusion(None, None, Isam2Config(sensor_state_interval_s=0.1))
    real_recover = fu.recover
    calls = {"n": 0}

    def failing_update_once(*args, **kwargs):
        raise RuntimeError("Indeterminant linear system detected while working near variable 1 (Symbol: x5).")

    for k in range(100):
        fu.process(_nav(k * 5_000_000))
    n_states = len(fu.states)

    class Once:
        def __init__(self, isam):
            self.isam = isam

        def __getattr__(self, name):
            return getattr(self.isam, name)

        def update(self, *args):
            if calls["n"] == 0:
                calls["n"] += 1
                failing_update_once()
            return self.isam.update(*args)

    def recover_fails(graph, values, message):
        raise FgslamError("the factor graph cannot be solved even after recovery: test")

    fu.isam = Once(fu.isam)
    monkeypatch.setattr(fu, "recover", recover_fails)
    out = [fu.process(_nav(k * 5_000_000)) for k in range(100, 200)]
    monkeypatch.setattr(fu, "recover", real_recover)
    assert fu.stats()["skipped"].get("state") == 1
    assert all(p is not None for p in out)
    assert len(fu.states) >= n_states + 3  # the next states went in (one every 0.1 s of the 0.5 s)
    for st in fu.states:
        assert fu.estimate.exists(X(st.index))
    assert fu.keyframes().positions_m[-1, 0] == pytest.approx(0.1 * 199 * 0.005, abs=0.01)


def test_when_the_graph_cannot_be_rebuilt_the_smoother_restarts_at_the_newest_state(monkeypatch):
    """A graph that iSAM2 solved incrementally can fail as one batch: then the smoother restarts from the newest
    state (prior at its estimate) instead of failing every later update."""
    fu = Isam2Fusion(None, None, Isam2Config(sensor_state_interval_s=0.1))
    for k in range(100):
        fu.process(_nav(k * 5_000_000))
    x_before = fu.keyframes().positions_m[-1, 0]

    def recover_fails(graph, values, message):
        raise FgslamError("the factor graph cannot be solved even after recovery: test")

    real_isam2 = gtsam.ISAM2
    failures = {"n": 0}

    class FailingTwice:
        """iSAM2 whose next two updates (the state's, then the rebuild of the graph before it) fail."""

        def __init__(self, params):
            self.isam = real_isam2(params)

        def __getattr__(self, name):
            return getattr(self.isam, name)

        def update(self, *args):
            if failures["n"] < 2:
                failures["n"] += 1
                raise RuntimeError("Indeterminant linear system detected near variable 1 (Symbol: x5).")
            return self.isam.update(*args)

    monkeypatch.setattr(fu, "recover", recover_fails)
    fu.isam = FailingTwice(fu.params)
    monkeypatch.setattr(gtsam, "ISAM2", FailingTwice)
    out = [fu.process(_nav(k * 5_000_000)) for k in range(100, 200)]
    monkeypatch.setattr(gtsam, "ISAM2", real_isam2)
    stats = fu.stats()
    assert stats["restarts"] == 1 and stats["skipped"]["state"] == 1
    assert all(p is not None for p in out)
    for st in fu.states[-3:]:
        assert fu.estimate.exists(X(st.index))
    # the motion goes on from where the restart put it
    assert fu.keyframes().positions_m[-1, 0] > x_before + 0.03
    assert out[-1].T_world_body[0, 3] == pytest.approx(0.1 * 199 * 0.005, abs=0.01)


def test_a_restart_at_the_newest_state_leaves_no_landmark_named_in_the_graph(monkeypatch):
    """When a keyframe's update, its recovery and the rebuild of the graph before it all fail, the smoother restarts
    at the newest state without any landmark; the landmarks seen again re-enter as new ones. (Before: the failed
    state's handler named the landmarks of before the restart in the graph again, so every later observation of one
    was a factor on a key the smoother did not have, and every later update failed.)"""
    from fgslam.factors.keys import L
    from fgslam.geometry import T_BODY_CAM_BOTTOM
    from fgslam.types import UCL_DRONE_BOTTOM
    from tests.synthetic import fly

    fu = Isam2Fusion(UCL_DRONE_BOTTOM.K, T_BODY_CAM_BOTTOM, Isam2Config())
    real_isam2, real_recover, real_add_state = gtsam.ISAM2, fu.recover, fu.make_state
    failures = {"armed": False, "n": 0}

    class FailingTwice:
        """iSAM2 whose next two updates once armed (the keyframe's, then the rebuild of the graph before it) fail."""

        def __init__(self, params):
            self.isam = real_isam2(params)

        def __getattr__(self, name):
            return getattr(self.isam, name)

        def update(self, *args, **kwargs):
            if failures["armed"] and failures["n"] < 2:
                failures["n"] += 1
                raise RuntimeError("Indeterminant linear system detected near variable 1 (Symbol: x5).")
            return self.isam.update(*args, **kwargs)

    def recover(graph, values, message):
        if failures["n"] < 2:
            raise FgslamError("the factor graph cannot be solved even after recovery: test")
        return real_recover(graph, values, message)

    def add_state(t_ns, frame):
        if frame is not None and len(fu.states) == 8 and not failures["armed"]:
            failures["armed"] = True
            fu.isam = FailingTwice(fu.params)
        return real_add_state(t_ns, frame)

    monkeypatch.setattr(gtsam, "ISAM2", FailingTwice)
    monkeypatch.setattr(fu, "recover", recover)
    monkeypatch.setattr(fu, "make_state", add_state)
    p_true = fly(fu, seconds=4.0)
    stats = fu.stats()
    assert failures["n"] == 2 and stats["restarts"] == 1 and stats["skipped"]["state"] == 1
    assert fu.recoveries == 0 and "visual-update" not in stats["skipped"]
    assert fu.landmarks_in_graph and all(fu.estimate.exists(L(j)) for j in fu.landmarks_in_graph)
    assert sum(st.has_vision for st in fu.states[-6:]) == 6
    assert np.linalg.norm(fu.keyframes().positions_m[-1] - p_true) < 0.02


@pytest.mark.parametrize("average_s", [0.0, 0.2])
def test_attitude_factor_averages_the_ahrs_around_the_state(average_s):
    """With attitude_average_s the attitude factor of a state waits for the AHRS samples after it and measures
    the mean within +-average_s / 2 (here a 0.2 deg square wave around 0.5 deg); without, the nearest sample."""
    from fgslam.types import Attitude

    fu = Isam2Fusion(None, None, Isam2Config(sensor_state_interval_s=0.25, attitude_average_s=average_s))
    roll0, wobble = math.radians(0.5), math.radians(0.2)
    for k in range(400):
        t = k * 5_000_000
        fu.process(_nav(t))
        if k % 4 == 1:
            roll = roll0 + (wobble if (k // 4) % 2 else -wobble)
            fu.process(Measurement(t, Sensor.ATTITUDE, Attitude(roll, 0.0, 0.0)))
    measured = [st.ahrs_rp_rad[0] for st in fu.states if st.has_attitude]
    assert len(measured) >= len(fu.states) - 1  # (the newest may still wait for its samples)
    err = np.abs(np.array(measured) - roll0)
    if average_s > 0:
        assert err.max() < 0.25 * wobble
    else:
        assert err.min() > 0.9 * wobble


@pytest.mark.parametrize("window_s", [0.0, 1.5])
def test_ahrs_bias_is_estimated_in_the_graph(window_s):
    """A constant AHRS roll/pitch bias of ~0.3 deg: as a tilt prior it moves the drone and the map sideways by
    height x bias; with the bias as a variable of each state (also across fixed-lag windows) vision and the floor
    recover it and the final position."""
    from fgslam.geometry import T_BODY_CAM_BOTTOM
    from fgslam.types import UCL_DRONE_BOTTOM
    from tests.synthetic import fly

    bias = np.array([0.006, -0.005])
    err = {}
    for estimate in (False, True):
        fu = Isam2Fusion(UCL_DRONE_BOTTOM.K, T_BODY_CAM_BOTTOM, Isam2Config(
            estimate_ahrs_bias=estimate, attitude_sigma_rad=0.003, window_s=window_s, window_rebase_every=6))
        p_true = fly(fu, seconds=6.0, ahrs_bias_rad=bias)
        err[estimate] = float(np.linalg.norm(fu.keyframes().positions_m[-1] - p_true))
        if estimate:
            assert np.abs(fu.ahrs_bias_rad - bias).max() < 0.0015
            assert fu.stats()["ahrs_bias_deg"] == pytest.approx(np.degrees(fu.ahrs_bias_rad), abs=1e-3)
            assert fu.recoveries == 0 and fu.restarts == 0
            assert (fu.rebases > 0) == (window_s > 0)
        else:
            assert fu.ahrs_bias_rad is None
    assert err[True] < 0.005 < 0.01 < err[False]


def test_updates_iterate_while_the_newest_state_has_a_large_step_left():
    """One iSAM2 update is one Gauss-Newton step. With update_iterations_max the smoother iterates while the
    newest state's pending step exceeds update_iteration_step (here fine, 1 mm, as the relinearize_threshold); the
    extra steps relinearize it, leave it a smaller step and converge to the same solution."""
    from fgslam.geometry import T_BODY_CAM_BOTTOM
    from fgslam.types import UCL_DRONE_BOTTOM
    from tests.synthetic import fly

    runs = {}
    for iterations in (1, 3):
        fu = Isam2Fusion(UCL_DRONE_BOTTOM.K, T_BODY_CAM_BOTTOM, Isam2Config(
            update_iterations_max=iterations, relinearize_threshold=1e-3, update_iteration_step=1e-3))
        steps = []
        update = fu.update

        def recorded(values, new_state=False, fu=fu, update=update, steps=steps):
            update(values, new_state)
            delta = fu.isam.getDelta()
            newest = X(fu.states[-1].index)
            if new_state and delta.exists(newest):
                steps.append(float(np.abs(delta.at(newest)).max()))
        fu.update = recorded
        p_true = fly(fu, seconds=4.0)
        runs[iterations] = (fu, np.array(steps), p_true)
    (fu1, steps1, p_true), (fu3, steps3, _) = runs[1], runs[3]
    assert fu1.extra_iterations == 0 < fu3.extra_iterations == fu3.stats()["extra_iterations"]
    assert np.mean(steps3 > 1e-3) < 0.5 * np.mean(steps1 > 1e-3)
    end1, end3 = fu1.keyframes().positions_m[-1], fu3.keyframes().positions_m[-1]
    assert np.linalg.norm(end3 - end1) < 0.002 and np.linalg.norm(end3 - p_true) < 0.01


def test_culprit_landmark_is_read_from_gtsam_message():
    msg = "Indeterminate linear system detected while working near variable\n7782 (Symbol: l17)."
    assert _culprit_landmark(msg) == 17
    assert _culprit_landmark("near variable 8646 (Symbol: x3)") is None


def test_fixed_lag_bounds_the_graph_and_keeps_the_trajectory(simulated_log):
    reader = LogReader(simulated_log("translate-y-2m"))
    est, _ = run_estimator(reader, Isam2Config(window_s=4.0, window_rebase_every=8, window_catchup_steps=2))
    fu = est.fusion
    assert fu.name == "fixed-lag" and fu.rebases >= 2
    in_window = [s for s in fu.states if fu.estimate.exists(X(s.index))]
    assert len(in_window) < len(fu.states)
    # the window, plus the states since the last rebase, plus those of a catch-up (2 chunks + the replay)
    assert (fu.states[-1].t_ns - in_window[0].t_ns) / 1e9 <= 4.0 + (8 + 3) * 0.5 + 0.1
    kf = fu.keyframes()
    assert len(kf) == len(fu.states)
    m = trajectory_metrics(fu.trajectory(), reader.ground_truth())
    assert m["drift_percent"] < 1.0


def test_map_of_a_run_round_trips_through_the_map_folder(ty2_run, tmp_path):
    from fgslam.io.mapformat import read_map, write_map

    _, est = ty2_run
    kf, points, stats = est.fusion.batch_optimize()
    assert stats["ba_error_after"] <= stats["ba_error_before"]
    m = est.fusion.map_data(kf, points, source="test")
    assert len(m.landmark_ids) == len(points) > 100 and m.landmark_n_obs.min() >= 2
    back = read_map(write_map(tmp_path / "map", m))
    np.testing.assert_array_equal(back.keyframe_t_ns, m.keyframe_t_ns)
    np.testing.assert_allclose(back.landmark_xyz_m, m.landmark_xyz_m)
    np.testing.assert_allclose(back.observations, m.observations)
    # landmarks lie on the simulated floor
    assert np.median(np.abs(back.landmark_xyz_m[:, 2])) < 0.01


def test_front_end_map_window_bounds_the_map_and_keeps_tracking(ty2_run):
    """With ``map_window_s`` the front-end forgets keyframes and landmarks that left the window (long flights)."""
    from fgslam.frontend.config import FrontendConfig

    reader, full = ty2_run
    windowed, _ = run_estimator(reader, None, FrontendConfig(map_window_s=1.5))
    fe = windowed.frontend
    assert fe.forgotten_landmarks > 0
    assert len(fe.landmarks) < len(full.frontend.landmarks)
    assert all(kf.t_ns >= fe.keyframes[-1].t_ns - 1.5e9 for kf in fe.keyframes[:-2])
    gt = reader.ground_truth()
    assert trajectory_metrics(windowed.fusion.keyframes(), gt)["ate_rmse_m"] < 0.01


def _sonar_step_run(output_blend_s: float) -> np.ndarray:
    """Output positions of a navdata + sonar flight whose sonar steps up by 6 cm at 0.5 s (a state every 0.1 s):
    each state moves the estimate towards the sonar and re-anchors the output."""
    fu = Isam2Fusion(None, None, Isam2Config(sensor_state_interval_s=0.1, output_blend_s=output_blend_s,
                                             sonar_vz_window_s=0.0))
    out = []
    for k in range(800):
        t = k * 5_000_000
        out.append(fu.process(_nav(t, vx=0.0)))
        if k % 8 == 0:
            fu.process(Measurement(t + 1, Sensor.ALTITUDE, SonarAltitude(1.0 if k < 100 else 1.06)))
    return np.array([p.T_world_body[:3, 3] for p in out if p is not None])


def test_blended_reanchoring_spreads_the_steps_of_the_output_and_converges_to_the_same_estimate():
    at_once = _sonar_step_run(0.0)
    blended = _sonar_step_run(0.2)
    step_at_once = np.abs(np.diff(at_once[:, 2])).max()
    step_blended = np.abs(np.diff(blended[:, 2])).max()
    assert step_at_once > 0.005  # a re-anchoring is a step of the output
    assert step_blended < 0.2 * step_at_once
    # the graph is the same (no camera: the output is never fed back), so the output ends where it would have
    assert blended[-1, 2] == pytest.approx(at_once[-1, 2], abs=1e-3)
    assert at_once[-1, 2] == pytest.approx(1.06, abs=0.005)


def _take_off_heights(config: Isam2Config) -> tuple[np.ndarray, np.ndarray]:
    """A take-off as the AR.Drone logs it: vz reported as 0 throughout, the sonar below its range (0) until 0.3 m,
    then the climb at 1 m/s to 0.8 m; a state every 0.1 s, no camera. (time s, estimated - true height m)."""
    fu = Isam2Fusion(None, None, config)
    ts, err = [], []
    for k in range(800):
        t = k * 5_000_000
        z = min(0.8, max(0.0, (k - 200) * 0.005))
        out = fu.process(_nav(t, vx=0.0, alt=z if z >= 0.3 else 0.0))
        fu.process(Measurement(t + 1, Sensor.ALTITUDE, SonarAltitude(z if z >= 0.3 else 0.0)))
        if out is not None:
            ts.append(t / 1e9)
            err.append(out.T_world_body[2, 3] - z)
    return np.array(ts), np.array(err)


def test_a_take_off_with_unreported_vz_follows_the_sonar_once_it_reads():
    """vz = 0 is no measurement: the odometry must not hold the height against the sonar (the TU Delft take-off)."""
    t, err = _take_off_heights(Isam2Config(sensor_state_interval_s=0.1))
    climb = (t > 1.45) & (t < 1.8)  # the sonar reads from 1.3 s (0.3 m) on; the drone reaches 0.8 m at 1.8 s
    assert np.abs(err[climb]).max() < 0.05
    assert np.abs(err[t > 2.2]).max() < 0.01
    # trusted as a measured 0 (only the sonar's slope replacing it), the odometry held the estimate 30 cm back
    _, held = _take_off_heights(Isam2Config(sensor_state_interval_s=0.1,
                                            navdata=NavdataNoiseConfig(vz_unreported_sigma_mps=0.0)))
    assert np.abs(held[climb]).max() > 0.25


def test_bundle_adjustment_stops_at_its_relative_tolerance(ty2_run):
    """The end-of-run adjustment stops once an iteration gains less than ``ba_relative_error_tol``."""
    import dataclasses

    _, est = ty2_run
    fu = est.fusion
    default = fu.config
    try:
        _, _, coarse = fu.batch_optimize()
        fu.config = dataclasses.replace(default, ba_relative_error_tol=1e-9)
        _, _, fine = fu.batch_optimize()
    finally:
        fu.config = default
    assert coarse["ba_iterations"] <= fine["ba_iterations"]
    assert fine["ba_error_after"] <= coarse["ba_error_after"] <= coarse["ba_error_before"]
    assert (coarse["ba_error_after"] - fine["ba_error_after"]) <= 1e-3 * coarse["ba_error_before"]


@pytest.mark.parametrize("tol", [0.0, 1.0, float("nan")])
def test_bundle_adjustment_tolerance_is_checked(tol):
    with pytest.raises(ConfigError, match="ba_relative_error_tol"):
        Isam2Config(ba_relative_error_tol=tol)
