"""The baselines as online fusions (fgslam/control/fusions.py): what they publish, and through the Pipeline."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from fgslam.config import Config
from fgslam.control.fusions import EkfFusion, NavdataFusion, ReplaceFusion, baseline_factory
from fgslam.geometry import make_T, rot_from_euler
from fgslam.types import Measurement, Navdata, Sensor


def nav(vx: float) -> Navdata:
    return Navdata(vx, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 90.0, state=3)


def fly_forward(fusion, visual_x: float | None = None) -> np.ndarray:  # noqa: ANN001
    fusion.clock_ns = lambda: 100 * 5_000_000 + 50_000_000  # the visual pose arrives 50 ms after its image
    T = None
    for k in range(201):  # 1 s at 0.5 m/s
        p = fusion.process(Measurement(k * 5_000_000, Sensor.NAVDATA, nav(0.5)))
        assert p is not None
        T = p.T_world_body
        if visual_x is not None and k == 100:
            frame = SimpleNamespace(pose=SimpleNamespace(T_world_body=make_T(rot_from_euler(0, 0, 0),
                                                                               (visual_x, 0.0, 1.0))))
            assert fusion.process(Measurement(k * 5_000_000, Sensor.CAMERA, frame)) is None
    assert T is not None
    return T


def test_navdata_fusion_dead_reckons() -> None:
    f = NavdataFusion()
    T = fly_forward(f, visual_x=3.0)  # a visual pose is ignored
    assert T[0, 3] == pytest.approx(0.5, abs=0.01) and T[2, 3] == pytest.approx(1.0)
    assert len(f.trajectory()) == 201 and f.stats()["visual_used"] == 0


def test_replace_fusion_replaces_on_arrival() -> None:
    f = ReplaceFusion()
    T = fly_forward(f, visual_x=2.0)
    # replaced at the image (t 0.5 s, x 2.0) plus what navdata said since its capture: 2.0 + 0.25
    assert T[0, 3] == pytest.approx(2.25, abs=0.01) and f.stats()["visual_used"] == 1


def test_ekf_fusion_integrates_and_takes_visual_poses() -> None:
    f = EkfFusion()
    T = fly_forward(f)
    assert T[0, 3] == pytest.approx(0.5, abs=0.02)
    assert math.atan2(T[1, 0], T[0, 0]) == pytest.approx(0.0, abs=1e-6)
    f.process(Measurement(1_001_000_000, Sensor.ALTITUDE, (1.0,)))
    assert f.predict(0) is not None and f.keyframes().t_ns.size == 0


@pytest.mark.parametrize("method", ["navdata", "replace", "ekf"])
def test_the_pipeline_runs_a_baseline(method: str, small_log: Path, tmp_path: Path) -> None:
    from fgslam.control.fly import ControlSink
    from fgslam.drivers import open_driver
    from fgslam.online import Pipeline

    sink = ControlSink()
    cfg = Config()
    p = Pipeline(open_driver("log", path=small_log), cfg, tmp_path / "run", sinks=[sink],
                 fusion_factory=baseline_factory(method, cfg), method=method)
    metrics = p.run()
    assert metrics["method"] == method and metrics["outputs"] == 200 and sink.count == 200
    assert (tmp_path / "run" / "trajectory.tum").is_file()
