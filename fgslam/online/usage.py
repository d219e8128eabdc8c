"""What a run costs the machine: process CPU time, per-core utilisation, resident memory (for ``metrics.json``).

The process CPU (user + system) comes from :func:`os.times`, which also counts child processes once they have
ended and been waited for (a front-end child process joined before the run ends is counted; one still running is
not). The per-core figures are read from ``/proc/stat`` and the resident memory from ``/proc/self/status``: Linux
only, ``None`` elsewhere (no psutil: it is not a dependency of fgslam).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

PROC_STAT = Path("/proc/stat")
PROC_SELF_STATUS = Path("/proc/self/status")


def process_cpu_s() -> float:
    """CPU time (user + system, s) of this process and of its ended, waited-for children."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def core_ticks() -> list[tuple[int, int]] | None:
    """``(busy, total)`` clock ticks of each core since boot, from ``/proc/stat``; None where it cannot be read."""
    try:
        lines = PROC_STAT.read_text().splitlines()
    except OSError:
        return None
    out: list[tuple[int, int]] = []
    for line in lines:
        name, *fields = line.split()
        if not (name.startswith("cpu") and name[3:].isdigit()):
            continue
        ticks = [int(f) for f in fields[:8]]  # user nice system idle iowait irq softirq steal
        idle = ticks[3] + ticks[4]
        out.append((sum(ticks) - idle, sum(ticks)))
    return out or None


def rss_mb() -> float | None:
    """Resident memory of this process (MB, from ``VmRSS``); None where ``/proc/self/status`` cannot be read."""
    return _status_mb("VmRSS:")


def peak_rss_mb() -> float | None:
    """Peak resident memory of this process so far (MB, from ``VmHWM``); None off Linux."""
    return _status_mb("VmHWM:")


def _status_mb(key: str) -> float | None:
    try:
        for line in PROC_SELF_STATUS.read_text().splitlines():
            if line.startswith(key):
                return int(line.split()[1]) / 1024.0  # kB
    except (OSError, ValueError, IndexError):
        return None
    return None


@dataclass(frozen=True)
class CpuSnapshot:
    """Wall clock, process CPU and per-core ticks at one moment; the difference of two is what a span cost."""

    wall_s: float
    cpu_s: float
    cores: list[tuple[int, int]] | None

    @classmethod
    def now(cls) -> CpuSnapshot:
        return cls(time.perf_counter(), process_cpu_s(), core_ticks())

    def since(self, start: CpuSnapshot) -> dict[str, float | list[float] | None]:
        """CPU figures from ``start`` to this snapshot: process CPU (s), as a fraction of the wall time (1.0 = one
        core busy all the time; up to the number of cores), and each core's busy fraction (the whole machine's,
        every process on it)."""
        wall_s = self.wall_s - start.wall_s
        cpu_s = self.cpu_s - start.cpu_s
        per_core: list[float] | None = None
        if self.cores is not None and start.cores is not None and len(self.cores) == len(start.cores):
            per_core = [(b1 - b0) / (t1 - t0) if t1 > t0 else 0.0
                        for (b0, t0), (b1, t1) in zip(start.cores, self.cores, strict=True)]
        return {"cpu_process_s": cpu_s, "cpu_utilisation": cpu_s / wall_s if wall_s > 0 else None,
                "cpu_per_core_utilisation": per_core}


__all__ = ["CpuSnapshot", "core_ticks", "peak_rss_mb", "process_cpu_s", "rss_mb"]
