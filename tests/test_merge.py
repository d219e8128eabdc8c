"""Several maps, one map (issue #26): the place index, the verification, the merge, the CLI, flights.csv, export.

Small synthetic maps (no images, no simulation): floor points with random ORB descriptors seen by the bottom camera
of keyframes along a line; a second map sees part of the same floor from its own frame (a known ``T_a_b``).
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fgslam.errors import LogFormatError, MapMergeError
from fgslam.geometry import T_BODY_CAM_BOTTOM, inv_T, make_T, quat_wxyz_from_rot, rot_from_euler
from fgslam.io.mapformat import MapData, read_map, write_map
from fgslam.maps.index import PlaceIndex, keyframe_descriptors
from fgslam.maps.merge import merge_maps
from fgslam.maps.verify import verify_maps
from fgslam.types import UCL_DRONE_BOTTOM
from tests.synthetic import visible_landmarks

runner = CliRunner()
CAM = UCL_DRONE_BOTTOM
K = np.array([[CAM.fx, 0, CAM.cx], [0, CAM.fy, CAM.cy], [0, 0, 1.0]])
T_A_B = make_T(rot_from_euler(0.0, 0.0, math.radians(30.0)), [0.9, 0.35, 0.0])


def _floor(rng: np.random.Generator, n: int, x: tuple[float, float], y: tuple[float, float]) -> np.ndarray:
    return np.column_stack([rng.uniform(*x, n), rng.uniform(*y, n), np.zeros(n)])


def _flip_bits(d: np.ndarray, rng: np.random.Generator, n_bits: int) -> np.ndarray:
    """Descriptors with ``n_bits`` random bits flipped each (the same place seen again)."""
    out = d.copy()
    for row in out:
        for b in rng.choice(256, n_bits, replace=False):
            row[b // 8] ^= np.uint8(1 << (b % 8))
    return out


def _map(points_world: np.ndarray, desc: np.ndarray, ids: np.ndarray, T_frame_world: np.ndarray,
         path_world: list[tuple[float, float, float]], rng: np.random.Generator, source: str) -> MapData:
    """A map in its own frame (``T_frame_world`` moves the world into it) of keyframes at 1 m over ``path_world``
    (x, y, yaw), observing the visible points with 0.2 px noise."""
    kf_poses, obs = [], []
    for k, (x, y, yaw) in enumerate(path_world):
        T_wb = make_T(rot_from_euler(0.0, 0.0, yaw), [x, y, 1.0])
        vis, uv = visible_landmarks(points_world, T_wb, K, CAM.width, CAM.height)
        for i, (u, v) in zip(vis.tolist(), uv, strict=True):
            obs.append((int(ids[i]), k, u + rng.normal(0, 0.2), v + rng.normal(0, 0.2)))
        T = T_frame_world @ T_wb
        kf_poses.append(np.concatenate([T[:3, 3], quat_wxyz_from_rot(T[:3, :3])]))
    o = np.asarray(obs, dtype=float)
    seen = np.isin(ids, o[:, 0].astype(np.int64))
    p = points_world[seen] @ T_frame_world[:3, :3].T + T_frame_world[:3, 3]
    lm_ids = ids[seen]
    n_obs = np.array([(o[:, 0] == j).sum() for j in lm_ids])
    return MapData(np.arange(len(path_world)), np.arange(len(path_world), dtype=np.int64) * 100_000_000,
                   np.asarray(kf_poses), lm_ids, p + rng.normal(0, 0.001, p.shape), n_obs, o,
                   {"fx": CAM.fx, "fy": CAM.fy, "cx": CAM.cx, "cy": CAM.cy, "width": CAM.width,
                    "height": CAM.height}, T_BODY_CAM_BOTTOM.copy(), source, desc[seen], "orb")


def _line(x0: float, x1: float, y: float, yaw: float, n: int) -> list[tuple[float, float, float]]:
    return [(x, y, yaw) for x in np.linspace(x0, x1, n)]


@pytest.fixture(scope="module")
def maps() -> dict[str, MapData]:
    """``a`` (world frame) along x 0..1.5 m; ``b`` along x 0.8..2.3 m in its own frame (``T_A_B``), overlapping
    ``a`` over x 0.8..1.5; ``far`` 6 m away; ``lookalike``: ``b``'s descriptors on a different layout."""
    rng = np.random.default_rng(0)
    pts = _floor(rng, 900, (-0.6, 3.0), (-1.0, 1.0))
    desc = rng.integers(0, 256, (len(pts), 32), dtype=np.uint8)
    ids = np.arange(len(pts))
    a = _map(pts, desc, ids, np.eye(4), _line(0.0, 1.5, 0.0, 0.0, 8), rng, "logs/a")
    # b: the same floor points (same physical places: descriptors a few bits apart), other ids, its own frame
    b = _map(pts, _flip_bits(desc, rng, 6), ids + 5000, inv_T(T_A_B), _line(0.8, 2.3, 0.1, 0.2, 8), rng, "logs/b")
    far_pts = _floor(rng, 300, (5.5, 7.5), (5.5, 6.5))
    far = _map(far_pts, rng.integers(0, 256, (300, 32), dtype=np.uint8), np.arange(300) + 9000, np.eye(4),
               _line(6.0, 7.0, 6.0, 0.0, 6), rng, "logs/far")
    # the look-alike: b's landmarks and descriptors, but the layout shuffled (same texture, other geometry)
    perm = rng.permutation(len(b.landmark_ids))
    look = MapData(b.keyframe_index, b.keyframe_t_ns, b.keyframe_poses, b.landmark_ids, b.landmark_xyz_m[perm],
                   b.landmark_n_obs, b.observations, b.camera, b.T_body_cam, "logs/look", b.descriptors, "orb")
    return {"a": a, "b": b, "far": far, "lookalike": look}


def test_index_returns_the_keyframe_of_the_query(maps: dict[str, MapData]) -> None:
    a = maps["a"]
    index = PlaceIndex(a)
    rng = np.random.default_rng(1)
    for k in (0, 3, 7):
        _, d = keyframe_descriptors(a, k)
        best = index.query(_flip_bits(d, rng, 8), top_k=3)
        assert best[0].keyframe_index == k
        assert best[0].votes >= 0.8 * len(d)
    # a keyframe of b over the overlap finds a's keyframes there (a's x >= 0.6 m: indices 3..7), not a's start
    _, d_b = keyframe_descriptors(maps["b"], 0)
    assert index.query(d_b, top_k=1)[0].keyframe_index >= 3
    assert index.query(np.asarray(maps["far"].descriptors), top_k=1) == []


def test_verification_recovers_the_relative_pose(maps: dict[str, MapData]) -> None:
    v = verify_maps(maps["a"], maps["b"])
    assert v.accepted, v.reason
    assert np.linalg.norm(v.T_a_b[:3, 3] - T_A_B[:3, 3]) < 0.005
    R = v.T_a_b[:3, :3].T @ T_A_B[:3, :3]
    assert math.degrees(math.acos(min(1.0, (np.trace(R) - 1) / 2))) < 0.2
    assert v.inliers >= 50 and v.pnp_inliers >= 20
    assert np.all(v.pairs[:, 1] - v.pairs[:, 0] == 5000)  # every shared landmark is the same floor point


def test_verification_rejects_a_lookalike_place(maps: dict[str, MapData]) -> None:
    # the same texture (descriptors) laid out differently: descriptor matches, but no geometry agrees
    v = verify_maps(maps["a"], maps["lookalike"])
    assert v.mutual_matches >= 50
    assert not v.accepted
    assert "PnP" in v.reason or "RANSAC" in v.reason or "ICP" in v.reason
    # too few chance matches
    v = verify_maps(maps["a"], maps["far"])
    assert not v.accepted and "mutual descriptor matches" in v.reason


def test_merge_two_small_maps(maps: dict[str, MapData], tmp_path: Path) -> None:
    res = merge_maps([maps["a"], maps["b"]], ["a", "b"])
    assert res.merged_maps == [0, 1] and res.unmerged == []
    T = res.T_merged_map[1]
    assert np.linalg.norm(T[:3, 3] - T_A_B[:3, 3]) < 0.003
    assert abs(math.degrees(math.atan2(T[1, 0], T[0, 0])) - 30.0) < 0.1
    m = res.merged
    assert m is not None
    assert res.fused_landmarks >= 50
    assert len(m.landmark_ids) == len(maps["a"].landmark_ids) + len(maps["b"].landmark_ids) - res.fused_landmarks
    assert m.flights() == ["a", "b"] and len(m.keyframe_index) == 16
    # the first map's frame and ids are kept
    assert np.allclose(m.keyframe_poses[0], maps["a"].keyframe_poses[0], atol=1e-3)
    assert set(maps["a"].landmark_ids.tolist()) <= set(m.landmark_ids.tolist())
    assert res.ba["reprojection_rms_px_after"] < 0.5
    back = read_map(write_map(tmp_path / "merged", m))
    assert back.keyframe_flight == m.keyframe_flight
    assert back.flight_sources == {"a": "logs/a", "b": "logs/b"} and back.source_of("b") == "logs/b"
    assert np.array_equal(back.landmark_ids, m.landmark_ids)


def test_non_overlapping_maps_are_reported_not_merged(maps: dict[str, MapData]) -> None:
    res = merge_maps([maps["a"], maps["far"]], ["a", "far"])
    assert res.merged is None and res.unmerged == [1]
    res = merge_maps([maps["a"], maps["far"], maps["b"]], ["a", "far", "b"])
    assert res.merged_maps == [0, 2] and res.unmerged == [1]
    assert res.merged is not None and res.merged.flights() == ["a", "b"]


def test_merge_refuses_other_cameras(maps: dict[str, MapData]) -> None:
    b = maps["b"]
    other = MapData(b.keyframe_index, b.keyframe_t_ns, b.keyframe_poses, b.landmark_ids, b.landmark_xyz_m,
                    b.landmark_n_obs, b.observations, {**b.camera, "fx": 400.0}, b.T_body_cam, b.source,
                    b.descriptors, "orb")
    with pytest.raises(MapMergeError, match="another camera"):
        merge_maps([maps["a"], other])
    with pytest.raises(MapMergeError, match="at least two"):
        merge_maps([maps["a"]])


def test_merge_cli(maps: dict[str, MapData], tmp_path: Path) -> None:
    from fgslam.cli import app

    for name in ("a", "b", "far"):
        write_map(tmp_path / name / "map", maps[name])
    out = tmp_path / "merged"
    r = runner.invoke(app, ["merge", str(tmp_path / "a" / "map"), str(tmp_path / "b"), "--out", str(out),
                            "--json", "-q"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert rep["not_merged"] == [] and rep["flights"] == ["a", "b"] and rep["pairs"][0]["overlap"]
    assert read_map(out).flights() == ["a", "b"]
    r = runner.invoke(app, ["merge", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)])
    assert r.exit_code == 1 and "exists" in r.output
    r = runner.invoke(app, ["merge", str(tmp_path / "a"), str(tmp_path / "far"), "--out", str(tmp_path / "m2")])
    assert r.exit_code == 3
    assert "not merged" in r.output and "nothing written" in r.output and not (tmp_path / "m2").exists()
    r = runner.invoke(app, ["merge", str(tmp_path / "a"), str(tmp_path / "nope"), "--out", str(tmp_path / "m3")])
    assert r.exit_code == 1 and "no such" in r.output and len(r.output.strip().splitlines()) == 1


def test_flights_csv_is_checked(maps: dict[str, MapData], tmp_path: Path) -> None:
    res = merge_maps([maps["a"], maps["b"]], ["a", "b"])
    assert res.merged is not None
    p = write_map(tmp_path / "m", res.merged)
    text = (p / "flights.csv").read_text().splitlines()
    (p / "flights.csv").write_text("\n".join(text[:-1]) + "\n")
    with pytest.raises(LogFormatError, match="no flight for 1 keyframe"):
        read_map(p)
    (p / "flights.csv").write_text("\n".join([*text, "99,x"]) + "\n")
    with pytest.raises(LogFormatError, match="flights.csv:18: keyframe_index 99 is not in keyframes.csv"):
        read_map(p)
    (p / "flights.csv").unlink()
    assert read_map(p).flights() == ["a"]  # unlabelled: one flight, named after the source (logs/a)


def test_export_tum_per_flight(maps: dict[str, MapData], tmp_path: Path) -> None:
    from fgslam.io.export import export_map
    from fgslam.io.tum import read_tum

    res = merge_maps([maps["a"], maps["b"]], ["a", "b"])
    assert res.merged is not None
    p = write_map(tmp_path / "merged", res.merged)
    out = export_map(p, "tum", tmp_path / "tum")
    assert sorted(f.name for f in (tmp_path / "tum").iterdir()) == ["a.tum", "b.tum"]
    assert out.n_keyframes == 16
    b = read_tum(tmp_path / "tum" / "b.tum")
    assert np.array_equal(b.t_ns, maps["b"].keyframe_t_ns)  # the flight's own log times
    # in the merged frame: b's first keyframe is where T_A_B puts it
    T_b0 = T_A_B @ make_T(np.eye(3), maps["b"].keyframe_poses[0, :3])
    assert np.linalg.norm(b.positions_m[0] - T_b0[:3, 3]) < 0.005


def test_simulate_start_moves_the_trajectory_not_the_body_motion() -> None:
    from fgslam.cli import parse_start
    from fgslam.errors import FgslamError
    from fgslam.sim.scenarios import get_scenario

    traj = get_scenario("translate-x-2m").trajectory(0)
    moved = traj.moved(1.0, -2.0, math.radians(90.0))
    t = np.linspace(0, traj.duration_s, 9)
    p0, p1 = traj.position(t), moved.position(t)
    assert np.allclose(p1[:, 0], 1.0 - p0[:, 1]) and np.allclose(p1[:, 1], -2.0 + p0[:, 0])
    assert np.allclose(p1[:, 2], p0[:, 2])
    assert np.allclose(moved.velocity_body(t), traj.velocity_body(t), atol=1e-12)
    assert np.allclose(moved.euler(t)[:, :2], traj.euler(t)[:, :2], atol=1e-12)
    assert np.allclose(moved.euler(t)[:, 2], traj.euler(t)[:, 2] + math.pi / 2, atol=1e-12)
    assert parse_start("1,2,90") == (1.0, 2.0, math.pi / 2)
    with pytest.raises(FgslamError, match="X,Y,YAW"):
        parse_start("1,2")


def test_grow_map_adds_a_relocalised_flight(maps: dict[str, MapData], tmp_path: Path) -> None:
    from fgslam.backend.run import replay
    from fgslam.errors import FgslamError
    from fgslam.maps.merge import grow_map

    a = maps["a"]
    rng = np.random.default_rng(3)
    # a flight relocalised in a: its map is in a's frame and a's landmarks keep their ids (new ones above them)
    pts = np.vstack([a.landmark_xyz_m, _floor(rng, 200, (1.2, 2.6), (-0.8, 0.8))])
    ids = np.concatenate([a.landmark_ids, np.arange(200) + 10_000])
    desc = np.vstack([np.asarray(a.descriptors), rng.integers(0, 256, (200, 32), dtype=np.uint8)])
    flight = _map(pts, desc, ids, np.eye(4), _line(1.0, 2.0, 0.05, 0.1, 6), rng, "logs/c")
    shared = len(set(flight.landmark_ids.tolist()) & set(a.landmark_ids.tolist()))
    grown, n_shared, ba = grow_map(a, flight)
    assert n_shared == shared > 30
    assert grown.flights() == ["a", "c"] and len(grown.keyframe_index) == 14
    assert len(grown.landmark_ids) == len(a.landmark_ids) + len(flight.landmark_ids) - shared
    assert ba["reprojection_rms_px_after"] < 0.5
    assert np.allclose(grown.keyframe_poses[8, :3], flight.keyframe_poses[0, :3], atol=0.003)
    with pytest.raises(FgslamError, match="--update-map grows the map given with --map"):
        replay(tmp_path / "nolog", "isam2", tmp_path / "run", update_map=True)


def test_simulate_start_and_world_seed(tmp_path: Path) -> None:
    import cv2

    from fgslam.io.logformat import LogReader
    from fgslam.sim.scenarios import scenario_from_trajectory_file
    from fgslam.sim.simulate import simulate
    from fgslam.types import Sensor

    t = np.linspace(0.0, 0.5, 11)
    (tmp_path / "t.tum").write_text("".join(f"{tk:.3f} {0.2 * tk:.4f} 0.0 1.0 0 0 0 1\n" for tk in t))
    sc = scenario_from_trajectory_file(tmp_path / "t.tum")
    start = (1.0, -2.0, math.radians(90.0))
    simulate(sc, tmp_path / "a", seed=1, start=start, world_seed=5)
    simulate(sc, tmp_path / "b", seed=2, start=start, world_seed=5)
    ra, rb = LogReader(tmp_path / "a"), LogReader(tmp_path / "b")
    gt = ra.values(Sensor.GROUND_TRUTH)
    assert np.allclose(gt[0, :3], [1.0, -2.0, 1.0])  # the truth is in the world frame
    assert np.allclose(gt[-1, :3], [1.0, -1.9, 1.0], atol=1e-6)  # +x of the flight is the world's +y
    nav = ra.values(Sensor.NAVDATA)
    assert abs(nav[0, 5]) < 0.02  # the AHRS yaw starts near 0: the start's 90 deg is not given away
    # one world: other sensor noise, the same floor under the same pose
    fa, fb = (sorted((p / "cam0" / "data").iterdir())[0] for p in (tmp_path / "a", tmp_path / "b"))
    assert np.array_equal(cv2.imread(str(fa)), cv2.imread(str(fb)))
    assert not np.array_equal(nav, rb.values(Sensor.NAVDATA))


def test_a_floor_that_repeats_is_refused_not_merged_at_an_aliased_pose() -> None:
    from fgslam.maps.verify import self_similarity

    rng = np.random.default_rng(4)
    # identical 1 m mats: the same points and descriptors every metre along x
    tile = _floor(rng, 150, (0.0, 1.0), (-1.0, 1.0))
    tile_desc = rng.integers(0, 256, (150, 32), dtype=np.uint8)
    pts = np.vstack([tile + [k, 0.0, 0.0] for k in range(-1, 5)])
    desc = np.vstack([_flip_bits(tile_desc, rng, 2) for _ in range(-1, 5)])
    ids = np.arange(len(pts))
    a = _map(pts, desc, ids, np.eye(4), _line(0.0, 1.5, 0.0, 0.0, 8), rng, "logs/mats-a")
    # b flies 2 m further: in truth no common floor point, but the same look
    b = _map(pts, desc, ids + 5000, make_T(np.eye(3), [-2.0, 0.0, 0.0]), _line(2.0, 3.5, 0.0, 0.0, 8), rng,
             "logs/mats-b")
    n_rep, shift_m = self_similarity(a)
    assert n_rep >= 25 and 0.5 < shift_m < 1.5
    v = verify_maps(a, b)
    assert not v.accepted and "repeats itself" in v.reason
    res = merge_maps([a, b], ["a", "b"])
    assert res.merged is None and res.unmerged == [1]


def test_shared_frame_places_a_drone_once_its_map_overlaps(maps: dict[str, MapData]) -> None:
    from fgslam.maps.fleet import FleetConfig, SharedFrame

    frame = SharedFrame(["a", "b", "far"], FleetConfig())
    # b's map not there yet, far's does not overlap: nothing placed
    assert frame.try_merge({"a": maps["a"], "b": None, "far": maps["far"]}, 1.0) == []
    assert frame.unmerged() == ["b", "far"] and frame.to_shared("b", np.eye(4)) is None
    assert frame.try_merge({"a": maps["a"], "b": maps["b"], "far": maps["far"]}, 2.0) == ["b"]
    assert frame.merged_at_s["b"] == 2.0 and frame.unmerged() == ["far"]
    T = frame.to_shared("b", np.eye(4))
    assert T is not None and np.linalg.norm(T[:3, 3] - T_A_B[:3, 3]) < 0.005
    assert [e.drone for e in frame.events] == ["far", "b", "far", "far"]  # far is tried against a, then b too


def test_a_snapshot_with_a_keyframe_it_has_no_pose_of_is_still_verified(maps: dict[str, MapData]) -> None:
    # a live map read while its smoother added a keyframe: observations of a keyframe without a pose
    b = copy.deepcopy(maps["b"])
    keep = b.keyframe_index != b.keyframe_index[0]
    b.keyframe_index, b.keyframe_t_ns, b.keyframe_poses = (b.keyframe_index[keep], b.keyframe_t_ns[keep],
                                                          b.keyframe_poses[keep])
    v = verify_maps(maps["a"], b)
    assert v.accepted, v.reason


def test_a_verification_that_raises_is_an_attempt_not_the_merger_s_end(maps: dict[str, MapData],
                                                                      monkeypatch: pytest.MonkeyPatch,
                                                                      caplog: pytest.LogCaptureFixture) -> None:
    from fgslam.maps import fleet
    from fgslam.maps.fleet import FleetConfig, SharedFrame

    def boom(*_a: object, **_k: object) -> None:
        raise KeyError(33)

    monkeypatch.setattr(fleet, "verify_maps", boom)
    frame = SharedFrame(["a", "b"], FleetConfig())
    assert frame.try_merge({"a": maps["a"], "b": maps["b"]}, 1.0) == []
    assert frame.unmerged() == ["b"]
    assert "verification failed: KeyError: 33" in frame.events[-1].verification.reason
    assert "KeyError" in caplog.text


def test_fleet_sources() -> None:
    from fgslam.commands.fleet import parse_source
    from fgslam.errors import FgslamError

    assert parse_source("ardrone:127.0.0.1:47554") == ("ardrone", {"host": "127.0.0.1", "port_base": 47554})
    with pytest.raises(FgslamError, match="ardrone:HOST:PORT_BASE"):
        parse_source("ardrone:127.0.0.1")
    with pytest.raises(FgslamError, match="not an fgslam log folder"):
        parse_source("/nonexistent/log")
