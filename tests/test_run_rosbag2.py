"""fgslam run --rosbag2: the fused pose recorded live into a ROS 2 bag (a pose sink of the pipeline, on a thread
of its own), then the keyframe path and the map cloud after the bundle adjustment; read back with rosbags."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fgslam.cli import app
from fgslam.config import Config
from fgslam.drivers import open_driver
from fgslam.errors import FgslamError
from fgslam.io.export import load_run_map
from fgslam.io.tum import read_tum
from fgslam.online import Pipeline
from fgslam.online.sinks import MapSink, QueuedSink
from fgslam.sim.scenarios import scenario_from_trajectory_file
from fgslam.sim.simulate import simulate
from fgslam.types import PoseEstimate, Trajectory
from tests.test_rosbag2_export import _ns, _read_bag

from .test_simulate import write_tum

runner = CliRunner()


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("run-rosbag2")
    out = root / "sim"
    simulate(scenario_from_trajectory_file(write_tum(root / "t.tum")), out, seed=0)
    return out


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_run_records_the_fused_pose_live_into_a_bag(sim_log: Path, tmp_path: Path, storage: str) -> None:
    run, bag = tmp_path / "run", tmp_path / "bag"
    r = runner.invoke(app, ["run", "--driver", "log", "--path", str(sim_log), "--out", str(run), "--rosbag2",
                            str(bag), "--rosbag2-storage", storage, "--quiet"])
    assert r.exit_code == 0, r.output
    assert r.output == ""
    traj = read_tum(run / "trajectory.tum")
    msgs, info = _read_bag(bag)
    assert info["topics"] == {"/fgslam/odometry", "/tf", "/tf_static", "/fgslam/path", "/fgslam/map"}
    # one odometry (and one /tf) per pose of the run, at exactly its stamps (bag time and header)
    odo = msgs["/fgslam/odometry"]
    assert len(odo) == len(traj) == json.loads((run / "metrics.json").read_text())["outputs"] > 100
    np.testing.assert_array_equal([t for t, _ in odo], traj.t_ns)
    np.testing.assert_array_equal([_ns(m.header.stamp) for _, m in odo], traj.t_ns)
    pos = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z] for _, m in odo])
    np.testing.assert_allclose(pos, traj.positions_m, atol=1e-9)  # trajectory.tum: 9 decimals
    assert len(msgs["/tf"]) == len(traj) and len(msgs["/tf_static"]) == 1
    # after the bundle adjustment: the keyframe path and the map, stamped at the run's last time
    kfs = read_tum(run / "keyframes_ba.tum")
    (t_path, path), = msgs["/fgslam/path"]
    np.testing.assert_array_equal([_ns(p.header.stamp) for p in path.poses], kfs.t_ns)
    (t_map, cloud), = msgs["/fgslam/map"]
    assert t_path == t_map == max(int(traj.t_ns[-1]), int(kfs.t_ns[-1]))
    m = load_run_map(run)
    assert cloud.width == len(m.landmark_ids) > 10
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "rgb"]  # coloured from the recorded log's images
    xyz = np.frombuffer(cloud.data.tobytes(), dtype=np.float32).reshape(cloud.width, 4)[:, :3]
    np.testing.assert_allclose(xyz, m.landmark_xyz_m, atol=1e-6)


def test_run_refuses_an_existing_bag_and_leaves_no_bag_when_it_fails(sim_log: Path, tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("x")
    r = runner.invoke(app, ["run", "--driver", "log", "--path", str(sim_log), "--out", str(tmp_path / "run"),
                            "--rosbag2", str(bag), "-q"])
    assert r.exit_code == 1 and "exists" in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert not (tmp_path / "run" / "trajectory.tum").exists() and (bag / "metadata.yaml").read_text() == "x"
    r = runner.invoke(app, ["run", "--driver", "log", "--path", str(tmp_path / "nope"), "--out",
                            str(tmp_path / "run2"), "--rosbag2", str(tmp_path / "bag2"), "-q"])
    assert r.exit_code == 1 and not (tmp_path / "bag2").exists()


class _MapRecorder:
    """A map sink that notes the thread of every call."""

    def __init__(self, fail_on_write: bool = False) -> None:
        self.threads: set[int] = {threading.get_ident()}
        self.poses: list[int] = []
        self.paths: list[tuple[int, int]] = []
        self.clouds: list[tuple[int, int]] = []
        self.closed = 0
        self.fail_on_write = fail_on_write

    def write(self, pose: PoseEstimate) -> None:
        self.threads.add(threading.get_ident())
        if self.fail_on_write:
            raise FgslamError("disk full")
        self.poses.append(pose.t_ns)

    def write_path(self, t_ns: int, keyframes: Trajectory) -> None:
        self.threads.add(threading.get_ident())
        self.paths.append((t_ns, len(keyframes)))

    def write_cloud(self, t_ns: int, points: np.ndarray, colours: np.ndarray | None = None) -> None:
        self.threads.add(threading.get_ident())
        self.clouds.append((t_ns, len(points)))

    def close(self) -> None:
        self.threads.add(threading.get_ident())
        self.closed += 1


def test_a_map_sink_gets_the_path_and_the_cloud_before_it_is_closed(sim_log: Path, tmp_path: Path) -> None:
    direct = _MapRecorder()
    queued = QueuedSink(_MapRecorder, name="test")
    assert isinstance(direct, MapSink) and isinstance(queued, MapSink)
    metrics = Pipeline(open_driver("log", sim_log), Config(), tmp_path / "run", sinks=[direct, queued]).run()
    inner = queued.sink
    for sink in (direct, inner):
        assert len(sink.poses) == metrics["outputs"] and sink.closed == 1
        assert len(sink.paths) == 1 and sink.paths[0][0] >= sink.poses[-1] and sink.paths[0][1] >= 2
        assert sink.clouds and sink.clouds[0][1] == metrics["map_landmarks"]
    # the queued sink was made, written and closed on one thread of its own
    assert len(inner.threads) == 1 and threading.get_ident() not in inner.threads
    queued.close()  # idempotent


def test_a_queued_sink_raises_its_failure_and_the_run_reports_it(sim_log: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="bad"):
        QueuedSink(lambda: (_ for _ in ()).throw(ValueError("bad")))
    sink = QueuedSink(lambda: _MapRecorder(fail_on_write=True))
    with pytest.raises(FgslamError, match="disk full"):
        Pipeline(open_driver("log", sim_log), Config(), tmp_path / "run", sinks=[sink]).run()
    assert sink.sink.closed == 1
    aborted = QueuedSink(_MapRecorder)
    aborted.abort()  # no abort(): closed instead
    assert aborted.sink.closed == 1
