"""A Nanonis TCP server on loopback, backed by the simulated microscope, with fault injection.

:class:`NanonisEmulator` listens on 127.0.0.1 (port 0 = any free port), speaks the protocol of
:mod:`atomlib.drivers.nanonis_wire` in a background thread, logs every decoded request in ``received`` and
can inject faults (:meth:`NanonisEmulator.inject`). Its answers come from a
:class:`~atomlib.sim.twins.nanonis_core.NanonisEmulatorCore`.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from atomlib.drivers.nanonis_wire import COMMANDS, HEADER_BYTES, NanonisProtocolError, decode_request
from atomlib.sim.twins.nanonis_core import EmulatorCommandError, NanonisEmulatorCore

__all__ = ["FAULT_KINDS", "NanonisEmulator"]


FAULT_KINDS = ("split", "delay", "error", "wrong_name", "disconnect")


@dataclass
class _Fault:
    kind: str
    command: str | None
    count: int
    options: dict[str, Any] = field(default_factory=dict)


class NanonisEmulator:
    """A Nanonis TCP server on loopback, backed by a simulated microscope, with fault injection.

    Parameters
    ----------
    sim : the simulated microscope (default: a new one from ``species``/``tip``/``seed``).
    host, port : where to listen; port 0 picks a free port (read ``.port`` after :meth:`start`).
    keep_raw : also keep the raw request and reply bytes in ``raw_requests`` / ``raw_replies``.
    **core_options : passed to :class:`NanonisEmulatorCore` (scan_pixels, z_channel_index, …).

    ``received`` lists every decoded request as ``(name, args)`` in arrival order (malformed ones with
    ``args=None``). Use as a context manager, or call :meth:`start` and :meth:`close`.
    """

    def __init__(
        self,
        sim: Any = None,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        species: Any = "ag",
        tip: Any = "tip1",
        seed: int | None = None,
        keep_raw: bool = False,
        **core_options: Any,
    ) -> None:
        self.core = NanonisEmulatorCore(sim, species=species, tip=tip, seed=seed, **core_options)
        self.sim = self.core.sim
        self.host, self.port = host, int(port)
        self.keep_raw = bool(keep_raw)
        self.received: list[tuple[str, tuple | None]] = []
        self.raw_requests: list[bytes] = []
        self.raw_replies: list[bytes] = []
        self._faults: list[_Fault] = []
        self._lock = threading.Lock()
        self._listener: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._conns: list[socket.socket] = []
        self._stop = threading.Event()

    # -- lifecycle ------------------------------------------------------------------------------------
    def start(self) -> NanonisEmulator:
        """Bind, listen and serve in a background thread; returns self."""
        if self._listener is not None:
            return self
        ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        ls.bind((self.host, self.port))
        ls.listen(4)
        ls.settimeout(0.05)  # lets the accept loop notice close() promptly
        self._listener = ls
        self.host, self.port = ls.getsockname()[:2]
        t = threading.Thread(target=self._accept_loop, name=f"nanonis-emulator:{self.port}", daemon=True)
        t.start()
        self._threads.append(t)
        return self

    def close(self) -> None:
        """Stop serving and close every connection; idempotent."""
        self._stop.set()
        with self._lock:
            conns, self._conns = self._conns, []
        for c in conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()
        if self._listener is not None:
            self._listener.close()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)

    def __enter__(self) -> NanonisEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- faults ---------------------------------------------------------------------------------------
    def inject(self, kind: str, *, command: str | None = None, count: int = 1, **options: Any) -> None:
        """Make the next ``count`` replies (to ``command``, or to any command) misbehave.

        kinds and options:
        ``split`` — the reply goes out in ``chunk_bytes`` (default 3) pieces, ``pause_s`` (0.001) apart;
        ``delay`` — the reply is sent after ``delay_s`` (default 2.0) seconds;
        ``error`` — the command is not executed and answers ``status`` (default 7) with ``description``;
        ``wrong_name`` — the reply carries the command name ``name`` (default ``"Bias.Get"``);
        ``disconnect`` — the header and ``fraction`` (default 0.5) of the body go out, then the line drops.
        """
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {kind!r}; allowed: {FAULT_KINDS}")
        if command is not None and command not in COMMANDS:
            raise ValueError(f"unknown command {command!r}; known: {sorted(COMMANDS)}")
        if int(count) != count or count < 1:
            raise ValueError(f"count must be a positive integer, got {count!r}")
        with self._lock:
            self._faults.append(_Fault(kind, command, int(count), options))

    def clear_faults(self) -> None:
        with self._lock:
            self._faults.clear()

    def clear_log(self) -> None:
        """Forget the received-command log (and raw bytes)."""
        with self._lock:
            self.received.clear()
            self.raw_requests.clear()
            self.raw_replies.clear()

    def _take_fault(self, name: str) -> _Fault | None:
        with self._lock:
            for f in self._faults:
                if f.command is None or f.command == name:
                    f.count -= 1
                    if f.count == 0:
                        self._faults.remove(f)
                    return f
        return None

    # -- serving --------------------------------------------------------------------------------------
    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.settimeout(None)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._conns.append(conn)
            t = threading.Thread(
                target=self._serve, args=(conn,), name=f"nanonis-emulator-conn:{self.port}", daemon=True
            )
            t.start()
            self._threads = [x for x in self._threads if x.is_alive()] + [t]

    @staticmethod
    def _recv_exact(conn: socket.socket, n: int) -> bytes | None:
        buf = bytearray()
        while len(buf) < n:
            chunk = conn.recv(n - len(buf))
            if not chunk:
                return None
            buf += chunk
        return bytes(buf)

    def _serve(self, conn: socket.socket) -> None:
        try:
            while not self._stop.is_set():
                header = self._recv_exact(conn, HEADER_BYTES)
                if header is None:
                    return
                try:
                    name, size, respond = decode_request(header)
                except NanonisProtocolError:
                    return  # unreadable framing: a real server would drop the client too
                body = self._recv_exact(conn, size)
                if body is None:
                    return
                try:
                    args, error = self.core.decode_args(name, body), None
                except EmulatorCommandError as exc:
                    args, error = None, exc
                with self._lock:
                    self.received.append((name, args))
                    if self.keep_raw:
                        self.raw_requests.append(header + body)
                fault = self._take_fault(name)
                if fault is not None and fault.kind == "error":
                    error = EmulatorCommandError(
                        int(fault.options.get("status", 7)),
                        str(fault.options.get("description", "emulated failure")),
                    )
                reply = self.core.reply(name, args, error)
                if self.keep_raw:
                    with self._lock:
                        self.raw_replies.append(reply)
                if not respond:
                    continue
                if not self._send(conn, reply, fault):
                    return
        except OSError:
            return  # the client went away or close() shut the socket
        finally:
            with self._lock:
                if conn in self._conns:
                    self._conns.remove(conn)
            conn.close()

    def _send(self, conn: socket.socket, reply: bytes, fault: _Fault | None) -> bool:
        """Send a reply, misbehaving as ``fault`` says; False when the connection is to be dropped."""
        if fault is None or fault.kind == "error":
            conn.sendall(reply)
            return True
        o = fault.options
        if fault.kind == "split":
            step = max(1, int(o.get("chunk_bytes", 3)))
            pause = float(o.get("pause_s", 0.001))
            for i in range(0, len(reply), step):
                conn.sendall(reply[i : i + step])
                if pause:
                    time.sleep(pause)
            return True
        if fault.kind == "delay":
            if self._stop.wait(float(o.get("delay_s", 2.0))):
                return False
            conn.sendall(reply)
            return True
        if fault.kind == "wrong_name":
            other = str(o.get("name", "Bias.Get")).encode("ascii").ljust(32, b"\x00")
            conn.sendall(other + reply[32:])
            return True
        # disconnect: the header and part of the body, then hang up
        body_len = len(reply) - HEADER_BYTES
        cut = HEADER_BYTES + int(body_len * float(o.get("fraction", 0.5)))
        conn.sendall(reply[:cut])
        conn.shutdown(socket.SHUT_RDWR)
        return False
