"""The floor check: the floor prior only where the ground is the floor plane (issue 21: the prior must not lie)."""

from __future__ import annotations

import numpy as np

from fgslam.backend.config import Isam2Config
from fgslam.backend.plugins.vision import FloorCheck, triangulate_views

K = np.array([[529.1, 0.0, 320.0], [0.0, 529.1, 180.0], [0.0, 0.0, 1.0]])
R_DOWN = np.diag([1.0, -1.0, -1.0])  # camera z along world -z: looking down


def cam(x_m: float, z_m: float = 1.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R_DOWN
    T[:3, 3] = (x_m, 0.0, z_m)
    return T


def views(p: np.ndarray, xs: tuple[float, ...]) -> tuple[list[np.ndarray], np.ndarray]:
    Ts = [cam(x) for x in xs]
    uv = []
    for T in Ts:
        pc = np.linalg.inv(T)[:3, :3] @ p + np.linalg.inv(T)[:3, 3]
        q = K @ pc
        uv.append(q[:2] / q[2])
    return Ts, np.array(uv)


def floor_guess(T: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Where the first view's ray meets z = 0 (what the vision plugin's floor initialisation gives)."""
    ray = T[:3, :3] @ np.linalg.solve(K, np.array([uv[0], uv[1], 1.0]))
    return T[:3, 3] + (-T[2, 3] / ray[2]) * ray


def test_triangulation_of_n_views_is_exact():
    p = np.array([0.3, -0.2, 0.15])
    Ts, uv = views(p, (0.0, 0.1, 0.25))
    np.testing.assert_allclose(triangulate_views(K, Ts, uv), p, atol=1e-9)


def test_a_point_on_a_ramp_is_no_floor_point_and_many_distrust_the_floor():
    chk = FloorCheck(Isam2Config(), K)
    for i in range(12):
        p = np.array([0.1 + 0.01 * i, 0.05, 0.15])  # 15 cm up a ramp
        Ts, uv = views(p, (0.0, 0.2))
        on_floor, pos = chk.check(Ts, uv, floor_guess(Ts[0], uv[0]), 0.0)
        assert not on_floor
        np.testing.assert_allclose(pos, p, atol=1e-6)  # enters where its views put it
    assert not chk.trusted and chk.stats()["floor_distrusted"] == 1
    # distrusted: a floor-looking point without parallax gets no floor prior (it waits for parallax)
    Ts, uv = views(np.array([0.1, 0.0, 0.0]), (0.0, 0.01))
    assert chk.check(Ts, uv, floor_guess(Ts[0], uv[0]), 0.0)[0] is False


def test_floor_points_keep_the_prior_and_the_trust():
    chk = FloorCheck(Isam2Config(), K)
    for i in range(30):
        p = np.array([-0.2 + 0.02 * i, 0.1, 0.0])
        Ts, uv = views(p, (0.0, 0.2))
        assert chk.check(Ts, uv, p, 0.0)[0] is True
    assert chk.trusted
    # no parallax yet: nothing to tell, the floor is trusted
    Ts, uv = views(np.array([0.1, 0.0, 0.0]), (0.0, 0.01))
    assert chk.check(Ts, uv, np.array([0.1, 0.0, 0.0]), 0.0) is None


def test_the_trust_comes_back_on_flat_ground():
    chk = FloorCheck(Isam2Config(), K)
    for i in range(12):
        Ts, uv = views(np.array([0.01 * i, 0.0, 0.15]), (0.0, 0.2))
        chk.check(Ts, uv, floor_guess(Ts[0], uv[0]), 0.0)
    assert not chk.trusted
    for i in range(30):
        Ts, uv = views(np.array([0.01 * i, 0.0, 0.0]), (0.0, 0.2))
        chk.check(Ts, uv, np.array([0.01 * i, 0.0, 0.0]), 0.0)
    assert chk.trusted


def test_complement_sigma_makes_the_pair_as_tight_as_the_plane():
    from fgslam.backend.plugins.sonar import complement_sigma

    s = complement_sigma(0.01, 0.05)
    assert abs(1 / 0.01**2 - (1 / 0.05**2 + 1 / s**2)) < 1e-6
    assert complement_sigma(0.01, 0.01) > 1e3  # nothing to add


def test_the_ground_model_follows_a_ramp_the_plane_cannot(simulated_log):
    """Over a 15 cm ramp the plane floor makes the sonar's height above the ramp the drone's height; the ground
    model (opt-in) keeps the keyframes' height within centimetres; on the flat take-off area both agree."""
    import dataclasses

    from fgslam.backend.estimator import run_estimator
    from fgslam.backend.run import method_backend
    from fgslam.config import Config
    from fgslam.factors.keys import X
    from fgslam.io.logformat import LogReader
    from fgslam.types import Sensor

    reader = LogReader(simulated_log("ramp-back-and-forth-y-2m", seed=3))
    gt = reader.ground_truth()
    cfg = Config()
    errors = {}
    for walk in (0.0, 0.1):
        backend = dataclasses.replace(method_backend(cfg.backend, "isam2"), terrain_walk_m_per_sqrt_m=walk)
        est, _ = run_estimator(reader, backend, cfg.frontend)
        core = est.fusion
        dz = [core.estimate.atPose3(X(st.index)).translation()[2]
              - np.interp(st.t_ns, gt.t_ns, gt.positions_m[:, 2])
              for st in core.states if core.estimate.exists(X(st.index))]
        errors[walk] = max(abs(d) for d in dz)
        if walk > 0:
            ground = core.sonar.ground
            assert ground is not None and ground.loose_states
            # the states that flew over the ramp tie the floor landmarks under them to their own ground
            assert ground.near_floors > 0
            # a floor landmark waiting for its ground enters with parallax: no indeterminate system, no rebuild
            assert core.recoveries == 0
    assert Sensor.ALTITUDE in reader.streams
    assert errors[0.0] > 0.08  # the plane: the sonar's 15 cm less over the plateau
    assert errors[0.1] < 0.6 * errors[0.0]


def test_the_sonar_bias_waits_for_a_climb_measured_without_the_sonar(simulated_log, tmp_path):
    """A sonar bias variable (opt-in prior, step kernel) exists only once navdata reports a vz: without one (a real
    AR.Drone) the bias would trade with the vision's scale; with it, the bias is estimated."""
    import dataclasses
    import shutil

    from fgslam.backend.estimator import run_estimator
    from fgslam.backend.run import method_backend
    from fgslam.config import Config
    from fgslam.io.logformat import LogReader

    src = simulated_log("translate-y-2m", seed=1)
    no_vz = tmp_path / "no-vz"
    shutil.copytree(src, no_vz)
    nav = (no_vz / "navdata.csv").read_text().splitlines()
    head = nav[0].split(",")
    iz = head.index("vz_mps")
    rows = [r.split(",") for r in nav[1:]]
    for r in rows:
        r[iz] = "0.0"
    (no_vz / "navdata.csv").write_text("\n".join([nav[0]] + [",".join(r) for r in rows]) + "\n")
    cfg = Config()
    backend = dataclasses.replace(method_backend(cfg.backend, "isam2"), sonar_bias_prior_sigma_m=0.05,
                                  bias_step_kernel="cauchy", bias_step_k=0.3)
    biases = {}
    for name, path in (("vz", src), ("no vz", no_vz)):
        est, _ = run_estimator(LogReader(path), backend, cfg.frontend)
        biases[name] = est.fusion.sonar.bias_m()
    assert biases["vz"] is not None and abs(biases["vz"]) < 0.03  # the simulated sonar has no bias
    assert biases["no vz"] is None
