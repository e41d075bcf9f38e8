"""Stand-ins for the two microscopes, backed by the simulated STM: for users (rehearsals) and tests.

* :class:`FakeCreatecCOM` has exactly the COM methods and the ``scanstatus`` property that
  :class:`~atomlib.drivers.createc.CreatecMicroscope` uses, keeps the STMAFM parameters in a dict, converts
  pixels/DAC counts back to nm with the conventions of :mod:`atomlib.drivers.createc`, and records every call
  in ``calls`` as ``(name, args)``.
* :class:`NanonisEmulator` is a TCP server on 127.0.0.1 (port 0 = any free port) that speaks the Nanonis
  protocol of :mod:`atomlib.drivers.nanonis` in a background thread, logs every decoded request in
  ``received`` and can inject faults (:meth:`NanonisEmulator.inject`). Its command logic,
  :class:`NanonisEmulatorCore`, also answers the dry-run transport.

Both forward scans and manipulations to a :class:`~atomlib.sim.microscope.SimulatedMicroscope`, so
``AtomManipulationEnv(backend=<driver on an emulator>)`` runs the same physics as the simulator itself.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from atomlib.drivers.base import SafetyError, ScanRegion
from atomlib.drivers.createc import DAC_VOLT_PER_COUNT, write_dat
from atomlib.drivers.nanonis import (
    COMMANDS,
    HEADER_BYTES,
    NanonisProtocolError,
    decode_request,
    encode_reply,
    pack_values,
    unpack_values,
)

__all__ = [
    "CREATEC_DEFAULT_PARAMS",
    "FAULT_KINDS",
    "EmulatorCommandError",
    "FakeCOMError",
    "FakeCreatecCOM",
    "NanonisEmulator",
    "NanonisEmulatorCore",
]


def _sim(sim: Any, species: Any, tip: Any, seed: int | None) -> Any:
    if sim is not None:
        return sim
    from atomlib.sim.microscope import SimulatedMicroscope

    return SimulatedMicroscope(species=species, tip=tip, seed=seed)


def _tidy(x: float, digits: int = 12) -> float:
    """``x`` to ``digits`` significant digits: undoes float noise of unit conversions (6.000000000000001)."""
    return float(f"{x:.{digits}g}")


# -- Createc -------------------------------------------------------------------------------------------------


class FakeCOMError(RuntimeError):
    """What the fake STMAFM raises where the real COM call would fail (like ``pywintypes.com_error``)."""


CREATEC_DEFAULT_PARAMS: dict[str, float] = {
    "Num.X": 128,
    "Num.Y": 128,
    "Delta X [Dac]": 143,  # 128 px × 143 counts × 3.81 mÅ ≈ 7 nm
    "DX/DDeltaX": 16,
    "GainX": 10.0,
    "GainY": 10.0,
    "GainZ": 10.0,
    "Xpiezoconst": 20.0,
    "Ypiezoconst": 20.0,
    "Zpiezoconst": 2.0,  # Å per piezo volt
    "Sec/Image:": 60.0,
    "Delay Y": 1,
    "Biasvolt.[mV]": 500.0,
    "OffsetX": 0.0,
    "OffsetY": 64 * 143,  # first line at −L/2: the default frame is centred on (0, 0)
    "Latmangain": 9.0,
    "LatmanVolt": 10.0,
    "Latmanlgi": 60_000.0,
    "TipForm_Z": 0.0,
}
"""The fake STMAFM's parameters at start (``Length x[A]``/``Length y[A]`` are derived from them)."""
_DERIVED = ("Length x[A]", "Length y[A]")
_DAC_LIMIT = 2**19


class FakeCreatecCOM:
    """A scripted STMAFM COM object backed by a SimulatedMicroscope.

    Parameters
    ----------
    sim : the simulated microscope (default: a new one from ``species``/``tip``/``seed``).
    params : overrides of :data:`CREATEC_DEFAULT_PARAMS`.
    scan_polls : how many ``scanstatus`` reads report 2 (scanning) after ``scanstart()``.
    save_dir : where ``quicksave()`` writes ``.dat`` files (None: nowhere).
    tip_form_changes_tip : ``btn_tipform`` gives the simulated tip a new random condition.

    ``calls`` lists every method call and property read as ``(name, args)``, in order.
    """

    def __init__(
        self,
        sim: Any = None,
        *,
        species: Any = "ag",
        tip: Any = "tip1",
        seed: int | None = None,
        params: dict[str, float] | None = None,
        scan_polls: int = 2,
        save_dir: str | Path | None = None,
        tip_form_changes_tip: bool = True,
    ) -> None:
        self.sim = _sim(sim, species, tip, seed)
        self.params: dict[str, float] = dict(CREATEC_DEFAULT_PARAMS)
        for k, v in (params or {}).items():
            if k not in self.params:
                raise ValueError(f"unknown STMAFM parameter {k!r}; known: {sorted(self.params)}")
            self.params[k] = v
        self.calls: list[tuple[str, tuple]] = []
        self.scan_polls = int(scan_polls)
        self.save_dir = None if save_dir is None else Path(save_dir)
        self.tip_form_changes_tip = bool(tip_form_changes_tip)
        self._polls_left = 0
        self._images: tuple[np.ndarray, np.ndarray] | None = None
        self._latman: dict[tuple[int, int], np.ndarray] | None = None
        self._saves = 0
        self.last_scan = None
        self.last_manipulation = None

    # -- geometry (the conventions of atomlib.drivers.createc, evaluated independently of the driver) -----
    def _A_per_dac(self, axis: str) -> float:
        return (
            DAC_VOLT_PER_COUNT
            * float(self.params[f"Gain{axis.upper()}"])
            * float(self.params[f"{axis.upper()}piezoconst"])
        )

    def _length_A(self, axis: str) -> float:
        n = self.params["Num.X" if axis == "x" else "Num.Y"]
        return float(n) * float(self.params["Delta X [Dac]"]) * self._A_per_dac(axis)

    def frame_nm(self) -> tuple[np.ndarray, float, int]:
        """(first-line centre in nm, frame size in nm, pixels) of the present frame."""
        off = (
            np.array(
                [
                    -float(self.params["OffsetX"]) * self._A_per_dac("x"),
                    -float(self.params["OffsetY"]) * self._A_per_dac("y"),
                ]
            )
            / 10.0
        )
        return off, self._length_A("x") / 10.0, int(self.params["Num.X"])

    def pixel_to_nm(self, px: float, py: float) -> np.ndarray:
        off, size, n = self.frame_nm()
        pitch = size / n
        return np.array([off[0] - size / 2 + px * pitch, off[1] + py * pitch])

    def _record(self, name: str, *args: Any) -> None:
        self.calls.append((name, args))

    # -- the COM surface ---------------------------------------------------------------------------------
    def stmready(self) -> int:
        self._record("stmready")
        return 1

    def getparam(self, name: str) -> str:
        self._record("getparam", name)
        if name == "Length x[A]":
            return repr(self._length_A("x"))
        if name == "Length y[A]":
            return repr(self._length_A("y"))
        if name not in self.params:
            raise FakeCOMError(f"getparam: unknown parameter {name!r}")
        return repr(self.params[name])

    def setparam(self, name: str, value: Any) -> None:
        self._record("setparam", name, value)
        if name in _DERIVED:
            raise FakeCOMError(f"setparam: {name!r} is computed by STMAFM, set Num.X / Delta X [Dac] instead")
        if name not in self.params:
            raise FakeCOMError(f"setparam: unknown parameter {name!r}")
        v = float(value)
        if not math.isfinite(v):
            raise FakeCOMError(f"setparam({name!r}, {value!r}): not a finite number")
        if name in ("Num.X", "Num.Y", "Delta X [Dac]"):
            if v != int(v) or v < 1:
                raise FakeCOMError(f"setparam({name!r}, {value!r}): must be a positive integer")
            v = int(v)
        self.params[name] = v

    def setxyoffvolt(self, vx: float, vy: float) -> None:
        self._record("setxyoffvolt", vx, vy)
        counts = []
        for axis, volts in (("X", vx), ("Y", vy)):
            # Piezo volts along the image axis → LV DAC counts, quantised and sign-inverted like STMAFM's.
            c = -round(float(volts) / (DAC_VOLT_PER_COUNT * float(self.params[f"Gain{axis}"])))
            if abs(c) >= _DAC_LIMIT:
                raise FakeCOMError(f"setxyoffvolt: {axis} offset {volts} V is beyond the DAC range")
            counts.append(float(c))
        self.params["OffsetX"], self.params["OffsetY"] = counts

    def scanstart(self) -> None:
        self._record("scanstart")
        if self.params["Num.X"] != self.params["Num.Y"]:
            raise FakeCOMError("the emulated instrument scans square frames only (Num.X == Num.Y)")
        off, size, n = self.frame_nm()
        region = ScanRegion((float(off[0]), float(off[1] + size / 2)), size, n)
        try:
            scan = self.sim.scan(region, float(self.params["Biasvolt.[mV]"]))
        except SafetyError as exc:
            raise FakeCOMError(f"scanstart refused by the simulated instrument: {exc}") from exc
        self.last_scan = scan
        self._images = (scan.forward_nm, scan.backward_nm)
        self._polls_left = self.scan_polls

    @property
    def scanstatus(self) -> int:
        self._record("scanstatus")
        if self._polls_left > 0:
            self._polls_left -= 1
            return 2
        return 0

    def scandata(self, channel: int, unit: int) -> tuple:
        self._record("scandata", channel, unit)
        if self._images is None:
            raise FakeCOMError("scandata: no image scanned yet")
        if unit != 4 or channel not in (1, 257):
            raise FakeCOMError(
                f"scandata({channel}, {unit}): the emulator has channels 1 and 257 in unit 4 (nm)"
            )
        img = self._images[0 if channel == 1 else 1]
        return tuple(map(tuple, img.tolist()))  # a COM SAFEARRAY arrives as nested tuples

    def latmanip(self, x0: int, y0: int, x1: int, y1: int) -> None:
        self._record("latmanip", x0, y0, x1, y1)
        for v in (x0, y0, x1, y1):
            if float(v) != int(v):
                raise FakeCOMError(f"latmanip takes whole image pixels, got {(x0, y0, x1, y1)}")
        v_mV = float(self.params["LatmanVolt"])
        current_pA = float(self.params["Latmanlgi"]) / (1e-9 * 10.0 ** float(self.params["Latmangain"]))
        if v_mV == 0:
            raise FakeCOMError("latmanip with LatmanVolt = 0")
        g = _tidy(current_pA / (abs(v_mV) * 1e3))
        s, e = self.pixel_to_nm(x0, y0), self.pixel_to_nm(x1, y1)
        try:
            m = self.sim.lateral_manipulation(s, e, v_mV, g)
        except SafetyError as exc:
            raise FakeCOMError(f"latmanip refused by the simulated instrument: {exc}") from exc
        self.last_manipulation = m
        off, size, _ = self.frame_nm()
        origin = np.array([off[0] - size / 2, off[1]])
        self._latman = {
            (0, 0): m.time_s,
            (1, 4): m.tip_x_nm - origin[0],
            (2, 4): m.tip_y_nm - origin[1],
            (3, 3): m.current_A,
            (15, 4): m.tip_z_nm,
        }

    def latmandata(self, channel: int, unit: int) -> tuple:
        self._record("latmandata", channel, unit)
        if self._latman is None:
            raise FakeCOMError("latmandata: no manipulation yet")
        key = (int(channel), int(unit))
        if key not in self._latman:
            raise FakeCOMError(f"latmandata({channel}, {unit}): the emulator has {sorted(self._latman)}")
        return tuple(self._latman[key].tolist())

    def btn_tipform(self, x: int, y: int) -> None:
        self._record("btn_tipform", x, y)
        if self.tip_form_changes_tip:
            self.sim.set_tip("random")

    def waitms(self, ms: int) -> None:
        self._record("waitms", ms)  # instrument-side wait: nothing to wait for in the emulator

    def filesave(self, path: str) -> None:
        self._record("filesave", path)
        self._save(Path(path))

    def quicksave(self) -> None:
        self._record("quicksave")
        if self.save_dir is not None:
            self._saves += 1
            self._save(self.save_dir / f"quicksave{self._saves:04d}.dat")

    def _save(self, path: Path) -> None:
        if self._images is None:
            raise FakeCOMError("nothing to save: no image scanned yet")
        header = {k: v for k, v in self.params.items()}
        header.update({"Length x[A]": self._length_A("x"), "Length y[A]": self._length_A("y")})
        write_dat(path, header, np.stack(self._images))


# -- Nanonis -------------------------------------------------------------------------------------------------


class EmulatorCommandError(Exception):
    """A command the emulated Nanonis refuses: answered with ``status`` and ``description``."""

    def __init__(self, status: int, description: str) -> None:
        super().__init__(description)
        self.status, self.description = int(status), description


def _zero(t: str) -> Any:
    return {"str": "", "str_u32": "", "f32_2d": np.zeros((0, 0))}.get(t, 0)


class NanonisEmulatorCore:
    """The emulated Nanonis software: the commands of :data:`atomlib.drivers.nanonis.COMMANDS` on a simulator.

    Parameters
    ----------
    sim : the simulated microscope (default: a new one from ``species``/``tip``/``seed``).
    scan_pixels : pixels and lines of the scan module (FrameDataGrab returns this size).
    z_channel_index : the channel index under which Z is recorded.
    manipulation_threshold_A : a follow-me move with the set-point at or above this current drags adatoms
        (a lateral manipulation); below it the tip moves at imaging height.
    samples_per_manipulation : how many ``Current.Get`` polls a drag lasts (the simulated trace, decimated).
    initial_bias_mV, initial_setpoint_A : state at start.

    State changes and answers are serialised by a lock (several connections may share one core).
    """

    def __init__(
        self,
        sim: Any = None,
        *,
        species: Any = "ag",
        tip: Any = "tip1",
        seed: int | None = None,
        scan_pixels: int = 128,
        z_channel_index: int = 30,
        manipulation_threshold_A: float = 1e-9,
        samples_per_manipulation: int = 64,
        initial_bias_mV: float = 500.0,
        initial_setpoint_A: float = 100e-12,
    ) -> None:
        self.sim = _sim(sim, species, tip, seed)
        self.scan_pixels = int(scan_pixels)
        self.z_channel_index = int(z_channel_index)
        self.manipulation_threshold_A = float(manipulation_threshold_A)
        if int(samples_per_manipulation) < 2:
            raise ValueError(f"samples_per_manipulation must be >= 2, got {samples_per_manipulation!r}")
        self.samples_per_manipulation = int(samples_per_manipulation)
        self.bias_V = float(np.float32(initial_bias_mV * 1e-3))
        self.setpoint_A = float(np.float32(initial_setpoint_A))
        self.z_on = True
        self.tip_m = np.zeros(2)
        self.frame = (0.0, 0.0, 7e-9, 7e-9, 0.0)
        self.images: tuple[np.ndarray, np.ndarray] | None = None
        self.last_manipulation = None
        self._play: dict[str, Any] | None = None
        self.lock = threading.RLock()

    # -- playback of a drag ---------------------------------------------------------------------------
    def _finish_drag(self) -> None:
        if self._play is not None:
            self.tip_m = self._play["end_m"]
            self._play = None

    def _sample(self) -> int:
        p = self._play
        return int(p["idx"][max(p["k"] - 1, 0)])

    def _bias_mV(self) -> float:
        return _tidy(self.bias_V * 1e3, 7)  # float32 on the wire: 7 significant digits are the real value

    def execute(self, name: str, args: tuple) -> tuple:
        """Run one decoded command; returns its return values or raises EmulatorCommandError."""
        with self.lock:
            handler = getattr(self, "_cmd_" + name.replace(".", "_"), None)
            if handler is None or name not in COMMANDS:
                raise EmulatorCommandError(1, f"unknown command {name!r}")
            return handler(*args)

    def _cmd_Bias_Set(self, v: float) -> tuple:
        self.bias_V = v
        return ()

    def _cmd_Bias_Get(self) -> tuple:
        return (self.bias_V,)

    def _cmd_Current_Get(self) -> tuple:
        p = self._play
        if p is None:
            return (self.setpoint_A if self.z_on else 0.0,)
        p["k"] += 1
        j = self._sample()
        value = float(p["m"].current_A[j])
        if p["k"] >= len(p["idx"]):
            self._finish_drag()  # the last sample: the tip has arrived
        return (value,)

    def _cmd_ZCtrl_SetpntSet(self, a: float) -> tuple:
        if a < self.manipulation_threshold_A:
            self._finish_drag()  # the drag is interrupted; the simulator has already done the physics
        self.setpoint_A = a
        return ()

    def _cmd_ZCtrl_OnOffSet(self, on: int) -> tuple:
        self.z_on = bool(on)
        return ()

    def _cmd_ZCtrl_ZPosGet(self) -> tuple:
        if self._play is None:
            return (0.0,)
        return (float(self._play["m"].tip_z_nm[self._sample()]) * 1e-9,)

    def _cmd_FolMe_XYPosSet(self, x: float, y: float, wait: int) -> tuple:
        self._finish_drag()
        target = np.array([x, y])
        if self.setpoint_A < self.manipulation_threshold_A:
            self.tip_m = target
            return ()
        v = self._bias_mV()
        if v == 0:
            raise EmulatorCommandError(2, "follow-me drag at 0 V bias")
        g = _tidy(_tidy(self.setpoint_A, 7) * 1e9 / abs(v))
        try:
            m = self.sim.lateral_manipulation(self.tip_m * 1e9, target * 1e9, v, g)
        except SafetyError as exc:
            raise EmulatorCommandError(3, f"refused by the simulated instrument: {exc}") from None
        self.last_manipulation = m
        n = len(m.current_A)
        idx = np.unique(np.round(np.linspace(0, n - 1, min(self.samples_per_manipulation, n))).astype(int))
        self._play = {"m": m, "idx": idx, "k": 0, "end_m": target}
        if wait:
            self._finish_drag()
        return ()

    def _cmd_FolMe_XYPosGet(self, wait: int) -> tuple:
        if self._play is None:
            return (float(self.tip_m[0]), float(self.tip_m[1]))
        m, j = self._play["m"], self._sample()
        return (float(m.tip_x_nm[j]) * 1e-9, float(m.tip_y_nm[j]) * 1e-9)

    def _cmd_Scan_FrameSet(self, cx: float, cy: float, w: float, h: float, angle: float) -> tuple:
        if angle != 0:
            raise EmulatorCommandError(4, f"the emulator scans unrotated frames only, got angle {angle}°")
        if not (w > 0 and abs(w - h) <= 1e-6 * w):
            raise EmulatorCommandError(4, f"the emulator scans square frames only, got {w} × {h} m")
        self.frame = (cx, cy, w, h, angle)
        return ()

    def _cmd_Scan_Action(self, action: int, direction: int) -> tuple:
        if action != 0:
            return ()  # stop / pause / resume: the emulated scan is already complete
        self._finish_drag()
        cx, cy, w, _, _ = self.frame
        region = ScanRegion((_tidy(cx * 1e9, 7), _tidy(cy * 1e9, 7)), _tidy(w * 1e9, 7), self.scan_pixels)
        try:
            scan = self.sim.scan(region, self._bias_mV())
        except SafetyError as exc:
            raise EmulatorCommandError(5, f"scan refused by the simulated instrument: {exc}") from None
        self.images = (scan.forward_nm, scan.backward_nm)
        return ()

    def _cmd_Scan_StatusGet(self) -> tuple:
        return (0,)

    def _cmd_Scan_WaitEndOfScan(self, timeout_ms: int) -> tuple:
        return (0, "")

    def _cmd_Scan_FrameDataGrab(self, channel: int, direction: int) -> tuple:
        if self.images is None:
            raise EmulatorCommandError(6, "no scan data yet")
        if channel != self.z_channel_index:
            raise EmulatorCommandError(
                6, f"channel {channel} is not recorded; Z is channel {self.z_channel_index}"
            )
        img = self.images[0 if direction == 1 else 1]
        return ("Z (m)", img[::-1] * 1e-9, 1)  # as displayed: top row first

    # -- bytes in, bytes out ------------------------------------------------------------------------------
    def decode_args(self, name: str, body: bytes) -> tuple:
        """The arguments of a request body (EmulatorCommandError if malformed)."""
        cmd = COMMANDS.get(name)
        if cmd is None:
            raise EmulatorCommandError(1, f"unknown command {name!r}")
        try:
            args, end = unpack_values(cmd.args, body, what=f"{name} request")
        except NanonisProtocolError as exc:
            raise EmulatorCommandError(2, str(exc)) from None
        if end != len(body):
            raise EmulatorCommandError(2, f"{name} request body has {len(body)} bytes, expected {end}")
        return args

    def reply(self, name: str, args: tuple | None, error: EmulatorCommandError | None = None) -> bytes:
        """The full reply bytes for a request (``error`` set: its status and description, zero returns)."""
        cmd = COMMANDS.get(name)
        returns = cmd.returns if cmd is not None else ()
        if error is None:
            try:
                values = self.execute(name, args)
            except EmulatorCommandError as exc:
                error = exc
        if error is not None:
            return encode_reply(
                name, pack_values(returns, tuple(_zero(t) for t in returns)), error.status, error.description
            )
        return encode_reply(name, pack_values(returns, values, f"{name} returns"))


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
