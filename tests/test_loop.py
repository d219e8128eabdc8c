"""Loop re-observations: found after a gap, kept when PnP verifies them, re-keyed when loop closure is off."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from fgslam.backend.loop import REKEY_BASE, LoopIsam2Fusion
from fgslam.errors import ConfigError
from fgslam.geometry import T_BODY_CAM_BOTTOM
from fgslam.types import UCL_DRONE_BOTTOM, Attitude, Measurement, Navdata, Sensor, SonarAltitude
from tests.synthetic import visible_landmarks


def out_and_back(fusion, seed: int = 0) -> None:
    """0.4 m/s along +y for 5 s, then back: the ground of the first seconds is seen again at the end."""
    rng = np.random.default_rng(seed)
    cam = UCL_DRONE_BOTTOM
    lms = np.column_stack([rng.uniform(-1.0, 1.0, 1500), rng.uniform(-1.0, 3.0, 1500), np.zeros(1500)])
    for k in range(int(10.0 / 0.005) + 1):
        t = k * 0.005
        t_ns = int(round(t * 1e9))
        vy = 0.4 if t < 5.0 else -0.4
        y = 0.4 * t if t < 5.0 else 2.0 - 0.4 * (t - 5.0)
        p = np.array([0.0, y, 1.0])
        fusion.process(Measurement(t_ns, Sensor.NAVDATA, Navdata(0.0, vy + 0.03 + rng.normal(0, 0.01), 0.0, 0.0,
                                                                 0.0, 0.0, 1.0)))
        if k % 8 == 0:
            fusion.process(Measurement(t_ns, Sensor.ALTITUDE, SonarAltitude(1.0 + rng.normal(0, 0.005))))
        if k % 4 == 0:
            fusion.process(Measurement(t_ns, Sensor.ATTITUDE, Attitude(0.0, 0.0, 0.0)))
        if k % 50 == 0:
            T_wb = np.eye(4)
            T_wb[:3, 3] = p
            ids, uv = visible_landmarks(lms, T_wb, cam.K, cam.width, cam.height)
            new = [SimpleNamespace(landmark_id=int(j), p_world_m=lms[j]) for j in ids]
            fr = SimpleNamespace(t_ns=t_ns, is_keyframe=True, obs_ids=ids, new_landmarks=new, pose=None,
                                 obs_uv_px=uv + rng.normal(0, 0.3, (len(ids), 2)), updated_landmarks=[])
            fusion.process(Measurement(t_ns, Sensor.CAMERA, fr))
    fusion.finish()


@pytest.fixture(scope="module")
def runs():
    out = {}
    for mode in ("verified", "off"):
        f = LoopIsam2Fusion(UCL_DRONE_BOTTOM.K, T_BODY_CAM_BOTTOM, mode=mode, min_age_s=4.0)
        out_and_back(f)
        out[mode] = f
    return out


def test_verified_mode_keeps_pnp_supported_reobservations(runs):
    f = runs["verified"]
    st = f.stats()
    # the old ground comes back into view a strip at a time: keyframes with fewer than 12 re-observations
    # cannot be checked by PnP and are re-keyed
    assert st["loop_reobserved"] > 50 and st["loop_kept"] > 0.6 * st["loop_reobserved"]
    checked = [e for e in f.loop_events if e.get("verified")]
    assert checked and all(e["pnp_inliers"] >= 12 and e["pnp_shift_m"] < 0.3 for e in checked)
    assert all(e["kept"] == 0 for e in f.loop_events if e["reobserved"] < 12)
    assert st["loop_rekeyed_landmarks"] == st["loop_reobserved"] - st["loop_kept"]


def test_off_mode_rekeys_every_reobservation_and_drifts_more(runs):
    off, on = runs["off"], runs["verified"]
    st = off.stats()
    assert st["loop_kept"] == 0 and st["loop_rekeyed_landmarks"] == st["loop_reobserved"] > 50
    assert any(j >= REKEY_BASE for j in off._landmarks_in_graph)
    # back at the start: with the old landmarks the final state is closer to it than without
    end_on = np.linalg.norm(on.keyframes().positions_m[-1] - [0.0, 0.0, 1.0])
    end_off = np.linalg.norm(off.keyframes().positions_m[-1] - [0.0, 0.0, 1.0])
    assert end_on < 0.03 and end_on <= end_off + 1e-3


def test_unknown_mode_is_a_config_error():
    with pytest.raises(ConfigError, match="loop mode"):
        LoopIsam2Fusion(UCL_DRONE_BOTTOM.K, T_BODY_CAM_BOTTOM, mode="maybe")
