"""The Nanonis V5 TCP wire format (vendor document "TCP Protocol", R13742; all numbers big-endian).

Request: 32-byte command name (ASCII, NUL-padded) · int32 body size · uint16 send-response flag (1) · 2 zero
bytes · body. Response: 32-byte command name · int32 body size · 4 zero bytes · body, where the body is the
return values followed by uint32 error status (non-zero = error) · int32 description length · description.
Types: int32, uint16, uint32, float32, float64; strings are an int32 length and the bytes; 2-D float32 arrays
are int32 rows · int32 cols · row-major data. :data:`COMMANDS` lists the commands used here with their types.

Pure functions of bytes, shared by the client (:mod:`atomlib.drivers.nanonis`) and the simulator's twins
(:mod:`atomlib.sim.twins`); nothing here opens a connection.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "COMMANDS",
    "DEFAULT_PORT",
    "HEADER_BYTES",
    "MAX_BODY_BYTES",
    "NAME_BYTES",
    "TYPES",
    "Command",
    "NanonisError",
    "NanonisProtocolError",
    "NanonisTimeout",
    "decode_reply_header",
    "decode_request",
    "encode_reply",
    "encode_request",
    "pack_values",
    "unpack_values",
]

DEFAULT_PORT = 6501
HEADER_BYTES = 40
NAME_BYTES = 32
MAX_BODY_BYTES = 256 * 2**20
"""Largest reply body accepted (a 4096² float32 image is 64 MiB); a bigger size means a broken stream."""

_REQUEST = struct.Struct(">32siHH")
_REPLY = struct.Struct(">32si4x")
_ERROR = struct.Struct(">Ii")


class NanonisError(RuntimeError):
    """The Nanonis software answered a command with a non-zero error status.

    Attributes ``command``, ``status`` (uint32) and ``description`` (the software's text).
    """

    def __init__(self, command: str, status: int, description: str) -> None:
        self.command, self.status, self.description = command, int(status), description
        super().__init__(
            f"Nanonis {command} failed with error status {status}: {description or '(no description)'}"
        )


class NanonisProtocolError(RuntimeError):
    """The byte stream is not a valid answer: wrong command name, bad sizes, a connection closed mid-reply."""


class NanonisTimeout(NanonisProtocolError):
    """No complete reply within the timeout (the connection is closed so a late reply cannot be misread)."""


# -- types and commands --------------------------------------------------------------------------------------

_SCALARS = {
    "i32": struct.Struct(">i"),
    "u32": struct.Struct(">I"),
    "u16": struct.Struct(">H"),
    "f32": struct.Struct(">f"),
    "f64": struct.Struct(">d"),
}
_INT_RANGES = {"i32": (-(2**31), 2**31 - 1), "u32": (0, 2**32 - 1), "u16": (0, 2**16 - 1)}
TYPES = tuple(_SCALARS) + ("str", "str_u32", "str_array", "f32_2d")
"""Wire types: scalars; ``str`` (int32 length + bytes); ``str_u32`` (uint32 length + bytes); ``str_array``
(int32 size in bytes of what follows the count · int32 count · that many ``str``, as ``Signals.NamesGet``
returns the signal names); ``f32_2d`` (int32 rows · int32 cols · float32 data, row-major)."""


@dataclass(frozen=True)
class Command:
    """One Nanonis TCP command: its name and the wire types of its arguments and return values."""

    name: str
    args: tuple[str, ...]
    returns: tuple[str, ...]


COMMANDS: dict[str, Command] = {
    c.name: c
    for c in (
        Command("Bias.Set", ("f32",), ()),  # bias, V
        Command("Bias.Get", (), ("f32",)),  # → bias, V
        Command("Current.Get", (), ("f32",)),  # → current, A
        Command("ZCtrl.SetpntSet", ("f32",), ()),  # set-point current, A
        Command("ZCtrl.SetpntGet", (), ("f32",)),  # → set-point current, A
        Command("ZCtrl.OnOffSet", ("u32",), ()),  # 1 on, 0 off
        Command("ZCtrl.OnOffGet", (), ("u32",)),  # → 1 on, 0 off
        Command("ZCtrl.ZPosGet", (), ("f32",)),  # → z, m
        Command("FolMe.XYPosSet", ("f64", "f64", "u32"), ()),  # x, y (m), wait for the end of the move
        Command("FolMe.XYPosGet", ("u32",), ("f64", "f64")),  # wait for newest data → x, y (m)
        Command("FolMe.SpeedSet", ("f32", "u32"), ()),  # speed (m/s), 1 custom speed / 0 the scan speed
        Command("FolMe.SpeedGet", (), ("f32", "u32")),  # → speed (m/s), custom-speed flag
        Command("Signals.NamesGet", (), ("str_array",)),  # → the signal names, in slot order
        # centre x, y, width, height (m), angle (deg)
        Command("Scan.FrameSet", ("f32", "f32", "f32", "f32", "f32"), ()),
        Command("Scan.FrameGet", (), ("f32", "f32", "f32", "f32", "f32")),  # → the same
        Command("Scan.Action", ("u16", "u32"), ()),  # 0 start 1 stop 2 pause 3 resume; 0 down 1 up
        Command("Scan.StatusGet", (), ("u32",)),  # → 1 while scanning
        Command("Scan.WaitEndOfScan", ("i32",), ("u32", "str_u32")),  # timeout ms → timed out, file path
        # channel, direction (1 forward, 0 backward) → channel name, data, scan direction
        Command("Scan.FrameDataGrab", ("u32", "u32"), ("str", "f32_2d", "u32")),
    )
}


def _encode_name(name: str) -> bytes:
    raw = name.encode("ascii")
    if not raw or len(raw) > NAME_BYTES or b"\x00" in raw:
        raise ValueError(f"Nanonis command name must be 1–{NAME_BYTES} ASCII characters, got {name!r}")
    return raw


def _decode_name(raw: bytes) -> str:
    name = raw.split(b"\x00", 1)[0]
    try:
        return name.decode("ascii")
    except UnicodeDecodeError:
        raise NanonisProtocolError(f"reply header carries a non-ASCII command name {raw!r}") from None


def pack_values(types: tuple[str, ...], values: tuple[Any, ...], what: str = "values") -> bytes:
    """Encode ``values`` as the wire ``types`` (big-endian); ValueError for a count, type or range error."""
    if len(types) != len(values):
        raise ValueError(
            f"{what}: expected {len(types)} values ({', '.join(types) or 'none'}), got {len(values)}"
        )
    out = []
    for t, v in zip(types, values):
        if t in _INT_RANGES:
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise ValueError(f"{what}: {t} value must be an integer, got {v!r}")
            lo, hi = _INT_RANGES[t]
            if not lo <= int(v) <= hi:
                raise ValueError(f"{what}: {t} value {v} is outside [{lo}, {hi}]")
            out.append(_SCALARS[t].pack(int(v)))
        elif t in ("f32", "f64"):
            f = float(v)
            if not math.isfinite(f):
                raise ValueError(f"{what}: {t} value must be finite, got {v!r}")
            if t == "f32" and abs(f) > 3.4e38:
                raise ValueError(f"{what}: {f!r} does not fit a float32")
            out.append(_SCALARS[t].pack(f))
        elif t in ("str", "str_u32"):
            raw = v.encode("utf-8") if isinstance(v, str) else bytes(v)
            out.append((_SCALARS["i32"] if t == "str" else _SCALARS["u32"]).pack(len(raw)) + raw)
        elif t == "str_array":
            if isinstance(v, (str, bytes)):
                raise ValueError(f"{what}: str_array value must be a sequence of strings, got {v!r}")
            items = pack_values(("str",) * len(v), tuple(v), what)
            out.append(struct.pack(">ii", len(items), len(v)) + items)
        elif t == "f32_2d":
            a = np.asarray(v, dtype=float)
            if a.ndim != 2:
                raise ValueError(f"{what}: f32_2d value must be a 2-D array, got shape {a.shape}")
            out.append(struct.pack(">ii", *a.shape) + a.astype(">f4").tobytes())
        else:
            raise ValueError(f"{what}: unknown wire type {t!r}; known: {TYPES}")
    return b"".join(out)


def unpack_values(
    types: tuple[str, ...], buf: bytes | memoryview, offset: int = 0, what: str = "body"
) -> tuple[tuple[Any, ...], int]:
    """Decode wire ``types`` from ``buf`` at ``offset``; returns the values and the offset after them.

    Raises NanonisProtocolError when the buffer ends early or a size field is negative.
    """
    mv = memoryview(buf)
    values: list[Any] = []

    def take(n: int, for_what: str) -> memoryview:
        nonlocal offset
        if n < 0 or offset + n > len(mv):
            raise NanonisProtocolError(
                f"{what}: {for_what} needs {n} bytes at offset {offset}, but the body has {len(mv)} bytes"
            )
        chunk = mv[offset : offset + n]
        offset += n
        return chunk

    for t in types:
        if t in _SCALARS:
            s = _SCALARS[t]
            values.append(s.unpack(take(s.size, t))[0])
        elif t in ("str", "str_u32"):
            n = (_SCALARS["i32"] if t == "str" else _SCALARS["u32"]).unpack(take(4, f"{t} length"))[0]
            values.append(bytes(take(n, f"{t} of length {n}")).decode("utf-8", errors="replace"))
        elif t == "str_array":
            size, count = struct.unpack(">ii", take(8, "string array size and count"))
            if size < 0 or count < 0:
                raise NanonisProtocolError(f"{what}: string array of {size} bytes and {count} items")
            block = bytes(take(size, f"string array of {size} bytes"))
            names, end = unpack_values(("str",) * count, block, what=f"{what} string array")
            if end != size:
                raise NanonisProtocolError(
                    f"{what}: string array declares {size} bytes, its {count} strings take {end}"
                )
            values.append(list(names))
        elif t == "f32_2d":
            rows, cols = struct.unpack(">ii", take(8, "array dimensions"))
            if rows < 0 or cols < 0:
                raise NanonisProtocolError(f"{what}: array dimensions {rows} × {cols} are negative")
            data = np.frombuffer(take(4 * rows * cols, f"{rows} × {cols} float32 array"), dtype=">f4")
            values.append(data.astype(np.float64).reshape(rows, cols))
        else:
            raise ValueError(f"unknown wire type {t!r}; known: {TYPES}")
    return tuple(values), offset


def encode_request(name: str, body: bytes = b"", send_response: bool = True) -> bytes:
    """The request bytes: 32-byte name · int32 body size · uint16 send-response · 2 zero bytes · body."""
    return _REQUEST.pack(_encode_name(name), len(body), 1 if send_response else 0, 0) + body


def encode_reply(name: str, returns: bytes = b"", status: int = 0, description: str = "") -> bytes:
    """The reply bytes: 32-byte name · int32 body size · 4 zero bytes · returns · status · description."""
    desc = description.encode("utf-8")
    body = returns + _ERROR.pack(int(status), len(desc)) + desc
    return _REPLY.pack(_encode_name(name), len(body)) + body


def decode_request(header: bytes) -> tuple[str, int, bool]:
    """Parse a 40-byte request header: (command name, body size, send-response flag)."""
    if len(header) != HEADER_BYTES:
        raise NanonisProtocolError(f"a request header is {HEADER_BYTES} bytes, got {len(header)}")
    raw, size, flag, _ = _REQUEST.unpack(header)
    if size < 0 or size > MAX_BODY_BYTES:
        raise NanonisProtocolError(f"request body size {size} is outside [0, {MAX_BODY_BYTES}]")
    return _decode_name(raw), size, bool(flag)


def decode_reply_header(header: bytes) -> tuple[str, int]:
    """Parse a 40-byte reply header: (command name, declared body size; not range-checked)."""
    raw, size = _REPLY.unpack(header)
    return _decode_name(raw), size
