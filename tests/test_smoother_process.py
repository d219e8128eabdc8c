"""The smoother in a child process (fgslam/backend/smoother/process.py): the same estimate in lock-step, publishing
that does not wait for an update, errors of the child, and the online pipeline's use of it."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from fgslam.backend.config import Isam2Config
from fgslam.backend.isam2 import Isam2Fusion
from fgslam.backend.smoother.process import SmootherProcess
from fgslam.errors import FgslamError, SmootherProcessError
from fgslam.geometry import T_BODY_CAM_BOTTOM
from fgslam.types import UCL_DRONE_BOTTOM, Measurement, Navdata, Sensor
from tests.synthetic import fly

GATE_ENV = "FGSLAM_TEST_SMOOTHER_GATE"


class GatedSmoother(Isam2Fusion):
    """A smoother whose first camera frame blocks until the file named by $FGSLAM_TEST_SMOOTHER_GATE exists (an
    update that takes as long as the test wants)."""

    def process(self, m: Measurement):
        gate = Path(os.environ[GATE_ENV])
        deadline = time.monotonic() + 30.0
        while m.sensor is Sensor.CAMERA and not gate.exists() and time.monotonic() < deadline:
            time.sleep(0.005)
        return super().process(m)


class BrokenSmoother(Isam2Fusion):
    def __init__(self, *args, **kwargs) -> None:
        raise FgslamError("broken on purpose")


def _nav(t_s: float, y_m: float, vy_mps: float = 0.4) -> Measurement:
    return Measurement(int(round(t_s * 1e9)), Sensor.NAVDATA, Navdata(0.0, vy_mps, 0.0, 0.0, 0.0, 0.0, 1.0))


def test_lockstep_gives_the_one_process_estimate() -> None:
    cfg = Isam2Config()
    one = Isam2Fusion(UCL_DRONE_BOTTOM.K, T_BODY_CAM_BOTTOM, cfg)
    fly(one, seconds=3.0)
    child = SmootherProcess(UCL_DRONE_BOTTOM.K, T_BODY_CAM_BOTTOM, cfg, lockstep=True)
    try:
        fly(child, seconds=3.0)
        a, b = one.trajectory(), child.trajectory()
        assert np.array_equal(a.t_ns, b.t_ns)
        assert np.allclose(a.positions_m, b.positions_m, atol=1e-12, rtol=0)
        ka, kb = one.keyframes(), child.keyframes()
        assert np.array_equal(ka.t_ns, kb.t_ns) and np.allclose(ka.positions_m, kb.positions_m, atol=1e-12, rtol=0)
        assert child.n_states == one.n_states and child.n_landmarks == one.n_landmarks > 0
        assert set(child.landmark_estimates()) == set(one.landmark_estimates())
        assert child.stats()["smoother_process"] is True
    finally:
        child.close()


def test_publishing_goes_on_while_the_child_is_in_an_update(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    gate = tmp_path / "gate"
    monkeypatch.setenv(GATE_ENV, str(gate))
    fu = SmootherProcess(None, None, Isam2Config(sensor_state_interval_s=0.1), factory=GatedSmoother)
    try:
        t = 0.0
        for _ in range(200):  # 1 s of navdata at 200 Hz: the output has started
            fu.process(_nav(t, 0.4 * t))
            t += 0.005
        assert fu.trajectory().t_ns.size > 0
        fu.call("n_states")  # the child has fused all of it
        updates = fu.n_updates
        # a frame the child blocks on (no camera model: the smoother only notes it), then navdata
        frame = SimpleNamespace(t_ns=int(t * 1e9), is_keyframe=True, new_landmarks=[], updated_landmarks=[],
                                obs_ids=np.zeros(0, np.int64))
        fu.process(Measurement(int(t * 1e9), Sensor.CAMERA, frame))
        poses = []
        for _ in range(40):
            t += 0.005
            poses.append(fu.process(_nav(t, 0.4 * t)))
        # every sample was published at once, moved on by the navdata alone, while the child had fused none of them
        assert all(p is not None for p in poses)
        y = np.array([p.T_world_body[1, 3] for p in poses])
        assert np.all(np.diff(y) > 0) and y[-1] - y[0] == pytest.approx(0.4 * 39 * 0.005, rel=0.05)
        assert fu.n_updates == updates
        assert not fu.fused_frames or fu.fused_frames[-1][0] < frame.t_ns
        # a viewer's queries meanwhile are answered from the snapshots, not by the blocked child
        t_q = time.monotonic()
        assert len(fu.keyframes()) == fu.n_states and isinstance(fu.landmarks(), dict)
        assert time.monotonic() - t_q < 5.0
        gate.touch()
        fu.call("n_states")  # the child has caught up: its snapshots and poses are applied
        assert fu.n_updates > updates
        assert fu.fused_frames and fu.fused_frames[-1][0] == frame.t_ns
    finally:
        fu.close()


def test_a_child_that_cannot_start_raises_its_error() -> None:
    with pytest.raises(FgslamError, match="broken on purpose"):
        SmootherProcess(None, None, Isam2Config(), factory=BrokenSmoother)


def test_errors_of_calls_and_of_a_dead_child() -> None:
    fu = SmootherProcess(None, None, Isam2Config())
    try:
        with pytest.raises(AttributeError):
            fu.call("no_such_attribute")
        assert fu.n_states == 0  # the child still serves
        os.kill(fu._proc.pid, signal.SIGKILL)
        with pytest.raises(SmootherProcessError, match="SIGKILL"):
            fu.call("n_states")
        with pytest.raises(SmootherProcessError):
            fu.process(_nav(0.0, 0.0))
    finally:
        fu.close()
    fu.close()  # idempotent


def test_config_rejects_a_bad_process_value() -> None:
    from fgslam.errors import ConfigError

    with pytest.raises(ConfigError, match="backend.process"):
        Isam2Config(process="sometimes")


def test_paced_run_uses_the_child_and_reports_the_fused_latency(tmp_path: Path) -> None:
    from fgslam.config import Config
    from fgslam.drivers import open_driver
    from fgslam.online import Pipeline
    from fgslam.sim.scenarios import scenario_from_trajectory_file
    from fgslam.sim.simulate import simulate
    from tests.synthetic import outputs_after_alignment

    from .test_simulate import write_tum

    log = tmp_path / "sim"
    simulate(scenario_from_trajectory_file(write_tum(tmp_path / "t.tum")), log, seed=0)
    metrics = Pipeline(open_driver("log", log), Config(), tmp_path / "run", replay_speed=4.0).run()
    assert metrics["smoother_process"] is True
    assert metrics["outputs"] == outputs_after_alignment(metrics["counts"]["navdata"], metrics)
    assert metrics["fused_latency_ms_p95"] is not None and metrics["fused_latency_ms_p95"] >= 0
    assert metrics["frames_processed"] > 0 and metrics["keyframes"] > 1
    # the start-up heap was frozen out of the full collections for the run, and given back after it
    import gc

    assert metrics["heap_frozen_objects"] > 10_000 and gc.get_freeze_count() == 0
    # an unpaced recording has no real time to keep up with: fused in this process
    unpaced = Pipeline(open_driver("log", log), Config(), tmp_path / "run2").run()
    assert unpaced["smoother_process"] is False


class _Paced:
    """Frames a few tens of ms apart, as a camera gives them (the child keeps up between them)."""

    def __init__(self, fusion: SmootherProcess) -> None:
        self.fusion = fusion

    def process(self, m: Measurement):
        out = self.fusion.process(m)
        if m.sensor is Sensor.CAMERA:
            time.sleep(0.04)
        return out

    def finish(self) -> None:
        self.fusion.finish()


def test_frames_are_refined_in_the_parent_without_waiting_for_the_child() -> None:
    # each frame's pose is refined in the parent on the landmarks of the last snapshot, and the published output
    # stays on the true path
    cfg = Isam2Config()
    fu = SmootherProcess(UCL_DRONE_BOTTOM.K, T_BODY_CAM_BOTTOM, cfg)
    try:
        p_true = fly(_Paced(fu), seconds=3.0)
        traj = fu.trajectory()
        assert fu.frames_refined > 0
        assert fu.fused_frames and fu.fused_frames[-1][0] > 0
        # the navdata sample after a frame does not wait for the child's pose (the child is fusing the frame);
        # the samples once the child has it do
        assert fu.pose_waits_skipped_for_frame > 0 and fu.pose_waits > 0
        assert np.linalg.norm(traj.positions_m[-1] - p_true) < 0.05
    finally:
        fu.close()
