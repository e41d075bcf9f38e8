"""The Nanonis driver: a small client of the Nanonis V5 TCP protocol and the Microscope protocol on top of it.

The wire format (the vendor's "TCP Protocol", :data:`~atomlib.drivers.nanonis_wire.COMMANDS`) is in
:mod:`atomlib.drivers.nanonis_wire`, the client that speaks it (:class:`NanonisClient`, :class:`SocketTransport`)
in :mod:`atomlib.drivers.nanonis_client`. The driver receives its transport,
``NanonisMicroscope(NanonisClient(t))``: a :class:`SocketTransport` (:meth:`NanonisMicroscope.connect`) or
any object with ``send``, ``recv_exact`` and ``close`` (the simulator's dry-run transport, composed in
:mod:`atomlib.backends`).

The Microscope protocol
-----------------------
* scan: ``Signals.NamesGet`` (the Z channel's index is its slot in the instrument's own signal list, found by
  name, ``z_channel_name``; a list without it is refused before anything moves) → ``ZCtrl.SetpntSet``
  (imaging current) → bias ramp → ``Scan.FrameSet`` → ``Scan.Action`` (start, up)
  → ``Scan.WaitEndOfScan`` → ``Scan.FrameDataGrab`` of the Z channel, forward and backward (m → nm); an
  image whose reply names another channel is refused (:class:`NanonisChannelError`). The
  images are taken to come as displayed, first row at the top of the frame (high y); the driver flips them to
  the :class:`~atomlib.instrument.Scan` orientation (row 0 at low y). Set ``rows_top_first=False`` if an
  instrument delivers them the other way up. The pixel count is the one set in the Nanonis scan module (the
  listed commands cannot set it); a frame of another size raises.
* lateral manipulation: read the Z controller state and the follow-me speed (``ZCtrl.OnOffGet``,
  ``FolMe.SpeedGet``) → Z controller on (``ZCtrl.OnOffSet 1``) and the drag speed set explicitly
  (``FolMe.SpeedSet``, ``tip_speed_nm_per_s``, custom speed; refused before anything moves above
  ``SafetyLimits.max_tip_speed_nm_per_s``) → tip to the start at imaging conditions (``FolMe.XYPosSet``,
  wait) → bias ramp (``Bias.Set`` in log steps) → at negative bias, a check that the controller regulates
  the imaging set-point there (``Current.Get`` within a factor ``setpoint_check_factor`` of it; the sign
  convention of the set-point at negative bias is not assumed: an instrument that regulates on a signed
  set-point fails here, before the manipulation set-point is sent) → ``ZCtrl.SetpntSet`` to I = |V|·G → ``FolMe.XYPosSet`` to the end *without*
  waiting, so the follow-me module drags the tip along the straight path at its set speed, while the driver
  samples ``Current.Get``, ``FolMe.XYPosGet`` and ``ZCtrl.ZPosGet`` until the tip is at the end → imaging
  set-point → bias ramp back → the follow-me speed and the Z controller state as they were. One straight move (rather than many stop-and-go steps) keeps the tip speed
  constant, so the current trace shows the adatom's hops and not the steps; the samples carry the measured
  tip positions. The imaging set-point, bias, speed and Z controller state are restored on every error path (reconnecting once if the
  connection broke); the set-point is lowered *before* the bias goes up, so high bias never meets high
  conductance.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from atomlib.drivers.commissioning_record import (
    DEFAULT_MAX_AGE_DAYS,
    Commissioned,
    check_can_arm,
)
from atomlib.drivers.nanonis_client import NanonisClient, SocketTransport
from atomlib.drivers.nanonis_wire import DEFAULT_PORT, NanonisProtocolError, NanonisTimeout
from atomlib.instrument import (
    Manipulation,
    SafetyError,
    SafetyLimits,
    Scan,
    ScanRegion,
    Species,
    as_species,
    bias_ramp_mV,
    check_int,
    check_real,
)

__all__ = [
    "NanonisChannelError",
    "NanonisClient",
    "NanonisConventionError",
    "NanonisMicroscope",
    "NanonisOptions",
    "SocketTransport",
]


class NanonisChannelError(RuntimeError):
    """The instrument's signal list or an image's channel name is not what the driver asked for."""


class NanonisConventionError(RuntimeError):
    """The instrument does not behave as a convention the driver relies on (e.g. the set-point sign)."""


# -- the Microscope ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NanonisOptions:
    """How :class:`NanonisMicroscope` drives the instrument (checked on construction)."""

    imaging_current_A: float = 100e-12
    """The imaging set-point, set before each scan and restored after each manipulation, A."""
    z_channel_name: str = "Z (m)"
    """The name of the topography signal in the instrument's signal list (``Signals.NamesGet``); its slot
    there is the ``Scan.FrameDataGrab`` channel index, and the image's reply must carry this name."""
    ramp_steps_per_decade: int = 10
    """Bias ramp resolution (see :func:`~atomlib.instrument.bias_ramp_mV`)."""
    ramp_dwell_s: float = 0.01
    """Wait after each bias ramp step, s."""
    scan_timeout_s: float = 900.0
    """The longest a scan may take, s."""
    tip_speed_nm_per_s: float = 1.0
    """The follow-me speed set (``FolMe.SpeedSet``) for each drag and used for its timeout, nm/s (at most
    ``SafetyLimits.max_tip_speed_nm_per_s``)."""
    setpoint_check_factor: float = 3.0
    """At negative bias the current measured at the imaging set-point must be within this factor of it."""
    move_timeout_margin_s: float = 5.0
    """Extra time a move may take beyond twice its expected duration, s."""
    position_tolerance_nm: float = 0.005
    """The tip counts as arrived this close to the end, nm."""
    sample_z: bool = True
    """Also sample ``ZCtrl.ZPosGet`` during a manipulation."""
    rows_top_first: bool = True
    """The scan images arrive with the top (high-y) row first."""
    max_samples: int = 100_000
    """Most samples of one manipulation."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.imaging_current_A) and self.imaging_current_A > 0):
            raise SafetyError(f"imaging_current_A={self.imaging_current_A!r} A must be > 0")
        check_int("ramp_steps_per_decade", self.ramp_steps_per_decade, 1)
        for name in ("ramp_dwell_s", "move_timeout_margin_s"):
            check_real(name, getattr(self, name), 0, strict=False, unit=" s")
        for name in ("scan_timeout_s", "tip_speed_nm_per_s", "position_tolerance_nm"):
            check_real(name, getattr(self, name), 0, strict=True)
        check_real("setpoint_check_factor", self.setpoint_check_factor, 1, strict=True)
        if not isinstance(self.z_channel_name, str) or not self.z_channel_name:
            raise ValueError(f"z_channel_name must be a non-empty signal name, got {self.z_channel_name!r}")
        check_int("max_samples", self.max_samples, 2)


class NanonisMicroscope(Commissioned):
    """A Nanonis-controlled STM behind the Microscope protocol, in nm, mV, µA/V, A and s.

    Parameters
    ----------
    client : the :class:`NanonisClient` (see :meth:`connect`).
    species : species key or :class:`~atomlib.instrument.Species`: default limits and scan bias.
    limits : SafetyLimits checked before every command; default: the species'.
    options : a :class:`NanonisOptions`; keyword arguments (its field names) override single fields.
    on_close : called once by :meth:`close` (e.g. to stop an emulator started for this driver).
    record : a commissioning record to verify now (:meth:`verify_commissioning`, backend ``record_backend``,
        at most ``max_record_age_days`` old); CommissioningError (connection closed) when it does not hold.
    """

    DRIVER = "nanonis"

    def __init__(
        self,
        client: NanonisClient,
        *,
        species: str | Species = "ag",
        limits: SafetyLimits | None = None,
        options: NanonisOptions | None = None,
        on_close: Callable[[], None] | None = None,
        record: Any = None,
        record_backend: str = "nanonis",
        max_record_age_days: float = DEFAULT_MAX_AGE_DAYS,
        **option_values: Any,
    ) -> None:
        self.species = as_species(species)
        self.limits = limits if limits is not None else self.species.limits
        self.options = replace(options or NanonisOptions(), **option_values)
        if self.options.imaging_current_A > self.limits.max_current_A:
            raise SafetyError(
                f"imaging_current_A={self.options.imaging_current_A!r} A must be in (0, max_current_A="
                f"{self.limits.max_current_A:.3g}] A"
            )
        self.client = client
        self._on_close = on_close
        self._closed = False
        if record is not None:
            try:
                self.verify_commissioning(record, backend=record_backend, max_age_days=max_record_age_days)
            except BaseException:
                self.close()
                raise

    @classmethod
    def connect(
        cls,
        host: str | None = None,
        port: int = DEFAULT_PORT,
        *,
        timeout_s: float = 5.0,
        record: Any = None,
        commissioning: bool = False,
        **kwargs: Any,
    ) -> NanonisMicroscope:
        """Connect to the Nanonis software at ``host``:``port``; ``kwargs`` go to the constructor.

        A live instrument is armed only by a commissioning record (``record=``, verified before any command
        but read-only queries is sent); ``commissioning=True`` connects without one, for the commissioning
        notebook that writes it.
        """
        if not host:
            raise ValueError("NanonisMicroscope.connect needs host= (the PC running the Nanonis software)")
        check_can_arm(record, commissioning, "Nanonis")
        return cls(NanonisClient.connect(host, port, timeout_s=timeout_s), record=record, **kwargs)

    # -- commissioning -------------------------------------------------------------------------------------
    def instrument_settings(self) -> dict[str, Any]:
        """The signal list (``Signals.NamesGet``), which fixes the Z slot the images are grabbed from."""
        self._check_open()
        (names,) = self.client.call("Signals.NamesGet")
        return {"signal_names": list(names)}

    def read_state(self) -> dict[str, Any]:
        """What the instrument is set to now: bias, set-point, Z controller, follow-me speed, scan frame."""
        self._check_open()
        speed, custom = self.client.call("FolMe.SpeedGet")
        cx, cy, w, h, angle = self.client.call("Scan.FrameGet")
        return {
            "bias_mV": self.bias_mV(),
            "setpoint_A": self.client.call("ZCtrl.SetpntGet")[0],
            "z_controller_on": bool(self.client.call("ZCtrl.OnOffGet")[0]),
            "follow_me_speed_nm_per_s": speed * 1e9 if custom else "the scan speed",
            "frame_center_nm": (cx * 1e9, cy * 1e9),
            "frame_size_nm": (w * 1e9, h * 1e9),
            "frame_angle_deg": angle,
        }

    def conventions(self) -> dict[str, Any]:
        """What the driver assumes: the Z signal's name, the row order, the backward image unmirrored, the
        set-point sent as a magnitude at either polarity."""
        return {
            "z_channel_name": self.options.z_channel_name,
            "rows_top_first": self.options.rows_top_first,
            "backward_mirrored": False,
            "setpoint": "magnitude",
        }

    def current_at_bias(self, bias_mV: float) -> float:
        """The current (A) the Z controller regulates at the imaging set-point at ``bias_mV``; the bias is
        ramped there and back (set-point first). The commissioning check of the set-point sign at negative
        bias; raises NanonisConventionError when the magnitude is off (see ``setpoint_check_factor``)."""
        self._check_open()
        present = self.bias_mV()
        self._imaging_ramp(present, bias_mV, "check ramp")
        self._imaging_ramp(bias_mV, present, "restore ramp")
        self.client.call("ZCtrl.SetpntSet", self.options.imaging_current_A)
        try:
            self._ramp(present, bias_mV, "check ramp")
            return self._check_setpoint_regulated(bias_mV)
        finally:
            self._ramp(self.bias_mV(), present, "restore ramp")

    # -- helpers -----------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("this NanonisMicroscope is closed")

    def bias_mV(self) -> float:
        """The present bias (``Bias.Get``), mV."""
        self._check_open()
        return float(self.client.call("Bias.Get")[0]) * 1e3

    def _check_imaging(self, bias_mV: float, what: str) -> None:
        """SafetyError if the imaging set-point at ``bias_mV`` is in the damaging high-bias/high-G corner."""
        v = abs(float(bias_mV))
        if v == 0 or not math.isfinite(v):
            raise SafetyError(f"{what} bias {bias_mV!r} mV: cannot ramp from or to 0 V")
        g = self.options.imaging_current_A / (v * 1e-3) * 1e6
        if v >= self.limits.damage_bias_mV and g >= self.limits.damage_conductance_uA_per_V:
            raise SafetyError(
                f"imaging set-point {self.options.imaging_current_A:.3g} A at {what} bias {bias_mV} mV is "
                f"{g:.3g} µA/V, in the "
                f"damaging corner (|V| >= {self.limits.damage_bias_mV} mV and G >= "
                f"{self.limits.damage_conductance_uA_per_V} µA/V)"
            )

    def _imaging_ramp(self, present_mV: float, target_mV: float, what: str) -> list[float]:
        """The ramp present → target at the imaging set-point, every value (ends included) checked first.

        The imaging conductance I/|V| changes along the ramp, so checking only its ends could miss a step
        inside the damaging high-bias/high-G corner.
        """
        ramp = bias_ramp_mV(present_mV, target_mV, self.options.ramp_steps_per_decade)
        for v in [present_mV, *ramp]:
            self._check_imaging(v, what)
        return ramp

    def _ramp(self, present_mV: float, target_mV: float, what: str = "ramp") -> None:
        for v in self._imaging_ramp(present_mV, target_mV, what):
            self.client.call("Bias.Set", v * 1e-3)
            if self.options.ramp_dwell_s:
                time.sleep(self.options.ramp_dwell_s)

    def z_channel_index(self) -> int:
        """The slot of ``z_channel_name`` in the instrument's signal list (``Signals.NamesGet``).

        Raises :class:`NanonisChannelError` when the list lacks it (or holds it twice).
        """
        self._check_open()
        (names,) = self.client.call("Signals.NamesGet")
        want = self.options.z_channel_name
        slots = [i for i, n in enumerate(names) if n == want]
        if len(slots) != 1:
            shown = ", ".join(repr(n) for n in names[:40]) + (" …" if len(names) > 40 else "")
            raise NanonisChannelError(
                f"the instrument's signal list (Signals.NamesGet) has {len(slots)} signals named {want!r} "
                f"(need exactly one) among its {len(names)} signals: {shown}; set z_channel_name to the name "
                "of the topography signal"
            )
        return slots[0]

    # -- Microscope protocol -----------------------------------------------------------------------------
    def scan(self, region: ScanRegion, bias_mV: float | None = None) -> Scan:
        """Forward and backward Z images of ``region`` at ``bias_mV`` (Scan.FrameSet … FrameDataGrab), nm."""
        self._check_open()
        bias = self.species.scan_bias_mV if bias_mV is None else float(bias_mV)
        self.limits.check_scan(region, bias)
        self._check_imaging(bias, "scan")
        channel = self.z_channel_index()
        present = self.bias_mV()
        self._imaging_ramp(present, bias, "scan ramp")
        t0 = time.monotonic()
        # Set-point first, then the bias: whichever way the bias goes, the tip is at imaging current.
        self.client.call("ZCtrl.SetpntSet", self.options.imaging_current_A)
        self._ramp(present, bias, "scan ramp")
        c = region.center_nm
        w = region.size_nm * 1e-9
        self.client.call("Scan.FrameSet", c[0] * 1e-9, c[1] * 1e-9, w, w, 0.0)
        self.client.call("Scan.Action", 0, 1)
        wait_ms = int(math.ceil(self.options.scan_timeout_s * 1e3))
        timed_out, path = self.client.call(
            "Scan.WaitEndOfScan", wait_ms, timeout_s=self.options.scan_timeout_s + self.client.timeout_s
        )
        if timed_out:
            self.client.call("Scan.Action", 1, 1)
            raise NanonisTimeout(
                f"the scan did not finish within scan_timeout_s={self.options.scan_timeout_s} s; stopped it"
            )
        images = []
        for direction in (1, 0):
            name, data, _ = self.client.call("Scan.FrameDataGrab", channel, direction)
            if name != self.options.z_channel_name:
                raise NanonisChannelError(
                    f"Scan.FrameDataGrab of channel {channel} (the slot of {self.options.z_channel_name!r} in "
                    f"Signals.NamesGet) returned an image named {name!r}: the image channel indices are not "
                    "the signal slots on this instrument; refusing it as topography"
                )
            if data.shape != (region.pixels, region.pixels):
                raise ValueError(
                    f"Scan.FrameDataGrab of channel {channel} ({name!r}) gave a "
                    f"{data.shape[0]} × {data.shape[1]} image, the region asks for "
                    f"{region.pixels} × {region.pixels}: set the scan "
                    "module's pixels and lines to match"
                )
            if not np.all(np.isfinite(data)):
                raise ValueError(
                    f"Scan.FrameDataGrab of channel {channel} holds non-finite values "
                    "(an unfinished scan?)"
                )
            img = data * 1e9
            images.append(img[::-1].copy() if self.options.rows_top_first else img)
        return Scan(
            forward_nm=images[0],
            backward_nm=images[1],
            region=region,
            bias_mV=bias,
            time_s=t0,
            metadata={
                "backend": "nanonis",
                "file": path,
                "z_channel": (channel, self.options.z_channel_name),
                "scan_duration_s": time.monotonic() - t0,
            },
        )

    def lateral_manipulation(
        self, start_nm: Any, end_nm: Any, bias_mV: float, conductance_uA_per_V: float
    ) -> Manipulation:
        """Drag the tip from ``start_nm`` to ``end_nm`` (instrument frame, nm) at the bias and conductance.

        See the module docstring for the command sequence. Returns the sampled current (A), tip x/y/z (nm)
        and sample times (s from the start of the drag).
        """
        self._check_open()
        self.limits.check_manipulation(start_nm, end_nm, bias_mV, conductance_uA_per_V)
        speed = self.options.tip_speed_nm_per_s
        if speed > self.limits.max_tip_speed_nm_per_s:
            raise SafetyError(
                f"tip speed {speed} nm/s (tip_speed_nm_per_s) exceeds "
                f"max_tip_speed_nm_per_s={self.limits.max_tip_speed_nm_per_s} nm/s"
            )
        s = np.asarray(start_nm, dtype=float)
        e = np.asarray(end_nm, dtype=float)
        v = float(bias_mV)
        g = float(conductance_uA_per_V)
        setpoint_A = abs(v) * 1e-3 * g * 1e-6
        present = self.bias_mV()
        # Both ramps run at the imaging set-point (down before raising it, up after lowering it): check them
        # all before anything moves.
        self._imaging_ramp(present, v, "manipulation ramp")
        self._imaging_ramp(v, present, "restore ramp")
        (z_on,) = self.client.call("ZCtrl.OnOffGet")
        before = (int(z_on), *self.client.call("FolMe.SpeedGet"))
        measured = None
        try:
            self.client.call("ZCtrl.OnOffSet", 1)
            self.client.call("FolMe.SpeedSet", speed * 1e-9, 1)
            self.client.call("FolMe.XYPosSet", s[0] * 1e-9, s[1] * 1e-9, 1)
            self._ramp(present, v, "manipulation ramp")
            if v < 0:
                measured = self._check_setpoint_regulated(v)
            self.client.call("ZCtrl.SetpntSet", setpoint_A)
            record = self._drag(s, e)
        except BaseException as exc:
            self._restore(v, present, before, exc)
            raise
        self._restore(v, present, before, None)
        t, i, x, y, z = record
        return Manipulation(
            start_nm=s,
            end_nm=e,
            bias_mV=v,
            conductance_uA_per_V=g,
            current_A=i,
            tip_x_nm=x,
            tip_y_nm=y,
            tip_z_nm=z,
            time_s=t,
            metadata={
                "backend": "nanonis",
                "setpoint_A": setpoint_A,
                "imaging_bias_mV": present,
                "tip_speed_nm_per_s": speed,
                "imaging_current_at_bias_A": measured,
                "samples": len(t),
            },
        )

    def _check_setpoint_regulated(self, bias_mV: float) -> float:
        """At ``bias_mV`` < 0: the measured current must be the imaging set-point in magnitude; returns it.

        The set-point is sent as a magnitude (|V|·G) at either polarity. An instrument whose controller
        regulates on a signed set-point cannot reach a positive one at negative bias (the current runs away
        or vanishes): refuse before the manipulation set-point is sent.
        """
        (i,) = self.client.call("Current.Get")
        want = self.options.imaging_current_A
        k = self.options.setpoint_check_factor
        if not (math.isfinite(i) and want / k <= abs(i) <= want * k):
            raise NanonisConventionError(
                f"at {bias_mV} mV the current is {i:.3g} A with the imaging set-point {want:.3g} A (allowed "
                f"magnitude {want / k:.3g}–{want * k:.3g} A, setpoint_check_factor={k}): the Z controller does "
                "not regulate a positive set-point at negative bias on this instrument (a signed set-point "
                "convention?); nothing was dragged"
            )
        return float(i)

    def _drag(self, s: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, ...]:
        travel = float(np.linalg.norm(e - s))
        timeout = 2 * travel / self.options.tip_speed_nm_per_s + self.options.move_timeout_margin_s
        tol_m = self.options.position_tolerance_nm * 1e-9
        ex, ey = e[0] * 1e-9, e[1] * 1e-9
        t0 = time.monotonic()
        self.client.call("FolMe.XYPosSet", ex, ey, 0)
        rows: list[tuple[float, float, float, float, float]] = []
        while True:
            (i,) = self.client.call("Current.Get")
            x, y = self.client.call("FolMe.XYPosGet", 1)
            z = self.client.call("ZCtrl.ZPosGet")[0] if self.options.sample_z else 0.0
            rows.append((time.monotonic() - t0, i, x * 1e9, y * 1e9, z * 1e9))
            if math.hypot(x - ex, y - ey) <= tol_m:
                break
            if time.monotonic() - t0 > timeout:
                raise NanonisTimeout(
                    f"the tip did not reach the end {e.tolist()} nm within {timeout:.1f} s "
                    f"(last at {[x * 1e9, y * 1e9]} nm); is the follow-me speed "
                    f"≈ tip_speed_nm_per_s={self.options.tip_speed_nm_per_s}?"
                )
            if len(rows) >= self.options.max_samples:
                raise RuntimeError(
                    f"more than max_samples={self.options.max_samples} samples and the tip is not at the end"
                )
        a = np.asarray(rows, dtype=float)
        return a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4]

    def _restore(
        self, bias_mV: float, imaging_bias_mV: float, before: tuple, cause: BaseException | None
    ) -> None:
        """Imaging set-point first, then the bias back up, then the follow-me speed and the Z controller
        state as ``before`` = (Z on, speed m/s, custom flag) says; reconnect once if the connection is broken."""
        z_on, speed_m_per_s, custom = before
        try:
            if self.client.broken and self.client.address is not None:
                self.client.reopen()
            self.client.call("ZCtrl.SetpntSet", self.options.imaging_current_A)
            self._ramp(self.bias_mV(), imaging_bias_mV, "restore ramp")
            self.client.call("FolMe.SpeedSet", speed_m_per_s, int(custom))
            self.client.call("ZCtrl.OnOffSet", int(z_on))
        except Exception as exc:
            raise NanonisProtocolError(
                f"could not restore the imaging set-point ({self.options.imaging_current_A:.3g} A), bias "
                f"({imaging_bias_mV} mV), follow-me speed ({speed_m_per_s:.3g} m/s) and Z controller state "
                f"({'on' if z_on else 'off'}) after a manipulation at {bias_mV} mV"
                + (f" that failed with {cause!r}" if cause is not None else "")
                + f": {exc}. CHECK THE INSTRUMENT: the tip may still be at the manipulation set-point"
            ) from exc

    def close(self) -> None:
        """Close the connection (and whatever ``on_close`` stops); idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self.client.close()
        finally:
            if self._on_close is not None:
                self._on_close()

    def __repr__(self) -> str:
        where = self.client.address or type(self.client.transport).__name__
        return f"NanonisMicroscope({where}, species={self.species.key!r})"
