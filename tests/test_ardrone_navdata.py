"""AR.Drone navdata: the real packet against its oracle, round trips, and malformed datagrams."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from fgslam.drivers.ardrone.navdata import (
    OPTION_LAYOUTS,
    SequenceFilter,
    decode_navdata,
    encode_navdata,
    flu_to_demo,
    flu_to_phys,
    packet_measurements,
    packet_to_options,
    s_to_navdata_time,
)
from fgslam.errors import (
    NavdataChecksumError,
    NavdataError,
    NavdataHeaderError,
    NavdataOptionError,
    NavdataTruncatedError,
)
from fgslam.types import Imu, Navdata, Sensor


@pytest.fixture(scope="module")
def real_packet(datasets_dir: Path) -> bytes:
    return (datasets_dir / "ardrone_navdata_packets" / "navdata.bin").read_bytes()


def test_real_packet_matches_oracle(real_packet: bytes) -> None:
    p = decode_navdata(real_packet)
    assert (p.magic, p.drone_state, p.sequence, p.vision_flag) == (0x55667788, 0x4F8000D0, 300711, 1)
    assert p.checksum == 46179
    assert [t for t, _, _ in p.option_order] == [*range(28), 0xFFFF]
    demo = p.options["demo"]
    assert demo["ctrl_state"] == 2 and demo["vbat_flying_percentage"] == 50
    assert demo["theta"] / 1000 == pytest.approx(2.974) and demo["phi"] / 1000 == pytest.approx(0.55)
    assert demo["psi"] / 1000 == pytest.approx(1.933) and demo["altitude"] == 0
    assert demo["vx"] == pytest.approx(0.0585307739675045) and demo["vy"] == pytest.approx(-0.8817979097366333)
    assert demo["vz"] == 0
    assert p.time_s == pytest.approx(362.979125)
    raw = p.options["raw_measures"]
    assert raw["raw_accs"] == [2040, 2036, 2528] and raw["raw_gyros"] == [-23, 15, 0]
    assert raw["vbat_raw"] == 11686 and raw["us_association_echo"] == 3758 and raw["alt_temp_raw"] == 243
    assert p.options["pwm"]["motor"] == [0, 0, 0, 0] and p.options["pwm"]["sat_motor"] == [255] * 4
    assert not p.state_flags["flying"] and not p.state_flags["navdata_demo"]


def test_real_packet_si_flu(real_packet: bytes) -> None:
    ms = {m.sensor: m.data for m in packet_measurements(decode_navdata(real_packet), 7)}
    nav = ms[Sensor.NAVDATA]
    assert nav.vy_mps == pytest.approx(0.8817979e-3)  # FRD vy -0.88 mm/s -> FLU +0.88e-3 m/s
    assert nav.roll_rad == pytest.approx(math.radians(0.55)) and nav.pitch_rad == pytest.approx(-math.radians(2.974))
    assert nav.yaw_rad == pytest.approx(-math.radians(1.933)) and nav.battery_pct == 50 and nav.state == 2
    assert ms[Sensor.ALTITUDE].altitude_m == pytest.approx(0.243)
    assert 9.0 < ms[Sensor.IMU].az_mps2 < 9.9  # landed: specific force up


def test_encode_decode_byte_exact(real_packet: bytes) -> None:
    p = decode_navdata(real_packet)
    assert encode_navdata(p.drone_state, p.sequence, packet_to_options(p), p.vision_flag, p.magic) == real_packet


def test_encoder_layout_and_si_round_trip(real_packet: bytes) -> None:
    nav = Navdata(0.5, -0.25, 0.1, 0.02, -0.03, 1.2, 1.05, 80.0, 3)
    imu = Imu(0.1, -0.2, 0.3, 0.4, -0.5, 9.7)
    opts = [(tag, flu_to_demo(nav) if tag == 0 else flu_to_phys(imu) if tag == 3 else
             {"time": s_to_navdata_time(12.5)} if tag == 1 else {}) for tag in OPTION_LAYOUTS]
    data = encode_navdata(1, 5, opts)
    ref = decode_navdata(real_packet)
    assert len(data) == len(real_packet)
    assert [(t, s) for t, s, _ in decode_navdata(data).option_order] == [(t, s) for t, s, _ in ref.option_order]
    ms = {m.sensor: m.data for m in packet_measurements(decode_navdata(data), 0)}
    got = ms[Sensor.NAVDATA]
    for a, b in zip(got[:6], nav[:6], strict=True):
        assert a == pytest.approx(b, abs=1e-6)
    assert got.altitude_m == pytest.approx(1.05) and got.state == 3
    for a, b in zip(ms[Sensor.IMU], imu, strict=True):
        assert a == pytest.approx(b, abs=1e-5)
    assert decode_navdata(data).time_s == pytest.approx(12.5)


def test_checksum_failure(real_packet: bytes) -> None:
    bad = bytearray(real_packet)
    bad[100] ^= 0x01
    with pytest.raises(NavdataChecksumError):
        decode_navdata(bytes(bad))
    decode_navdata(bytes(bad), verify_checksum=False)


@pytest.mark.parametrize("n", [0, 3, 15, 16, 17, 100, 2111, 2115, 2119])
def test_truncated(real_packet: bytes, n: int) -> None:
    with pytest.raises(NavdataTruncatedError):
        decode_navdata(real_packet[:n])


def test_bad_magic_and_option_size(real_packet: bytes) -> None:
    with pytest.raises(NavdataHeaderError):
        decode_navdata(b"\0" * 40)
    bad = bytearray(real_packet)
    bad[18:20] = (2).to_bytes(2, "little")  # demo option size 2 < 4
    with pytest.raises(NavdataOptionError):
        decode_navdata(bytes(bad), verify_checksum=False)
    short = encode_navdata(0, 1, [(0, {})])
    short = short[:16] + (0).to_bytes(2, "little") + (8).to_bytes(2, "little") + short[20:24] + short[-8:]
    with pytest.raises(NavdataError):
        decode_navdata(short, verify_checksum=False)


def test_sequence_filter_drops_duplicates_and_stale_keeps_reordered() -> None:
    f = SequenceFilter(window=64)
    got, newest = [], []
    for s in (1, 2, 2, 5, 3, 6, 6, 7, 3, 100, 36, 37):
        if f.accept(s):
            got.append(s)
            newest.append(f.newest_accepted)
    # 3 came after 5 (reordered): kept, not the newest; the second 2, 6 and 3 are duplicates; 36 is more than 64
    # behind 100 (stale), 37 is not
    assert got == [1, 2, 5, 3, 6, 7, 100, 37] and f.dropped == 4 and f.late == 2
    assert newest == [True, True, True, False, True, True, True, False]
    f.reset()
    assert f.accept(1) and f.newest_accepted


def test_cli_inspect_navdata(real_packet: bytes, datasets_dir: Path, tmp_path: Path) -> None:
    import json

    from typer.testing import CliRunner

    from fgslam.cli import app

    r = CliRunner().invoke(app, ["inspect", "navdata", str(datasets_dir / "ardrone_navdata_packets" / "navdata.bin")])
    assert r.exit_code == 0, r.output
    j = json.loads(r.output)
    assert j["checksum"] == 46179 and j["sequence"] == 300711 and j["control_state"] == "CTRL_LANDED"
    bad = tmp_path / "bad.bin"
    bad.write_bytes(real_packet[:50])
    r = CliRunner().invoke(app, ["inspect", "navdata", str(bad)])
    assert r.exit_code == 1 and "Traceback" not in r.output
