"""The worked example of a sensor plug-in (docs/architecture.md, "Adding a sensor"): a barometer.

A 20 s climb from 1 m to 3 m without camera or sonar, whose navdata reports no vz (0, as the AR.Drone's often
does): dead reckoning holds the start's height. With the barometer plug-in (a bias variable per state, the field
120 m above sea level, 0.3 m of reading noise) the height follows the pressure, and the bias is the field's height.
"""

from __future__ import annotations

import gtsam
import numpy as np

from fgslam.backend.config import Isam2Config
from fgslam.backend.isam2 import Isam2Fusion
from fgslam.backend.plugins.barometer import Barometer
from fgslam.types import Attitude, Measurement, Navdata, Sensor
from fgslam.types import Barometer as BarometerReading

FIELD_M = 120.0
_HEIGHT = gtsam.BarometricFactor(0, 1, 100.0, gtsam.noiseModel.Isotropic.Sigma(1, 1.0))


def pressure_pa(height_m: float) -> float:
    """The pressure whose standard-atmosphere height (GTSAM's) is ``height_m`` (bisection)."""
    lo, hi = 50.0, 110.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if _HEIGHT.heightOut(mid) < height_m else (mid, hi)
    return 0.5 * (lo + hi) * 1e3


def climb(fusion, seconds: float = 20.0, baro: bool = True) -> float:
    rng = np.random.default_rng(0)
    z = 1.0
    for k in range(int(seconds / 0.005) + 1):
        t_ns = k * 5_000_000
        z = 1.0 + 0.1 * k * 0.005
        fusion.process(Measurement(t_ns, Sensor.NAVDATA, Navdata(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)))
        if k % 4 == 0:
            fusion.process(Measurement(t_ns, Sensor.ATTITUDE, Attitude(0.0, 0.0, 0.0)))
            if baro:
                p = pressure_pa(FIELD_M + z + rng.normal(0, 0.3))
                fusion.process(Measurement(t_ns, Sensor.BAROMETER, BarometerReading(p)))
    fusion.process(Measurement(k * 5_000_000 + 1, Sensor.BAROMETER, BarometerReading(float("nan"))))
    fusion.finish()
    return z


def test_a_barometer_plugin_gives_the_height_where_navdata_has_no_vz() -> None:
    cfg = Isam2Config(sensor_state_interval_s=0.2)
    plain = Isam2Fusion(None, None, cfg)
    z_true = climb(plain, baro=False)
    fused = Isam2Fusion(None, None, cfg, extra_plugins=(Barometer(),))
    climb(fused)
    z_plain = plain.keyframes().positions_m[-1, 2]
    z_baro = fused.keyframes().positions_m[-1, 2]
    assert abs(z_plain - z_true) > 1.9  # dead reckoning: no climb
    assert abs(z_baro - z_true) < 0.3  # (the bias's random walk takes a share of the climb)
    stats = fused.stats()
    assert stats["barometer_factors"] >= 90 and abs(stats["barometer_bias_m"] - FIELD_M) < 0.5
    assert stats["skipped"]["barometer"] == 1  # the NaN reading: skipped, the run goes on


def test_each_backend_setting_belongs_to_one_part() -> None:
    """Every Isam2Config field is owned (``config_keys``) by exactly one part: the core, a plug-in, the window."""
    import dataclasses

    from fgslam.backend.smoother.fixed_lag import FixedLagWindow

    fusion = Isam2Fusion(None, None, Isam2Config(), extra_plugins=(Barometer(),))
    owners: dict[str, list[str]] = {}
    for part in (fusion, FixedLagWindow, *fusion.plugins):
        for key in part.config_keys:
            owners.setdefault(key, []).append(getattr(part, "name", type(part).__name__))
    fields = {f.name for f in dataclasses.fields(Isam2Config)}
    assert set(owners) == fields, (sorted(fields - set(owners)), sorted(set(owners) - fields))
    assert all(len(v) == 1 for v in owners.values()), {k: v for k, v in owners.items() if len(v) > 1}
