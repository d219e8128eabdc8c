"""The iSAM2 fusion's start in the air: the first state's height is the alignment interval's mean navdata altitude,
not one sample's; the output starts at the first state after that interval, and the front-end has a prediction
meanwhile."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam.backend.config import Isam2Config
from fgslam.backend.isam2 import Isam2Fusion
from fgslam.types import Measurement, Navdata, Sensor, SonarAltitude

HEIGHT_M = 1.0


def _hover(config: Isam2Config, seconds: float = 3.0, first_altitude_error_m: float = 0.006,
           seed: int = 0) -> tuple[list, Isam2Fusion, list]:
    """A hover at 1 m: navdata at 200 Hz (vz with 2 cm/s noise) whose altitude has 3 mm of white noise (the first
    sample 6 mm high), the sonar at 25 Hz with 1 cm. Returns the outputs (None where the fusion gave none), the
    fusion and the predictions asked for at each sample while it gave none."""
    rng = np.random.default_rng(seed)
    fu = Isam2Fusion(None, None, config)
    outs, predictions = [], []
    for k in range(int(seconds * 200)):
        t_ns = k * 5_000_000
        alt = HEIGHT_M + (first_altitude_error_m if k == 0 else rng.normal(0.0, 0.003))
        vz = rng.normal(0.0, 0.02)  # (a vz of exactly 0 would be "not reported")
        out = fu.process(Measurement(t_ns, Sensor.NAVDATA, Navdata(0.0, 0.0, vz, 0.0, 0.0, 0.0, alt)))
        outs.append(out)
        if out is None:
            predictions.append(fu.predict(t_ns))
        if k % 8 == 0:
            fu.process(Measurement(t_ns, Sensor.ALTITUDE, SonarAltitude(HEIGHT_M + rng.normal(0.0, 0.01))))
    fu.finish()
    return outs, fu, predictions


def test_the_output_starts_after_the_alignment_with_the_first_state_at_the_mean_navdata_height():
    cfg = Isam2Config(sensor_state_interval_s=0.1)
    outs, fu, predictions = _hover(cfg)
    first = next(i for i, o in enumerate(outs) if o is not None)
    assert first == 20  # the sample 0.1 s on ends the alignment...
    assert outs[first].t_ns == 0 == fu.trajectory().t_ns[0]  # ...with the first state's pose, at its time
    assert np.abs(outs[first].T_world_body[:2, 3]).max() < 1e-3  # (the origin of the estimate's frame)
    assert fu.trajectory().t_ns[1] == 105_000_000
    # the first pose's height is the interval's mean navdata altitude, not the first sample's (6 mm high)
    assert abs(outs[first].T_world_body[2, 3] - HEIGHT_M) < 0.0015
    # meanwhile the front-end gets a (provisional) prediction, which is not in the output
    assert len(predictions) == 20 and all(p is not None for p in predictions)
    assert len(fu.trajectory()) == len(outs) - 20 == len([o for o in outs if o is not None])
    assert fu.stats()["alignment_navdata_samples"] == 20


def test_the_first_height_is_the_alignments_mean_not_the_first_navdata_sample():
    """A first navdata altitude 3 cm off moves the first state by its share of the mean only (with vision the later
    states' heights are tied to it: at one sample 6 mm off, square-loop-4m's map was 0.4 % too large)."""
    outs, fu, _ = _hover(Isam2Config(sensor_state_interval_s=0.1), first_altitude_error_m=0.03)
    z_states = fu.keyframes().positions_m[:, 2]
    assert abs(z_states[0] - HEIGHT_M) < 0.003 and abs(z_states.mean() - HEIGHT_M) < 0.005
    # without (prior_height_sigma_m <= 0) the first state stays at the first sample's height
    _, fu_pinned, _ = _hover(Isam2Config(sensor_state_interval_s=0.1, prior_height_sigma_m=0.0),
                             first_altitude_error_m=0.03)
    assert fu_pinned.keyframes().positions_m[0, 2] == pytest.approx(HEIGHT_M + 0.03, abs=0.002)


def test_a_stream_that_ends_inside_the_alignment_keeps_its_provisional_poses():
    outs, fu, _ = _hover(Isam2Config(sensor_state_interval_s=0.1), seconds=0.05)
    assert all(o is None for o in outs)
    assert len(fu.trajectory()) == len(outs)


@pytest.mark.parametrize("seed", [1, 2])
def test_alignment_over_seeds_keeps_the_height_within_the_averaged_noise(seed):
    outs, _, _ = _hover(Isam2Config(sensor_state_interval_s=0.1), seconds=0.5, seed=seed)
    first = next(o for o in outs if o is not None)
    assert abs(first.T_world_body[2, 3] - HEIGHT_M) < 0.002
