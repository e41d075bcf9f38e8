"""A small client of the Nanonis V5 TCP protocol: a socket transport and typed calls over one connection.

The wire format is in :mod:`atomlib.drivers.nanonis_wire`; the Microscope on top of this client is
:class:`atomlib.drivers.nanonis.NanonisMicroscope`. The client reads every reply by exact size (a loop until the
declared body size is in hand) within a timeout, and checks that the reply names the command it answers. Any
framing problem (wrong name, a connection that closes mid-body, a timeout) raises
:class:`~atomlib.drivers.nanonis_wire.NanonisProtocolError` (``NanonisTimeout`` for timeouts) and closes the
connection, because a late or partial reply would otherwise be read as the answer to the next command. A reply
with a non-zero error status raises ``NanonisError``; the connection stays usable.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from typing import Any

from atomlib.drivers.nanonis_wire import (
    COMMANDS,
    DEFAULT_PORT,
    HEADER_BYTES,
    MAX_BODY_BYTES,
    NanonisError,
    NanonisProtocolError,
    NanonisTimeout,
    decode_reply_header,
    encode_request,
    pack_values,
    unpack_values,
)

__all__ = ["NanonisClient", "SocketTransport"]

class SocketTransport:
    """A TCP connection: ``send`` and exact-size ``recv_exact`` against a deadline."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        try:
            # Small request/response messages: do not let Nagle's algorithm hold them back.
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass  # not a TCP socket (e.g. a socketpair in tests)

    def _remaining(self, deadline: float, what: str, got: int, n: int) -> float:
        left = deadline - time.monotonic()
        if left <= 0:
            raise NanonisTimeout(f"timed out waiting for {what} ({got} of {n} bytes received)")
        return left

    def send(self, data: bytes, deadline: float) -> None:
        self.sock.settimeout(self._remaining(deadline, "the request to be sent", 0, len(data)))
        try:
            self.sock.sendall(data)
        except TimeoutError:
            raise NanonisTimeout("timed out sending a request") from None
        except OSError as exc:
            raise NanonisProtocolError(f"sending a request failed: {exc}") from exc

    def recv_exact(self, n: int, deadline: float, what: str) -> bytes:
        buf = bytearray(n)
        view = memoryview(buf)
        got = 0
        while got < n:
            self.sock.settimeout(self._remaining(deadline, what, got, n))
            try:
                k = self.sock.recv_into(view[got:], n - got)
            except TimeoutError:
                raise NanonisTimeout(f"timed out waiting for {what} ({got} of {n} bytes received)") from None
            except OSError as exc:
                raise NanonisProtocolError(
                    f"connection error while reading {what} ({got} of {n} bytes): {exc}"
                ) from exc
            if k == 0:
                raise NanonisProtocolError(
                    f"connection closed by the server after {got} of {n} bytes of {what}"
                )
            got += k
        return bytes(buf)

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


class NanonisClient:
    """Typed calls to the Nanonis TCP server over one connection (commands are executed serially).

    Parameters
    ----------
    transport : a :class:`SocketTransport` (see :meth:`connect`) or the dry-run transport.
    timeout_s : default time allowed for a whole reply, s.
    address : (host, port) to reconnect to (:meth:`reopen`); set by :meth:`connect`.
    """

    def __init__(
        self, transport: Any, *, timeout_s: float = 5.0, address: tuple[str, int] | None = None
    ) -> None:
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        self.transport = transport
        self.timeout_s = float(timeout_s)
        self.address = address
        self._broken: str | None = None
        self._lock = threading.Lock()

    @classmethod
    def connect(cls, host: str, port: int = DEFAULT_PORT, *, timeout_s: float = 5.0) -> NanonisClient:
        """Open a TCP connection to the Nanonis software (``host``:``port``)."""
        try:
            sock = socket.create_connection((host, int(port)), timeout=timeout_s)
        except OSError as exc:
            raise NanonisProtocolError(f"cannot connect to Nanonis at {host}:{port}: {exc}") from exc
        return cls(SocketTransport(sock), timeout_s=timeout_s, address=(host, int(port)))

    def reopen(self) -> None:
        """Replace a broken connection by a new one to the same address."""
        if self.address is None:
            raise NanonisProtocolError("this client has no address to reconnect to")
        self.transport.close()
        fresh = NanonisClient.connect(*self.address, timeout_s=self.timeout_s)
        self.transport, self._broken = fresh.transport, None

    @property
    def broken(self) -> bool:
        """Whether an earlier framing error or timeout closed the connection."""
        return self._broken is not None

    def call(self, command: str, *args: Any, timeout_s: float | None = None) -> tuple[Any, ...]:
        """Send ``command`` with ``args`` and return its return values (a tuple, empty for none).

        Raises NanonisError for a non-zero error status, NanonisProtocolError / NanonisTimeout for framing
        problems and timeouts (after which the connection is closed), ValueError for bad arguments.
        """
        try:
            cmd = COMMANDS[command]
        except KeyError:
            raise ValueError(f"unknown Nanonis command {command!r}; known: {sorted(COMMANDS)}") from None
        request = encode_request(cmd.name, pack_values(cmd.args, args, f"{command} arguments"))
        timeout = self.timeout_s if timeout_s is None else float(timeout_s)
        with self._lock:
            if self._broken is not None:
                raise NanonisProtocolError(
                    f"the connection was closed after an earlier error ({self._broken}); "
                    "reopen() or connect again"
                )
            try:
                deadline = time.monotonic() + timeout
                self.transport.send(request, deadline)
                header = self.transport.recv_exact(HEADER_BYTES, deadline, f"the reply header of {command}")
                name, size = decode_reply_header(header)
                if size < 0 or size > MAX_BODY_BYTES:
                    raise NanonisProtocolError(f"reply to {command} declares a body of {size} bytes")
                body = self.transport.recv_exact(size, deadline, f"the {size}-byte reply body of {command}")
                if name != command:
                    raise NanonisProtocolError(f"sent {command!r} but the reply is for {name!r}")
                values, end = unpack_values(cmd.returns, body, what=f"reply to {command}")
                (status, n_desc), end = unpack_values(
                    ("u32", "i32"), body, end, what=f"error status of {command}"
                )
                if n_desc < 0 or end + n_desc != len(body):
                    raise NanonisProtocolError(
                        f"reply to {command}: {len(body)}-byte body does not end with its "
                        f"{n_desc}-byte description "
                        f"at offset {end}"
                    )
            except NanonisProtocolError as exc:
                self._broken = str(exc)
                self.transport.close()
                raise
            description = body[end:].decode("utf-8", errors="replace")
        if status != 0:
            raise NanonisError(command, status, description)
        return values

    def close(self) -> None:
        """Close the connection; idempotent."""
        with self._lock:
            if self._broken is None:
                self._broken = "closed by the client"
            self.transport.close()


