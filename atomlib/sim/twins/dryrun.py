"""Dry run: drive a microscope driver through its whole command sequence, log every command, send none.

Both drivers receive their transport, so a dry run is a transport that never reaches an instrument:

* Createc: :class:`DryRunCOM` stands in for the COM proxy. Every method call and property read is logged and
  answered by a :class:`~atomlib.sim.twins.createc_com.FakeCreatecCOM` on a simulated microscope; win32com is
  never imported.
* Nanonis: :class:`DryRunNanonisTransport` stands in for the socket. Every request is encoded to its exact
  bytes, decoded and logged, and answered in-process by a
  :class:`~atomlib.sim.twins.nanonis_core.NanonisEmulatorCore`; no socket is opened.

So a dry run exercises the drivers' real code paths (limits, conversions, ramps, framing) with plausible
answers, and the log is exactly what would have gone to the instrument. Each entry is also logged at INFO
level on the ``atomlib.sim.twins.dryrun`` logger. The drivers never learn they are in a dry run:
:mod:`atomlib.backends` composes e.g. ``NanonisMicroscope(NanonisClient(DryRunNanonisTransport(core)))``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from typing import Any, NamedTuple

from atomlib.drivers.nanonis_wire import HEADER_BYTES, NanonisProtocolError, NanonisTimeout, decode_request
from atomlib.sim.twins.nanonis_core import EmulatorCommandError, NanonisEmulatorCore

__all__ = [
    "CommandLog",
    "DryRunCOM",
    "DryRunNanonisTransport",
    "LoggedCommand",
]

logger = logging.getLogger("atomlib.sim.twins.dryrun")


class LoggedCommand(NamedTuple):
    """One command a dry run did not send: which backend, the command, its arguments."""

    backend: str
    name: str
    args: tuple


class CommandLog:
    """The commands a dry run would have sent, in order."""

    def __init__(self) -> None:
        self.entries: list[LoggedCommand] = []

    def record(self, backend: str, name: str, args: tuple) -> None:
        self.entries.append(LoggedCommand(backend, name, tuple(args)))
        logger.info("dry run (%s): %s%r", backend, name, tuple(args))

    def names(self) -> list[str]:
        """The command names, in order."""
        return [e.name for e in self.entries]

    def clear(self) -> None:
        self.entries.clear()

    def __len__(self) -> int:
        return len(self.entries)

    def __iter__(self) -> Iterator[LoggedCommand]:
        return iter(self.entries)

    def __repr__(self) -> str:
        return f"CommandLog({len(self.entries)} commands)"


class DryRunCOM:
    """A stand-in for the STMAFM COM proxy that logs each call and lets a FakeCreatecCOM answer it."""

    _PROPERTIES = ("scanstatus",)

    def __init__(self, answers: Any, log: CommandLog | None = None) -> None:
        object.__setattr__(self, "_answers", answers)
        object.__setattr__(self, "log", log if log is not None else CommandLog())

    @property
    def scanstatus(self) -> int:
        self.log.record("createc", "scanstatus", ())
        return self._answers.scanstatus

    def __getattr__(self, name: str) -> Any:
        target = getattr(self._answers, name)  # AttributeError for a method the COM object lacks
        if not callable(target):
            raise AttributeError(f"DryRunCOM: {name!r} is not a COM method")

        def logged(*args: Any) -> Any:
            self.log.record("createc", name, args)
            return target(*args)

        return logged


class DryRunNanonisTransport:
    """A stand-in for the Nanonis socket: requests are logged and answered in-process, nothing is sent."""

    def __init__(self, core: NanonisEmulatorCore, log: CommandLog | None = None) -> None:
        self.core = core
        self.log = log if log is not None else CommandLog()
        self._pending = bytearray()
        self.closed = False

    def send(self, data: bytes, deadline: float) -> None:
        if self.closed:
            raise NanonisProtocolError("the dry-run transport is closed")
        name, size, respond = decode_request(data[:HEADER_BYTES])
        body = bytes(data[HEADER_BYTES : HEADER_BYTES + size])
        try:
            args, error = self.core.decode_args(name, body), None
        except EmulatorCommandError as exc:
            args, error = (), exc
        self.log.record("nanonis", name, args)
        if respond:
            self._pending += self.core.reply(name, args, error)

    def recv_exact(self, n: int, deadline: float, what: str) -> bytes:
        if len(self._pending) < n:
            if time.monotonic() > deadline:
                raise NanonisTimeout(f"timed out waiting for {what}")
            raise NanonisProtocolError(f"dry run: no answer pending for {what}")
        out = bytes(self._pending[:n])
        del self._pending[:n]
        return out

    def close(self) -> None:
        self.closed = True
