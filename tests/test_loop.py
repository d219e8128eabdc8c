"""Loop re-observations: found after a gap, kept when PnP verifies them, re-keyed when loop closure is off."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam.backend.loop import REKEY_BASE, LoopIsam2Fusion
from fgslam.errors import ConfigError
from fgslam.geometry import T_BODY_CAM_BOTTOM
from fgslam.types import UCL_DRONE_BOTTOM
from tests.synthetic import feed


def out_and_back(fusion, seed: int = 0) -> None:
    """0.4 m/s along +y for 5 s, then back: the ground of the first seconds is seen again at the end."""
    rng = np.random.default_rng(seed)
    lms = np.column_stack([rng.uniform(-1.0, 1.0, 1500), rng.uniform(-1.0, 3.0, 1500), np.zeros(1500)])

    def path(t: float) -> tuple[np.ndarray, np.ndarray]:
        y, vy = (0.4 * t, 0.4) if t < 5.0 else (2.0 - 0.4 * (t - 5.0), -0.4)
        return np.array([0.0, y, 1.0]), np.array([0.0, vy, 0.0])

    feed(fusion, lms, path, 10.0, rng, bias=(0.0, 0.03, 0.0))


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
    assert any(j >= REKEY_BASE for j in off.landmarks_in_graph)
    # back at the start: with the old landmarks the final state is closer to it than without
    end_on = np.linalg.norm(on.keyframes().positions_m[-1] - [0.0, 0.0, 1.0])
    end_off = np.linalg.norm(off.keyframes().positions_m[-1] - [0.0, 0.0, 1.0])
    assert end_on < 0.03 and end_on <= end_off + 1e-3


def test_unknown_mode_is_a_config_error():
    with pytest.raises(ConfigError, match="loop mode"):
        LoopIsam2Fusion(UCL_DRONE_BOTTOM.K, T_BODY_CAM_BOTTOM, mode="maybe")
