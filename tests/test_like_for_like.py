"""Issue 21 "like for like": one latency model for every method's visual input, and replace-fe / ekf-fe.

A visual measurement is usable only from its capture time plus the latency: checked on the fusions' published
output (replace-fe, ekf-fe, isam2), which up to ``t_c + L`` must not depend on the frame captured at ``t_c``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from fgslam.backend.ekf import fuse_ekf, log_events
from fgslam.backend.estimator import run_estimator
from fgslam.backend.latency import Latency, LatentStream, arrival_times, parse_latency
from fgslam.backend.replace import fuse_replace
from fgslam.cli import app
from fgslam.config import Config, load_config
from fgslam.errors import ConfigError
from fgslam.frontend.standalone import run_frontend_poses
from fgslam.io.logformat import LogReader
from fgslam.types import Measurement, Navdata, Sensor

L_S = 0.3
L_NS = int(L_S * 1e9)


def test_latency_settings_parse_and_validate():
    assert parse_latency("none") == Latency("none")
    assert parse_latency("measured") == Latency("measured")
    assert parse_latency(0.3) == Latency("fixed", 0.3)
    assert parse_latency("0.25") == Latency("fixed", 0.25)
    assert not parse_latency(0).active and parse_latency("measured").active
    assert Config().backend.replay_latency == "none"  # plain replay keeps its results
    assert Config().compare.like_for_like_latency == 0.3  # the thesis's 0.3 s, as the 2016 rows
    assert load_config({"backend": {"replay_latency": 0.1}}).backend.replay_latency == 0.1
    assert load_config({"backend": {"replay_latency": "measured"}}).backend.replay_latency == "measured"
    with pytest.raises(ConfigError, match="backend.replay_latency"):
        load_config({"backend": {"replay_latency": "soon"}})
    with pytest.raises(ConfigError, match="compare.like_for_like_latency"):
        load_config({"compare": {"like_for_like_latency": -0.1}})


def test_arrival_times_fixed_none_and_the_measured_queue():
    t = [0, 10_000_000, 20_000_000]
    assert arrival_times(t, Latency("none")) == t
    assert arrival_times(t, Latency("fixed", 0.3)) == [x + L_NS for x in t]
    # one front-end, frames in order: the second waits for the first (15 ms) before its own 2 ms
    assert arrival_times(t, Latency("measured"), [0.015, 0.002, 0.001]) == [15_000_000, 17_000_000, 21_000_000]


def test_latent_stream_delivers_each_image_at_capture_plus_latency():
    ms = []
    for k in range(200):
        t = k * 5_000_000
        ms.append(Measurement(t, Sensor.NAVDATA, Navdata(0, 0, 0, 0, 0, 0, 1.0)))
        if k % 7 == 3:
            ms.append(Measurement(t + 1, Sensor.CAMERA, None))
    out = list(LatentStream(Latency("fixed", 0.1)).stream(ms, lambda m: m.sensor is Sensor.CAMERA))
    assert sorted(id(m) for m in out) == sorted(id(m) for m in ms)
    for i, m in enumerate(out):
        if m.sensor is not Sensor.CAMERA:
            continue
        due = m.t_ns + 100_000_000  # its capture stamp is kept
        before = [x.t_ns for x in out[:i] if x.sensor is Sensor.NAVDATA]
        after = [x.t_ns for x in out[i + 1:] if x.sensor is Sensor.NAVDATA]
        assert all(t < due for t in before[-1:]) and all(t >= due for t in after[:1])
        assert (before and before[-1] > m.t_ns) or not after  # delivered after newer navdata (or at the end)


@pytest.fixture(scope="module")
def fe_log(simulated_log):
    """translate-y-2m and the new front-end's standalone poses on it."""
    reader = LogReader(simulated_log("translate-y-2m"))
    return reader, run_frontend_poses(reader)


def test_standalone_frontend_gives_a_pose_per_frame_at_capture_time(fe_log):
    reader, fe = fe_log
    t_cam = set(reader.times(Sensor.CAMERA).tolist())
    assert len(fe.poses) > 0.9 * len(t_cam)
    assert all(int(p.t_ns) in t_cam for p in fe.poses)
    assert len(fe.frame_s) == len(fe.frame_t_ns) and all(w > 0 for w in fe.frame_s)
    # navdata's world frame (x = y = 0 at the start), no ground truth used: first pose near the origin
    assert np.linalg.norm(fe.poses[0].T_world_body[:2, 3]) < 0.05


@pytest.mark.parametrize("fusion", ["replace", "ekf"])
def test_fe_fusions_publish_nothing_of_a_frame_before_capture_plus_latency(fe_log, fusion):
    reader, fe = fe_log
    poses = fe.poses
    arrive = arrival_times([p.t_ns for p in poses], Latency("fixed", L_S))
    k = len(poses) // 2
    drop = slice(k, k + 5)  # five frames from t_c: enough to move the output once they arrive
    t_c = int(poses[k].t_ns)
    rest = poses[:drop.start] + poses[drop.stop:]
    rest_arrive = arrive[:drop.start] + arrive[drop.stop:]
    t_nav, nav = reader.times(Sensor.NAVDATA), reader.values(Sensor.NAVDATA)
    cfg = Config()
    if fusion == "replace":
        a, _ = fuse_replace(t_nav, nav, poses, cfg.replace, arrive)
        b, _ = fuse_replace(t_nav, nav, rest, cfg.replace, rest_arrive)
    else:
        a, _ = fuse_ekf(log_events(reader, poses, cfg.ekf, arrive), cfg.ekf)
        b, _ = fuse_ekf(log_events(reader, rest, cfg.ekf, rest_arrive), cfg.ekf)
    ta = np.array([p.t_ns for p in a])
    assert np.array_equal(ta, [p.t_ns for p in b])
    Ta, Tb = np.array([p.T_world_body for p in a]), np.array([p.T_world_body for p in b])
    early = ta < t_c + L_NS
    assert early.sum() > 100
    np.testing.assert_array_equal(Ta[early], Tb[early])
    assert np.abs(Ta[~early] - Tb[~early]).max() > 1e-6  # ... and the frames do count once they have arrived


def test_isam2_with_a_configured_latency_publishes_nothing_of_an_image_before_capture_plus_latency(fe_log):
    reader, _ = fe_log
    t_cam = reader.times(Sensor.CAMERA)
    k = len(t_cam) // 2
    t_c = int(t_cam[k])
    dropped = set(t_cam[k:k + 5].tolist())

    class Without:
        meta = reader.meta
        streams = reader.streams

        def stream(self, sensors=None):
            return (m for m in reader.stream() if not (m.sensor is Sensor.CAMERA and m.t_ns in dropped))

    a, _ = run_estimator(reader, latency=L_S)
    b, _ = run_estimator(Without(), latency=L_S)
    ta, tb = a.trajectory(), b.trajectory()
    assert np.array_equal(ta.t_ns, tb.t_ns)
    early = ta.t_ns < t_c + L_NS
    assert early.sum() > 100
    np.testing.assert_array_equal(ta.positions_m[early], tb.positions_m[early])
    np.testing.assert_array_equal(ta.quats_wxyz[early], tb.quats_wxyz[early])
    assert np.abs(ta.positions_m[~early] - tb.positions_m[~early]).max() > 1e-6
    s = a.stats()
    assert s["visual_latency"] == {"mode": "fixed", "seconds": L_S}
    assert s["visual_latency_s_p50"] == pytest.approx(L_S, abs=0.006)  # delivered with the next navdata sample


def test_compare_shows_2016_and_like_for_like_rows(fe_log, tmp_path):
    reader, _ = fe_log
    out = tmp_path / "cmp"
    methods = ["isam2", "replace-fe", "ekf-fe", "replace", "navdata"]
    res = CliRunner().invoke(app, ["compare", str(reader.path), "--out", str(out), "--no-plots"]
                             + [a for m in methods for a in ("-m", m)])
    assert res.exit_code == 0, res.output
    assert "like-for-like, 0.3 s" in res.stdout and "2016, 0.3 s" in res.stdout
    doc = json.loads((out / "compare.json").read_text())["methods"]
    assert list(doc) == methods
    for name in ("isam2", "replace-fe", "ekf-fe"):
        assert doc[name]["rows"] == "like-for-like"
        assert doc[name]["visual_latency"] == {"mode": "fixed", "seconds": 0.3}
        assert doc[name]["ate_rmse_posyaw_m"] < doc["navdata"]["ate_rmse_posyaw_m"]
    assert doc["replace"]["rows"] == "2016" and doc["replace"]["visual_latency"]["seconds"] == 0.3
    assert doc["navdata"]["rows"] is None and doc["navdata"]["visual_latency"] is None
    # one standalone front-end run, shared
    assert doc["replace-fe"]["frontend_wall_s"] == doc["ekf-fe"]["frontend_wall_s"] > 0
    assert doc["replace-fe"]["visual_used"] > 0.8 * doc["replace-fe"]["frontend"]["visual_poses"]


def test_cli_lists_the_like_for_like_methods():
    res = CliRunner().invoke(app, ["compare", "--help"])
    assert res.exit_code == 0
    assert "replace-fe" in res.output and "ekf-fe" in res.output
