"""Driver <-> fake drone on 127.0.0.1 (ephemeral ports, bounded time): rates, AT commands, recording."""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

import pytest

from fgslam.drivers import open_driver
from fgslam.drivers.ardrone.driver import ArdroneDriver
from fgslam.drivers.ardrone.fake import FakeDrone, FakeDroneConfig, FlightData, compare_recording, flight_from_scenario
from fgslam.drivers.ardrone.navdata import CTRL_FLYING, CTRL_LANDED
from fgslam.errors import DriverError
from fgslam.types import Sensor
from tests.ports import free_ardrone_ports


@pytest.fixture(scope="module")
def flight() -> FlightData:
    return flight_from_scenario("translate-y-2m")


def _pair(flight: FlightData, **fake_kw: object) -> tuple[FakeDrone, dict[str, object]]:
    nav, video, at = free_ardrone_ports()
    fake = FakeDrone(flight, FakeDroneConfig(navdata_port=nav, video_port=video, at_port=at, **fake_kw))  # type: ignore[arg-type]
    return fake, {"host": "127.0.0.1", "navdata_port": nav, "video_port": video, "at_port": at,
                  "connect_timeout_s": 3.0}


def _collect(d: ArdroneDriver, seconds: float) -> Counter[Sensor]:
    c: Counter[Sensor] = Counter()
    end = time.monotonic() + seconds
    for m in d.stream():
        c[m.sensor] += 1
        if time.monotonic() > end:
            break
    return c


def test_session_rates_and_commands(flight: FlightData) -> None:
    fake, kw = _pair(flight)
    with fake:
        d = open_driver("ardrone", **kw)
        assert isinstance(d, ArdroneDriver)
        with d:
            c = _collect(d, 1.5)
            d.set_camera("front")
            d.land()
            d.move(0.1, -0.2, 0.0, 0.3)
            time.sleep(1.3)
            assert fake.state.ctrl == CTRL_LANDED and fake.state.channel == "front"
            d.takeoff()
            time.sleep(1.3)
            assert fake.state.ctrl == CTRL_FLYING
            d.emergency()
            time.sleep(0.2)
            assert fake.state.emergency
            assert d.send_pose() is None and d.ground_truth() is None
        rep = fake.report()
    assert c[Sensor.NAVDATA] > 200 and c[Sensor.ALTITUDE] > 200 and c[Sensor.IMU] > 200 and c[Sensor.ATTITUDE] > 200
    assert c[Sensor.CAMERA] > 25
    assert rep["served"]["navdata_rate_hz"] == pytest.approx(200, rel=0.05)
    assert rep["received"]["sequence_increasing"]
    names = rep["received"]["by_name"]
    # REF is re-sent until navdata confirms it (on an idle machine about once each; how often depends on the load),
    # plus the emergency bit's release
    assert names["COMWDG"] > 50 and names["REF"] >= 4 and names["PCMD"] > 10 and names["CONFIG"] >= 3
    pcmd = next(c for c in rep["received"]["commands"] if c["name"] == "PCMD")
    assert pcmd["pcmd"]["pitch"] == pytest.approx(-0.2)
    assert d.stats.navdata_errors == {} and d.stats.video_pictures > 25


def test_reconnect_after_silence(flight: FlightData) -> None:
    fake, kw = _pair(flight)
    with fake:
        with ArdroneDriver(**kw, navdata_timeout_s=0.2) as d:
            _collect(d, 0.3)
            with fake._lock:
                fake.state.client = ("127.0.0.1", 1)  # the fake forgets its client: navdata stops
            _collect(d, 1.0)
            assert d.stats.reconnects >= 1 and fake.state.client != ("127.0.0.1", 1)
            n = d.stats.navdata_packets
            _collect(d, 0.3)
            assert d.stats.navdata_packets > n


def test_no_drone_is_a_typed_error() -> None:
    nav, video, at = free_ardrone_ports()
    with pytest.raises(DriverError):
        ArdroneDriver(host="127.0.0.1", navdata_port=nav, video_port=video, at_port=at, connect_timeout_s=0.3).open()
    with pytest.raises(DriverError):
        ArdroneDriver(host="127.0.0.1", bogus=1)


def test_record_cli_matches_served(flight: FlightData, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from fgslam.cli import app
    from fgslam.io.logformat import LogReader

    fake, kw = _pair(flight)
    out = tmp_path / "rec"
    with fake:
        args = ["record", "--driver", "ardrone", "--duration", "2", "--out", str(out), "--quiet"]
        for k in ("host", "navdata_port", "video_port", "at_port"):
            args += [f"--{k.replace('_', '-')}", str(kw[k])]
        r = CliRunner().invoke(app, args)
        assert r.exit_code == 0, r.output
        rep = fake.report()
    reader = LogReader(out)
    assert len(reader.times(Sensor.NAVDATA)) > 300 and len(reader.times(Sensor.CAMERA)) > 40
    cmp = compare_recording(out, rep)
    # the first reply is the demo-only bootstrap packet; a loaded machine may drop a few loopback datagrams
    assert cmp["matched"] >= 0.97 * cmp["recorded_navdata"] - 1
    assert cmp["matched_in_order"] and cmp["max_abs_diff"] == 0.0
    assert cmp["missing_in_span"] <= 0.03 * cmp["recorded_navdata"]
    assert cmp["frames_matched_by_timestamp"] >= 0.9 * cmp["recorded_frames"] - 3  # frames before the first time
    assert cmp["frame_mean_abs_diff_max"] < 5.0


def test_clock_map_keeps_a_datagram_delayed_past_a_forward_jump() -> None:
    from fgslam.drivers.ardrone.driver import _ClockMap

    clock = _ClockMap()
    host0, period = 10_000_000_000, 5_000_000
    for k in range(20):
        clock.update(k * period, host0 + k * period)
    # the drone clock jumps 2 s ahead; one datagram sent just before the jump arrives after it
    jumped = clock.update(20 * period + 2_000_000_000, host0 + 20 * period)
    assert clock.jumps == 1 and jumped == host0 + 20 * period
    late = clock.update(19 * period + period // 2, host0 + 21 * period)
    assert late == host0 + 19 * period + period // 2  # at its own time, not 2 s in the past
    assert clock.update(21 * period + 2_000_000_000, host0 + 21 * period) == host0 + 21 * period
