"""AR.Drone AT commands (UDP 5556): an encoder with increasing sequence numbers, and a parser for the fake drone.

Each command is ``AT*NAME=<seq>[,<arg>...]\\r``; floats are sent as the decimal of their IEEE-754 int32 bits
(``-0.8 -> -1085485875``), strings in double quotes. The drone ignores a command whose sequence number is not
above the last one it accepted, except 1, which resets its counter. The SDK sends commands every 30 ms
(:data:`AT_PERIOD_S`); without any command for 2 s the drone sets its COM watchdog bit and, when flying,
hovers. One UDP datagram holds at most 1024 bytes of commands.

Commands: REF (take-off / land / emergency toggle), PCMD (progressive command: roll, pitch, gaz, yaw in
[-1, 1]), FTRIM (flat trim), CONFIG (+ CONFIG_IDS, needed before CONFIG in multi-configuration mode), CTRL
(acknowledge a CONFIG), COMWDG (reset the communication watchdog).
"""

from __future__ import annotations

import re
import struct
from typing import NamedTuple

from fgslam.errors import DriverError

AT_PERIOD_S = 0.03
AT_MAX_DATAGRAM = 1024
REF_BASE = 0x11540000
REF_TAKEOFF = 1 << 9
REF_EMERGENCY = 1 << 8
PCMD_PROGRESSIVE = 1
CTRL_ACK_CONFIG = 5
CTRL_GET_CONFIG = 4
VIDEO_CHANNEL_FRONT = 0
VIDEO_CHANNEL_BOTTOM = 1


def float_to_int32_bits(value: float) -> int:
    """The signed int32 whose bits are the IEEE-754 single-precision ``value``."""
    return struct.unpack("<i", struct.pack("<f", float(value)))[0]


def int32_bits_to_float(bits: int) -> float:
    """Inverse of :func:`float_to_int32_bits`."""
    return struct.unpack("<f", struct.pack("<i", int(bits)))[0]


def _clamp_unit(v: float) -> float:
    return max(-1.0, min(1.0, float(v)))


class AtEncoder:
    """Builds AT command strings with a sequence number that increases by one per command (from ``start``)."""

    def __init__(self, start: int = 1) -> None:
        self.sequence = start - 1

    def _next(self) -> int:
        self.sequence += 1
        return self.sequence

    def _cmd(self, name: str, *args: str) -> bytes:
        fields = ",".join((str(self._next()), *args))
        return f"AT*{name}={fields}\r".encode("ascii")

    def ref(self, takeoff: bool = False, emergency: bool = False) -> bytes:
        """REF: take off (``takeoff=True``), land (``False``), or toggle the emergency state."""
        arg = REF_BASE | (REF_TAKEOFF if takeoff else 0) | (REF_EMERGENCY if emergency else 0)
        return self._cmd("REF", str(arg))

    def takeoff(self) -> bytes:
        return self.ref(takeoff=True)

    def land(self) -> bytes:
        return self.ref(takeoff=False)

    def emergency(self) -> bytes:
        return self.ref(emergency=True)

    def pcmd(self, roll: float = 0.0, pitch: float = 0.0, gaz: float = 0.0, yaw: float = 0.0,
             hover: bool = False) -> bytes:
        """PCMD: normalised tilts/speeds in [-1, 1] (clamped); ``hover=True`` sends flag 0 (auto hover)."""
        flag = 0 if hover else PCMD_PROGRESSIVE
        vals = (float_to_int32_bits(_clamp_unit(v)) for v in (roll, pitch, gaz, yaw))
        return self._cmd("PCMD", str(flag), *(str(v) for v in vals))

    def ftrim(self) -> bytes:
        return self._cmd("FTRIM")

    def config(self, key: str, value: str) -> bytes:
        for s in (key, value):
            if '"' in s or "\r" in s:
                raise DriverError(f"AT*CONFIG: {s!r} may not contain a quote or CR")
        return self._cmd("CONFIG", f'"{key}"', f'"{value}"')

    def config_ids(self, session_id: str, user_id: str, application_id: str) -> bytes:
        return self._cmd("CONFIG_IDS", f'"{session_id}"', f'"{user_id}"', f'"{application_id}"')

    def ctrl(self, mode: int = CTRL_ACK_CONFIG) -> bytes:
        return self._cmd("CTRL", str(int(mode)), "0")

    def comwdg(self) -> bytes:
        return self._cmd("COMWDG")


class AtCommand(NamedTuple):
    """One parsed AT command: name, sequence number and arguments (strings unquoted, numbers as int)."""

    name: str
    sequence: int
    args: tuple[int | str, ...]

    def float_arg(self, i: int) -> float:
        """Argument ``i`` read as a float sent as its int32 bits."""
        v = self.args[i]
        if not isinstance(v, int):
            raise DriverError(f"AT*{self.name}: argument {i} is not a number")
        return int32_bits_to_float(v)

    def to_json(self) -> dict[str, object]:
        d: dict[str, object] = {"name": self.name, "sequence": self.sequence, "args": list(self.args)}
        if self.name == "PCMD" and len(self.args) == 5:
            d["pcmd"] = {k: self.float_arg(i + 1) for i, k in enumerate(("roll", "pitch", "gaz", "yaw"))}
        return d


_AT_RE = re.compile(r"AT\*([A-Z_]+)=([^\r]*)\r?")


def _parse_args(text: str) -> list[int | str]:
    out: list[int | str] = []
    for m in re.finditer(r'"[^"]*"|[^,]+', text):
        tok = m.group(0)
        if tok.startswith('"'):
            out.append(tok[1:-1])
        else:
            try:
                out.append(int(tok))
            except ValueError:
                out.append(tok)
    return out


def parse_at(datagram: bytes) -> list[AtCommand]:
    """All commands of one AT datagram; malformed pieces are skipped, as the drone does."""
    text = datagram.decode("ascii", errors="replace")
    cmds: list[AtCommand] = []
    for m in _AT_RE.finditer(text):
        args = _parse_args(m.group(2))
        if not args or not isinstance(args[0], int):
            continue
        cmds.append(AtCommand(m.group(1), args[0], tuple(args[1:])))
    return cmds


__all__ = ["AT_PERIOD_S", "AtCommand", "AtEncoder", "float_to_int32_bits", "int32_bits_to_float", "parse_at"]
