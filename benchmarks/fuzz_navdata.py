"""Fuzz the navdata decoder: mutated, truncated and random datagrams must raise only typed NavdataErrors.

Prints counts by outcome (decoded / error type) as JSON. Any other exception is a bug and is counted under
``unexpected`` with its first traceback printed; the exit code is 1 then.

Usage: python3 benchmarks/fuzz_navdata.py [--n 100000] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from collections import Counter
from pathlib import Path

import numpy as np

from fgslam.drivers.ardrone.navdata import (
    decode_navdata,
    encode_navdata,
    navdata_checksum,
    packet_measurements,
    packet_to_options,
)
from fgslam.errors import NavdataError

REAL = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "ardrone_navdata_packets" / "navdata.bin"


def _fix_checksum(buf: bytearray) -> bytearray:
    """Recompute the trailing checksum so mutations reach the option parser."""
    if len(buf) >= 8:
        buf[-4:] = navdata_checksum(buf[:-8]).to_bytes(4, "little")
    return buf


def mutate(rng: np.random.Generator, seed_packets: list[bytes]) -> bytes:
    base = bytearray(seed_packets[int(rng.integers(len(seed_packets)))])
    kind = int(rng.integers(6))
    if kind == 0:  # flip bytes
        for _ in range(int(rng.integers(1, 8))):
            base[int(rng.integers(len(base)))] = int(rng.integers(256))
    elif kind == 1:  # flip bytes, checksum repaired
        for _ in range(int(rng.integers(1, 8))):
            base[int(rng.integers(len(base)))] = int(rng.integers(256))
        _fix_checksum(base)
    elif kind == 2:  # truncate
        base = base[: int(rng.integers(len(base)))]
    elif kind == 3:  # random bytes after a valid magic
        base = bytearray(base[:4]) + bytearray(rng.integers(0, 256, int(rng.integers(0, 3000)), dtype=np.uint8))
    elif kind == 4:  # corrupt an option size, checksum repaired
        off = 16 + 2 * int(rng.integers(0, 40))
        if off + 2 <= len(base):
            base[off:off + 2] = int(rng.integers(0, 65536)).to_bytes(2, "little")
        _fix_checksum(base)
    else:  # pure random
        base = bytearray(rng.integers(0, 256, int(rng.integers(0, 2200)), dtype=np.uint8))
    return bytes(base)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    seeds: list[bytes] = []
    if REAL.is_file():
        real = REAL.read_bytes()
        seeds.append(real)
        pkt = decode_navdata(real)
        seeds.append(encode_navdata(pkt.drone_state, pkt.sequence, packet_to_options(pkt)[:1]))
    seeds.append(encode_navdata(0, 1, [("demo", {"vx": 10.0}), ("time", {"time": 5})]))
    outcomes: Counter[str] = Counter()
    worst_ms = 0.0
    first_bug: str | None = None
    t0 = time.perf_counter()
    for _ in range(args.n):
        data = mutate(rng, seeds)
        t1 = time.perf_counter()
        try:
            p = decode_navdata(data)
            packet_measurements(p, 0)
            p.to_json()
            outcomes["decoded"] += 1
        except NavdataError as exc:
            outcomes[type(exc).__name__] += 1
        except Exception:  # the fuzzer's job is to find these
            outcomes["unexpected"] += 1
            if first_bug is None:
                first_bug = traceback.format_exc()
        worst_ms = max(worst_ms, (time.perf_counter() - t1) * 1e3)
    result = {"packets": args.n, "seed": args.seed, "outcomes": dict(outcomes.most_common()),
              "wall_s": round(time.perf_counter() - t0, 2), "worst_packet_ms": round(worst_ms, 3)}
    print(json.dumps(result, indent=2))
    if first_bug:
        print(first_bug, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
