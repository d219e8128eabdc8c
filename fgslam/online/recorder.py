"""The recorder: writes every raw measurement of an online run to ``RUN/log/`` in a child process of its own.

The driver (and camera) threads hand measurements to :meth:`Recorder.record`, which only copies: a frame's image
into a shared-memory ring (:data:`LOG_BUFFER_MB`), a sensor row into a list. A sender thread passes them in
batches through a pipe to a spawned child process that owns the :class:`~fgslam.io.logformat.LogWriter`: it encodes
the PNGs (or copies the file of a frame read from a PNG as it is: :func:`png_source`) and writes the files with a GIL
of its own, so an estimator that holds the parent's GIL (gtsam does, through a ~250 ms iSAM2 update) cannot starve
the recording. Sensor rows are never dropped (the caller waits when :data:`LOG_QUEUE_SIZE` rows are pending); a
frame of a live run is left out only when the ring is full (counted in ``log_frames_dropped``, one warning), a
recording waits instead.

A write failure (full disk, file-size limit) stops the recording, never the run: a
:class:`~fgslam.errors.LogWriteError` is logged and shown, and the rows that follow are counted as lost. A child
that dies is the same failure (its rows not confirmed written are counted lost); it never hangs the run. The
child ignores SIGINT and SIGTERM (the parent, which handles them, closes the log), and closes the log and exits
when its pipe closes (the parent gone); :meth:`Recorder.close` and interpreter exit stop and reap it.
"""

from __future__ import annotations

import atexit
import collections
import logging
import multiprocessing
import multiprocessing.connection
import signal
import threading
import time
import weakref
from collections.abc import Callable
from multiprocessing import shared_memory
from pathlib import Path
from typing import Any

import numpy as np

try:
    import resource
except ImportError:  # not POSIX
    resource = None  # type: ignore[assignment]

from fgslam.errors import LogWriteError
from fgslam.io.log_process import (
    H_CONSUMED,
    H_FAST,
    H_HEAD,
    H_LOST,
    H_PROCESSED,
    H_ROWS,
    HEADER_LEN,
    SENSORS,
    child_main,
)
from fgslam.types import Measurement, Sensor

log = logging.getLogger(__name__)

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# sensor rows waiting for the log writer (they are never dropped: the driver thread waits beyond this)
LOG_QUEUE_SIZE = 100_000
# shared memory for frames waiting for the log writer (MB): 6 s of the AR.Drone's 640x360 BGR video at 30 Hz
# (21 MB/s), a disk that stalls for seconds; a frame of a live run is left out only when it is full
LOG_BUFFER_MB = 128.0
# rows per message to the writer process (one pickle and one pipe write for many rows)
BATCH_MAX = 512
# how long stop()/close() wait for the writer process without it making progress before it is declared hung (s)
PROGRESS_TIMEOUT_S = 30.0
# how long the writer process has to exit when asked, then after SIGKILL (s)
EXIT_TIMEOUT_S = 5.0

_SENSOR_INDEX = {s: i for i, s in enumerate(SENSORS)}


# -- the parent --------------------------------------------------------------------------------------------------
def _stop_child(proc: Any, conn: multiprocessing.connection.Connection,
                shm: list[shared_memory.SharedMemory]) -> None:
    """Close the pipe (the child closes the log and exits), then SIGKILL if it does not; reap it; free the memory."""
    try:
        conn.close()
    except OSError:
        pass
    if proc.pid is not None:
        proc.join(EXIT_TIMEOUT_S)
        if proc.is_alive():
            proc.kill()
            proc.join(EXIT_TIMEOUT_S)
    for seg in shm:
        try:
            seg.close()
            seg.unlink()
        except (OSError, BufferError):
            pass
    shm.clear()


def png_source(frame: Any) -> str | None:
    """The file a camera frame's image was read from, when storing that file is storing the image: a PNG whose
    header has the image's size and layout (8-bit gray for (H, W), 8-bit RGB for (H, W, 3)); a driver that edits
    pixels in place must drop ``path``. None otherwise (no file, another format, a frame converted after reading,
    e.g. to gray), and the image is encoded instead."""
    path, image = getattr(frame, "path", None), getattr(frame, "image", None)
    if not isinstance(path, str) or not path.lower().endswith(".png") or not isinstance(image, np.ndarray) or \
            image.dtype != np.uint8:
        return None
    try:
        with open(path, "rb") as f:
            head = f.read(26)
    except OSError:
        return None
    if len(head) < 26 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        return None
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    depth, colour = head[24], head[25]
    layout = {0: (height, width), 2: (height, width, 3)}.get(colour) if depth == 8 else None
    return path if layout == image.shape else None


class Recorder:
    """The ``RUN/log`` writer of a run: :class:`~fgslam.io.logformat.LogWriter` in a child process.

    ``live``: the source is a live vehicle (frames may be left out when the frame buffer is full); ``status``
    receives the failure line; ``aborted()`` tells a waiting :meth:`record` that the run has failed;
    ``buffer_mb``: the shared memory for frames (:data:`LOG_BUFFER_MB`).
    """

    def __init__(self, path: Path, meta: Any, overwrite: bool, live: bool,
                 status: Callable[[str], None], aborted: Callable[[], bool], buffer_mb: float = LOG_BUFFER_MB) -> None:
        self.path = Path(path)
        self.meta = meta
        self.live = live
        self._status = status
        self._aborted = aborted
        self.buffer_bytes = max(int(buffer_mb * 1e6), 1)
        self._t_start = time.perf_counter()
        self.log_frames_dropped = 0
        self.frames_copied = 0  # frames stored by copying the PNG they were read from
        self.log_error: str | None = None
        self.log_error_at_s: float | None = None
        self._lost_here = 0  # rows lost in this process (after a failure, or never sent to a dead child)
        self._lock = threading.Condition()
        self._pending: collections.deque[tuple[int, int, Any, Any]] = collections.deque()
        self._head = 0  # ring bytes handed out (the child's consumed counter trails it)
        self.buffer_peak_bytes = 0  # the most of the ring in use at once
        self.writer_cpu_s: float | None = None  # the writer process's CPU time (from its close reply)
        self._sent = 0  # items sent to the child
        self._stopping = False
        self._closed = False
        self._sender: threading.Thread | None = None
        self._sync_seen = -1
        self._close_reply: tuple[bool, str | None] | None = None

        from fgslam.io.logformat import LogWriter

        try:
            # the folder is checked (exists, not empty) and made here, at once; the child writes into it
            LogWriter(self.path, meta, overwrite=overwrite)
        except OSError as exc:
            raise LogWriteError(f"{self.path}: cannot start the log: {exc}") from exc
        try:
            self._shm: list[shared_memory.SharedMemory] = [shared_memory.SharedMemory(create=True, size=HEADER_LEN * 8)]
        except OSError as exc:
            raise LogWriteError(f"{self.path}: cannot allocate the log writer's counters: {exc}") from exc
        self._ring: np.ndarray | None = None
        ring_name: str | None = None
        fsize = resource.getrlimit(resource.RLIMIT_FSIZE)[0] if resource is not None else -1
        if 0 <= fsize < self.buffer_bytes:  # shared memory is a file: the frames go through the pipe instead
            log.warning("log: a file-size limit (%d bytes) below the %g MB frame buffer: frames go to the writer "
                        "through its pipe", fsize, buffer_mb)
        else:
            try:
                ring = shared_memory.SharedMemory(create=True, size=self.buffer_bytes)
                self._shm.append(ring)
                self._ring, ring_name = np.ndarray((self.buffer_bytes,), np.uint8, buffer=ring.buf), ring.name
            except OSError as exc:
                log.warning("log: no %g MB of shared memory (%s): frames go to the writer through its pipe",
                            buffer_mb, exc)
        self._header: np.ndarray | None = np.ndarray((HEADER_LEN,), np.int64, buffer=self._shm[0].buf)
        self._header[:] = 0
        self._final_rows: dict[str, int] = {}
        self._final_lost = 0
        self._final_fast = 0
        ctx = multiprocessing.get_context("spawn")
        self._conn, child_conn = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(target=child_main, name="fgslam-log-writer", daemon=True,
                                 args=(child_conn, str(self.path), meta, ring_name, self._shm[0].name,
                                       self.buffer_bytes))
        self._finalizer = weakref.finalize(self, _stop_child, self._proc, self._conn, self._shm)
        # before multiprocessing's own exit handler (registered earlier, so run later), which would wait for a
        # child that ignores SIGTERM: the pipe closes, the child closes the log and exits
        atexit.register(self._finalizer)
        try:
            self._proc.start()
        except Exception as exc:
            self._finalizer()
            raise LogWriteError(f"{self.path}: the log writer process could not start: {exc}") from exc
        child_conn.close()

    @property
    def pid(self) -> int | None:
        """The writer process's id."""
        return self._proc.pid

    def child_alive(self) -> bool:
        return bool(self._proc.is_alive())

    # -- the measurements ----------------------------------------------------------------------------------
    def start(self, t_start: float) -> None:
        """Start the sender thread; failure times are reported from ``t_start`` (``time.perf_counter``)."""
        self._t_start = t_start
        self._sender = threading.Thread(target=self._send_loop, name="pipeline-log", daemon=True)
        self._sender.start()

    def record(self, m: Measurement) -> None:
        """Hand ``m`` to the writer (see the module docstring for what waits and what is left out)."""
        si = _SENSOR_INDEX[m.sensor]
        source = png_source(m.data) if m.sensor is Sensor.CAMERA else None  # a file read: not under the lock
        with self._lock:
            if self.log_error is not None or self._stopping:
                self._lost_here += 1
                return
            if m.sensor is Sensor.CAMERA:
                image = getattr(m.data, "image", None)
                if source is not None:  # a frame read from a PNG as it is (a log played back): copied, not encoded
                    self.frames_copied += 1
                    self._pending.append((si, int(m.t_ns), source, None))
                elif isinstance(image, np.ndarray) and not image.dtype.hasobject:
                    frame = self._reserve(np.ascontiguousarray(image))
                    if frame is None:
                        return  # left out (counted) or the run ended while waiting
                    self._pending.append((si, int(m.t_ns), None, frame))
                else:
                    self._pending.append((si, int(m.t_ns), None, None))
            else:
                while len(self._pending) >= LOG_QUEUE_SIZE:
                    if self.log_error is not None or self._aborted() or self._stopping:
                        self._lost_here += 1
                        return
                    self._lock.wait(0.1)
                self._pending.append((si, int(m.t_ns), tuple(m.data), None))
            self._lock.notify_all()

    def _reserve(self, image: np.ndarray) -> tuple[int, tuple[int, ...], str, int, np.ndarray | None] | None:
        """Copy ``image`` into the ring (lock held); None when a live run's ring is full (counted) or the run ends."""
        n = int(image.nbytes)
        shape, dtype = tuple(image.shape), image.dtype.str
        if n > self.buffer_bytes:
            self._left_out(f"a {n / 1e6:.1f} MB frame is larger than the log's {self.buffer_bytes / 1e6:g} MB "
                           "frame buffer")
            return None
        while True:
            start = self._head
            off = start % self.buffer_bytes
            if off + n > self.buffer_bytes:  # no wrap inside a frame: it starts at the ring's beginning
                start += self.buffer_bytes - off
                off = 0
            end = start + n
            assert self._header is not None
            if end - int(self._header[H_CONSUMED]) <= self.buffer_bytes:
                break
            if self.live:
                self._left_out(f"the log's {self.buffer_bytes / 1e6:g} MB frame buffer is full (the writer is "
                               "behind the video)")
                return None
            if self.log_error is not None or self._aborted() or self._stopping:
                self._lost_here += 1
                return None
            self._lock.wait(0.01)  # a recording waits for the writer
        carried: np.ndarray | None = None
        if self._ring is not None:
            self._ring[off:off + n] = image.reshape(-1).view(np.uint8)
        else:
            carried = image.copy()  # through the pipe: the caller may reuse its buffer before the sender pickles it
        self._head = end
        self._header[H_HEAD] = end
        self.buffer_peak_bytes = max(self.buffer_peak_bytes, end - int(self._header[H_CONSUMED]))
        return off, shape, dtype, end, carried

    def _left_out(self, why: str) -> None:
        if self.log_frames_dropped == 0:
            log.warning("log: %s: frames are left out of the recording (counted in log_frames_dropped)", why)
        self.log_frames_dropped += 1

    def _send_loop(self) -> None:
        """Batches to the child; the child's replies; the child's death noticed."""
        while True:
            with self._lock:
                while not self._pending and not self._stopping:
                    self._lock.wait(0.05)
                    if self._poll_replies():
                        break
                batch = [self._pending.popleft() for _ in range(min(BATCH_MAX, len(self._pending)))]
                done = self._stopping and not self._pending
                self._lock.notify_all()
            if batch:
                if self.log_error is not None:
                    with self._lock:
                        self._lost_here += len(batch)
                else:
                    try:
                        self._conn.send(("batch", batch))
                        self._sent += len(batch)
                    except (OSError, ValueError):
                        with self._lock:
                            self._lost_here += len(batch)
                            self._failed_child()
            with self._lock:
                self._poll_replies()
            if done:
                return

    def _poll_replies(self) -> bool:
        """Read the child's replies that are waiting (lock held); True if something changed."""
        changed = False
        try:
            while self._conn.poll(0):
                self._handle(self._conn.recv())
                changed = True
        except (EOFError, OSError, ValueError):
            self._failed_child()
            return True
        if self.log_error is None and not self._proc.is_alive() and not self._closed:
            self._failed_child()
            changed = True
        return changed

    def _handle(self, reply: tuple[str, Any]) -> None:
        kind, value = reply
        if kind == "error":
            self._failed(value)
        elif kind == "warning":
            log.warning("%s", value)
        elif kind == "synced":
            self._sync_seen = max(self._sync_seen, int(value))
        elif kind == "closed":
            err, self.writer_cpu_s = value
            self._close_reply = (True, err)
        self._lock.notify_all()

    def _death(self) -> str:
        self._proc.join(0.5)
        code = self._proc.exitcode
        if code is None:
            return f"the log writer process (pid {self._proc.pid}) stopped answering"
        if code < 0:
            try:
                return f"the log writer process (pid {self._proc.pid}) was killed by {signal.Signals(-code).name}"
            except ValueError:
                return f"the log writer process (pid {self._proc.pid}) was killed by signal {-code}"
        return f"the log writer process (pid {self._proc.pid}) exited with code {code}"

    def _failed_child(self) -> None:
        """The child is gone or cannot be reached (lock held): a log failure, its unconfirmed rows lost."""
        if self.log_error is None:
            self._failed(f"{self.path}: recording stopped: {self._death()}")
        self._lock.notify_all()

    def _failed(self, message: str) -> None:
        if self.log_error is not None:
            return
        err = LogWriteError(message)
        self.log_error = str(err)
        self.log_error_at_s = time.perf_counter() - self._t_start
        log.error("%s; estimation continues", err)
        self._status(f"run: LOG WRITE FAILED - {err}; estimation continues")

    # -- the end -------------------------------------------------------------------------------------------
    def stop(self) -> None:
        """Write what was handed over (everything the sources gave before this) and end the sender thread."""
        with self._lock:
            self._stopping = True
            self._lock.notify_all()
        if self._sender is not None and self._sender.is_alive():
            self._sender.join()
        elif self._sender is None:  # never started: send what is pending here
            self._send_loop()
        if self.log_error is not None:
            return
        try:
            self._conn.send(("sync", self._sent))
        except (OSError, ValueError):
            with self._lock:
                self._failed_child()
            return
        self._wait(lambda: self._sync_seen >= self._sent, "the log's last rows")

    def _wait(self, done: Callable[[], bool], what: str) -> None:
        """Read replies until ``done()``, the child's death, or PROGRESS_TIMEOUT_S without progress."""
        progress, t_last = -1, time.monotonic()
        while True:
            with self._lock:
                if done() or self.log_error is not None and what != "closing the log":
                    return
                if self._close_reply is not None:
                    return
            ready = multiprocessing.connection.wait([self._conn, self._proc.sentinel], 0.2)
            with self._lock:
                if self._conn in ready:
                    try:
                        self._handle(self._conn.recv())
                    except (EOFError, OSError):
                        self._failed_child()
                        return
                elif self._proc.sentinel in ready:
                    self._failed_child()
                    return
                now_progress = int(self._header[H_PROCESSED]) if self._header is not None else progress
                if now_progress != progress:
                    progress, t_last = now_progress, time.monotonic()
                elif time.monotonic() - t_last > PROGRESS_TIMEOUT_S:
                    self._failed(f"{self.path}: recording stopped ({what}): the log writer process (pid "
                                 f"{self._proc.pid}) made no progress for {PROGRESS_TIMEOUT_S:g} s")
                    return

    def close(self, rates_hz: dict[str, float], recorded_s: float) -> None:
        """Close the log: its ``meta.yaml`` gets the measured stream rates, the length and any failure; the writer
        process is stopped and reaped (idempotent)."""
        if self._closed:
            return
        self.meta.rates_hz = rates_hz
        self.meta.extra["recorded_s"] = recorded_s
        if self._proc.is_alive():
            extra: dict[str, Any] = {"recorded_s": recorded_s}
            if self.log_error is not None:
                extra["log_error"] = self.log_error
            try:
                self._conn.send(("close", {"rates_hz": dict(rates_hz), "extra": extra}))
                self._wait(lambda: self._close_reply is not None, "closing the log")
            except (OSError, ValueError):
                with self._lock:
                    self._failed_child()
            if self._close_reply is not None and self._close_reply[1] is not None:
                with self._lock:
                    self._failed(self._close_reply[1])
        with self._lock:
            self._final_rows, self._final_lost = self.log_rows, self.log_rows_lost
            self._final_fast = int(self._header[H_FAST]) if self._header is not None else 0
            self._closed = True
            self._ring = self._header = None  # no view of the shared memory left: it can be freed
        self._finalizer()
        atexit.unregister(self._finalizer)

    def discard(self) -> None:
        """End the writer process without closing the log (a run that did not start: no meta.yaml is written)."""
        if self._closed:
            return
        try:
            self._conn.send(("discard", None))
        except (OSError, ValueError):
            pass
        with self._lock:
            self._final_rows, self._final_lost = self.log_rows, self.log_rows_lost
            self._closed = True
            self._ring = self._header = None
        self._finalizer()
        atexit.unregister(self._finalizer)

    # -- reporting ---------------------------------------------------------------------------------------
    @property
    def log_rows(self) -> dict[str, int]:
        """Rows written, per stream (counted by the writer process)."""
        header = self._header
        if header is None:  # closed: the figures read at close
            return dict(self._final_rows)
        return {s.value: int(header[H_ROWS + i]) for i, s in enumerate(SENSORS) if header[H_ROWS + i]}

    @property
    def log_rows_lost(self) -> int:
        """Rows handed over and not written: after a failure, and those a dead writer never confirmed."""
        header = self._header
        if header is None:
            return self._final_lost
        lost = self._lost_here + int(header[H_LOST])
        if self.log_error is not None and not self._proc.is_alive():
            lost += max(self._sent - int(header[H_PROCESSED]), 0)
        return lost

    @property
    def frames_uncompressed(self) -> int:
        """Frames the writer stored without deflate because it was behind (PNG level 0)."""
        header = self._header
        return self._final_fast if header is None else int(header[H_FAST])

    def status_suffix(self) -> str:
        """The status line's part about the log (empty while all is well)."""
        if self.log_error is not None:
            return f" | LOG FAILED ({self.log_rows_lost} rows lost)"
        if self.log_frames_dropped:
            return f" | log behind: {self.log_frames_dropped} frames not recorded"
        return ""

    def metrics(self) -> dict[str, Any]:
        """The log's figures for ``metrics.json``."""
        return {"log_ok": self.log_error is None, "log_error": self.log_error, "log_error_at_s": self.log_error_at_s,
                "log_rows_lost": self.log_rows_lost, "log_frames_dropped": self.log_frames_dropped,
                "log_rows": dict(self.log_rows), "log_buffer_peak_mb": self.buffer_peak_bytes / 1e6,
                "log_buffer_mb": self.buffer_bytes / 1e6, "log_writer_cpu_s": self.writer_cpu_s,
                "log_frames_uncompressed": self.frames_uncompressed,
                "log_frames_copied": self.frames_copied}


__all__ = ["LOG_BUFFER_MB", "LOG_QUEUE_SIZE", "Recorder", "png_source"]
