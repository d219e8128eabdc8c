"""fake-drone --dynamics over its sockets: the driver's take-off, PCMD and landing fly the model; the truth file."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from fgslam.drivers.ardrone.driver import ArdroneDriver
from fgslam.drivers.ardrone.dynamic import DynamicFlight
from fgslam.drivers.ardrone.fake import FakeDrone, FakeDroneConfig
from tests.ports import free_ardrone_ports


def test_pcmd_over_the_socket_moves_the_drone_and_the_truth_is_written(tmp_path: Path) -> None:
    truth = tmp_path / "truth.tum"
    flight = DynamicFlight(seed=0, truth_out=truth, render=False)
    nav, video, at = free_ardrone_ports()
    fake = FakeDrone(flight, FakeDroneConfig(navdata_port=nav, video_port=video, at_port=at, airborne=False,
                                             transition_s=1.0))
    with fake, ArdroneDriver(host="127.0.0.1", navdata_port=nav, video_port=video, at_port=at, video=False) as d:
        assert flight.true_pose()[2, 3] == 0.0  # landed until the take-off
        d.takeoff()
        time.sleep(1.1)
        z_after_takeoff = flight.true_pose()[2, 3]
        d.move(0.0, -0.5, 0.0, 0.0)  # pitch -0.5: nose down, forward
        time.sleep(1.0)
        T = flight.true_pose()
        d.hover()
        d.land()
        assert d.wait_landed(5.0)
    assert z_after_takeoff > 0.3
    assert T[0, 3] > 0.2 and abs(T[1, 3]) < 0.1  # it flew forward (+x), about straight
    assert flight.commands > 10  # the PCMDs repeated at the AT cadence
    rows = np.loadtxt(truth, comments="#", ndmin=2)
    assert rows.shape[1] == 8 and len(rows) > 100  # 100 Hz from the take-off on
    assert np.all(np.diff(rows[:, 0]) > 0)
    assert abs(rows[0, 0] - time.time()) < 30  # wall-clock stamps
    assert rows[:, 1].max() > 0.2
    assert fake.vehicle_state() == "landed"
