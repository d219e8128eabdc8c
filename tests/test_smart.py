"""The smart-factor back-end: factors grown in place in iSAM2 agree with batch LM, it tracks a synthetic flight."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fgslam.backend.smart import SmartIsam2Fusion, smart_factor, smart_params
from fgslam.errors import ConfigError
from fgslam.factors.keys import X
from fgslam.geometry import T_BODY_CAM_BOTTOM
from fgslam.types import UCL_DRONE_BOTTOM
from tests.synthetic import fly


@pytest.fixture(scope="module")
def flown():
    # unbiased navdata: smart factors have no landmark variable for the floor prior, so a navdata velocity bias
    # sets the x/y scale (measured in benchmarks/smart_vs_explicit.py); here the geometry alone is checked.
    # Relinearised finely: against the tight attitude factors iSAM2's default 0.01 threshold stops short of
    # the batch optimum's error (~1.5x here), which is not what is tested
    from fgslam.backend.config import Isam2Config

    fusion = SmartIsam2Fusion(UCL_DRONE_BOTTOM.K, T_BODY_CAM_BOTTOM, Isam2Config(relinearize_threshold=0.001))
    p_true = fly(fusion, bias=(0.0, 0.0, 0.0))
    return fusion, p_true


def test_smart_factor_zero_at_truth():
    rng = np.random.default_rng(3)
    K = gtsam.Cal3_S2(529.1, 529.1, 0.0, 350.6, 182.2)
    point = np.array([0.2, 0.1, 0.0])
    f = smart_factor(K, T_BODY_CAM_BOTTOM, 1.0, smart_params())
    values = gtsam.Values()
    for i in range(3):
        T = np.eye(4)
        T[:3, 3] = [0.1 * i, 0.2 * i, 1.0 + 0.05 * rng.normal()]
        values.insert(X(i), gtsam.Pose3(T))
        cam = gtsam.PinholeCameraCal3_S2(gtsam.Pose3(T @ T_BODY_CAM_BOTTOM), K)
        f.add(cam.project(point), X(i))
    assert f.error(values) == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(f.point(values).get(), point, atol=1e-6)


def test_bad_mode_names_are_config_errors():
    with pytest.raises(ConfigError, match="linearization"):
        smart_params(linearization="cholesky")
    with pytest.raises(ConfigError, match="degeneracy"):
        smart_params(degeneracy="none")
    from fgslam.backend.config import Isam2Config

    with pytest.raises(ConfigError, match="fixed-lag"):
        SmartIsam2Fusion(UCL_DRONE_BOTTOM.K, T_BODY_CAM_BOTTOM, Isam2Config(window_s=5.0))


def test_smart_fusion_tracks_flight_and_grows_factors_in_place(flown):
    fusion, p_true = flown
    st = fusion.stats()
    assert st["recoveries"] == 0 and st["smart_factors"] > 100
    # factors were grown with later views (more views than factors x min observations)
    assert st["smart_views"] > 2.5 * st["smart_factors"]
    # every smart factor's index in iSAM2 points at that very factor
    factors = fusion.isam.getFactorsUnsafe()
    for j, i in list(fusion.vision.strategy.smart_index.items())[:50]:
        assert factors.at(i) is fusion.vision.strategy.smart[j]
    final = fusion.keyframes().positions_m[-1]
    assert np.linalg.norm(final - p_true) < 0.03


def test_grown_factors_agree_with_batch_levenberg_marquardt(flown):
    fusion, _ = flown
    graph, values = fusion.factor_graph()
    batch = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    assert graph.error(values) < 1.05 * graph.error(batch) + 1.0
    for s in fusion.states[::5]:
        d = np.linalg.norm(batch.atPose3(X(s.index)).translation() - values.atPose3(X(s.index)).translation())
        assert d < 0.01
    pts = fusion.landmarks()
    assert len(pts) > 100 and np.median(np.abs([p[2] for p in pts.values()])) < 0.05
