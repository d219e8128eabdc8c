"""The estimator's input queues and the latency histogram of the online pipeline.

Sensor samples (navdata, IMU, altitude, attitude) go to a large ``queue.Queue`` (:data:`SENSOR_QUEUE_SIZE`) and
are never dropped: the reader blocks when it is full. Camera frames go to a :class:`FrameQueue` of
:data:`FRAME_QUEUE_SIZE` that drops the *oldest* frame when the estimator is behind (counted), or, for an unpaced
recording, makes the reader wait for room (:meth:`FrameQueue.put_wait`).
"""

from __future__ import annotations

import collections
import math
import threading
from collections.abc import Sequence

import numpy as np

from fgslam.types import Measurement

# frames waiting for the estimator; the oldest is dropped when a new one arrives and the queue is full
FRAME_QUEUE_SIZE = 2
# navdata / IMU / altitude / attitude waiting for the estimator; the driver thread blocks when it is full
SENSOR_QUEUE_SIZE = 100_000


class FrameQueue:
    """A bounded queue of ``(frame, arrival_s)`` that drops the oldest entry when full, counting drops."""

    def __init__(self, size: int = FRAME_QUEUE_SIZE) -> None:
        self._items: collections.deque[tuple[Measurement, float]] = collections.deque()
        self._size = size
        self._lock = threading.Lock()
        self._room = threading.Condition(self._lock)
        self.dropped = 0

    def put(self, item: tuple[Measurement, float]) -> None:
        with self._lock:
            if len(self._items) >= self._size:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)

    def put_wait(self, item: tuple[Measurement, float], timeout_s: float) -> bool:
        """Append without dropping: wait up to ``timeout_s`` for room; False (nothing appended) if none came."""
        with self._room:
            if len(self._items) >= self._size and \
                    not self._room.wait_for(lambda: len(self._items) < self._size, timeout_s):
                return False
            self._items.append(item)
            return True

    def peek(self) -> tuple[Measurement, float] | None:
        with self._lock:
            return self._items[0] if self._items else None

    def pop(self) -> tuple[Measurement, float]:
        with self._room:
            item = self._items.popleft()
            self._room.notify()
            return item

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)


class LatencyHistogram:
    """Latencies (ms) counted in log-spaced bins 1 % wide from 0.01 ms to 1000 s: constant memory over any flight.

    Percentiles are read to the bin's geometric centre (within 0.5 %); ``max_ms`` is exact.
    """

    LO_MS = 1e-2
    RATIO = 1.01
    N_BINS = int(math.ceil(math.log(1e8) / math.log(1.01)))

    def __init__(self) -> None:
        self.counts = np.zeros(self.N_BINS + 2, dtype=np.int64)
        self.n = 0
        self.max_ms = 0.0

    def add(self, ms: float) -> None:
        if ms <= self.LO_MS:
            i = 0
        else:
            i = min(int(math.log(ms / self.LO_MS) / math.log(self.RATIO)) + 1, self.N_BINS + 1)
        self.counts[i] += 1
        self.n += 1
        self.max_ms = max(self.max_ms, ms)

    def __len__(self) -> int:
        return self.n

    def percentile(self, q: float) -> float | None:
        """The ``q``-th percentile (0-100), or None without samples."""
        if self.n == 0:
            return None
        k = max(1, int(math.ceil(q / 100.0 * self.n)))
        i = int(np.searchsorted(np.cumsum(self.counts), k))
        if i == 0:
            return self.LO_MS
        return min(self.LO_MS * self.RATIO ** (i - 0.5), self.max_ms)


def percentile(values: Sequence[float] | LatencyHistogram, q: float) -> float | None:
    """The ``q``-th percentile of a histogram or a list (None when empty)."""
    if isinstance(values, LatencyHistogram):
        return values.percentile(q)
    return float(np.percentile(values, q)) if len(values) else None


__all__ = ["FRAME_QUEUE_SIZE", "SENSOR_QUEUE_SIZE", "FrameQueue", "LatencyHistogram", "percentile"]
