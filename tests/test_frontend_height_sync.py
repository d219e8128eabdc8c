"""``backend.frontend_height_sync_m``: the front-end's own tracked landmarks follow the graph's height where the
front-end's PnP height of the newest state's frame stays off it (the take-off can leave its floor map 20 cm low)."""

from __future__ import annotations

import collections
from types import SimpleNamespace

import numpy as np

from fgslam.backend.config import Isam2Config
from fgslam.backend.estimator import Estimator
from fgslam.frontend import Frontend, FrontendConfig
from fgslam.frontend.camera import CameraModel
from fgslam.frontend.track_log import iter_log_frames, make_predictor
from fgslam.geometry import T_BODY_CAM_BOTTOM
from fgslam.io.logformat import LogReader


def test_a_shifted_map_moves_the_pnp_height_with_it(simulated_log) -> None:
    reader = LogReader(simulated_log("translate-y-2m", 0))
    predict = make_predictor(reader, "groundtruth")
    frames = list(iter_log_frames(reader))
    fe = Frontend(CameraModel.from_intrinsics(reader.meta.camera), reader.meta.T_body_cam, FrontendConfig())
    for t_ns, img, alt in frames[:20]:
        fe.track(t_ns, img, predict(t_ns), alt)
    before = dict(fe.landmarks)
    n = fe.shift_landmarks_z(0.2)
    assert n > 50
    moved = [j for j, p in fe.landmarks.items() if abs(p[2] - before[j][2] - 0.2) < 1e-12]
    assert len(moved) == n
    t_ns, img, alt = frames[20]
    res = fe.track(t_ns, img, predict(t_ns), alt)
    assert res.pose is not None
    assert abs(res.pose.T_world_body[2, 3] - predict(t_ns)[2, 3] - 0.2) < 0.02  # PnP follows the moved map
    assert fe.shift_landmarks_z(float("nan")) == 0


class _FakeFusion:
    def __init__(self) -> None:
        self.states: dict[int, np.ndarray] = {}

    def state_pose(self, t_ns: int) -> np.ndarray | None:
        return self.states.get(t_ns)


class _FakeFrontend:
    def __init__(self) -> None:
        self.shifts: list[float] = []

    def shift_landmarks_z(self, dz_m: float) -> None:
        self.shifts.append(dz_m)


def _estimator(gate_m: float, updates: int) -> Estimator:
    est = Estimator.__new__(Estimator)  # the height sync alone: no front-end or smoother behind it
    est.backend_config = Isam2Config(frontend_height_sync_m=gate_m, frontend_height_sync_updates=updates)
    est.T_body_cam = T_BODY_CAM_BOTTOM
    est.fusion, est.frontend = _FakeFusion(), _FakeFrontend()
    est._fe_shift_m, est._fe_shift_at = 0.0, {}
    est._fe_heights = collections.OrderedDict()
    est.frontend_height_syncs = 0
    return est


def _T_z(z_m: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z_m
    return T


def _frame(est: Estimator, t_ns: int, z_fe_m: float, z_graph_m: float) -> None:
    T_body = np.eye(4)
    T_body[2, 3] = z_fe_m
    fr = SimpleNamespace(pose=SimpleNamespace(T_world_cam=T_body @ T_BODY_CAM_BOTTOM))
    est._note_frontend_height(t_ns, fr)
    T_graph = np.eye(4)
    T_graph[2, 3] = z_graph_m
    est.fusion.states[t_ns] = T_graph
    est._sync_frontend_height()


def test_only_a_lasting_offset_moves_the_map_once() -> None:
    est = _estimator(0.05, 3)
    _frame(est, 1, 0.60, 0.70)  # a climb: off for two updates, then back
    _frame(est, 2, 0.60, 0.70)
    _frame(est, 3, 0.70, 0.70)
    assert est.frontend.shifts == []
    for t in (4, 5, 6):  # 20 cm low for three updates: moved by their median
        _frame(est, t, 0.50, [0.70, 0.71, 0.72][t - 4])
    assert np.allclose(est.frontend.shifts, [0.21])
    # a frame tracked before the move (in flight in the front-end's child) counts with the move added
    est._fe_shift_at[7] = 0.0
    for t in (7, 8, 9):
        _frame(est, t, 0.50 if t == 7 else 0.71, 0.71)
    assert len(est.frontend.shifts) == 1


def test_the_same_state_counts_once_and_frames_without_a_state_are_passed_over() -> None:
    est = _estimator(0.05, 3)
    for _ in range(5):  # one state re-estimated at every update: one state, no move
        _frame(est, 1, 0.50, 0.70)
    assert est.frontend.shifts == []
    T_body = np.eye(4)
    T_body[2, 3] = 0.5
    est._note_frontend_height(2, SimpleNamespace(pose=SimpleNamespace(T_world_cam=T_body @ T_BODY_CAM_BOTTOM)))
    est._sync_frontend_height()  # frame 2 is no state: still one state
    assert est.frontend.shifts == []
    _frame(est, 3, 0.50, 0.70)
    _frame(est, 4, 0.50, 0.70)
    assert np.allclose(est.frontend.shifts, [0.2])


def test_a_state_re_estimated_within_the_gate_breaks_the_run() -> None:
    """The decision uses each state's current estimate: a climb's states that the smoother brings back to the
    PnP height no longer count."""
    est = _estimator(0.05, 3)
    for t in (1, 2, 3):
        est._note_frontend_height(t, SimpleNamespace(pose=SimpleNamespace(T_world_cam=_T_z(0.5) @ T_BODY_CAM_BOTTOM)))
        est.fusion.states[t] = _T_z(0.7)
    est.fusion.states[2] = _T_z(0.52)  # state 2 re-estimated close to the PnP height
    est._sync_frontend_height()
    assert est.frontend.shifts == []


def test_several_states_in_one_update_count_each() -> None:
    """Online, one result of the smoother's child can bring several states: each counts, as in a replay."""
    est = _estimator(0.05, 3)
    for t in (1, 2, 3):  # three frames tracked 20 cm low, their states arriving together
        est._note_frontend_height(t, SimpleNamespace(pose=SimpleNamespace(T_world_cam=_T_z(0.5) @ T_BODY_CAM_BOTTOM)))
        est.fusion.states[t] = _T_z(0.7)
    est._sync_frontend_height()
    assert np.allclose(est.frontend.shifts, [0.2])
    est._sync_frontend_height()  # nothing new: the states now agree with the moved map, no second move
    assert len(est.frontend.shifts) == 1


def test_a_zero_gate_turns_it_off() -> None:
    assert Isam2Config().frontend_height_sync_m == 0.05
    est = _estimator(0.0, 1)
    _frame(est, 1, 0.5, 0.7)
    assert est.frontend.shifts == []
