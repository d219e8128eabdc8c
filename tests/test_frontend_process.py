"""The front-end in a child process (``frontend.process``): the same results as in this process, errors typed,
a dead child a clear error, no child left behind; the estimator pipelined one frame ahead, deterministic."""

from __future__ import annotations

import dataclasses
import gc
import multiprocessing
import os
import signal
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from fgslam.backend.estimator import run_estimator
from fgslam.errors import FrontendError, FrontendProcessError, LogFormatError
from fgslam.eval.metrics import trajectory_metrics
from fgslam.frontend import Frontend, FrontendConfig
from fgslam.frontend.camera import CameraModel
from fgslam.frontend.process import FrontendProcess, _pack_error, _unpack_error
from fgslam.frontend.track_log import iter_log_frames, make_predictor
from fgslam.io.logformat import LogReader
from fgslam.types import Measurement
from tests.procs import gone as _gone


def _same(a: Any, b: Any) -> bool:
    """Equal values, arrays compared element-wise (FrameResults as dicts, ``ms`` left out)."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    return bool(a == b)


def _result_dict(fr: Any) -> dict[str, Any]:
    d = dataclasses.asdict(fr)
    d.pop("ms")
    return d


@pytest.fixture(scope="module")
def ty2(simulated_log):
    reader = LogReader(simulated_log("translate-y-2m"))
    camera = CameraModel.from_intrinsics(reader.meta.camera)
    return reader, camera, make_predictor(reader, "groundtruth"), list(iter_log_frames(reader))[:40]


def test_frames_ahead_come_back_in_order_with_the_same_results(ty2):
    # three frames in flight, each in its own shared-memory slot: the results, oldest first, are the in-process
    # front-end's; a fourth submit before a result is collected is refused
    reader, camera, predict, frames = ty2
    local = Frontend(camera, reader.meta.T_body_cam, FrontendConfig())
    expected = [_result_dict(local.track(t_ns, img, predict(t_ns), alt)) for t_ns, img, alt in frames]
    got = []
    with FrontendProcess(camera, reader.meta.T_body_cam, FrontendConfig(), frames_ahead=3) as remote:
        for t_ns, img, alt in frames:
            if remote.in_flight == 3:
                with pytest.raises(RuntimeError, match="in flight"):
                    remote.submit(t_ns, img, predict(t_ns), alt)
                got.append(_result_dict(remote.result()))
            remote.submit(t_ns, img.copy(), predict(t_ns), alt)
        while remote.in_flight:
            got.append(_result_dict(remote.result()))
    assert len(got) == len(expected) and all(_same(a, b) for a, b in zip(expected, got, strict=True))


def test_frames_ahead_out_of_range_is_a_config_error():
    from fgslam.errors import ConfigError

    with pytest.raises(ConfigError, match="process_frames_ahead"):
        FrontendConfig(process_frames_ahead=0)


def test_the_child_gives_the_same_frame_results_as_an_in_process_frontend(ty2):
    reader, camera, predict, frames = ty2
    local = Frontend(camera, reader.meta.T_body_cam, FrontendConfig())
    with FrontendProcess(camera, reader.meta.T_body_cam, FrontendConfig()) as remote:
        for k, (t_ns, img, alt) in enumerate(frames):
            if k == 20:  # the back-end's map, posted to the child: both move their landmarks the same way
                moved = {j: p + 0.001 for j, p in local.landmarks.items()}
                local.set_landmark_positions(moved)
                remote.set_landmark_positions(moved)
            a = local.track(t_ns, img, predict(t_ns), alt)
            remote.submit(t_ns, img, predict(t_ns), alt)
            b = remote.result()
            assert _same(_result_dict(a), _result_dict(b)), f"frame {k} differs"
            assert b.ms > 0.0  # the child's own timing comes back
        assert len(b.obs_ids) > 100 and b.state.value == "ok"
        assert _same(local.landmarks, remote.landmarks)
        ids = np.array(sorted(local.landmarks))
        assert np.array_equal(local.landmark_descriptors(ids), remote.landmark_descriptors(ids))
        assert remote.loop_merged_tracks == local.loop_merged_tracks


def test_relocalising_in_a_seeded_map_gives_the_same_pose_in_the_child(ty2):
    reader, camera, predict, frames = ty2
    mapper = Frontend(camera, reader.meta.T_body_cam)
    for t_ns, img, alt in frames[:20]:
        mapper.track(t_ns, img, predict(t_ns), alt)
    ids = np.array(sorted(mapper.landmarks))
    xyz = np.array([mapper.landmarks[j] for j in ids.tolist()])
    desc = mapper.landmark_descriptors(ids)
    local = Frontend(camera, reader.meta.T_body_cam)
    local.seed_map(ids, xyz, desc)
    with FrontendProcess(camera, reader.meta.T_body_cam) as remote:
        remote.seed_map(ids, xyz, desc)
        t_ns, img, _ = frames[30]
        a, b = local.relocalise_in_map(t_ns, img, 25), remote.relocalise_in_map(t_ns, img, 25)
        assert a is not None and b is not None and _same(dataclasses.asdict(a), dataclasses.asdict(b))
        remote.drop_tracks()
        local.drop_tracks()
        with pytest.raises(FrontendError, match="already started"):  # the child's error, typed
            remote.seed_map(ids, xyz, desc)


def test_a_frontend_error_in_the_child_comes_back_with_its_type_and_message(ty2):
    reader, camera, predict, frames = ty2
    t_ns, img, alt = frames[0]
    bad = img[:10]
    with pytest.raises(FrontendError) as local:
        Frontend(camera, reader.meta.T_body_cam).track(t_ns, bad, predict(t_ns), alt)
    with FrontendProcess(camera, reader.meta.T_body_cam) as remote:
        remote.submit(t_ns, bad, predict(t_ns), alt)
        with pytest.raises(FrontendError) as child:
            remote.result()
        assert type(child.value) is type(local.value) and str(child.value) == str(local.value)
        assert remote.track(t_ns, img, predict(t_ns), alt).n_new > 0  # the child goes on


def test_an_error_whose_init_takes_more_arguments_keeps_type_message_and_fields():
    try:
        raise LogFormatError("log/navdata.csv", "bad row", line=3)
    except LogFormatError as exc:
        back = _unpack_error(_pack_error(exc))
    assert type(back) is LogFormatError and str(back) == "log/navdata.csv:3: bad row" and back.line == 3
    assert any("raised in the front-end process" in n for n in back.__notes__)


def test_a_killed_child_gives_a_one_line_error_not_a_hang(ty2):
    reader, camera, predict, frames = ty2
    fp = FrontendProcess(camera, reader.meta.T_body_cam)
    fp.wait_ready()
    pid = fp.pid
    assert pid is not None
    t_ns, img, alt = frames[0]
    fp.submit(t_ns, img, predict(t_ns), alt)
    os.kill(pid, signal.SIGKILL)
    t0 = time.perf_counter()
    with pytest.raises(FrontendProcessError, match=r"^the front-end process \(pid \d+\) was killed by SIGKILL$"):
        fp.result()
    assert time.perf_counter() - t0 < 5.0
    assert _gone(pid)
    with pytest.raises(FrontendProcessError, match="closed"):
        fp.submit(t_ns, img, predict(t_ns), alt)
    fp.close()  # idempotent


def test_close_and_garbage_collection_leave_no_child(ty2):
    reader, camera, _, _ = ty2
    fp = FrontendProcess(camera, reader.meta.T_body_cam)
    fp.wait_ready()
    pid = fp.pid
    fp.close()
    assert _gone(pid) and fp.landmarks == {}  # the final map stays readable after close
    fp = FrontendProcess(camera, reader.meta.T_body_cam)
    fp.wait_ready()
    pid = fp.pid
    del fp
    gc.collect()
    assert _gone(pid) and not multiprocessing.active_children()


class _Head:
    """The first ``seconds`` of a log (a Driver for ``run_estimator``): keeps the estimator tests short."""

    def __init__(self, reader: LogReader, seconds: float) -> None:
        self.reader, self.seconds = reader, seconds
        self.meta, self.streams, self.path = reader.meta, reader.streams, reader.path

    def target_image(self) -> Any:
        return self.reader.target_image()

    def stream(self, sensors: Any = None) -> Iterator[Measurement]:
        t0 = None
        for m in self.reader.stream() if sensors is None else self.reader.stream(sensors=sensors):
            t0 = m.t_ns if t0 is None else t0
            if (m.t_ns - t0) / 1e9 > self.seconds:
                return
            yield m


def test_estimator_with_the_child_is_deterministic_and_close_to_the_in_process_one(simulated_log):
    reader = LogReader(simulated_log("translate-y-2m"))
    gt = reader.ground_truth()
    runs = {}
    for name, process in (("local", False), ("child", True), ("child again", True)):
        est, _ = run_estimator(_Head(reader, 4.0), frontend=FrontendConfig(process=process))
        runs[name] = est
        if process:  # run_estimator closed the child; the frames all came back and were fused
            assert _gone(est.frontend.pid) and not multiprocessing.active_children()
            assert est.stats()["frontend_wait_ms_p50"] >= 0.0
    local, child, again = (runs[k].trajectory() for k in ("local", "child", "child again"))
    # lock-step: the same log gives the same trajectory, bit for bit, however busy the machine was
    assert np.array_equal(child.t_ns, again.t_ns) and np.array_equal(child.positions_m, again.positions_m)
    assert np.array_equal(child.quats_wxyz, again.quats_wxyz)
    # every frame tracked and fused, one step later
    assert len(runs["child"].frame_results) == len(runs["local"].frame_results) > 100
    assert [f.t_ns for f in runs["child"].frame_results] == [f.t_ns for f in runs["local"].frame_results]
    # each frame is tracked in a map one update staler, from a prediction without the previous frame: the two
    # trajectories differ by the graph's noise (measured 3 mm at most over the whole 8 s flight), not by a drift
    assert np.array_equal(local.t_ns, child.t_ns)
    assert float(np.abs(local.positions_m - child.positions_m).max()) < 0.01
    for traj in (local, child):
        assert trajectory_metrics(traj, gt)["ate_rmse_m"] < 0.01
    # the front-end's final map is still readable after close (map_data, stats)
    assert len(runs["child"].frontend.landmarks) > 100 and runs["child"].stats()["loop_merged_tracks"] >= 0


def test_online_pipeline_with_the_child_fuses_the_frames_and_closes_it(simulated_log, tmp_path):
    from fgslam.config import Config
    from fgslam.drivers import open_driver
    from fgslam.online import Pipeline
    from fgslam.types import Sensor

    log = simulated_log("translate-y-2m")
    n_frames = sum(1 for m in LogReader(log).stream() if m.sensor is Sensor.CAMERA)
    metrics = Pipeline(open_driver("log", log), Config(frontend=FrontendConfig(process=True)), tmp_path / "run").run()
    # a step reports an earlier frame; the run waits for the child's last frames and steps them too
    assert metrics["frames_processed"] == n_frames and metrics["frames_dropped"] == 0
    assert metrics["ate_rmse_m"] < 0.02 and metrics["frontend_wait_ms_p50"] >= 0.0
    assert (tmp_path / "run" / "map" / "meta.yaml").is_file()  # map_data read the closed child's final map
    assert not multiprocessing.active_children()


def test_online_the_tracked_frame_is_fused_as_soon_as_the_child_has_it(simulated_log):
    from fgslam.backend.estimator import Estimator
    from fgslam.types import Sensor

    reader = LogReader(simulated_log("translate-y-2m"))
    camera = CameraModel.from_intrinsics(reader.meta.camera)
    est = Estimator(camera, reader.meta.T_body_cam, frontend=FrontendConfig(process=True))
    fused, frames = [], 0
    try:
        for m in _Head(reader, 2.0).stream():
            step = est.step(m)
            if m.sensor is not Sensor.CAMERA:
                continue
            frames += 1
            assert step.frame is None  # the previous frame was fused already: nothing was left in flight
            deadline = time.monotonic() + 10.0
            ready = est.step_ready_frame()
            while ready is None and est._in_flight is not None and time.monotonic() < deadline:
                time.sleep(0.002)
                ready = est.step_ready_frame()
            if ready is not None:
                assert ready.frame is not None and ready.frame.t_ns == m.t_ns and ready.sensor is Sensor.CAMERA
                fused.append(ready.frame.t_ns)
        assert est.step_ready_frame() is None  # nothing in flight
    finally:
        est.close()
    assert frames > 30 and len(fused) >= frames - 1
