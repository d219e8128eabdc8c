"""PaVE ("Parrot Video Encapsulation") de-framing of the AR.Drone 2.0 TCP 5555 video stream, and H.264 decoding.

Each frame is a little-endian header starting with ``b"PaVE"`` whose ``header_size`` field says how long it is
(64 bytes on most firmwares, 68 on some), followed by ``payload_size`` bytes of H.264 Annex-B data. Header
fields used here: version, codec (4 = H.264), encoded and display sizes, frame number, ``timestamp_ms`` (the
drone clock, milliseconds) and frame type (1 IDR, 2 I, 3 P). :class:`PaveDeframer` accepts the TCP stream in
arbitrary chunks and re-synchronises on the next ``PaVE`` signature after garbage.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from typing import Any, NamedTuple

import numpy as np

from fgslam.errors import PaveError

PAVE_SIGNATURE = b"PaVE"
PAVE_MIN_HEADER = 64
PAVE_MAX_PAYLOAD = 4 * 1024 * 1024
CODEC_H264 = 4
FRAME_TYPES = {0: "unknown", 1: "IDR", 2: "I", 3: "P", 4: "headers"}
FRAME_IDR = 1
FRAME_P = 3
# signature, version, codec, header_size, payload_size, encoded w/h, display w/h, frame_number, timestamp,
# total_chunks, chunk_index, frame_type, control, stream_byte_position lw/uw, stream_id, total_slices,
# slice_index, header1_size, header2_size, reserved2[2], advertised_size, reserved3[12]
_HEADER = struct.Struct("<4sBBHIHHHHIIBBBBIIHBBBB2sI12s")
assert _HEADER.size == PAVE_MIN_HEADER


class PaveFrame(NamedTuple):
    """One de-framed video frame: the header fields and the H.264 payload."""

    version: int
    codec: int
    header_size: int
    encoded_width: int
    encoded_height: int
    display_width: int
    display_height: int
    frame_number: int
    timestamp_ms: int
    frame_type: int
    payload: bytes
    offset: int = 0

    @property
    def frame_type_name(self) -> str:
        return FRAME_TYPES.get(self.frame_type, f"unknown ({self.frame_type})")

    def info(self) -> dict[str, Any]:
        """JSON-able header summary (no payload)."""
        return {"frame_number": self.frame_number, "type": self.frame_type_name, "frame_type": self.frame_type,
                "size_bytes": len(self.payload), "timestamp_ms": self.timestamp_ms, "header_size": self.header_size,
                "version": self.version, "codec": self.codec, "offset": self.offset,
                "encoded": [self.encoded_width, self.encoded_height],
                "display": [self.display_width, self.display_height]}


def parse_pave_header(buf: bytes | bytearray | memoryview, offset: int = 0) -> tuple[PaveFrame, int]:
    """Header at ``offset`` (payload left empty) and the total frame length; :class:`PaveError` if malformed."""
    if len(buf) - offset < PAVE_MIN_HEADER:
        raise PaveError(f"PaVE header at byte {offset} is truncated ({len(buf) - offset} bytes)")
    f = _HEADER.unpack_from(buf, offset)
    if f[0] != PAVE_SIGNATURE:
        raise PaveError(f"no PaVE signature at byte {offset}")
    header_size, payload_size = f[3], f[4]
    if header_size < PAVE_MIN_HEADER or header_size > 256:
        raise PaveError(f"PaVE header at byte {offset}: header size {header_size} out of range")
    if payload_size > PAVE_MAX_PAYLOAD:
        raise PaveError(f"PaVE header at byte {offset}: payload size {payload_size} too large")
    frame = PaveFrame(version=f[1], codec=f[2], header_size=header_size, encoded_width=f[5], encoded_height=f[6],
                      display_width=f[7], display_height=f[8], frame_number=f[9], timestamp_ms=f[10],
                      frame_type=f[13], payload=b"", offset=offset)
    return frame, header_size + payload_size


def encode_pave(payload: bytes, frame_number: int, timestamp_ms: int, frame_type: int, width: int = 640,
                height: int = 360, header_size: int = PAVE_MIN_HEADER, version: int = 2) -> bytes:
    """A PaVE frame (header + payload) as the drone sends it; the encoded height is rounded up to 16."""
    if header_size < PAVE_MIN_HEADER:
        raise PaveError(f"header size {header_size} < {PAVE_MIN_HEADER}")
    enc_h = (height + 15) // 16 * 16
    enc_w = (width + 15) // 16 * 16
    head = _HEADER.pack(PAVE_SIGNATURE, version, CODEC_H264, header_size, len(payload), enc_w, enc_h, width, height,
                        frame_number & 0xFFFFFFFF, timestamp_ms & 0xFFFFFFFF, 1, 0, frame_type, 0, 0, 0, 0, 1, 0,
                        0, 0, b"\0\0", len(payload), bytes(12))
    return head + bytes(header_size - PAVE_MIN_HEADER) + payload


class PaveDeframer:
    """Incremental de-framer: :meth:`feed` bytes as they arrive, get the complete frames back.

    Bytes before a ``PaVE`` signature are skipped and counted in ``skipped_bytes``; a bad header is skipped
    past its signature (counted in ``bad_headers``).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._pos = 0
        self.skipped_bytes = 0
        self.bad_headers = 0

    def feed(self, data: bytes) -> list[PaveFrame]:
        self._buf += data
        out: list[PaveFrame] = []
        while True:
            idx = self._buf.find(PAVE_SIGNATURE, self._pos)
            if idx < 0:
                keep = max(self._pos, len(self._buf) - 3)
                self.skipped_bytes += keep - self._pos
                self._pos = keep
                break
            self.skipped_bytes += idx - self._pos
            self._pos = idx
            if len(self._buf) - idx < PAVE_MIN_HEADER:
                break
            try:
                head, total = parse_pave_header(self._buf, idx)
            except PaveError:
                self.bad_headers += 1
                self._pos = idx + 1
                continue
            if len(self._buf) - idx < total:
                break
            payload = bytes(self._buf[idx + head.header_size: idx + total])
            out.append(head._replace(payload=payload))
            self._pos = idx + total
        if self._pos > 1 << 16:
            del self._buf[: self._pos]
            self._pos = 0
        return out

    @property
    def pending_bytes(self) -> int:
        return len(self._buf) - self._pos


def iter_pave_frames(data: bytes) -> Iterator[PaveFrame]:
    """Every complete frame of a capture, strictly: :class:`PaveError` on garbage or a truncated frame."""
    off = 0
    n = len(data)
    while off < n:
        head, total = parse_pave_header(data, off)
        if off + total > n:
            raise PaveError(f"PaVE frame {head.frame_number} at byte {off} is truncated "
                            f"({n - off} of {total} bytes)")
        yield head._replace(payload=bytes(data[off + head.header_size: off + total]))
        off += total


class H264Decoder:
    """PyAV H.264 decoder of PaVE payloads; :meth:`decode` returns BGR pictures (H, W, 3) uint8, or with
    ``color=False`` the luma plane (H, W) uint8: what a gray front-end uses, without a YUV -> BGR -> gray round
    trip (and a third of the pixels for a log to write).

    Payloads before the first IDR frame cannot be decoded (no SPS/PPS yet); they return no picture and are
    counted in ``undecodable``.
    """

    def __init__(self, color: bool = True) -> None:
        import av

        self._av = av
        self._ctx = av.CodecContext.create("h264", "r")
        self._format = "bgr24" if color else "gray"
        self.undecodable = 0

    def decode(self, payload: bytes) -> list[np.ndarray]:
        try:
            frames = self._ctx.decode(self._av.Packet(payload))
        except self._av.error.FFmpegError:
            self.undecodable += 1
            return []
        pics = [f.to_ndarray(format=self._format) for f in frames]
        if not pics:
            self.undecodable += 1
        return pics

    def flush(self) -> list[np.ndarray]:
        try:
            return [f.to_ndarray(format=self._format) for f in self._ctx.decode(None)]
        except self._av.error.FFmpegError:
            return []


class H264Encoder:
    """PyAV H.264 encoder (libx264 if present, else FFmpeg's ``h264``) for the fake drone, low latency.

    :meth:`encode` takes a BGR or gray image and returns ``(payload, is_keyframe)`` for each packet out.
    """

    def __init__(self, width: int, height: int, rate_hz: float, gop: int = 15, bitrate: int = 1_500_000) -> None:
        import av

        self._av = av
        name = "libx264" if "libx264" in av.codecs_available else "h264"
        ctx = av.CodecContext.create(name, "w")
        ctx.width = width
        ctx.height = height
        ctx.pix_fmt = "yuv420p"
        ctx.bit_rate = bitrate
        ctx.gop_size = gop
        ctx.max_b_frames = 0
        from fractions import Fraction

        ctx.time_base = Fraction(1, max(1, int(round(rate_hz))))
        ctx.framerate = Fraction(max(1, int(round(rate_hz))), 1)
        if name == "libx264":
            ctx.options = {"preset": "ultrafast", "tune": "zerolatency", "repeat-headers": "1"}
        ctx.open()
        self._ctx = ctx
        self._pts = 0
        self.codec_name = name

    def encode(self, image: np.ndarray) -> list[tuple[bytes, bool]]:
        # a gray image goes in as the luma plane (PyAV adds flat chroma), not repeated into three channels
        frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(image),
                                                 format="bgr24" if image.ndim == 3 else "gray")
        frame.pts = self._pts
        self._pts += 1
        return [(bytes(p), bool(p.is_keyframe)) for p in self._ctx.encode(frame)]


__all__ = ["H264Decoder", "H264Encoder", "PaveDeframer", "PaveFrame", "encode_pave", "iter_pave_frames",
           "parse_pave_header"]
