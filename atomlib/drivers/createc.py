"""The Createc STMAFM driver: the Microscope protocol over the ``pstmafm.stmafmrem`` COM object.

The driver receives its transport: ``CreatecMicroscope(com=...)`` takes any object with the COM methods it
uses (the real proxy from :meth:`CreatecMicroscope.connect`, the scripted stand-in
:class:`atomlib.drivers.emulators.FakeCreatecCOM`, or the dry-run proxy of :mod:`atomlib.drivers.dryrun`).
``win32com`` is imported only inside :func:`dispatch_stmafm`, so this module imports on Linux.

Conversions (all from the instrument's own parameters, read with ``getparam`` before each command)
---------------------------------------------------------------------------------------------------
The XY DACs have 2¹⁹ counts over 10 V, so one count is ``u = 10 / 2**19`` V. ``GainX`` is the high-voltage
amplifier gain and ``Xpiezoconst`` the piezo constant in Å per (high) volt (likewise for y), so

* one DAC count moves the tip ``q_x = u · GainX · Xpiezoconst`` Å;
* frame size: ``Length x[A] = Num.X · Delta X [Dac] · q_x`` (``Delta X [Dac]`` is the pixel step in counts;
  the driver sets ``Num.X``, ``Num.Y`` and ``Delta X [Dac]`` and reads ``Length x[A]``/``Length y[A]`` back
  as the truth);
* frame position: ``setxyoffvolt(vx, vy)`` takes piezo volts along the image axes, ``vx = x_Å / Xpiezoconst``;
  the software reports the offset as ``OffsetX`` DAC counts with the opposite sign,
  ``x_Å = −OffsetX · q_x`` (the convention of the lab's published control code and of the community ``.dat``
  readers). The driver reads the offset back after setting it and raises :class:`CreatecError` when the two
  disagree, so a different convention on an instrument fails loudly at the first scan instead of misplacing
  the tip;
* frame geometry: the offset is the centre of the *first* scan line, so the frame spans
  ``x ∈ [x_off − L/2, x_off + L/2]``, ``y ∈ [y_off, y_off + L]``; row 0 of ``scandata`` is that first line,
  the frame's low-y edge, which is the orientation of :class:`~atomlib.drivers.base.Scan`;
* image pixels (``latmanip``, ``btn_tipform``): ``px = (x − (x_off − L/2)) / pitch``,
  ``py = (y − y_off) / pitch`` with ``pitch = L / Num.X``, rounded to whole pixels (the software addresses
  pixels; the rounded end points are checked against SafetyLimits again and reported in the record). The
  rounding (±pitch/2, ±0.027 nm at 7 nm / 128 px) costs the paper's baseline about 1.5 points of success on
  the emulator (``benchmarks/e2e_drivers.py``; with sub-pixel coordinates the gap closes); a finer pitch
  reduces it;
* ``latmandata`` X/Y (unit 4, nm) are taken as positions in that pixel frame (``px · pitch``) and shifted to
  the instrument frame; a warning is raised if the trace's ends disagree with the commanded ends by more than
  three pixels (a sign that this assumption does not hold on an instrument);
* manipulation current: ``Latmanlgi = I_pA · 1e-9 · 10**Latmangain`` with ``I = |V| · G``
  (``I_pA = |V|_mV · G_µA/V · 1000``); ``LatmanVolt`` is the bias in mV;
* tip forming: ``TipForm_Z = −1000 · dip_Å / Zpiezoconst`` (piezo millivolts, negative = towards the sample).

Bias changes go through :func:`bias_ramp_mV` (log-spaced steps, ``waitms`` between them), never jumps.
"""

from __future__ import annotations

import math
import threading
import time
import warnings
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from atomlib.drivers.base import Manipulation, SafetyError, SafetyLimits, Scan, ScanRegion

__all__ = [
    "DAC_VOLT_PER_COUNT",
    "PROG_ID",
    "CreatecError",
    "CreatecFrame",
    "CreatecMicroscope",
    "DatFormatError",
    "DatImage",
    "bias_ramp_mV",
    "dispatch_stmafm",
    "read_dat",
    "write_dat",
]

PROG_ID = "pstmafm.stmafmrem"
DAC_VOLT_PER_COUNT = 10.0 / 2**19
"""One XY DAC count in volts (2¹⁹ counts = 10 V)."""

SCANNING = 2
"""``scanstatus`` while a scan runs."""
CH_FORWARD_TOPO, CH_BACKWARD_TOPO = 1, 257
"""``scandata`` channels of forward and backward topography."""
UNIT_NM = 4
LATMAN_TIME, LATMAN_X, LATMAN_Y, LATMAN_CURRENT, LATMAN_TOPO = 0, 1, 2, 3, 15
"""``latmandata`` channels."""
LATMAN_UNIT_DEFAULT, LATMAN_UNIT_A, LATMAN_UNIT_NM = 0, 3, 4
"""``latmandata`` units used here (0 default: seconds for the time channel, 3 A, 4 nm)."""
FRAME_PARAMS = (
    "Num.X",
    "Num.Y",
    "Length x[A]",
    "Length y[A]",
    "OffsetX",
    "OffsetY",
    "GainX",
    "GainY",
    "Xpiezoconst",
    "Ypiezoconst",
)
"""The parameters read (in this order) to know the present frame."""


class CreatecError(RuntimeError):
    """The instrument answered something the driver cannot use (read-back mismatch, bad data, timeout)."""


# -- bias ramps (shared with the Nanonis driver) -------------------------------------------------------------


def bias_ramp_mV(
    start_mV: float, end_mV: float, steps_per_decade: int = 10, flip_mV: float = 1.0
) -> list[float]:
    """The bias values to set, one after another, to go from ``start_mV`` to ``end_mV`` without a jump.

    Steps are log-spaced in |V|: consecutive values differ by at most a factor ``10**(1/steps_per_decade)``.
    A polarity change ramps down to ±``flip_mV`` (or less, if an end is smaller), crosses zero in one step
    of at most 2·``flip_mV``, and ramps up again. ``start_mV`` itself is not in the list; ``end_mV`` is its
    last item (exactly). Equal ends give an empty list.

    Parameters
    ----------
    start_mV, end_mV : float
        Present and wanted bias, mV; finite and non-zero (a log ramp cannot start or end at 0 V).
    steps_per_decade : int
        Steps per factor of ten in |V|.
    flip_mV : float
        Magnitude at which a polarity change crosses zero, mV.
    """
    s, e = float(start_mV), float(end_mV)
    for name, v in (("start_mV", s), ("end_mV", e)):
        if not math.isfinite(v) or v == 0.0:
            raise ValueError(f"bias ramp {name} must be finite and non-zero, got {v!r}")
    if int(steps_per_decade) != steps_per_decade or steps_per_decade < 1:
        raise ValueError(f"steps_per_decade must be an integer >= 1, got {steps_per_decade!r}")
    if not (math.isfinite(flip_mV) and flip_mV > 0):
        raise ValueError(f"flip_mV must be > 0, got {flip_mV!r}")
    if s == e:
        return []
    if (s > 0) != (e > 0):
        a = math.copysign(min(flip_mV, abs(s)), s)
        b = math.copysign(min(flip_mV, abs(e)), e)
        return (
            bias_ramp_mV(s, a, steps_per_decade, flip_mV)
            + [b]
            + bias_ramp_mV(b, e, steps_per_decade, flip_mV)
        )
    decades = abs(math.log10(e / s))
    n = max(1, math.ceil(decades * steps_per_decade - 1e-9))
    out = [s * (e / s) ** (k / n) for k in range(1, n)]
    return out + [e]


# -- the COM object ------------------------------------------------------------------------------------------


def dispatch_stmafm(prog_id: str = PROG_ID) -> Any:
    """The STMAFM COM proxy (Windows, pywin32): ``Dispatch``, falling back to ``DispatchEx``.

    ``EnsureDispatch`` is not used: it is reported to fail on STMAFM 4.3. The proxy belongs to the calling
    thread; use it from that thread only.
    """
    try:
        import win32com.client
    except ImportError as exc:
        raise CreatecError(
            "the Createc driver needs pywin32 (win32com) on the Windows PC that runs STMAFM; "
            "elsewhere use backend 'createc-emulator' or dry_run=True"
        ) from exc
    errors = []
    for how in ("Dispatch", "DispatchEx"):
        try:
            com = getattr(win32com.client, how)(prog_id)
            if com.stmready():
                return com
            errors.append(f"{how}: stmready() is false")
        except Exception as exc:  # pywintypes.com_error and friends
            errors.append(f"{how}: {exc}")
    raise CreatecError(f"cannot reach the STMAFM COM object {prog_id!r}: " + "; ".join(errors))


@dataclass(frozen=True)
class CreatecFrame:
    """The present scan frame and XY calibration, as the instrument reports them.

    ``offset_x_dac``/``offset_y_dac`` are ``OffsetX``/``OffsetY`` (DAC counts), ``length_x_A``/``length_y_A``
    the frame size in Å, ``gain_*`` the HV gains and ``piezo_*_A_per_V`` the piezo constants.
    """

    num_x: int
    num_y: int
    length_x_A: float
    length_y_A: float
    offset_x_dac: float
    offset_y_dac: float
    gain_x: float
    gain_y: float
    piezo_x_A_per_V: float
    piezo_y_A_per_V: float

    @property
    def A_per_dac_x(self) -> float:
        """Tip travel of one x DAC count, Å."""
        return DAC_VOLT_PER_COUNT * self.gain_x * self.piezo_x_A_per_V

    @property
    def A_per_dac_y(self) -> float:
        """Tip travel of one y DAC count, Å."""
        return DAC_VOLT_PER_COUNT * self.gain_y * self.piezo_y_A_per_V

    @property
    def offset_nm(self) -> np.ndarray:
        """Centre of the first scan line (instrument frame), nm."""
        return np.array([-self.offset_x_dac * self.A_per_dac_x, -self.offset_y_dac * self.A_per_dac_y]) / 10.0

    @property
    def size_nm(self) -> float:
        """Frame edge length (x), nm."""
        return self.length_x_A / 10.0

    @property
    def pitch_nm(self) -> float:
        """Pixel pitch, nm."""
        return self.size_nm / self.num_x

    @property
    def pixel_origin_nm(self) -> np.ndarray:
        """Where pixel coordinate (0, 0) lies: the first line's low-x end, nm."""
        off = self.offset_nm
        return np.array([off[0] - self.size_nm / 2, off[1]])

    @property
    def region(self) -> ScanRegion:
        """The frame as a ScanRegion (square pixels)."""
        off = self.offset_nm
        return ScanRegion(
            (float(off[0]) + 0.0, float(off[1] + self.length_y_A / 20.0) + 0.0), self.size_nm, self.num_x
        )

    def to_pixels(self, p_nm: Any) -> np.ndarray:
        """Continuous image-pixel coordinates of an instrument-frame point (not rounded)."""
        return (np.asarray(p_nm, dtype=float) - self.pixel_origin_nm) / self.pitch_nm

    def from_pixels(self, px: Any) -> np.ndarray:
        """Instrument-frame point of image-pixel coordinates, nm."""
        return self.pixel_origin_nm + np.asarray(px, dtype=float) * self.pitch_nm


def _moved(frame: CreatecFrame, first_line_centre_nm: np.ndarray) -> CreatecFrame:
    """``frame`` with its first line centred on the point (unquantised): the frame a move will give."""
    return replace(
        frame,
        offset_x_dac=-first_line_centre_nm[0] * 10.0 / frame.A_per_dac_x,
        offset_y_dac=-first_line_centre_nm[1] * 10.0 / frame.A_per_dac_y,
    )


def _in_frame(limits: SafetyLimits, what: str, p: np.ndarray) -> None:
    """SafetyError unless ``p`` lies in the square the tip may visit (SafetyLimits' check for tip points)."""
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise SafetyError(f"{what} must be a finite (x, y) pair in nm, got {p!r}")
    if np.any(np.abs(p - np.asarray(limits.frame_center_nm)) > limits.frame_half_width_nm):
        raise SafetyError(
            f"{what}={p.tolist()} nm is outside the allowed frame: centre {list(limits.frame_center_nm)} nm "
            f"± {limits.frame_half_width_nm} nm"
        )


class CreatecMicroscope:
    """A Createc STM (STMAFM 4.x) behind the Microscope protocol, in nm, mV, µA/V, A and s.

    Parameters
    ----------
    com : the STMAFM COM object or a stand-in with the same methods (see the module docstring);
        :meth:`connect` makes the real one.
    species : species/regime preset key or SpeciesPreset; gives the default limits and scan bias.
    limits : SafetyLimits checked before every command; default: the species preset's.
    ramp_steps_per_decade : bias ramp resolution (see :func:`bias_ramp_mV`).
    ramp_step_ms : instrument-side wait (``waitms``) after each ramp step, ms.
    poll_interval_s : sleep between ``scanstatus`` polls, s.
    scan_start_grace_s : how long a scan may take to report "scanning" after ``scanstart()``, s.
    scan_timeout_factor : a scan may take this many times ``Sec/Image:`` (+ 30 s) before it counts as hung.
    max_tip_form_dip_nm : deepest allowed tip-forming dip, nm.
    tip_form_wait_ms : wait after ``btn_tipform``, ms.
    dry_run_log : the command log when ``com`` is a dry-run proxy (set by :meth:`connect`).
    """

    def __init__(
        self,
        com: Any,
        *,
        species: Any = "ag",
        limits: SafetyLimits | None = None,
        ramp_steps_per_decade: int = 10,
        ramp_step_ms: int = 10,
        poll_interval_s: float = 0.5,
        scan_start_grace_s: float = 5.0,
        scan_timeout_factor: float = 3.0,
        max_tip_form_dip_nm: float = 1.0,
        tip_form_wait_ms: int = 100,
        dry_run_log: Any = None,
    ) -> None:
        from atomlib.sim.presets import get_species

        if com is None:
            raise ValueError(
                "CreatecMicroscope needs a COM object (com=...); use CreatecMicroscope.connect()"
            )
        self.species = get_species(species)
        self.limits = limits if limits is not None else self.species.limits
        if int(ramp_steps_per_decade) != ramp_steps_per_decade or ramp_steps_per_decade < 1:
            raise ValueError(f"ramp_steps_per_decade must be an integer >= 1, got {ramp_steps_per_decade!r}")
        for name, v in (("ramp_step_ms", ramp_step_ms), ("tip_form_wait_ms", tip_form_wait_ms)):
            if int(v) != v or v < 0:
                raise ValueError(f"{name} must be an integer >= 0 (ms), got {v!r}")
        for name, v in (("poll_interval_s", poll_interval_s), ("scan_start_grace_s", scan_start_grace_s)):
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0 s, got {v!r}")
        if not (math.isfinite(scan_timeout_factor) and scan_timeout_factor >= 1):
            raise ValueError(f"scan_timeout_factor must be >= 1, got {scan_timeout_factor!r}")
        if not (math.isfinite(max_tip_form_dip_nm) and max_tip_form_dip_nm > 0):
            raise ValueError(f"max_tip_form_dip_nm must be > 0, got {max_tip_form_dip_nm!r}")
        self.com = com
        self.ramp_steps_per_decade = int(ramp_steps_per_decade)
        self.ramp_step_ms = int(ramp_step_ms)
        self.poll_interval_s = float(poll_interval_s)
        self.scan_start_grace_s = float(scan_start_grace_s)
        self.scan_timeout_factor = float(scan_timeout_factor)
        self.max_tip_form_dip_nm = float(max_tip_form_dip_nm)
        self.tip_form_wait_ms = int(tip_form_wait_ms)
        self.dry_run_log = dry_run_log
        # A COM proxy belongs to the thread that created it: refuse calls from any other thread.
        self._thread = threading.get_ident()
        self._closed = False
        if not self.com.stmready():
            raise CreatecError("STMAFM reports stmready() false: is the software running and idle?")

    # -- construction ------------------------------------------------------------------------------------
    @classmethod
    def connect(
        cls,
        *,
        dry_run: bool = False,
        prog_id: str = PROG_ID,
        species: Any = "ag",
        tip: Any = "tip1",
        seed: int | None = None,
        **options: Any,
    ) -> CreatecMicroscope:
        """Open the STMAFM COM object (Windows), or with ``dry_run=True`` a proxy that sends nothing.

        In dry run every command is logged (``.dry_run_log``) and answered by a simulated instrument
        (``species``, ``tip``, ``seed`` configure it); no COM object is created and win32com is not imported.
        """
        if dry_run:
            from atomlib.drivers.dryrun import dry_run_createc_com

            com, log = dry_run_createc_com(species=species, tip=tip, seed=seed)
            return cls(com, species=species, dry_run_log=log, **options)
        return cls(dispatch_stmafm(prog_id), species=species, **options)

    # -- small helpers -----------------------------------------------------------------------------------
    def _check_usable(self) -> None:
        if self._closed:
            raise CreatecError("this CreatecMicroscope is closed")
        if threading.get_ident() != self._thread:
            raise CreatecError(
                "the STMAFM COM proxy belongs to the thread that created the driver; "
                "call it from that thread (or create the driver in this one)"
            )

    def _get(self, name: str) -> float:
        raw = self.com.getparam(name)
        try:
            v = float(raw)
        except (TypeError, ValueError):
            raise CreatecError(f"getparam({name!r}) returned {raw!r}, not a number") from None
        if not math.isfinite(v):
            raise CreatecError(f"getparam({name!r}) returned {raw!r}")
        return v

    def read_frame(self) -> CreatecFrame:
        """Read the present frame and calibration (:data:`FRAME_PARAMS`, in that order)."""
        v = {name: self._get(name) for name in FRAME_PARAMS}
        for name in ("Num.X", "Num.Y"):
            if v[name] != int(v[name]) or v[name] < 1:
                raise CreatecError(f"{name} = {v[name]!r} is not a positive pixel count")
        for name in ("Length x[A]", "Length y[A]", "GainX", "GainY", "Xpiezoconst", "Ypiezoconst"):
            if v[name] <= 0:
                raise CreatecError(f"{name} = {v[name]!r} must be > 0")
        f = CreatecFrame(
            int(v["Num.X"]),
            int(v["Num.Y"]),
            v["Length x[A]"],
            v["Length y[A]"],
            v["OffsetX"],
            v["OffsetY"],
            v["GainX"],
            v["GainY"],
            v["Xpiezoconst"],
            v["Ypiezoconst"],
        )
        pitch_y = f.length_y_A / f.num_y
        if abs(pitch_y - f.length_x_A / f.num_x) > 1e-6 * pitch_y:
            raise CreatecError(
                f"pixels are not square: {f.length_x_A} Å / {f.num_x} px in x, "
                f"{f.length_y_A} Å / {f.num_y} px in y"
            )
        return f

    def bias_mV(self) -> float:
        """The present bias (``Biasvolt.[mV]``), mV."""
        self._check_usable()
        return self._get("Biasvolt.[mV]")

    def _ramp_to(self, target_mV: float, present_mV: float | None = None) -> None:
        """Ramp ``Biasvolt.[mV]`` from its present value (read unless given) to ``target_mV`` in log steps."""
        present = self._get("Biasvolt.[mV]") if present_mV is None else present_mV
        for v in bias_ramp_mV(present, target_mV, self.ramp_steps_per_decade):
            self.com.setparam("Biasvolt.[mV]", v)
            if self.ramp_step_ms:
                self.com.waitms(self.ramp_step_ms)

    def _set_offset(self, frame: CreatecFrame, first_line_centre_nm: np.ndarray) -> CreatecFrame:
        """Move the frame so its first line is centred on the point; verify the read-back; the new frame."""
        vx = first_line_centre_nm[0] * 10.0 / frame.piezo_x_A_per_V
        vy = first_line_centre_nm[1] * 10.0 / frame.piezo_y_A_per_V
        self.com.setxyoffvolt(
            float(vx) + 0.0, float(vy) + 0.0
        )  # plain floats (+0.0 turns -0.0 into 0.0) for COM
        new = self.read_frame()
        # Accept the DAC's quantisation (one count) plus float slack; anything more is a convention mismatch.
        tol = 1.5 * max(new.A_per_dac_x, new.A_per_dac_y) / 10.0 + 1e-9
        if np.any(np.abs(new.offset_nm - first_line_centre_nm) > tol):
            raise CreatecError(
                f"offset read-back mismatch: asked for {np.round(first_line_centre_nm, 5).tolist()} nm, "
                f"STMAFM reports OffsetX={new.offset_x_dac}, OffsetY={new.offset_y_dac} = "
                f"{np.round(new.offset_nm, 5).tolist()} nm; "
                "check GainX/GainY, the piezo constants and the offset sign convention (module docstring)"
            )
        return new

    # -- Microscope protocol -----------------------------------------------------------------------------
    def scan(self, region: ScanRegion, bias_mV: float | None = None) -> Scan:
        """Forward (channel 1) and backward (channel 257) topography of ``region`` at ``bias_mV``, in nm.

        Sets ``Num.X``/``Num.Y`` and ``Delta X [Dac]`` (rounded to whole counts), reads the frame size back,
        places the frame with ``setxyoffvolt``, ramps the bias, starts the scan and polls ``scanstatus``.
        The returned Scan's region is the frame the instrument really scanned (size within one DAC count
        per pixel of the request).
        """
        self._check_usable()
        bias = self.species.scan_bias_mV if bias_mV is None else float(bias_mV)
        self.limits.check_scan(region, bias)
        cal = [self._get(n) for n in ("GainX", "Xpiezoconst")]
        A_per_dac = DAC_VOLT_PER_COUNT * cal[0] * cal[1]
        if not A_per_dac > 0:
            raise CreatecError(f"GainX={cal[0]}, Xpiezoconst={cal[1]} give no tip travel per DAC count")
        delta_dac = max(1, int(round(region.size_nm * 10.0 / (region.pixels * A_per_dac))))
        size_nm = region.pixels * delta_dac * A_per_dac / 10.0
        actual = ScanRegion(region.center_nm, size_nm, region.pixels)
        # Rounding may grow the frame a little: the frame actually scanned must pass the limits too.
        self.limits.check_scan(actual, bias)
        t0 = time.monotonic()
        self._ramp_to(bias)
        self.com.setparam("Num.X", region.pixels)
        self.com.setparam("Num.Y", region.pixels)
        self.com.setparam("Delta X [Dac]", delta_dac)
        frame = self.read_frame()
        if frame.num_x != region.pixels or frame.num_y != region.pixels:
            raise CreatecError(
                f"STMAFM did not take {region.pixels} × {region.pixels} pixels "
                f"(reports {frame.num_x} × {frame.num_y})"
            )
        if abs(frame.length_x_A - size_nm * 10.0) > 1e-6 * size_nm * 10.0 + 1e-9:
            raise CreatecError(
                f"frame size read-back mismatch: expected {size_nm * 10.0:.6g} Å from Delta X "
                f"{delta_dac}, STMAFM reports Length x[A]={frame.length_x_A}"
            )
        first_line = np.array([region.center_nm[0], region.center_nm[1] - frame.length_y_A / 20.0])
        frame = self._set_offset(frame, first_line)
        self.com.scanstart()
        self._wait_scan()
        fwd = self._image(CH_FORWARD_TOPO, frame)
        bwd = self._image(CH_BACKWARD_TOPO, frame)
        return Scan(
            forward_nm=fwd,
            backward_nm=bwd,
            region=frame.region,
            bias_mV=bias,
            time_s=t0,
            metadata={
                "backend": "createc",
                "delta_x_dac": delta_dac,
                "requested_region": region,
                "offset_dac": (frame.offset_x_dac, frame.offset_y_dac),
                "scan_duration_s": time.monotonic() - t0,
            },
        )

    def _wait_scan(self) -> None:
        seconds_per_image = self._get("Sec/Image:")
        timeout = self.scan_timeout_factor * max(seconds_per_image, 0.0) + 30.0
        t0 = time.monotonic()
        seen = False
        while True:
            status = int(self.com.scanstatus)
            if status == SCANNING:
                seen = True
            elif seen:
                return
            elif time.monotonic() - t0 > self.scan_start_grace_s:
                raise CreatecError(
                    f"scanstart() was not followed by scanstatus == {SCANNING} within "
                    f"{self.scan_start_grace_s} s (last status {status})"
                )
            if time.monotonic() - t0 > timeout:
                raise CreatecError(
                    f"scan still running after {timeout:.0f} s (Sec/Image: {seconds_per_image}); "
                    "stop it in STMAFM"
                )
            if self.poll_interval_s:
                time.sleep(self.poll_interval_s)

    def _image(self, channel: int, frame: CreatecFrame) -> np.ndarray:
        img = np.asarray(self.com.scandata(channel, UNIT_NM), dtype=float)
        if img.shape != (frame.num_y, frame.num_x) or not np.all(np.isfinite(img)):
            raise CreatecError(
                f"scandata({channel}, {UNIT_NM}) gave an array of shape {img.shape} "
                f"(finite: {bool(np.all(np.isfinite(img)))}), expected {(frame.num_y, frame.num_x)}"
            )
        return img

    def _plan_points(self, points_nm: list[np.ndarray]) -> tuple[CreatecFrame, np.ndarray | None]:
        """The present frame, and where to move its first line if the points are not all inside it."""
        frame = self.read_frame()
        px = np.array([frame.to_pixels(p) for p in points_nm])
        n = np.array([frame.num_x, frame.num_y])
        if np.all(np.round(px) >= 0) and np.all(np.round(px) <= n - 1):
            return frame, None
        lo, hi = np.min(points_nm, axis=0), np.max(points_nm, axis=0)
        # Keep two pixels of margin on every side so rounding cannot push a point out again.
        if np.any(hi - lo > frame.size_nm - 4 * frame.pitch_nm):
            raise CreatecError(
                f"the points {np.round(points_nm, 4).tolist()} nm do not fit in the present "
                f"{frame.size_nm:.3f} nm frame; scan a larger frame first"
            )
        centre = (lo + hi) / 2
        first_line = np.array([centre[0], centre[1] - frame.length_y_A / 20.0])
        region = ScanRegion(tuple(centre), frame.size_nm, frame.num_x)
        half = frame.size_nm / 2
        for corner in (np.asarray(region.center_nm) - half, np.asarray(region.center_nm) + half):
            _in_frame(self.limits, "re-centred frame corner", corner)
        return frame, first_line

    def lateral_manipulation(
        self, start_nm: Any, end_nm: Any, bias_mV: float, conductance_uA_per_V: float
    ) -> Manipulation:
        """Drag the tip from ``start_nm`` to ``end_nm`` (instrument frame, nm) with ``latmanip``.

        The bias is ramped to ``bias_mV`` and back to the imaging bias afterwards (also on errors);
        ``LatmanVolt``/``Latmanlgi`` carry the bias and the current |V|·G. If an end point lies outside the
        present frame, the frame is first moved (at imaging conditions) to centre on the path. The record has
        ``latmandata`` time (s), tip X/Y/Z (nm, instrument frame) and current (A).
        """
        self._check_usable()
        self.limits.check_manipulation(start_nm, end_nm, bias_mV, conductance_uA_per_V)
        s = np.asarray(start_nm, dtype=float)
        e = np.asarray(end_nm, dtype=float)
        v = float(bias_mV)
        g = float(conductance_uA_per_V)
        frame, move_to = self._plan_points([s, e])
        if move_to is not None:
            # Check the whole-pixel end points in the frame as it will be before moving anything, then again
            # in the frame the instrument reports (its offset is quantised to DAC counts).
            self._whole_pixels(_moved(frame, move_to), s, e, v, g)
            frame = self._set_offset(frame, move_to)
        px, s_sent, e_sent = self._whole_pixels(frame, s, e, v, g)
        current_pA = abs(v) * g * 1e3
        imaging_bias = self._get("Biasvolt.[mV]")
        try:
            self._ramp_to(v, imaging_bias)
            gain_exp = self._get("Latmangain")
            self.com.setparam("LatmanVolt", v)
            self.com.setparam("Latmanlgi", current_pA * 1e-9 * 10.0**gain_exp)
            self.com.latmanip(int(px[0, 0]), int(px[0, 1]), int(px[1, 0]), int(px[1, 1]))
            t = self._trace(LATMAN_TIME, LATMAN_UNIT_DEFAULT)
            x = self._trace(LATMAN_X, LATMAN_UNIT_NM)
            y = self._trace(LATMAN_Y, LATMAN_UNIT_NM)
            i = self._trace(LATMAN_CURRENT, LATMAN_UNIT_A)
            z = self._trace(LATMAN_TOPO, LATMAN_UNIT_NM)
        finally:
            self._ramp_to(imaging_bias)
        n = {len(t), len(x), len(y), len(i), len(z)}
        if len(n) != 1 or 0 in n:
            raise CreatecError(
                f"latmandata channels have lengths {sorted(n)}; expected one common non-zero length"
            )
        origin = frame.pixel_origin_nm
        tip_x, tip_y = origin[0] + x, origin[1] + y
        tol = 3 * frame.pitch_nm
        if (
            math.hypot(tip_x[0] - s_sent[0], tip_y[0] - s_sent[1]) > tol
            or math.hypot(tip_x[-1] - e_sent[0], tip_y[-1] - e_sent[1]) > tol
        ):
            warnings.warn(
                f"latmandata X/Y run from {[tip_x[0], tip_y[0]]} to {[tip_x[-1], tip_y[-1]]} nm, "
                "but the tip was sent "
                f"from {s_sent.tolist()} to {e_sent.tolist()} nm: the X/Y convention assumed in "
                "atomlib.drivers.createc may not hold on this instrument",
                RuntimeWarning,
                stacklevel=2,
            )
        return Manipulation(
            start_nm=s,
            end_nm=e,
            bias_mV=v,
            conductance_uA_per_V=g,
            current_A=i,
            tip_x_nm=tip_x,
            tip_y_nm=tip_y,
            tip_z_nm=z,
            time_s=t - t[0],
            metadata={
                "backend": "createc",
                "pixels": px.tolist(),
                "sent_start_nm": s_sent,
                "sent_end_nm": e_sent,
                "frame_moved": move_to is not None,
                "imaging_bias_mV": imaging_bias,
            },
        )

    def _whole_pixels(self, frame: CreatecFrame, s: np.ndarray, e: np.ndarray, v: float, g: float):
        """Whole-pixel end points in ``frame`` and their positions; SafetyError unless they pass limits."""
        px = np.round([frame.to_pixels(s), frame.to_pixels(e)]).astype(int)
        s_sent, e_sent = frame.from_pixels(px[0]), frame.from_pixels(px[1])
        # The whole-pixel end points are what the instrument gets: they must pass the limits as well.
        self.limits.check_manipulation(s_sent, e_sent, v, g)
        return px, s_sent, e_sent

    def _trace(self, channel: int, unit: int) -> np.ndarray:
        a = np.asarray(self.com.latmandata(channel, unit), dtype=float).ravel()
        if not np.all(np.isfinite(a)):
            raise CreatecError(f"latmandata({channel}, {unit}) holds non-finite values")
        return a

    def tip_form(self, position_nm: Any, dip_nm: float) -> dict[str, Any]:
        """Reshape the tip by dipping it ``dip_nm`` into the surface at ``position_nm`` (``btn_tipform``).

        ``0 < dip_nm <= max_tip_form_dip_nm``; the point must lie in the allowed frame. Returns what was sent.
        """
        self._check_usable()
        p = np.asarray(position_nm, dtype=float)
        _in_frame(self.limits, "tip-forming point", p)
        d = float(dip_nm)
        if not (math.isfinite(d) and 0 < d <= self.max_tip_form_dip_nm):
            raise SafetyError(
                f"tip-forming dip {d!r} nm is outside the allowed range (0, {self.max_tip_form_dip_nm}] nm"
            )
        frame, move_to = self._plan_points([p])
        if move_to is not None:
            _in_frame(
                self.limits,
                "tip-forming point (whole pixels)",
                _moved(frame, move_to).from_pixels(np.round(_moved(frame, move_to).to_pixels(p))),
            )
            frame = self._set_offset(frame, move_to)
        px = np.round(frame.to_pixels(p)).astype(int)
        _in_frame(self.limits, "tip-forming point (whole pixels)", frame.from_pixels(px))
        z_piezo = self._get("Zpiezoconst")
        if not z_piezo > 0:
            raise CreatecError(f"Zpiezoconst = {z_piezo!r} must be > 0")
        tipform_z = -1000.0 * d * 10.0 / z_piezo
        self.com.setparam("TipForm_Z", tipform_z)
        self.com.btn_tipform(int(px[0]), int(px[1]))
        if self.tip_form_wait_ms:
            self.com.waitms(self.tip_form_wait_ms)
        return {"pixels": px.tolist(), "TipForm_Z": tipform_z, "position_nm": frame.from_pixels(px)}

    def save_image(self, path: str | Path | None = None) -> None:
        """Save the last image in STMAFM: ``filesave(path)``, or ``quicksave()`` without a path."""
        self._check_usable()
        if path is None:
            self.com.quicksave()
        else:
            self.com.filesave(str(path))

    def close(self) -> None:
        """Forget the COM proxy; idempotent. STMAFM itself keeps running."""
        self._closed = True

    def __repr__(self) -> str:
        mode = "dry-run" if self.dry_run_log is not None else type(self.com).__name__
        return f"CreatecMicroscope({mode}, species={self.species.key!r})"


# -- .dat image files ----------------------------------------------------------------------------------------

DAT_HEADER_BYTES = 0x4000
"""Size of the text header of a Createc ``.dat`` file; the data start right after it."""
DAT_MAGIC = "[Paramco32]"


class DatFormatError(ValueError):
    """A ``.dat`` file is truncated, corrupt or of an unsupported kind; the message says which and where."""


@dataclass
class DatImage:
    """A Createc ``.dat`` image: the header (``key -> value`` strings) and the channels as stored.

    ``images`` has shape ``(channels, num_y, num_x)`` (float32, the file's raw values, row 0 = first line).
    Keys of the form ``"Num.X / Num.X"`` can be looked up by either part (:meth:`param`).
    """

    path: Path | None
    header: dict[str, str]
    images: np.ndarray
    aliases: dict[str, str] = field(default_factory=dict, repr=False)

    def param(self, name: str) -> str:
        """The raw header value for ``name`` (a full key or either side of ``a / b``); KeyError if absent."""
        if name in self.header:
            return self.header[name]
        if name in self.aliases:
            return self.header[self.aliases[name]]
        raise KeyError(f"{name!r} is not in the .dat header{'' if self.path is None else f' of {self.path}'}")

    def number(self, name: str) -> float:
        """A header value as a float (``,`` decimal separators accepted)."""
        raw = self.param(name)
        try:
            return float(raw.replace(",", "."))
        except ValueError:
            raise DatFormatError(f"header {name}={raw!r} is not a number") from None

    @property
    def num_x(self) -> int:
        return self.images.shape[2]

    @property
    def num_y(self) -> int:
        return self.images.shape[1]

    @property
    def channels(self) -> int:
        return self.images.shape[0]

    @property
    def length_x_nm(self) -> float:
        """Frame size along x (``Length x[A]``), nm."""
        return self.number("Length x[A]") / 10.0

    @property
    def length_y_nm(self) -> float:
        """Frame size along y (``Length y[A]``), nm."""
        return self.number("Length y[A]") / 10.0


def _parse_header(raw: bytes, where: str) -> tuple[dict[str, str], dict[str, str]]:
    text = raw.decode("cp1252", errors="replace").replace("\x00", "")
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    if not lines or lines[0].strip() != DAT_MAGIC:
        raise DatFormatError(
            f"{where}: first header line is {lines[0].strip()[:40]!r}, expected {DAT_MAGIC!r} "
            "(only zlib-compressed float32 .dat files are supported)"
        )
    header: dict[str, str] = {}
    aliases: dict[str, str] = {}
    for line in lines[1:]:
        if "=" not in line:
            continue
        key, value = line.split("=", 1)
        key = key.strip()
        if not key:
            continue
        header[key] = value.strip()
        if " / " in key:
            for part in key.split(" / "):
                aliases.setdefault(part.strip(), key)
    return header, aliases


def read_dat(path: str | Path | None = None, *, data: bytes | None = None) -> DatImage:
    """Read a Createc ``[Paramco32]`` ``.dat`` image (from ``path``, or from the file's bytes in ``data``).

    Layout: a 16 384-byte cp1252 text header of ``key=value`` lines (first line ``[Paramco32]``), then from
    byte 0x4000 a zlib stream of little-endian float32 values: one leading value that is skipped, then
    ``channels × Num.Y × Num.X`` pixels. ``Channels`` comes from the header (if absent: from the data size).

    Raises
    ------
    DatFormatError
        For a file shorter than its header, a wrong first line, a missing or non-integer ``Num.X``/``Num.Y``,
        a truncated or corrupt zlib stream, or fewer values than the header promises.
    """
    if (path is None) == (data is None):
        raise ValueError("read_dat needs exactly one of path or data")
    where = "data" if path is None else str(path)
    blob = Path(path).read_bytes() if data is None else bytes(data)
    if len(blob) < DAT_HEADER_BYTES:
        raise DatFormatError(
            f"{where}: {len(blob)} bytes, shorter than the {DAT_HEADER_BYTES}-byte header (truncated file)"
        )
    header, aliases = _parse_header(blob[:DAT_HEADER_BYTES], where)
    img = DatImage(None if path is None else Path(path), header, np.zeros((0, 0, 0), np.float32), aliases)
    dims = []
    for name in ("Num.X", "Num.Y"):
        try:
            v = img.number(name)
        except KeyError:
            raise DatFormatError(f"{where}: header has no {name}") from None
        if v != int(v) or v < 1:
            raise DatFormatError(f"{where}: header {name}={img.param(name)!r} is not a positive integer")
        dims.append(int(v))
    nx, ny = dims
    d = zlib.decompressobj()
    try:
        raw = d.decompress(blob[DAT_HEADER_BYTES:])
    except zlib.error as exc:
        raise DatFormatError(
            f"{where}: image data from byte {DAT_HEADER_BYTES:#x} are not a valid zlib stream "
            f"({exc}); the file is corrupt"
        ) from None
    if not d.eof:
        raise DatFormatError(
            f"{where}: the zlib stream ends early ({len(blob) - DAT_HEADER_BYTES} compressed bytes, "
            f"{len(raw)} decompressed); the file is truncated"
        )
    if len(raw) % 4:
        raise DatFormatError(
            f"{where}: {len(raw)} decompressed bytes is not a whole number of float32 values"
        )
    values = np.frombuffer(raw, dtype="<f4")
    try:
        channels = int(img.number("Channels"))
    except KeyError:
        channels = (len(values) - 1) // (nx * ny)
    if channels < 1:
        raise DatFormatError(f"{where}: {len(values)} values cannot hold one {ny} × {nx} channel")
    need = channels * ny * nx + 1
    if len(values) < need:
        raise DatFormatError(
            f"{where}: {len(values)} float32 values, but 1 + {channels} channels × {ny} × {nx} = "
            f"{need} are needed; the data are truncated"
        )
    img.images = values[1:need].reshape(channels, ny, nx).copy()
    return img


def write_dat(path: str | Path | None, header: dict[str, Any], images: Any) -> bytes:
    """Write (and return the bytes of) a ``[Paramco32]`` ``.dat`` file: the inverse of :func:`read_dat`.

    ``images`` is ``(channels, ny, nx)``; ``Num.X``, ``Num.Y`` and ``Channels`` are set from it (as
    ``"Num.X / Num.X"`` etc., the way STMAFM writes them). ``path=None`` only returns the bytes.
    """
    arr = np.asarray(images, dtype="<f4")
    if arr.ndim != 3 or 0 in arr.shape:
        raise ValueError(f"images must be a non-empty (channels, ny, nx) array, got shape {arr.shape}")
    ch, ny, nx = arr.shape
    fields = {k: v for k, v in header.items() if k.split(" / ")[0] not in ("Num.X", "Num.Y", "Channels")}
    fields.update({"Num.X / Num.X": nx, "Num.Y / Num.Y": ny, "Channels / Channels": ch})
    text = DAT_MAGIC + "\r\n" + "".join(f"{k}={v}\r\n" for k, v in fields.items())
    head = text.encode("cp1252")
    if len(head) > DAT_HEADER_BYTES:
        raise ValueError(
            f"header text is {len(head)} bytes, more than the {DAT_HEADER_BYTES} a .dat file has"
        )
    payload = np.concatenate([np.zeros(1, "<f4"), arr.ravel()]).tobytes()
    blob = head.ljust(DAT_HEADER_BYTES, b"\x00") + zlib.compress(payload)
    if path is not None:
        Path(path).write_bytes(blob)
    return blob
