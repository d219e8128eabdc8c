"""The MAVLink decoder on valid, split, garbage and malformed bytes: typed errors, counted, never a crash."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from fgslam.drivers.mavlink import MavlinkDecoder, frame_length, iter_tlog
from fgslam.errors import MavlinkFrameError, MavlinkMessageError
from fgslam.types import Sensor


def _frames() -> tuple[mavlink2.MAVLink, io.BytesIO]:
    buf = io.BytesIO()
    return mavlink2.MAVLink(buf, srcSystem=1, srcComponent=1), buf


def test_valid_stream_split_anywhere_decodes_every_message() -> None:
    mav, buf = _frames()
    mav.heartbeat_send(2, 12, 0, 0, 4)
    for k in range(10):
        mav.attitude_send(1000 + 20 * k, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
        mav.distance_sensor_send(1000 + 20 * k, 5, 600, 150, 1, 0, mavlink2.MAV_SENSOR_ROTATION_PITCH_270, 255)
    data = buf.getvalue()
    dec = MavlinkDecoder()
    out = []
    for i in range(0, len(data), 7):
        out.extend(dec.feed(data[i:i + 7], 10**10))
    assert dec.peer == (1, 1)
    assert sum(m.sensor is Sensor.ATTITUDE for m in out) == 10
    alt = [m.data.altitude_m for m in out if m.sensor is Sensor.ALTITUDE]
    assert alt == pytest.approx([1.5] * 10)
    att = next(m.data for m in out if m.sensor is Sensor.ATTITUDE)
    assert (att.roll_rad, att.pitch_rad, att.yaw_rad) == pytest.approx((0.1, -0.2, math.pi / 2 - 0.3))
    assert dec.errors_total == 0


def test_garbage_and_corrupted_frames_are_counted() -> None:
    mav, buf = _frames()
    mav.attitude_send(1000, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
    good = buf.getvalue()
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    rng = np.random.default_rng(0)
    garbage = rng.integers(0, 256, 500, dtype=np.uint8).tobytes().replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x00")
    dec = MavlinkDecoder()
    out = dec.feed(garbage + bytes(bad_crc) + good + garbage[:10] + good, 10**10)
    assert sum(m.sensor is Sensor.ATTITUDE for m in out) == 2
    assert dec.error_counts["MavlinkFrameError"] >= 2
    assert dec.problems
    with pytest.raises(MavlinkFrameError):
        MavlinkDecoder(strict=True).feed(garbage + good, 10**10)


def test_unusable_messages_are_typed_errors() -> None:
    mav, buf = _frames()
    mav.attitude_quaternion_send(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    mav.attitude_send(1000, float("nan"), 0.0, 0.0, 0.0, 0.0, 0.0)
    mav.distance_sensor_send(1000, 5, 600, 700, 1, 0, mavlink2.MAV_SENSOR_ROTATION_PITCH_270, 255)
    dec = MavlinkDecoder()
    assert dec.feed(buf.getvalue(), 10**10) == []
    assert dec.error_counts["MavlinkMessageError"] == 2
    assert dec.skipped["distance_out_of_range"] == 1
    with pytest.raises(MavlinkMessageError):
        MavlinkDecoder(strict=True).feed(buf.getvalue(), 10**10)


def test_own_messages_are_ignored_and_timesync_requests_queued() -> None:
    mav, buf = _frames()
    mav.timesync_send(0, 123456)
    mav.attitude_send(1000, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
    dec = MavlinkDecoder(own_system=1, own_component=1)
    dec.feed(buf.getvalue(), 10**10)
    assert dec.skipped["own_message"] == 2 and dec.timesync_requests == []
    dec = MavlinkDecoder()
    dec.feed(buf.getvalue(), 10**10)
    assert dec.timesync_requests == [123456]


def test_tlog_framing_resyncs_after_garbage() -> None:
    mav, buf = _frames()
    mav.attitude_send(1000, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
    frame = buf.getvalue()
    assert frame_length(frame, 0) == len(frame)
    rec = (1_533_737_161_905_000).to_bytes(8, "big") + frame
    errors: list[Exception] = []
    records = list(iter_tlog(rec + b"\x01\x02\x03garbage" + rec + rec[:-3], errors.append))
    assert len(records) == 2 and all(f == frame for _, f in records)
    assert len(errors) == 2 and all(isinstance(e, MavlinkFrameError) for e in errors)
