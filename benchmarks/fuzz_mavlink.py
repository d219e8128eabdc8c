"""Fuzz the MAVLink parser: mutated, truncated and random byte streams must give only typed errors, never hang.

Each stream goes through the driver's :class:`~fgslam.drivers.mavlink.MavlinkDecoder` twice: lenient (errors
counted in ``error_counts``) and strict (the first typed error raised and counted here), fed in random-sized
chunks as a socket would deliver them. Every tenth stream is also read as a .tlog by
:func:`~fgslam.drivers.mavlink.iter_tlog`. Any exception that is not a
:class:`~fgslam.errors.MavlinkError`, or a stream taking longer than the watchdog, is a failure.

Usage: python3 benchmarks/fuzz_mavlink.py [--streams 100000] [--seed 0]   (prints JSON)
"""

from __future__ import annotations

import argparse
import io
import json
import signal
import time
import traceback
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from fgslam.drivers.mavlink import MavlinkDecoder, iter_tlog
from fgslam.errors import MavlinkError

REPO = Path(__file__).resolve().parents[1]
TLOG = REPO.parent / "shared" / "datasets" / "mavlink_tlog_sitl_vtol" / "vtol.tlog"
WATCHDOG_S = 2.0


class Hang(Exception):
    """Raised by the watchdog when one stream takes longer than WATCHDOG_S."""


def _on_alarm(signum: int, frame: Any) -> None:
    raise Hang()


def valid_frames(rng: np.random.Generator) -> list[bytes]:
    """Valid frames of every message the driver reads (MAVLink 2 and 1), plus raw frames from the real tlog."""
    buf = io.BytesIO()
    mav = mavlink2.MAVLink(buf, srcSystem=1, srcComponent=1)
    frames: list[bytes] = []

    def take() -> None:
        frames.append(buf.getvalue())
        buf.seek(0)
        buf.truncate()

    for _ in range(20):
        r = rng.normal(size=8).tolist()
        q = rng.normal(size=4)
        q = (q / np.linalg.norm(q)).tolist()
        mav.heartbeat_send(2, 12, 0, 0, 4)
        take()
        mav.highres_imu_send(int(rng.integers(1, 10**9)), *r[:6], 0, 0, 0, 1013.0, 0, 1.0, 25.0, 63)
        take()
        mav.scaled_imu_send(int(rng.integers(1, 10**6)), *rng.integers(-2000, 2000, 9).tolist())
        take()
        mav.attitude_send(int(rng.integers(1, 10**6)), *r[:6])
        take()
        mav.attitude_quaternion_send(int(rng.integers(1, 10**6)), *q, *r[:3])
        take()
        mav.distance_sensor_send(int(rng.integers(1, 10**6)), 5, 600, int(rng.integers(0, 700)), 1, 0, 25, 255)
        take()
        mav.optical_flow_rad_send(int(rng.integers(1, 10**9)), 0, 20000, *r[:5], 2500, 255, 0, float(abs(r[5])))
        take()
        mav.local_position_ned_send(int(rng.integers(1, 10**6)), *r[:6])
        take()
        mav.timesync_send(int(rng.integers(0, 10**12)), int(rng.integers(0, 10**12)))
        take()
        mav.command_ack_send(511, 0)
        take()
        mav.odometry_send(1, 20, 12, *r[:3], q, *r[3:6], 0, 0, 0, [0.0] * 21, [0.0] * 21, 0, 3, 100)
        take()
        mav.attitude_send(1, float("nan"), 0, 0, 0, 0, 0)
        take()
        mav.attitude_send(int(rng.integers(1, 10**6)), *r[:6], force_mavlink1=True)
        take()
    if TLOG.is_file():
        data = TLOG.read_bytes()[:200_000]
        real = [frame for _, frame in iter_tlog(data, lambda e: None)]
        frames = frames * max(1, len(real) // len(frames)) + real  # about half generated, half real
    return frames


def mutate(rng: np.random.Generator, frames: list[bytes]) -> bytes:
    """One fuzzed stream: a few frames, then one of several mutations."""
    k = int(rng.integers(1, 6))
    stream = bytearray(b"".join(frames[int(i)] for i in rng.integers(0, len(frames), k)))
    kind = int(rng.integers(0, 8))
    n = len(stream)
    if kind == 0:  # bit flips
        for i in rng.integers(0, n, int(rng.integers(1, 8))):
            stream[int(i)] ^= 1 << int(rng.integers(0, 8))
    elif kind == 1:  # random byte replacements
        for i in rng.integers(0, n, int(rng.integers(1, 16))):
            stream[int(i)] = int(rng.integers(0, 256))
    elif kind == 2:  # truncation
        stream = stream[: int(rng.integers(0, n))]
    elif kind == 3:  # insertions of random bytes
        for _ in range(int(rng.integers(1, 6))):
            i = int(rng.integers(0, len(stream) + 1))
            stream[i:i] = rng.integers(0, 256, int(rng.integers(1, 20)), dtype=np.uint8).tobytes()
    elif kind == 4:  # pure random bytes, often starting with a frame marker
        stream = bytearray(rng.integers(0, 256, int(rng.integers(1, 400)), dtype=np.uint8).tobytes())
        if rng.random() < 0.5:
            stream[0] = 0xFD if rng.random() < 0.5 else 0xFE
    elif kind == 5:  # corrupt length / flags / message id bytes of the first frame
        for i in (1, 2, 7, 8, 9):
            if i < n and rng.random() < 0.5:
                stream[i] = int(rng.integers(0, 256))
    elif kind == 6:  # frame markers sprinkled everywhere
        for i in rng.integers(0, n, int(rng.integers(1, 10))):
            stream[int(i)] = 0xFD if rng.random() < 0.5 else 0xFE
    else:  # duplicated and shuffled slices
        cut = sorted(rng.integers(0, n, 2).tolist())
        stream = stream[cut[0]:] + stream[: cut[1]] + stream[cut[0]: cut[1]]
    return bytes(stream)


def feed_chunks(dec: MavlinkDecoder, data: bytes, rng: np.random.Generator) -> int:
    pos, got = 0, 0
    while pos < len(data):
        step = int(rng.integers(1, 300))
        got += len(dec.feed(data[pos:pos + step], 10**12))
        pos += step
    return got


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--streams", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    frames = valid_frames(rng)
    signal.signal(signal.SIGALRM, _on_alarm)
    lenient_errors: Counter[str] = Counter()
    strict_errors: Counter[str] = Counter()
    tlog_errors: Counter[str] = Counter()
    failures: Counter[str] = Counter()
    failure_samples: list[str] = []
    measurements = 0
    slowest_s = 0.0
    t0 = time.perf_counter()
    for i in range(args.streams):
        data = mutate(rng, frames)
        s0 = time.perf_counter()
        signal.setitimer(signal.ITIMER_REAL, WATCHDOG_S)
        try:
            lenient = MavlinkDecoder()
            measurements += feed_chunks(lenient, data, rng)
            lenient_errors.update(lenient.error_counts)
            strict = MavlinkDecoder(strict=True)
            try:
                feed_chunks(strict, data, rng)
            except MavlinkError as exc:
                strict_errors[type(exc).__name__] += 1
            if i % 10 == 0:
                for _, frame in iter_tlog(b"\x00\x05\x73\x9a\x7e\x2c\x41\x00" + data,
                                          lambda e: tlog_errors.update([type(e).__name__])):
                    if lenient.decode_frame(frame) is None:
                        tlog_errors["MavlinkFrameError (decode)"] += 1
        except Hang:
            failures["hang"] += 1
            failure_samples.append(data.hex()[:200])
        except Exception as exc:  # the point of the fuzz: anything untyped is a failure, recorded
            failures[type(exc).__name__] += 1
            if len(failure_samples) < 5:
                failure_samples.append(f"{type(exc).__name__}: {exc} | {data.hex()[:200]}\n{traceback.format_exc()}")
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        slowest_s = max(slowest_s, time.perf_counter() - s0)
    wall = time.perf_counter() - t0
    print(json.dumps({
        "streams": args.streams, "seed": args.seed, "seed_frames": len(frames), "wall_s": round(wall, 2),
        "streams_per_s": round(args.streams / wall, 1), "slowest_stream_ms": round(slowest_s * 1e3, 2),
        "measurements_decoded": measurements,
        "lenient_typed_errors": dict(lenient_errors), "strict_typed_errors_raised": dict(strict_errors),
        "tlog_typed_errors": dict(tlog_errors),
        "untyped_failures": dict(failures), "failure_samples": failure_samples,
    }, indent=2))


if __name__ == "__main__":
    main()
