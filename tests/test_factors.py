"""Every factor: zero error at the truth, Jacobians equal to numerical derivatives."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fgslam.factors.altitude import altitude_factor, sonar_height_m
from fgslam.factors.attitude import ahrs_bias_walk, attitude_factor, biased_attitude_factor
from fgslam.factors.keys import A, X
from fgslam.factors.navdata import NavdataIntegrator, NavdataNoiseConfig, YawStepFilter, navdata_odometry_factor
from fgslam.factors.noise import pose_sigmas, robust
from fgslam.geometry import euler_from_rot, rot_from_euler


def numerical_jacobians(factor: gtsam.NonlinearFactor, values: gtsam.Values, eps: float = 1e-6) -> list[np.ndarray]:
    """Central differences of the whitened error over each Pose3 key's tangent space."""
    out = []
    for key in factor.keys():
        pose = values.atPose3(key)
        cols = []
        for d in range(6):
            delta = np.zeros(6)
            delta[d] = eps
            vp, vm = gtsam.Values(values), gtsam.Values(values)
            vp.update(key, pose.retract(delta))
            vm.update(key, pose.retract(-delta))
            cols.append((factor.whitenedError(vp) - factor.whitenedError(vm)) / (2 * eps))
        out.append(np.column_stack(cols))
    return out


def check_jacobians(factor: gtsam.NonlinearFactor, values: gtsam.Values) -> None:
    lin = factor.linearize(values)
    A, _ = lin.jacobian()
    num = np.hstack(numerical_jacobians(factor, values))
    np.testing.assert_allclose(A, num, atol=1e-5, rtol=1e-4)


def random_pose(rng: np.random.Generator) -> gtsam.Pose3:
    R = rot_from_euler(*rng.uniform([-0.3, -0.3, -np.pi], [0.3, 0.3, np.pi]))
    return gtsam.Pose3(gtsam.Rot3(R), rng.uniform(-2, 2, size=3))


def test_pose_sigmas_order_is_rotation_then_translation():
    np.testing.assert_allclose(pose_sigmas(0.1, [1, 2, 3]), [0.1, 0.1, 0.1, 1, 2, 3])


def test_altitude_factor_zero_at_truth_and_jacobians():
    rng = np.random.default_rng(0)
    for _ in range(5):
        pose = random_pose(rng)
        v = gtsam.Values()
        v.insert(X(0), pose)
        f = altitude_factor(X(0), float(pose.translation()[2]), 0.02, kernel=None)
        assert f.error(v) == pytest.approx(0.0, abs=1e-12)
        f_off = altitude_factor(X(0), float(pose.translation()[2]) + 0.1, 0.02, kernel=None)
        assert f_off.error(v) == pytest.approx(0.5 * (0.1 / 0.02) ** 2, rel=1e-9)
        check_jacobians(f_off, v)
    assert sonar_height_m(1.0, 0.0, 0.0) == 1.0
    assert sonar_height_m(1.0, 0.1, 0.2) == pytest.approx(np.cos(0.1) * np.cos(0.2))
    with pytest.raises(ValueError):
        altitude_factor(X(0), float("nan"), 0.02)


def test_altitude_factor_robust_down_weights_outlier():
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(gtsam.Rot3(), np.array([0, 0, 1.0])))
    plain = altitude_factor(X(0), 0.6, 0.02, kernel=None)
    huber = altitude_factor(X(0), 0.6, 0.02, kernel="huber", k=1.345)
    assert huber.error(v) < 0.2 * plain.error(v)


def test_attitude_factor_zero_at_truth_any_yaw_and_jacobians():
    rng = np.random.default_rng(1)
    for _ in range(5):
        pose = random_pose(rng)
        roll, pitch, _ = euler_from_rot(pose.rotation().matrix())
        v = gtsam.Values()
        v.insert(X(1), pose)
        f = attitude_factor(X(1), roll, pitch, 0.01)
        assert f.error(v) == pytest.approx(0.0, abs=1e-12)
        # yaw is free: rotating the pose about world z changes nothing
        R_yawed = rot_from_euler(0, 0, 0.7) @ pose.rotation().matrix()
        v2 = gtsam.Values()
        v2.insert(X(1), gtsam.Pose3(gtsam.Rot3(R_yawed), pose.translation()))
        assert f.error(v2) == pytest.approx(0.0, abs=1e-10)
        f_off = attitude_factor(X(1), roll + 0.02, pitch - 0.01, 0.01)
        assert f_off.error(v) > 1.0
        check_jacobians(f_off, v)


def test_biased_attitude_factor_zero_at_truth_and_jacobians():
    """Measured roll/pitch = the pose's + the bias variable; Jacobians on the pose and the bias numerically."""
    rng = np.random.default_rng(2)
    eps = 1e-6
    for _ in range(5):
        pose = random_pose(rng)
        roll, pitch, _ = euler_from_rot(pose.rotation().matrix())
        bias = rng.normal(0.0, 0.01, 2)
        v = gtsam.Values()
        v.insert(X(1), pose)
        v.insert(A(1), bias)
        f = biased_attitude_factor(X(1), A(1), roll + bias[0], pitch + bias[1], 0.003)
        assert f.error(v) == pytest.approx(0.0, abs=1e-12)
        f_off = biased_attitude_factor(X(1), A(1), roll + 0.02, pitch - 0.01, 0.003)
        assert f_off.error(v) > 1.0
        cols = []
        for d in range(8):
            vp, vm = gtsam.Values(v), gtsam.Values(v)
            if d < 6:
                delta = np.eye(6)[d] * eps
                vp.update(X(1), pose.retract(delta))
                vm.update(X(1), pose.retract(-delta))
            else:
                delta = np.eye(2)[d - 6] * eps
                vp.update(A(1), bias + delta)
                vm.update(A(1), bias - delta)
            cols.append((f_off.whitenedError(vp) - f_off.whitenedError(vm)) / (2 * eps))
        A_lin, _ = f_off.linearize(v).jacobian()
        np.testing.assert_allclose(A_lin, np.column_stack(cols), atol=1e-5, rtol=1e-4)
    walk = ahrs_bias_walk(A(1), A(2), 1e-4, 0.25)
    v = gtsam.Values()
    v.insert(A(1), np.array([0.01, -0.02]))
    v.insert(A(2), np.array([0.01, -0.02]))
    assert walk.error(v) == pytest.approx(0.0, abs=1e-12)


def test_bias_walk_with_a_step_kernel_lets_a_bias_jump():
    """A robust walk (bias_step_kernel) lets a bias step where its measurements say so; a Gaussian walk smears it."""
    def solve(kernel: str | None) -> tuple[np.ndarray, np.ndarray]:
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for i, b in ((0, 0.0), (1, 0.01)):  # the bias as measured on either side of a 0.6 deg jump
            g.add(gtsam.PriorFactorPoint2(A(i), np.array([b, b]), gtsam.noiseModel.Isotropic.Sigma(2, 1e-3)))
            v.insert(A(i), np.array([b, b]))  # (iSAM2 sees the jump as it grows: start from the measurements)
        g.add(ahrs_bias_walk(A(0), A(1), 1e-4, 0.033, kernel, 1.0 if kernel else None))
        r = gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
        return r.atPoint2(A(0)), r.atPoint2(A(1))

    b0, b1 = solve(None)
    assert np.allclose(b0, b1, atol=1e-4)  # 0.6 deg is 550 sigma of one walk step: no jump
    b0, b1 = solve("cauchy")
    assert np.allclose(b0, 0.0, atol=2e-4) and np.allclose(b1, 0.01, atol=2e-4)


def test_navdata_integrator_recovers_relative_pose_and_grows_sigma():
    T = 1.0
    n = 200
    yaw0 = 0.4
    v_world = np.array([0.3, -0.2, 0.05])
    wz = 0.2
    integ = NavdataIntegrator(NavdataNoiseConfig())
    integ.reset(0, 0.0, 0.0, yaw0)
    p = np.zeros(3)
    for k in range(1, n + 1):
        t = k * T / n
        yaw = yaw0 + wz * t
        v_body = rot_from_euler(0, 0, yaw).T @ v_world
        integ.add(int(t * 1e9), *v_body, 0.0, 0.0, yaw)
        p += v_world * (T / n)
    delta = integ.delta()
    R0 = rot_from_euler(0, 0, yaw0)
    np.testing.assert_allclose(delta.translation(), R0.T @ p, atol=1e-9)
    np.testing.assert_allclose(euler_from_rot(delta.rotation().matrix())[2], wz * T, atol=1e-9)
    s1 = integ.sigmas()
    assert integ.duration_s == pytest.approx(1.0)
    integ.extend_to(int(2e9))
    s2 = integ.sigmas()
    assert np.all(s2[3:] > s1[3:]) and s2[2] > s1[2]
    assert s1[4] > s1[3]  # the y bias is larger than the x bias


def test_navdata_factor_zero_at_truth_and_jacobians():
    rng = np.random.default_rng(2)
    a, b = random_pose(rng), random_pose(rng)
    v = gtsam.Values()
    v.insert(X(0), a)
    v.insert(X(1), b)
    f = navdata_odometry_factor(X(0), X(1), a.between(b), pose_sigmas(0.01, 0.02))
    assert f.error(v) == pytest.approx(0.0, abs=1e-12)
    noisy = a.between(b).compose(gtsam.Pose3(gtsam.Rot3.Rz(0.01), np.array([0.01, -0.02, 0.0])))
    f2 = navdata_odometry_factor(X(0), X(1), noisy, pose_sigmas(0.01, 0.02))
    check_jacobians(f2, v)
    with pytest.raises(ValueError):
        navdata_odometry_factor(X(0), X(1), noisy, np.array([1.0, 2.0]))


def test_integrator_rejects_non_increasing_time():
    integ = NavdataIntegrator()
    integ.reset(100, 0, 0, 0)
    with pytest.raises(ValueError, match="does not increase"):
        integ.add(100, 0, 0, 0, 0, 0, 0)


def test_yaw_step_filter_removes_a_re_reference_and_keeps_real_turns():
    # 200 Hz navdata turning at 1 rad/s (a real rotation), with the AR.Drone's take-off re-reference of -143.5 deg
    # between samples 100 and 101, and a wrap through +-pi later on
    t_ns = np.arange(300) * 5_000_000
    true_yaw = 2.5 + 1.0 * t_ns / 1e9
    reported = true_yaw.copy()
    reported[101:] += np.radians(-143.5)
    reported = np.remainder(reported + np.pi, 2 * np.pi) - np.pi
    f = YawStepFilter()
    out = np.array([f(int(t), float(y)) for t, y in zip(t_ns, reported, strict=True)])
    assert f.steps == 1
    err = np.remainder(out - true_yaw + np.pi, 2 * np.pi) - np.pi
    # the step's own sample interval is lost (held): 5 ms at 1 rad/s
    assert np.all(np.abs(err) <= 0.005 + 1e-9)
    off = YawStepFilter(NavdataNoiseConfig(yaw_step_rad=0.0))
    assert [off(int(t), float(y)) for t, y in zip(t_ns, reported, strict=True)] == reported.tolist()
    assert off.steps == 0


def test_unknown_kernel_is_a_config_error():
    from fgslam.errors import ConfigError

    with pytest.raises(ConfigError, match="kernel"):
        robust(gtsam.noiseModel.Isotropic.Sigma(1, 1.0), "welsh2", 1.0)


def test_imu_preintegration_predicts_a_simulated_flight():
    from fgslam.factors.imu import imu_factor, preintegrate, preintegration_params
    from fgslam.factors.keys import B, V
    from fgslam.sim.scenarios import get_scenario
    from fgslam.sim.sensors import SensorModelConfig, simulate_sensors

    traj = get_scenario("square-loop-4m").trajectory(0)
    cfg = SensorModelConfig(imu_enabled=True, imu_gyro_noise_density_radps_per_sqrt_hz=0.0,
                            imu_accel_noise_density_mps2_per_sqrt_hz=0.0, imu_gyro_bias_std_radps=0.0,
                            imu_accel_bias_std_mps2=0.0, imu_gyro_bias_random_walk_radps2_per_sqrt_hz=0.0,
                            imu_accel_bias_random_walk_mps3_per_sqrt_hz=0.0)
    streams = simulate_sensors(traj, lambda x, y: np.zeros_like(x), cfg, np.random.default_rng(0))
    t0, t1 = 3.0, 4.0
    pim = preintegrate(streams.imu_t_ns, streams.imu, int(t0 * 1e9), int(t1 * 1e9), preintegration_params())
    Ti, Tj = gtsam.Pose3(traj.pose(t0)), gtsam.Pose3(traj.pose(t1))
    vi = traj.velocity_world(np.array([t0]))[0]
    vj = traj.velocity_world(np.array([t1]))[0]
    pred = pim.predict(gtsam.NavState(Ti, vi), gtsam.imuBias.ConstantBias())
    assert np.linalg.norm(pred.pose().translation() - Tj.translation()) < 0.01
    f = imu_factor(pim, X(0), V(0), X(1), V(1), B(0), B(1))
    v = gtsam.Values()
    v.insert(X(0), Ti)
    v.insert(X(1), Tj)
    v.insert(V(0), vi)
    v.insert(V(1), vj)
    v.insert(B(0), gtsam.imuBias.ConstantBias())
    v.insert(B(1), gtsam.imuBias.ConstantBias())
    e_true = f.error(v)
    v.update(X(1), Tj.compose(gtsam.Pose3(gtsam.Rot3(), np.array([0.1, 0.0, 0.0]))))
    assert e_true < 20.0 and f.error(v) > 100 * e_true  # zero-order-hold discretisation only, vs a 10 cm error


def _retract(values: gtsam.Values, key: int, delta: np.ndarray) -> gtsam.Values:
    """``values`` with ``key`` moved by ``delta`` in its tangent space (Pose3, Vector3 or ConstantBias)."""
    out = gtsam.Values(values)
    sym = gtsam.Symbol(key).chr()
    if sym == ord("x"):
        out.update(key, values.atPose3(key).retract(delta))
    elif sym == ord("b"):
        b = values.atConstantBias(key)
        out.update(key, gtsam.imuBias.ConstantBias(b.accelerometer() + delta[:3], b.gyroscope() + delta[3:]))
    else:
        out.update(key, values.atVector(key) + delta)
    return out


def _dims(values: gtsam.Values, key: int) -> int:
    return {ord("x"): 6, ord("b"): 6}.get(gtsam.Symbol(key).chr(), 3)


def numerical_jacobian_any(factor: gtsam.NonlinearFactor, values: gtsam.Values, eps: float = 1e-6) -> np.ndarray:
    """Central differences of the whitened error over every key (Pose3, Vector3, ConstantBias)."""
    cols = []
    for key in factor.keys():
        for d in range(_dims(values, key)):
            delta = np.zeros(_dims(values, key))
            delta[d] = eps
            cols.append((factor.whitenedError(_retract(values, key, delta))
                         - factor.whitenedError(_retract(values, key, -delta))) / (2 * eps))
    return np.column_stack(cols)


def _imu_problem(seed: int = 5):
    from fgslam.factors.imu import imu_factor, preintegrate, preintegration_params
    from fgslam.factors.keys import B, V

    rng = np.random.default_rng(seed)
    t = np.arange(0, 41) * 5_000_000
    imu = np.column_stack([rng.normal(0, 0.3, (41, 3)), rng.normal(0, 1.0, (41, 3)) + [0, 0, 9.81]])
    bias = gtsam.imuBias.ConstantBias(rng.normal(0, 0.05, 3), rng.normal(0, 0.002, 3))
    pim = preintegrate(t, imu, 0, int(t[-1]), preintegration_params(), bias)
    Ti = random_pose(rng)
    vi = rng.normal(0, 0.5, 3)
    pred = pim.predict(gtsam.NavState(Ti, vi), bias)
    f = imu_factor(pim, X(0), V(0), X(1), V(1), B(0), B(1))
    v = gtsam.Values()
    v.insert(X(0), Ti)
    v.insert(V(0), vi)
    v.insert(X(1), pred.pose())
    v.insert(V(1), np.asarray(pred.velocity()))
    v.insert(B(0), bias)
    v.insert(B(1), bias)
    return f, v, rng


def test_combined_imu_factor_zero_at_prediction_and_jacobians():
    from fgslam.factors.keys import B, V

    f, v, rng = _imu_problem()
    assert f.error(v) == pytest.approx(0.0, abs=1e-9)
    # away from the prediction (pose, velocity and bias of state j moved), analytic = numerical Jacobians
    off = _retract(_retract(_retract(v, X(1), rng.normal(0, 0.02, 6)), V(1), rng.normal(0, 0.05, 3)),
                   B(1), rng.normal(0, 0.01, 6))
    assert f.error(off) > 1.0
    A, _ = f.linearize(off).jacobian()
    np.testing.assert_allclose(A, numerical_jacobian_any(f, off), atol=1e-4, rtol=1e-4)


def test_imu_state_priors_zero_at_truth_and_jacobians():
    from fgslam.factors.keys import B, V

    _, v, rng = _imu_problem(6)
    bias = v.atConstantBias(B(0))
    fb = gtsam.PriorFactorConstantBias(B(0), bias, gtsam.noiseModel.Isotropic.Sigma(6, 0.1))
    fv = gtsam.PriorFactorVector(V(0), v.atVector(V(0)), gtsam.noiseModel.Isotropic.Sigma(3, 0.05))
    assert fb.error(v) == pytest.approx(0.0, abs=1e-12) and fv.error(v) == pytest.approx(0.0, abs=1e-12)
    off = _retract(_retract(v, B(0), rng.normal(0, 0.05, 6)), V(0), rng.normal(0, 0.1, 3))
    for f in (fb, fv):
        A, _ = f.linearize(off).jacobian()
        np.testing.assert_allclose(A, numerical_jacobian_any(f, off), atol=1e-6, rtol=1e-5)


def test_smart_factor_zero_at_truth_and_jacobians():
    """The smart factor's Hessian and gradient are the Schur complement (landmark eliminated) of the numerical
    Jacobians of its reprojection residuals at the point it triangulates."""
    from fgslam.backend.smart import smart_factor, smart_params
    from fgslam.geometry import T_BODY_CAM_BOTTOM

    rng = np.random.default_rng(7)
    K = gtsam.Cal3_S2(529.1, 529.1, 0.0, 350.6, 182.2)
    point = np.array([0.1, 0.2, 0.0])
    sigma = 1.5
    f = smart_factor(K, T_BODY_CAM_BOTTOM, sigma, smart_params(outlier_px=0.0))
    v = gtsam.Values()
    uvs = []
    for i in range(4):
        T = np.eye(4)
        T[:3, :3] = rot_from_euler(*rng.normal(0, 0.03, 3))
        T[:3, 3] = [0.15 * i, 0.1 * i, 1.0 + rng.normal(0, 0.02)]
        v.insert(X(i), gtsam.Pose3(T))
        uvs.append(gtsam.PinholeCameraCal3_S2(gtsam.Pose3(T @ T_BODY_CAM_BOTTOM), K).project(point))
        f.add(uvs[-1], X(i))
    assert f.error(v) == pytest.approx(0.0, abs=1e-9)
    off = gtsam.Values(v)
    for i in range(1, 4):
        off.update(X(i), v.atPose3(X(i)).retract(rng.normal(0, 0.003, 6)))
    assert f.error(off) > 0.5
    p_star = np.asarray(f.point(off).get())
    Tbc = gtsam.Pose3(T_BODY_CAM_BOTTOM)

    def residuals(poses: list[gtsam.Pose3], p: np.ndarray) -> np.ndarray:
        return np.concatenate([(gtsam.PinholeCameraCal3_S2(P.compose(Tbc), K).project(p) - uv) / sigma
                               for P, uv in zip(poses, uvs, strict=True)])

    poses = [off.atPose3(X(i)) for i in range(4)]
    r = residuals(poses, p_star)
    eps = 1e-6
    Ax = np.zeros((8, 24))
    for i in range(4):
        for d in range(6):
            delta = np.zeros(6)
            delta[d] = eps
            pp, pm = list(poses), list(poses)
            pp[i], pm[i] = poses[i].retract(delta), poses[i].retract(-delta)
            Ax[:, 6 * i + d] = (residuals(pp, p_star) - residuals(pm, p_star)) / (2 * eps)
    Ap = np.column_stack([(residuals(poses, p_star + e) - residuals(poses, p_star - e)) / (2 * eps)
                          for e in np.eye(3) * eps])
    Pinv = np.linalg.inv(Ap.T @ Ap)
    G = Ax.T @ Ax - Ax.T @ Ap @ Pinv @ Ap.T @ Ax
    g = -(Ax.T @ r - Ax.T @ Ap @ Pinv @ Ap.T @ r)
    lin = f.linearize(off)
    np.testing.assert_allclose(lin.information(), G, atol=1e-3 * np.abs(G).max(), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(lin.linearTerm()).ravel(), g, atol=1e-3 * np.abs(g).max(), rtol=1e-4)


def test_navdata_without_vz_leaves_the_height_to_other_sensors():
    """Samples that report no vz (exactly 0 on the AR.Drone) grow the vertical sigma by vz_unreported_sigma_mps a
    second; x, y and the rotation keep theirs, and the delta is the same."""
    noise = NavdataNoiseConfig(vz_unreported_sigma_mps=0.5)
    known, unknown = NavdataIntegrator(noise), NavdataIntegrator(noise)
    for integ in (known, unknown):
        integ.reset(0, 0.0, 0.0, 0.0)
    for k in range(1, 41):  # 0.2 s at 200 Hz, the last 0.1 s without vz
        known.add(k * 5_000_000, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0)
        unknown.add(k * 5_000_000, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, vz_known=k <= 20)
    s_known, s_unknown = known.sigmas(), unknown.sigmas()
    np.testing.assert_allclose(s_unknown[:5], s_known[:5])
    assert s_unknown[5] == pytest.approx(np.hypot(s_known[5], 0.5 * 0.1), rel=1e-6)
    assert known.delta().equals(unknown.delta(), 1e-12)
    unknown.reset(0, 0.0, 0.0, 0.0)  # a new interval starts afresh
    unknown.add(5_000_000, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0)
    fresh = NavdataIntegrator(noise)
    fresh.reset(0, 0.0, 0.0, 0.0)
    fresh.add(5_000_000, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(unknown.sigmas(), fresh.sigmas())


def test_refine_pose_on_points_matches_gtsam_motion_only_problem():
    """The numpy motion-only refinement solves the same problem as GTSAM's graph of a pose prior, robust projection
    factors and fixed (NonlinearEquality) points, outliers included."""
    from fgslam.factors.projection import ProjectionFactors, calibration, refine_pose_on_points

    rng = np.random.default_rng(0)
    K = calibration(200.0, 200.0, 160.0, 120.0)
    T_body_cam = np.array([[0, -1, 0, 0.02], [-1, 0, 0, 0.0], [0, 0, -1, -0.05], [0, 0, 0, 1.0]])
    pf = ProjectionFactors(K, T_body_cam, 1.0, "huber", 2.0)
    T_true = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.01, -0.02, 0.7), np.array([0.3, -0.2, 1.2]))
    P = np.column_stack([rng.uniform(-1, 1.5, 300), rng.uniform(-1, 1, 300), np.zeros(300)])
    cam = gtsam.PinholeCameraCal3_S2(T_true.compose(gtsam.Pose3(T_body_cam)), K)
    uv = np.array([cam.project(p) for p in P]) + rng.normal(0, 1, (300, 2))
    uv[:10] += 15.0  # outliers, down-weighted by the Huber kernel
    inside = (uv[:, 0] > 0) & (uv[:, 0] < 320) & (uv[:, 1] > 0) & (uv[:, 1] < 240)
    P, uv = P[inside], uv[inside]
    T_prior = T_true.compose(gtsam.Pose3(gtsam.Rot3.RzRyRx(0.01, 0.005, -0.01), np.array([0.02, -0.015, 0.01])))
    sigmas = np.array([0.01] * 3 + [0.02] * 3)
    T_np = refine_pose_on_points(T_prior, sigmas, P, uv, K, T_body_cam, pf.model)

    key = gtsam.symbol("t", 0)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    values.insert(key, T_prior)
    graph.add(gtsam.PriorFactorPose3(key, T_prior, gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
    for j, (p, u) in enumerate(zip(P, uv, strict=True)):
        values.insert(gtsam.symbol("l", j), p)
        graph.add(gtsam.NonlinearEqualityPoint3(gtsam.symbol("l", j), p))
        graph.add(pf(key, gtsam.symbol("l", j), u))
    T_gt = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize().atPose3(key)
    assert np.abs(gtsam.Pose3.Logmap(T_np.between(T_gt))).max() < 1e-5
    assert np.linalg.norm(T_np.translation() - T_true.translation()) < 0.01
