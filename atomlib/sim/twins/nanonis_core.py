"""The emulated Nanonis software: the commands of the Nanonis TCP protocol answered by the simulator.

:class:`NanonisEmulatorCore` decodes request bodies, runs them on a
:class:`~atomlib.sim.microscope.SimulatedMicroscope` and encodes the replies (bytes in, bytes out). The
loopback server (:mod:`atomlib.sim.twins.nanonis_server`) and the dry-run transport
(:mod:`atomlib.sim.twins.dryrun`) both answer through it.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from atomlib.drivers.nanonis_wire import (
    COMMANDS,
    NanonisProtocolError,
    encode_reply,
    pack_values,
    unpack_values,
)
from atomlib.instrument import SafetyError, ScanRegion
from atomlib.sim.twins.common import simulator, tidy

__all__ = ["CURRENT_NAME", "NANONIS_CONVENTIONS", "Z_NAME", "EmulatorCommandError", "NanonisEmulatorCore", "default_signal_names"]


class EmulatorCommandError(Exception):
    """A command the emulated Nanonis refuses: answered with ``status`` and ``description``."""

    def __init__(self, status: int, description: str) -> None:
        super().__init__(description)
        self.status, self.description = int(status), description


def _zero(t: str) -> Any:
    return {"str": "", "str_u32": "", "str_array": [], "f32_2d": np.zeros((0, 0))}.get(t, 0)


Z_NAME, CURRENT_NAME = "Z (m)", "Current (A)"
NANONIS_CONVENTIONS: dict[str, tuple[str, ...]] = {
    "rows": ("top-first", "bottom-first"),
    "backward": ("as-forward", "mirrored"),
}
"""How the emulated software may deliver ``Scan.FrameDataGrab`` images, each key's first value the default (as
the driver assumes): ``rows``: the top (high-y) row first, as displayed, or the bottom row first;
``backward``: the backward image in the forward one's orientation or mirrored left-right."""


def default_signal_names(z_channel_index: int = 30, current_index: int = 0) -> list[str]:
    """The 128 signal names of the emulated software in slot order (``Signals.NamesGet``): the current,
    the bias and Z where the Nanonis software names them (``"Current (A)"``, ``"Bias (V)"``, ``"Z (m)"``)."""
    names = [f"Input {k + 1} (V)" for k in range(24)] + [f"Internal {k + 1} (V)" for k in range(104)]
    names[24] = "Bias (V)"
    names[current_index] = CURRENT_NAME
    names[z_channel_index] = Z_NAME
    return names


class NanonisEmulatorCore:
    """The emulated Nanonis software: the commands of :data:`~atomlib.drivers.nanonis_wire.COMMANDS` on a
    simulator.

    Parameters
    ----------
    sim : the simulated microscope (default: a new one from ``species``/``tip``/``seed``).
    scan_pixels : pixels and lines of the scan module (FrameDataGrab returns this size).
    z_channel_index : the channel index under which Z is recorded (its slot in ``signal_names``).
    signal_names : what ``Signals.NamesGet`` answers (default :func:`default_signal_names`).
    recorded : the channels ``Scan.FrameDataGrab`` can return, index → name (default: Z and the current under
        their slots in ``signal_names``); a ``recorded`` that disagrees with ``signal_names`` emulates an
        instrument whose image channel indices are not the signal slots.
    manipulation_threshold_A : a follow-me move with the set-point at or above this current drags adatoms
        (a lateral manipulation); below it the tip moves at imaging height.
    samples_per_manipulation : how many ``Current.Get`` polls a drag lasts (the simulated trace, decimated).
    initial_bias_mV, initial_setpoint_A : state at start.
    signed_setpoint : the emulated Z controller regulates on the signed set-point (the current carries the
        bias' sign), so a positive set-point at negative bias is never reached: the tip approaches and the
        current runs away (``Current.Get`` answers 100× the set-point). False (default): it regulates on
        the set-point's magnitude, the convention the driver uses.
    convention : how images are delivered (:data:`NANONIS_CONVENTIONS`; default: as the driver assumes), to
        emulate an instrument that commissioning must catch. (The Z channel's name and slot are set with
        ``signal_names`` / ``recorded``, the set-point sign with ``signed_setpoint``.)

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
        signal_names: list[str] | None = None,
        recorded: dict[int, str] | None = None,
        manipulation_threshold_A: float = 1e-9,
        samples_per_manipulation: int = 64,
        initial_bias_mV: float = 500.0,
        initial_setpoint_A: float = 100e-12,
        signed_setpoint: bool = False,
        convention: dict[str, str] | None = None,
    ) -> None:
        self.convention = {k: v[0] for k, v in NANONIS_CONVENTIONS.items()}
        for k, v in (convention or {}).items():
            if k not in NANONIS_CONVENTIONS or v not in NANONIS_CONVENTIONS[k]:
                raise ValueError(f"unknown Nanonis image convention {k}={v!r}; allowed: {NANONIS_CONVENTIONS}")
            self.convention[k] = v
        self.signed_setpoint = bool(signed_setpoint)
        self.sim = simulator(sim, species, tip, seed)
        self.scan_pixels = int(scan_pixels)
        self.z_channel_index = int(z_channel_index)
        self.signal_names = (
            list(signal_names) if signal_names is not None else default_signal_names(self.z_channel_index)
        )
        if recorded is None:
            recorded = {i: n for i, n in enumerate(self.signal_names) if n in (Z_NAME, CURRENT_NAME)}
        self.recorded = {int(k): str(v) for k, v in recorded.items()}
        self.manipulation_threshold_A = float(manipulation_threshold_A)
        if int(samples_per_manipulation) < 2:
            raise ValueError(f"samples_per_manipulation must be >= 2, got {samples_per_manipulation!r}")
        self.samples_per_manipulation = int(samples_per_manipulation)
        self.bias_V = float(np.float32(initial_bias_mV * 1e-3))
        self.setpoint_A = float(np.float32(initial_setpoint_A))
        self.z_on = True
        self.folme_speed_m_per_s = float(np.float32(2e-9))
        self.folme_custom_speed = 0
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
        return tidy(self.bias_V * 1e3, 7)  # float32 on the wire: 7 significant digits are the real value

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
            if not self.z_on:
                return (0.0,)
            sign = -1.0 if self.bias_V < 0 else 1.0
            if self.signed_setpoint and sign * self.setpoint_A < 0:
                return (sign * 100 * abs(self.setpoint_A),)  # the set-point is out of reach: runaway
            return (sign * abs(self.setpoint_A),)  # regulated: the current follows the bias' sign
        p["k"] += 1
        j = self._sample()
        value = float(p["m"].current_A[j])
        if p["k"] >= len(p["idx"]):
            self._finish_drag()  # the last sample: the tip has arrived
        return (value,)

    def _cmd_ZCtrl_SetpntSet(self, a: float) -> tuple:
        if abs(a) < self.manipulation_threshold_A:
            self._finish_drag()  # the drag is interrupted; the simulator has already done the physics
        self.setpoint_A = a
        return ()

    def _cmd_ZCtrl_SetpntGet(self) -> tuple:
        return (self.setpoint_A,)

    def _cmd_ZCtrl_OnOffSet(self, on: int) -> tuple:
        self.z_on = bool(on)
        return ()

    def _cmd_ZCtrl_OnOffGet(self) -> tuple:
        return (int(self.z_on),)

    def _cmd_FolMe_SpeedSet(self, speed: float, custom: int) -> tuple:
        if custom and not speed > 0:
            raise EmulatorCommandError(8, f"follow-me speed must be > 0 m/s, got {speed}")
        self.folme_speed_m_per_s, self.folme_custom_speed = speed, int(custom)
        return ()

    def _cmd_FolMe_SpeedGet(self) -> tuple:
        return (self.folme_speed_m_per_s, self.folme_custom_speed)

    def _cmd_Signals_NamesGet(self) -> tuple:
        return (list(self.signal_names),)

    def _cmd_ZCtrl_ZPosGet(self) -> tuple:
        if self._play is None:
            return (0.0,)
        return (float(self._play["m"].tip_z_nm[self._sample()]) * 1e-9,)

    def _cmd_FolMe_XYPosSet(self, x: float, y: float, wait: int) -> tuple:
        self._finish_drag()
        target = np.array([x, y])
        if abs(self.setpoint_A) < self.manipulation_threshold_A:
            self.tip_m = target
            return ()
        v = self._bias_mV()
        if v == 0:
            raise EmulatorCommandError(2, "follow-me drag at 0 V bias")
        g = tidy(tidy(abs(self.setpoint_A), 7) * 1e9 / abs(v))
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

    def _cmd_Scan_FrameGet(self) -> tuple:
        return self.frame

    def _cmd_Scan_Action(self, action: int, direction: int) -> tuple:
        if action != 0:
            return ()  # stop / pause / resume: the emulated scan is already complete
        self._finish_drag()
        cx, cy, w, _, _ = self.frame
        region = ScanRegion((tidy(cx * 1e9, 7), tidy(cy * 1e9, 7)), tidy(w * 1e9, 7), self.scan_pixels)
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
        name = self.recorded.get(channel)
        if name is None:
            raise EmulatorCommandError(
                6, f"channel {channel} is not recorded; the recorded channels are {self.recorded}"
            )
        img = self.images[0 if direction == 1 else 1]
        if name != Z_NAME:  # the current channel at constant-current imaging: the set-point
            return (name, np.full(img.shape, self.setpoint_A), 1)
        if direction == 0 and self.convention["backward"] == "mirrored":
            img = img[:, ::-1]
        if self.convention["rows"] == "top-first":
            img = img[::-1]  # as displayed: top row first
        return (name, img * 1e-9, 1)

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
