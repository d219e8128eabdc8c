"""The IMU smoother: it tracks a known simulated motion (IMU + synthetic floor landmarks + sonar + attitude); the
factors it adds are zero at the truth; bad samples are skipped; a static start levels and finds the gyro bias."""

from __future__ import annotations

from types import SimpleNamespace

import gtsam
import numpy as np
import pytest

from fgslam.backend.imu_fusion import ImuFusionConfig, ImuIsam2Fusion
from fgslam.errors import ConfigError
from fgslam.factors.keys import B, V, X
from fgslam.geometry import T_BODY_CAM_BOTTOM
from fgslam.sim.scenarios import get_scenario
from fgslam.sim.sensors import SensorModelConfig, simulate_sensors
from fgslam.types import UCL_DRONE_BOTTOM, Measurement, Sensor
from tests.synthetic import visible_landmarks


def sim_streams(scenario: str = "square-loop-4m", seed: int = 0):
    traj = get_scenario(scenario).trajectory(0)
    # IMU noise as simulated, biases constant at zero and an unbiased AHRS: without any x/y measurement a tilt
    # bias b of the attitude factor is indistinguishable from an accelerometer bias and the position drifts by
    # g sin(b) t^2 / 2 (metres here); this test checks the smoother, not that observability limit
    cfg = SensorModelConfig(imu_enabled=True, imu_gyro_bias_std_radps=0.0, imu_accel_bias_std_mps2=0.0,
                            imu_gyro_bias_random_walk_radps2_per_sqrt_hz=0.0,
                            imu_accel_bias_random_walk_mps3_per_sqrt_hz=0.0, ahrs_roll_pitch_bias_std_rad=0.0)
    streams = simulate_sensors(traj, lambda x, y: np.zeros_like(x), cfg, np.random.default_rng(seed))
    return traj, streams


def keyframes(traj, seconds: float, rng: np.random.Generator, every_s: float = 0.2) -> list[Measurement]:
    """Front-end results of a bottom camera over random floor landmarks along the true trajectory."""
    cam = UCL_DRONE_BOTTOM
    lms = np.column_stack([rng.uniform(-1, 2, 3000), rng.uniform(-1, 2, 3000), np.zeros(3000)])
    out = []
    for k in range(int(seconds / every_s) + 1):
        t_ns = int(round(k * every_s * 1e9))
        ids, uv = visible_landmarks(lms, traj.pose(t_ns / 1e9), cam.K, cam.width, cam.height)
        new = [SimpleNamespace(landmark_id=int(j), p_world_m=lms[j]) for j in ids]
        fr = SimpleNamespace(t_ns=t_ns, is_keyframe=True, obs_ids=ids, pose=None, new_landmarks=new,
                             obs_uv_px=uv + rng.normal(0, 0.5, (len(ids), 2)), updated_landmarks=[])
        out.append(Measurement(t_ns, Sensor.CAMERA, fr))
    return out


@pytest.fixture(scope="module")
def smoothed():
    traj, streams = sim_streams()
    T0 = traj.pose(0.0)
    fusion = ImuIsam2Fusion(UCL_DRONE_BOTTOM.K, T_BODY_CAM_BOTTOM, T_world_body0=T0)
    # the first 8 s of the loop (two sides, one turn)
    ms = [m for m in streams.measurements() if m.sensor not in (Sensor.NAVDATA, Sensor.GROUND_TRUTH)
          and m.t_ns <= 8_000_000_000]
    ms += keyframes(traj, 8.0, np.random.default_rng(1))
    ms.sort(key=lambda m: (m.t_ns, m.sensor is Sensor.CAMERA))
    n_out = 0
    for m in ms:
        if fusion.process(m) is not None:
            n_out += 1
    fusion.finish()
    return traj, streams, fusion, n_out


def test_imu_smoother_tracks_a_known_motion(smoothed):
    traj, streams, fusion, n_out = smoothed
    kf = fusion.keyframes()
    assert len(kf) > 35 and fusion.recoveries == 0 and fusion.stats()["landmarks"] > 200
    t_s = kf.t_ns / 1e9
    p_true = np.array([traj.pose(t)[:3, 3] for t in t_s])
    err = np.linalg.norm(kf.positions_m - p_true, axis=1)
    assert err.max() < 0.03 and np.sqrt(np.mean(err**2)) < 0.015
    v_true = traj.velocity_world(np.array([t_s[-1]]))[0]
    assert np.linalg.norm(fusion.velocity() - v_true) < 0.03
    # one output per IMU sample after the start window
    assert n_out >= 8 * 200 - int(0.25 * 200)
    # the high-rate output follows the truth too
    out = fusion.trajectory()
    i = len(out) // 2
    assert np.linalg.norm(out.positions_m[i] - traj.pose(out.t_ns[i] / 1e9)[:3, 3]) < 0.03


def test_imu_smoother_rejects_bad_samples_and_fixed_lag():
    from fgslam.backend.config import Isam2Config
    from fgslam.types import Imu

    fusion = ImuIsam2Fusion(None, None)
    assert fusion.process(Measurement(0, Sensor.IMU, Imu(0, 0, 0, 0, 0, 9.81))) is None
    fusion.process(Measurement(0, Sensor.IMU, Imu(0, 0, 0, 0, 0, 9.81)))
    fusion.process(Measurement(5_000_000, Sensor.IMU, Imu(float("nan"), 0, 0, 0, 0, 9.81)))
    assert fusion.skipped["imu"] == 2
    with pytest.raises(ConfigError, match="fixed-lag"):
        ImuIsam2Fusion(None, None, Isam2Config(window_s=5.0))
    with pytest.raises(ConfigError, match="init_static_s"):
        ImuFusionConfig(init_static_s=0.0)


def test_static_start_levels_and_estimates_gyro_bias():
    from fgslam.types import Imu

    rng = np.random.default_rng(4)
    fusion = ImuIsam2Fusion(None, None)
    g_bias = np.array([0.004, -0.002, 0.003])
    tilt = 0.05  # roll: gravity appears on body y and z
    for k in range(400):
        w = g_bias + rng.normal(0, 1e-3, 3)
        a = np.array([0.0, 9.81 * np.sin(tilt), 9.81 * np.cos(tilt)]) + rng.normal(0, 0.02, 3)
        fusion.process(Measurement(k * 5_000_000, Sensor.IMU, Imu(*w, *a)))
    fusion.finish()
    R = fusion.keyframes()
    assert len(R) >= 6
    np.testing.assert_allclose(fusion.bias().gyroscope(), g_bias, atol=1e-3)
    assert np.linalg.norm(fusion.velocity()) < 0.05
    assert np.linalg.norm(R.positions_m[-1]) < 0.05


def test_factors_added_are_zero_at_truth(smoothed):
    traj, streams, fusion, _ = smoothed
    graph, values = fusion.factor_graph()
    truth = gtsam.Values()
    for s in fusion.states:
        t = s.t_ns / 1e9
        truth.insert(X(s.index), gtsam.Pose3(traj.pose(t)))
        truth.insert(V(s.index), traj.velocity_world(np.array([t]))[0])
        truth.insert(B(s.index), gtsam.imuBias.ConstantBias())
    kinds = {"CombinedImuFactor": [], "PriorFactorVector": [], "PriorFactorConstantBias": []}
    for i in range(graph.size()):
        f = graph.at(i)
        name = type(f).__name__
        if name in kinds:
            kinds[name].append(f.error(truth))
    assert all(kinds.values())
    # IMU factors at the truth: only sensor noise and the zero-order hold remain (chi2 of a 15-dof factor)
    assert np.median(kinds["CombinedImuFactor"]) < 15.0
    # the bias prior is centred on the start window's mean gyro rate (true bias 0 + the mean of 40 noisy samples)
    assert max(kinds["PriorFactorConstantBias"]) < 1e-2
    assert max(kinds["PriorFactorVector"]) < 1e-6
