"""The CityU downward-camera reader and ``fgslam simulate --sensors-from`` (real camera, simulated AR.Drone sensors)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fgslam.cli import app
from fgslam.config import SimConfig, merge
from fgslam.errors import DatasetError
from fgslam.io.cityu import CITYU_CAMERA_LATENCY_S, CITYU_FX_PX, CITYU_LEVER_ARM_M, CityuReader
from fgslam.io.convert import convert
from fgslam.io.logformat import LogReader
from fgslam.sim.sensors import _first_order_lowpass
from fgslam.sim.sensors_from import sensors_from
from fgslam.types import Sensor
from tests.conftest import make_measurements, write_log

runner = CliRunner()


@pytest.fixture(scope="module")
def cityu(datasets_dir: Path) -> Path:
    p = datasets_dir / "cityu_downward_mocap"
    if not (p / "mocap_data.mat").is_file():
        pytest.skip(f"CityU dataset not at {p}")
    return p


@pytest.fixture(scope="module")
def cityu_log(cityu: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cityu") / "log"
    convert(cityu, out, "cityu", png_compression=0)
    return out


def test_reader_frames_ground_truth_and_camera(cityu: Path) -> None:
    r = CityuReader(cityu)
    t_cam = r.times(Sensor.CAMERA)
    assert len(t_cam) == 1430  # 1457 images, 27 of them with an id the motion capture never logged
    assert np.all(np.diff(t_cam) > 0)
    gt = r.ground_truth()
    assert gt is not None and len(gt) == 12127  # 500 Hz, the all-zero first row left out
    # the horizontal origin at the first pose, z from the mocap's floor: 12.7 cm landed, 1.3 m at the top
    assert np.allclose(gt.positions_m[0, :2], 0.0) and 0.12 < gt.positions_m[0, 2] < 0.135
    assert 0.11 <= gt.positions_m[:, 2].min() and 1.1 < gt.positions_m[:, 2].max() < 1.4
    assert np.allclose(np.linalg.norm(gt.quats_wxyz, axis=1), 1.0)
    # (the images' stamps are the mocap's frame times less the camera latency: the first one precedes the mocap)
    lat_ns = round(CITYU_CAMERA_LATENCY_S * 1e9)
    assert gt.t_ns[0] - lat_ns <= t_cam[0] and t_cam[-1] <= gt.t_ns[-1]
    # the optical axis (camera +z) is body -z: the camera looks down
    assert np.allclose(r.T_body_cam[:3, :3] @ [0.0, 0.0, 1.0], [0.0, 0.0, -1.0], atol=0.03)  # (1 deg mounting)
    assert np.allclose(r.T_body_cam[:3, 3], CITYU_LEVER_ARM_M)
    assert r.camera is not None and r.camera.fx == CITYU_FX_PX and (r.camera.width, r.camera.height) == (320, 240)


def test_camera_info_replaces_the_default(cityu: Path, tmp_path: Path) -> None:
    info = tmp_path / "camera_info.yaml"
    info.write_text("image_width: 320\nimage_height: 240\ndistortion_model: plumb_bob\n"
                    "camera_matrix: {rows: 3, cols: 3, data: [200.0, 0, 161.0, 0, 201.0, 119.0, 0, 0, 1]}\n"
                    "distortion_coefficients: {rows: 1, cols: 5, data: [-0.3, 0.1, 0, 0, 0]}\n")
    cam = CityuReader(cityu, camera_info=info).camera
    assert cam is not None and (cam.fx, cam.fy, cam.cx, cam.distortion[0]) == (200.0, 201.0, 161.0, -0.3)


def test_converter_writes_a_log(cityu_log: Path) -> None:
    log = LogReader(cityu_log)
    assert set(log.streams) == {Sensor.CAMERA, Sensor.GROUND_TRUTH}
    assert len(log.times(Sensor.CAMERA)) == 1430
    assert np.allclose(log.meta.T_body_cam[:3, :3] @ [0, 0, 1], [0, 0, -1], atol=0.03)
    gt = log.ground_truth()
    assert gt is not None and np.allclose(gt.positions_m[0, :2], 0.0) and gt.positions_m[0, 2] > 0.1


def _navdata_displacement_errors_m(log: LogReader, window_s: float = 1.0) -> np.ndarray:
    """Navdata body velocity turned to the world by the ground truth's rotation and integrated over windows,
    minus the ground truth's displacement over the same windows (xy, m)."""
    from fgslam.sim.augment import poses_at

    gt = log.ground_truth()
    assert gt is not None
    t = log.times(Sensor.NAVDATA)
    v = log.values(Sensor.NAVDATA)[:, :3]  # vz too: tilted, a climb has a horizontal part
    R = poses_at(gt, t)[:, :3, :3]
    v_world = np.einsum("nij,nj->ni", R, v)[:, :2]
    dt_s = np.diff(t) / 1e9
    disp = np.vstack([[0.0, 0.0], np.cumsum(v_world[:-1] * dt_s[:, None], axis=0)])
    n = int(round(window_s * 200))
    p = poses_at(gt, t)[:, :2, 3]
    return (disp[n:] - disp[:-n]) - (p[n:] - p[:-n])


def test_sensors_from_rates_and_consistency(cityu_log: Path, tmp_path: Path) -> None:
    # no navdata bias: what is left over 1 s is the white noise (about 2 mm) and the mocap smoothing
    cfg = merge(SimConfig(), {"sensors": {"navdata_vx_bias_std_mps": 0.0, "navdata_vy_bias_std_mps": 0.0}}, "sim")
    res = sensors_from(cityu_log, tmp_path / "s", seed=3, config=cfg)
    log = LogReader(res.path)
    assert set(log.streams) == {Sensor.CAMERA, Sensor.GROUND_TRUTH, Sensor.NAVDATA, Sensor.ALTITUDE,
                                Sensor.ATTITUDE}
    src = LogReader(cityu_log)
    assert np.array_equal(log.times(Sensor.CAMERA), src.times(Sensor.CAMERA))
    assert np.array_equal(log.times(Sensor.GROUND_TRUTH), src.times(Sensor.GROUND_TRUTH))
    for sensor, rate_hz in ((Sensor.NAVDATA, 200.0), (Sensor.ALTITUDE, 25.0), (Sensor.ATTITUDE, 50.0)):
        t = log.times(sensor)
        assert abs((len(t) - 1) / ((t[-1] - t[0]) / 1e9) - rate_hz) < 0.01 * rate_hz
        assert t[0] >= src.times(Sensor.GROUND_TRUTH)[0]
    err = _navdata_displacement_errors_m(log)
    assert np.percentile(np.abs(err), 95) < 0.01, np.percentile(np.abs(err), 95)
    # onboard altitude and sonar follow the ground-truth height (floor at z = 0; sonar clipped at its 5 cm minimum)
    gt = log.ground_truth()
    assert gt is not None
    z_nav = np.interp(log.times(Sensor.NAVDATA), gt.t_ns, gt.positions_m[:, 2])
    z_nav = _first_order_lowpass(z_nav, 1 / 200, cfg.sensors.navdata_altitude_lowpass_tau_s)  # onboard lag
    assert np.median(np.abs(log.values(Sensor.NAVDATA)[:, 6] - z_nav)) < 0.01
    t_alt = log.times(Sensor.ALTITUDE)
    z_alt = np.interp(t_alt, gt.t_ns, gt.positions_m[:, 2])
    high = z_alt > 0.2
    assert np.median(np.abs(log.values(Sensor.ALTITUDE)[high, 0] - z_alt[high])) < 0.02


def test_sensors_from_cli_default_noise(cityu_log: Path, tmp_path: Path) -> None:
    r = runner.invoke(app, ["simulate", "--sensors-from", str(cityu_log), "--out", str(tmp_path / "s"), "--seed",
                            "0", "--noise-profile", "tud", "--quiet"])
    assert r.exit_code == 0, r.output
    log = LogReader(tmp_path / "s")
    assert log.meta.extra["noise_profile"] == "tud"
    err = _navdata_displacement_errors_m(log)
    # the tud profile: biases of a few cm/s, 15 % scale error and correlated noise, over 1 s
    assert np.percentile(np.abs(err), 95) < 0.25


def test_errors_are_one_line(cityu: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="missing"):
        CityuReader(tmp_path / "nowhere")
    (tmp_path / "no_mat" / "images").mkdir(parents=True)
    with pytest.raises(DatasetError, match="mocap_data.mat"):
        CityuReader(tmp_path / "no_mat")
    r = runner.invoke(app, ["convert", str(tmp_path / "no_mat"), "--format", "cityu", "--out", str(tmp_path / "o")])
    assert r.exit_code == 1 and len(r.output.strip().splitlines()) == 1, r.output
    # a log without ground truth
    no_gt = write_log(tmp_path / "no_gt", [m for m in make_measurements() if m.sensor is not Sensor.GROUND_TRUTH])
    r = runner.invoke(app, ["simulate", "--sensors-from", str(no_gt), "--out", str(tmp_path / "s")])
    assert r.exit_code == 1 and "no ground truth" in r.output and len(r.output.strip().splitlines()) == 1, r.output
    r = runner.invoke(app, ["simulate", "--sensors-from", str(no_gt), "--out", str(tmp_path / "s"), "--imu"])
    assert r.exit_code == 1 and "--imu" in r.output
