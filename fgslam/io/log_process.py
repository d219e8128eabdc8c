"""The log writer process of :class:`fgslam.online.recorder.Recorder` (its child side; a light module: the spawned
child imports only this and :mod:`fgslam.io.logformat`, not the estimator).

The parent sends batches of ``(sensor index, t_ns, values, frame)`` items through a pipe; a frame's image is in
the shared-memory ring at ``frame = (offset, shape, dtype, end, None)`` (or, when no ring could be made, in the item:
``(0, shape, dtype, end, image)``; ``end`` counts the bytes either way), or, for a frame read from a PNG file as it
is, ``values`` is that file's path and ``frame`` None: the file is copied (no decoding, no encoding). The child
writes them in order with a :class:`~fgslam.io.logformat.LogWriter` and keeps its counts in a shared int64
header (:data:`H_CONSUMED`: the ring's bytes it is done with; items processed; items lost; rows written per
sensor), so that the parent knows them even if the child dies.
"""

from __future__ import annotations

import multiprocessing.connection
import os
import signal
import time
from multiprocessing import shared_memory
from pathlib import Path
from typing import Any

import numpy as np

from fgslam.errors import LogFormatError
from fgslam.types import Measurement, Sensor

# the writer's scheduling priority below the run's: it is a background job with a buffer, the estimator is not (on a
# busy machine the frames wait in the buffer, and are stored without deflate, instead of the estimator dropping them)
WRITER_NICE = 10
# bad records reported one by one at most (the rest only counted in log_rows_lost): the replies must not fill the pipe
WARNINGS_MAX = 20

SENSORS = tuple(Sensor)
# the shared counters (int64): bytes of the ring consumed (child), handed out (parent), items processed, items lost,
# frames stored without deflate, then rows per sensor
H_CONSUMED, H_HEAD, H_PROCESSED, H_LOST, H_FAST, H_ROWS = 0, 1, 2, 3, 4, 5
HEADER_LEN = H_ROWS + len(SENSORS)
# above this share of the frame buffer in use, a frame is stored without deflate (PNG level 0: 8.5 against 9.6 ms for
# a 640x360 BGR frame at level 1 with the Up filter, for 3x the bytes) so that a writer short of CPU catches up
# before frames must be left out
FAST_ABOVE = 0.5


# -- the child ---------------------------------------------------------------------------------------------------
def child_main(conn: multiprocessing.connection.Connection, path: str, meta: Any, ring_name: str | None,
               header_name: str, ring_bytes: int) -> None:
    """The writer process: items in order from the pipe to the LogWriter, until ``close`` or the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if hasattr(signal, "SIGXFSZ"):
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a file-size limit fails the write (EFBIG), not the process
    if WRITER_NICE and hasattr(os, "nice"):
        try:
            os.nice(WRITER_NICE)
        except OSError:
            pass
    import cv2

    cv2.setNumThreads(1)
    ring = shared_memory.SharedMemory(name=ring_name) if ring_name is not None else None
    header_shm = shared_memory.SharedMemory(name=header_name)
    header = np.ndarray((HEADER_LEN,), np.int64, buffer=header_shm.buf)
    try:
        _child_serve(conn, Path(path), meta, ring, header, ring_bytes)
    finally:
        del header
        if ring is not None:
            ring.close()
        header_shm.close()


def _child_serve(conn: multiprocessing.connection.Connection, path: Path, meta: Any,
                 ring: shared_memory.SharedMemory | None, header: np.ndarray, ring_bytes: int) -> None:
    from fgslam.io.logformat import LogWriter
    from fgslam.types import CameraFrame

    failed = False
    warnings = 0
    writer: Any = LogWriter(path, meta, overwrite=True)  # the parent has checked and made the folder
    png_compression = writer.png_compression
    ring_arr = np.ndarray((ring.size,), np.uint8, buffer=ring.buf) if ring is not None else None

    def fail(exc: BaseException, what: str) -> None:
        nonlocal failed
        failed = True
        conn.send(("error", f"{path}: recording stopped ({what}): {type(exc).__name__}: {exc}"))

    try:
        while True:
            try:
                op, payload = conn.recv()
            except (EOFError, OSError):
                op, payload = "close", None  # the parent is gone: close the log with what it has
            if op == "batch":
                for item in payload:
                    si, t_ns, values, frame = item
                    sensor = SENSORS[si]
                    try:
                        if failed:
                            header[H_LOST] += 1
                            continue
                        if frame is not None:  # (offset, shape, dtype, end, image): the image in the ring, or here
                            off, shape, dtype, _, image = frame
                            if image is None:
                                assert ring_arr is not None
                                n = int(np.prod(shape)) * np.dtype(dtype).itemsize
                                image = ring_arr[off:off + n].view(np.dtype(dtype)).reshape(shape)
                            m = Measurement(t_ns, sensor, CameraFrame(image, "cam0"))  # type: ignore[arg-type]
                            fast = int(header[H_HEAD]) - int(header[H_CONSUMED]) > FAST_ABOVE * ring_bytes
                            writer.png_compression = 0 if fast else png_compression
                            header[H_FAST] += int(fast)
                        elif sensor is Sensor.CAMERA:  # values: the PNG file to copy, or None (the row only)
                            m = Measurement(t_ns, sensor, CameraFrame(None, "cam0", values))  # type: ignore[arg-type]
                        else:
                            m = Measurement(t_ns, sensor, values)
                        try:
                            writer.write(m)
                            header[H_ROWS + si] += 1
                        except (OSError, LogFormatError) as exc:
                            header[H_LOST] += 1
                            fail(exc, f"{sensor.value} at t_ns={t_ns}")
                        except Exception as exc:  # noqa: BLE001 - a bad record must not stop the recording of the rest
                            header[H_LOST] += 1
                            warnings += 1
                            if warnings <= WARNINGS_MAX:  # the replies must not fill the pipe
                                conn.send(("warning", f"log: {sensor.value} at t_ns={t_ns} not recorded: {exc}"))
                    finally:
                        if frame is not None:
                            header[H_CONSUMED] = frame[3]  # the ring's bytes up to the end of this frame are free
                        header[H_PROCESSED] += 1
            elif op == "discard":  # the run did not start: nothing written, no meta.yaml
                return
            elif op == "sync":
                conn.send(("synced", payload))
            elif op == "close":
                meta_update = payload
                if meta_update is not None:
                    writer.meta.rates_hz = meta_update["rates_hz"]
                    writer.meta.extra.update(meta_update["extra"])
                err: str | None = None
                try:
                    writer.close()
                except (OSError, LogFormatError) as exc:
                    err = f"{path}: recording stopped (closing the log): {type(exc).__name__}: {exc}"
                try:
                    conn.send(("closed", (err, time.process_time())))
                except (OSError, ValueError):
                    pass
                return
    except (EOFError, OSError, BrokenPipeError):
        try:
            writer.close()
        except (OSError, LogFormatError):
            pass



__all__ = ["FAST_ABOVE", "HEADER_LEN", "H_CONSUMED", "H_FAST", "H_HEAD", "H_LOST", "H_PROCESSED", "H_ROWS", "SENSORS",
           "WARNINGS_MAX", "child_main"]
