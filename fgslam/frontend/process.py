"""The visual front-end in a child process, so that tracking and the smoother run on two cores.

``FrontendProcess(camera, T_body_cam, config, target_image)`` owns a :class:`~fgslam.frontend.frontend.Frontend` in
a child process (the ``spawn`` start method: the parent has gtsam and OpenCV loaded, a forked copy of their thread
pools is not safe) and exposes its methods. ``track`` is split in two: :meth:`FrontendProcess.submit` sends a frame
and returns at once, :meth:`FrontendProcess.result` waits for its ``FrameResult``; the caller works in between.

Up to ``frames_ahead`` frames may be in flight (submitted, their results not collected yet); results come back in
the order the frames were sent. Images go through shared-memory slots, one per frame in flight (the pipe carries
the slot's name): a 640x360 frame through the pipe costs several ms of blocked writes and wake-ups on a loaded
machine, the copy into a slot tens of µs. A slot is written again only after the result of the frame it held was
collected, and the child copies the image out before tracking it.

One pipe carries the requests, which the child serves strictly in order, one reply each. Requests whose reply
nobody waits for (``set_landmark_positions``, ``drop_tracks``) are *posted*: their replies are read, and their errors
raised, with the next reply that is waited for. The order of the requests alone decides what the child computes, so
a run is the same on a loaded or an idle machine.

Errors: an exception raised in the child comes back as the same type with the same message (the child's
traceback as a note); a child that dies or cannot start raises :class:`~fgslam.errors.FrontendProcessError`. The
child ignores SIGINT (the parent decides when to stop) and exits when its pipe closes; :meth:`close`, garbage
collection and interpreter exit stop it (asked, then terminated, then killed) and reap it.
"""

from __future__ import annotations

import collections
import importlib
import multiprocessing
import multiprocessing.connection
import os
import pickle
import signal
import socket
import time
import traceback
import weakref
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Any

import numpy as np

from fgslam.errors import FrontendProcessError
from fgslam.frontend.camera import CameraModel
from fgslam.frontend.config import FrontendConfig
from fgslam.frontend.frontend import FrameResult, PnpPose

# how long close() waits for the child to exit when asked, then after SIGTERM (s)
CLOSE_TIMEOUT_S = 2.0
# how long a reply may take before the child is declared hung (s): a frame takes tens of ms
REPLY_TIMEOUT_S = 120.0
# the parent's pipe send buffer asked for (bytes; the kernel caps it at net.core.wmem_max): posted map updates
# then do not block while the child is tracking
SEND_BUFFER_BYTES = 4 << 20
# frames in flight at most (frontend.process_frames_ahead is checked against it)
MAX_FRAMES_AHEAD = 16


@dataclass(frozen=True)
class _SharedImage:
    """An image in the shared-memory slot ``name``."""

    name: str
    shape: tuple[int, ...]
    dtype: str


def _positions_to_arrays(positions_m: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """A landmark dict as two arrays (ids (N,), positions (N, 3)): one buffer each through the pipe, not N."""
    ids = np.fromiter(positions_m.keys(), dtype=np.int64, count=len(positions_m))
    pos = (np.stack([np.asarray(p, dtype=float) for p in positions_m.values()]) if positions_m
           else np.zeros((0, 3)))
    return ids, pos


def _pack_error(exc: BaseException) -> tuple[Any, ...]:
    """An exception for the pipe: pickled when it survives a round trip, else its type's name, message and
    attributes (e.g. ``LogFormatError.line``)."""
    tb = "".join(traceback.format_exception(exc))
    blob: bytes | None
    try:
        blob = pickle.dumps(exc)
        pickle.loads(blob)  # e.g. an __init__ with extra arguments does not unpickle
    except Exception:  # noqa: BLE001 - the fallback below carries type and message
        blob = None
    try:
        attrs: dict[str, Any] = pickle.loads(pickle.dumps(dict(vars(exc))))
    except Exception:  # noqa: BLE001 - type and message still go
        attrs = {}
    return type(exc).__module__, type(exc).__qualname__, str(exc), tb, blob, attrs


def _unpack_error(packed: tuple[Any, ...]) -> BaseException:
    """The child's exception in the parent: the same type and message, the child's traceback as a note."""
    module, qualname, message, tb, blob, attrs = packed
    exc: BaseException | None = None
    if blob is not None:
        try:
            exc = pickle.loads(blob)
        except Exception:  # noqa: BLE001 - rebuilt from the name below
            exc = None
    if exc is None:
        try:
            cls: Any = importlib.import_module(module)
            for part in qualname.split("."):
                cls = getattr(cls, part)
            if not (isinstance(cls, type) and issubclass(cls, Exception)):
                raise TypeError(qualname)
            exc = cls.__new__(cls)
            exc.args = (message,)
            vars(exc).update(attrs)
        except Exception:  # noqa: BLE001 - an unknown type: named in a typed error
            exc = FrontendProcessError(f"the front-end process raised {qualname}: {message}")
    exc.add_note("raised in the front-end process:\n" + tb.rstrip())
    return exc


class _ImageSlots:
    """The child's side of the shared-memory slot: the image, copied out (the front-end keeps it as the previous
    frame, the parent writes the next one there)."""

    def __init__(self) -> None:
        self._shm: dict[str, shared_memory.SharedMemory] = {}

    def get(self, image: Any) -> Any:
        if not isinstance(image, _SharedImage):
            return image
        seg = self._shm.get(image.name)
        if seg is None:
            if len(self._shm) >= 2 * MAX_FRAMES_AHEAD:  # slots the parent replaced (bigger images): let them go
                self.close()
            seg = self._shm[image.name] = shared_memory.SharedMemory(name=image.name)
        return np.ndarray(image.shape, np.dtype(image.dtype), buffer=seg.buf).copy()

    def close(self) -> None:
        for seg in self._shm.values():
            seg.close()
        self._shm.clear()


def _serve(conn: multiprocessing.connection.Connection, args: tuple[Any, ...]) -> None:
    """The child: build the front-end, then serve requests in order until ``close`` or the pipe closes."""
    slots = _ImageSlots()
    try:
        _serve_requests(conn, args, slots)
    finally:
        slots.close()


def _serve_requests(conn: multiprocessing.connection.Connection, args: tuple[Any, ...], slots: _ImageSlots) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import cv2

    from fgslam.frontend.frontend import Frontend

    cv2.setNumThreads(1)  # one core for the front-end, the other for the smoother (no oversubscription)

    frontend: Any = None
    while True:
        try:
            op, payload = conn.recv()
        except (EOFError, OSError):
            return  # the parent is gone
        if op == "close":
            return
        try:
            if op == "init":
                frontend = Frontend(*args)
                value: Any = None
            elif op == "track":
                t_ns, image, pred, alt = payload
                value = frontend.track(t_ns, slots.get(image), pred, alt)
            elif op == "relocalise_in_map":
                t_ns, image, min_inliers = payload
                value = frontend.relocalise_in_map(t_ns, slots.get(image), min_inliers)
            elif op == "set_landmark_positions":
                ids, pos, keep_method = payload
                value = frontend.set_landmark_positions(dict(zip(ids.tolist(), pos, strict=True)),
                                                        keep_method=keep_method)
            elif op == "get":
                value = getattr(frontend, payload[0])
            elif op == "snapshot":
                value = _Snapshot.of(frontend)
            else:  # a method by name: seed_map, drop_tracks, landmark_descriptors
                value = getattr(frontend, op)(*payload)
            reply: tuple[Any, ...] = ("ok", value)
        except Exception as exc:  # noqa: BLE001 - every error goes back to the parent, typed
            reply = ("err", _pack_error(exc))
        try:
            conn.send(reply)
        except (EOFError, OSError):
            return


class _Snapshot:
    """What a closed :class:`FrontendProcess` still answers: the front-end's final map and counts."""

    def __init__(self, landmarks: dict[int, np.ndarray], descriptors: dict[int, np.ndarray], empty_desc: np.ndarray,
                 keyframes: list[Any], loop_merged_tracks: int, forgotten_landmarks: int) -> None:
        self.landmarks = landmarks
        self.descriptors = descriptors
        self.empty_desc = empty_desc
        self.keyframes = keyframes
        self.loop_merged_tracks = loop_merged_tracks
        self.forgotten_landmarks = forgotten_landmarks

    @classmethod
    def of(cls, fe: Any) -> _Snapshot:
        ids = np.fromiter(fe.landmarks.keys(), dtype=np.int64)
        desc = fe.landmark_descriptors(ids)
        return cls(fe.landmarks, dict(zip(ids.tolist(), desc, strict=True)), desc[:0].copy(), fe.keyframes,
                   fe.loop_merged_tracks, fe.forgotten_landmarks)

    def landmark_descriptors(self, ids: np.ndarray) -> np.ndarray:
        rows = [self.descriptors[int(i)] for i in np.asarray(ids).tolist()]
        return np.stack(rows) if rows else self.empty_desc.copy()


def _stop_child(proc: Any, conn: multiprocessing.connection.Connection,
                shm: list[shared_memory.SharedMemory]) -> None:
    """Ask the child to exit, then terminate, then kill it; reap it (no zombie); close the pipe, free the slot."""
    if proc.is_alive():
        try:
            conn.send(("close", None))
        except (OSError, ValueError):
            pass
        proc.join(CLOSE_TIMEOUT_S)
    if proc.is_alive():
        proc.terminate()
        proc.join(CLOSE_TIMEOUT_S)
    if proc.is_alive():
        proc.kill()
    proc.join()
    conn.close()
    for seg in shm:
        seg.close()
        seg.unlink()
    shm.clear()


class FrontendProcess:
    """A :class:`~fgslam.frontend.frontend.Frontend` in a child process (see the module docstring).

    The constructor starts the child (its start-up, about a second of imports, overlaps the caller's work until
    the first reply is needed). Up to ``frames_ahead`` frames are in flight: :meth:`submit`, then :meth:`result`
    for the oldest.
    """

    def __init__(self, camera: CameraModel, T_body_cam: np.ndarray, config: FrontendConfig | None = None,
                 target_image: np.ndarray | None = None, frames_ahead: int = 1) -> None:
        self.config = config or FrontendConfig()
        if not 1 <= int(frames_ahead) <= MAX_FRAMES_AHEAD:
            raise ValueError(f"frames_ahead: must be in 1..{MAX_FRAMES_AHEAD}, got {frames_ahead}")
        self.frames_ahead = int(frames_ahead)
        ctx = multiprocessing.get_context("spawn")
        self._conn, child_conn = ctx.Pipe(duplex=True)
        args = (camera, np.asarray(T_body_cam, dtype=float), self.config, target_image)
        self._proc = ctx.Process(target=_serve, args=(child_conn, args), name="fgslam-frontend", daemon=True)
        try:
            self._proc.start()
        except Exception as exc:
            raise FrontendProcessError(f"the front-end process could not start: {type(exc).__name__}: {exc}") from exc
        child_conn.close()
        try:
            with socket.socket(fileno=os.dup(self._conn.fileno())) as sock:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
        except OSError:
            pass  # the default buffer: posted updates may wait for the child, nothing else changes
        self._shm: list[shared_memory.SharedMemory] = []  # the image slots' segments (the finalizer frees them)
        self._slots: list[shared_memory.SharedMemory | None] = [None] * self.frames_ahead
        self._submitted = 0
        self._finalizer = weakref.finalize(self, _stop_child, self._proc, self._conn, self._shm)
        self.send_s = 0.0  # time spent sending requests (blocked writes included)
        self._pending: collections.deque[str] = collections.deque()  # ops sent whose replies are unread
        self._ready_replies: collections.deque[tuple[str, Any]] = collections.deque()  # read, not yet consumed
        self._in_flight = 0  # frames submitted whose results are not collected
        self._closed = False
        self._final: _Snapshot | None = None  # the front-end's final map, read at close()
        self._post("init")

    # -- the protocol ------------------------------------------------------------------------------------
    @property
    def pid(self) -> int | None:
        """The child's process id."""
        return self._proc.pid

    def _died(self) -> FrontendProcessError:
        self._proc.join(0.5)
        code = self._proc.exitcode
        if code is None:
            how = "stopped answering"
        elif code < 0:
            try:
                how = f"was killed by {signal.Signals(-code).name}"
            except ValueError:
                how = f"was killed by signal {-code}"
        else:
            how = f"exited with code {code}"
        pid = self._proc.pid
        self._closed, self._in_flight = True, 0
        self._pending.clear()
        self._ready_replies.clear()
        self._finalizer()
        return FrontendProcessError(f"the front-end process (pid {pid}) {how}")

    def _send(self, op: str, payload: Any = None) -> None:
        if self._closed:
            raise FrontendProcessError("the front-end process is closed")
        t0 = time.perf_counter()
        try:
            self._conn.send((op, payload))
        except (OSError, ValueError) as exc:
            raise self._died() from exc
        finally:
            self.send_s += time.perf_counter() - t0
        self._pending.append(op)

    def _share(self, image: Any, slot: int = 0) -> Any:
        """Copy an image into slot ``slot`` (a bigger one when it does not fit); only when no frame in flight
        uses that slot. What is no plain array goes through the pipe as it is (the front-end rejects it, typed)."""
        if not isinstance(image, np.ndarray) or image.dtype.hasobject:
            return image
        image = np.ascontiguousarray(image)
        seg = self._slots[slot]
        if seg is None or seg.size < image.nbytes:
            if seg is not None:  # the child lets its mapping go when it holds too many
                self._shm.remove(seg)
                seg.close()
                seg.unlink()
            seg = shared_memory.SharedMemory(create=True, size=max(int(image.nbytes), 1))
            self._shm.append(seg)
            self._slots[slot] = seg
        np.ndarray(image.shape, image.dtype, buffer=seg.buf)[...] = image
        return _SharedImage(seg.name, tuple(image.shape), image.dtype.str)

    def _post(self, op: str, payload: Any = None) -> None:
        """Send a request whose reply is read (and its error raised) with the next one waited for."""
        self._send(op, payload)

    def _recv_one(self) -> tuple[str, Any]:
        if self._ready_replies:  # read ahead by result_ready()
            self._pending.popleft()
            return self._ready_replies.popleft()
        ready = multiprocessing.connection.wait([self._conn, self._proc.sentinel], REPLY_TIMEOUT_S)
        if self._conn not in ready:
            raise self._died()
        try:
            reply = self._conn.recv()
        except (EOFError, OSError) as exc:
            raise self._died() from exc
        self._pending.popleft()
        return reply  # type: ignore[no-any-return]

    def _drain(self, until: int) -> Any:
        """Read replies up to the ``until``-th pending one (0-based); its value, or the first error among them."""
        first_error: BaseException | None = None
        value: Any = None
        for _ in range(until + 1):
            kind, v = self._recv_one()
            if kind == "err" and first_error is None:
                first_error = _unpack_error(v)
            value = v
        if first_error is not None:
            raise first_error
        return value

    def _call(self, op: str, *payload: Any) -> Any:
        if self._closed and self._final is not None and op in ("get", "landmark_descriptors"):
            # closed: the final map answers the read-only queries
            if op == "get":
                return getattr(self._final, payload[0])
            return self._final.landmark_descriptors(*payload)
        if self._in_flight:
            raise RuntimeError(f"{op}: a frame is in flight, collect it with result() first")
        self._send(op, payload)
        return self._drain(len(self._pending) - 1)

    # -- tracking ----------------------------------------------------------------------------------------
    @property
    def in_flight(self) -> int:
        """The frames submitted whose results are not collected (0 is false)."""
        return self._in_flight

    def submit(self, t_ns: int, image: np.ndarray, T_world_body_pred: np.ndarray | None = None,
               altitude_m: float | None = None) -> None:
        """Send one frame to be tracked (``Frontend.track``'s arguments); returns without waiting."""
        if self._in_flight >= self.frames_ahead:
            raise RuntimeError(f"submit: {self._in_flight} frames already in flight, collect one with result() first")
        slot = self._submitted % self.frames_ahead
        self._send("track", (t_ns, self._share(image, slot), T_world_body_pred, altitude_m))
        self._submitted += 1
        self._in_flight += 1

    def result_ready(self) -> bool:
        """True when the oldest frame in flight has been tracked: :meth:`result` then returns without waiting."""
        if not self._in_flight:
            return False
        try:
            while self._conn.poll(0):
                self._ready_replies.append(self._conn.recv())
        except (EOFError, OSError) as exc:
            raise self._died() from exc
        return len(self._ready_replies) > self._pending.index("track")

    def result(self) -> FrameResult:
        """Wait for the oldest submitted frame's result; raises what ``Frontend.track`` raised (e.g.
        FrontendError)."""
        if not self._in_flight:
            raise RuntimeError("result: no frame in flight")
        self._in_flight -= 1
        return self._drain(self._pending.index("track"))  # type: ignore[no-any-return]

    def track(self, t_ns: int, image: np.ndarray, T_world_body_pred: np.ndarray | None = None,
              altitude_m: float | None = None) -> FrameResult:
        """``submit`` then ``result``: a drop-in for ``Frontend.track``."""
        self.submit(t_ns, image, T_world_body_pred, altitude_m)
        return self.result()

    # -- the rest of the Frontend ------------------------------------------------------------------------
    def set_landmark_positions(self, positions_m: dict[int, np.ndarray], keep_method: bool = False) -> None:
        """Posted (no wait, and no count returned): applied before the next frame submitted after it (the frames
        already in flight are tracked without it)."""
        ids, pos = _positions_to_arrays(positions_m)
        self._post("set_landmark_positions", (ids, pos, bool(keep_method)))

    def drop_tracks(self) -> None:
        """Posted, like :meth:`set_landmark_positions`."""
        self._post("drop_tracks", ())

    def shift_landmarks_z(self, dz_m: float) -> None:
        """Posted, like :meth:`set_landmark_positions`."""
        self._post("shift_landmarks_z", (float(dz_m),))

    def seed_map(self, ids: np.ndarray, positions_m: np.ndarray, descriptors: np.ndarray) -> None:
        self._call("seed_map", ids, positions_m, descriptors)

    def relocalise_in_map(self, t_ns: int, image: np.ndarray, min_inliers: int) -> PnpPose | None:
        if self._in_flight:
            raise RuntimeError("relocalise_in_map: a frame is in flight, collect it with result() first")
        return self._call("relocalise_in_map", t_ns, self._share(image), min_inliers)  # type: ignore[no-any-return]

    def landmark_descriptors(self, ids: np.ndarray) -> np.ndarray:
        return self._call("landmark_descriptors", ids)  # type: ignore[no-any-return]

    def reset(self) -> None:
        """A fresh front-end in the same child (what ``Frontend(...)`` anew would be, without a second start-up)."""
        self._call("init")

    @property
    def landmarks(self) -> dict[int, np.ndarray]:
        return self._call("get", "landmarks")  # type: ignore[no-any-return]

    @property
    def keyframes(self) -> list[Any]:
        return self._call("get", "keyframes")  # type: ignore[no-any-return]

    @property
    def loop_merged_tracks(self) -> int:
        return self._call("get", "loop_merged_tracks")  # type: ignore[no-any-return]

    @property
    def forgotten_landmarks(self) -> int:
        return self._call("get", "forgotten_landmarks")  # type: ignore[no-any-return]

    @property
    def feature_type(self) -> str:
        """``orb`` or ``sift`` (from the config, no round trip)."""
        return self.config.features

    # -- lifetime ----------------------------------------------------------------------------------------
    def wait_ready(self) -> None:
        """Block until the child has built its front-end (raises its error if it could not)."""
        if self._pending and not self._in_flight:
            self._drain(len(self._pending) - 1)

    def close(self) -> None:
        """Read the front-end's final map (``landmarks``, ``landmark_descriptors``, the counts stay readable), then
        stop the child and reap it; idempotent. A frame still in flight is dropped."""
        if not self._closed and self._proc.is_alive():
            try:
                while self._in_flight:
                    self._in_flight -= 1
                    self._drain(self._pending.index("track"))
            except Exception:  # noqa: BLE001 - a dropped frame's error does not matter any more
                pass
            try:
                self._final = self._call("snapshot")
            except Exception:  # noqa: BLE001 - a child that cannot answer is stopped all the same
                self._final = None
        self._closed = True
        self._in_flight = 0
        self._pending.clear()
        self._ready_replies.clear()
        self._finalizer()

    def __enter__(self) -> FrontendProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
