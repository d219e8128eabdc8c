"""Shared fixtures. Real datasets are read from ``../shared/datasets`` through the ``datasets_dir`` fixture only."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from fgslam.geometry import T_BODY_CAM_BOTTOM
from fgslam.io.logformat import LogMeta, LogWriter
from fgslam.types import (
    UCL_DRONE_BOTTOM,
    Attitude,
    CameraFrame,
    GroundTruthPose,
    Imu,
    Measurement,
    Navdata,
    Sensor,
    SonarAltitude,
)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def datasets_dir() -> Path:
    """The real public datasets beside the checkout (``../shared/datasets``, or ``$FGSLAM_DATASETS``)."""
    p = Path(os.environ.get("FGSLAM_DATASETS", REPO.parent / "shared" / "datasets"))
    if not p.is_dir():
        pytest.fail(f"datasets folder not found at {p} (set FGSLAM_DATASETS)")
    return p


def make_measurements(seed: int = 0, duration_s: float = 1.0, imu: bool = True,
                      images: bool = True) -> list[Measurement]:
    """A small, seeded, time-ordered set of measurements of every stream."""
    rng = np.random.default_rng(seed)
    out: list[Measurement] = []
    for k in range(int(duration_s * 200)):
        t = k * 5_000_000
        out.append(Measurement(t, Sensor.NAVDATA, Navdata(*rng.normal(size=7).tolist())))
        if imu:
            out.append(Measurement(t + 1, Sensor.IMU, Imu(*rng.normal(size=6).tolist())))
        if k % 8 == 0:
            out.append(Measurement(t + 2, Sensor.ALTITUDE, SonarAltitude(float(rng.uniform(0.5, 1.5)))))
        if k % 4 == 0:
            out.append(Measurement(t + 3, Sensor.ATTITUDE, Attitude(*rng.normal(scale=0.1, size=3).tolist())))
        if k % 2 == 0:
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
            pose = GroundTruthPose(*rng.normal(size=3).tolist(), *q.tolist())
            out.append(Measurement(t + 4, Sensor.GROUND_TRUTH, pose))
        if images and k % 20 == 0:
            img = rng.integers(0, 256, size=(36, 64), dtype=np.uint8)
            out.append(Measurement(t + 5, Sensor.CAMERA, CameraFrame(img)))
    return out


def write_log(path: Path, measurements: list[Measurement]) -> Path:
    meta = LogMeta(camera=UCL_DRONE_BOTTOM, T_body_cam=T_BODY_CAM_BOTTOM, rates_hz={"navdata": 200.0},
                   source="test", scenario="unit")
    with LogWriter(path, meta) as w:
        for m in measurements:
            w.write(m)
    return path


@pytest.fixture
def small_log(tmp_path: Path) -> Path:
    return write_log(tmp_path / "log", make_measurements())


@pytest.fixture(scope="session")
def simulated_log(tmp_path_factory: pytest.TempPathFactory):
    """``simulated_log("translate-y-2m", seed=0)`` -> Path of that simulated log, made once per test session."""
    from fgslam.sim.scenarios import get_scenario
    from fgslam.sim.simulate import simulate

    cache: dict[tuple[str, int], Path] = {}
    root = tmp_path_factory.mktemp("simlogs")

    def get(name: str, seed: int = 0) -> Path:
        key = (name, seed)
        if key not in cache:
            out = root / f"{name}-{seed}"
            simulate(get_scenario(name), out, seed=seed)
            cache[key] = out
        return cache[key]

    return get
