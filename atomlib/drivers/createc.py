"""The Createc STMAFM driver: the Microscope protocol over the ``pstmafm.stmafmrem`` COM object.

The driver receives its transport: ``CreatecMicroscope(com=...)`` takes any object with the COM methods it
uses (the real proxy from :meth:`CreatecMicroscope.connect`, or the simulator's scripted stand-ins in
:mod:`atomlib.sim.twins`, composed in :mod:`atomlib.backends`). The ``.dat`` files and the COM API's numbers
are in :mod:`atomlib.drivers.createc_dat`.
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
* frame geometry: the offset is the centre of the *first* scan line; row 0 of ``scandata`` is that first
  line, the frame's low-y edge, which is the orientation of :class:`~atomlib.instrument.Scan`;
* pixels, one convention for images and ``latmanip``/``btn_tipform`` (the paper's code's
  ``pixel_to_nm``): pixel (i, j) lies at ``(x_off − L/2 + i · pitch, y_off + j · pitch)`` with
  ``pitch = L / Num.X``, so the :class:`~atomlib.instrument.Scan`'s region (column i at its edge +
  (i + ½) · pitch) starts half a pixel before ``x_off − L/2`` and an adatom seen in image pixel i is dragged
  from ``latmanip`` pixel i. A point goes to ``px = (x − (x_off − L/2)) / pitch``,
  ``py = (y − y_off) / pitch``, rounded to whole pixels (the software addresses pixels; the rounded end
  points are checked against SafetyLimits again and reported in the record). A drag whose two ends round
  to the same pixel is not sent (the record says ``skipped``). The
  rounding (±pitch/2, ±0.027 nm at 7 nm / 128 px) costs the paper's baseline about 1.5 points of success on
  the emulator (``benchmarks/e2e_drivers.py``; with sub-pixel coordinates the gap closes); a finer pitch
  reduces it;
* ``latmandata`` X/Y (unit 4, nm) are taken as positions in that pixel frame (``px · pitch``) and shifted to
  the instrument frame; a warning is raised if the trace's ends disagree with the commanded ends by more than
  three pixels (a sign that this assumption does not hold on an instrument);
* manipulation current: ``Latmanlgi = I_pA · 1e-9 · 10**Latmangain`` with ``I = |V| · G``
  (``I_pA = |V|_mV · G_µA/V · 1000``); ``LatmanVolt`` is the bias in mV;
* tip forming: ``TipForm_Z = +1000 · approach_Å / Zpiezoconst``, a positive "Z approach" (towards the
  sample) in the vendor's sense, as the paper's own instrument code sets it (``set_Z_approach``, approaches
  of 20–55 Å); ``TipForm_Z`` is set back to the value it had once ``btn_tipform`` is done (also on errors).
  The approach is bounded by ``SafetyLimits.max_tip_form_approach_nm``.

Bias changes go through :func:`~atomlib.instrument.bias_ramp_mV` (log-spaced steps, ``waitms`` between
them), never jumps.
"""

from __future__ import annotations

import math
import threading
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from atomlib.drivers.commissioning_record import (
    DEFAULT_MAX_AGE_DAYS,
    Commissioned,
    check_can_arm,
)
from atomlib.drivers.createc_dat import (
    CH_BACKWARD_TOPO,
    CH_FORWARD_TOPO,
    DAC_VOLT_PER_COUNT,
    LATMAN_CURRENT,
    LATMAN_TIME,
    LATMAN_TOPO,
    LATMAN_UNIT_A,
    LATMAN_UNIT_DEFAULT,
    LATMAN_UNIT_NM,
    LATMAN_X,
    LATMAN_Y,
    SCANNING,
    UNIT_NM,
    CreatecFrame,
    moved_frame,
    skipped_drag,
)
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
    "PROG_ID",
    "CreatecError",
    "CreatecMicroscope",
    "CreatecOptions",
    "dispatch_stmafm",
]

PROG_ID = "pstmafm.stmafmrem"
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
CALIBRATION_PARAMS = ("GainX", "GainY", "Xpiezoconst", "Ypiezoconst", "Zpiezoconst", "Latmangain")
"""The settings a commissioning record holds for: the XY/Z calibration and the manipulation current gain."""


class CreatecError(RuntimeError):
    """The instrument answered something the driver cannot use (read-back mismatch, bad data, timeout)."""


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
            "elsewhere use backend 'createc-emulator' or a dry run (atomlib.backends)"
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
class CreatecOptions:
    """How :class:`CreatecMicroscope` drives STMAFM (checked on construction)."""

    ramp_steps_per_decade: int = 10
    """Bias ramp resolution (see :func:`~atomlib.instrument.bias_ramp_mV`)."""
    ramp_step_ms: int = 10
    """Instrument-side wait (``waitms``) after each ramp step, ms."""
    poll_interval_s: float = 0.5
    """Sleep between ``scanstatus`` polls, s."""
    scan_start_grace_s: float = 5.0
    """How long a scan may take to report "scanning" after ``scanstart()``, s."""
    scan_timeout_factor: float = 3.0
    """A scan may take this many times ``Sec/Image:`` (+ 30 s) before it counts as hung."""
    tip_form_wait_ms: int = 100
    """Wait after ``btn_tipform``, ms."""

    def __post_init__(self) -> None:
        check_int("ramp_steps_per_decade", self.ramp_steps_per_decade, 1)
        for name in ("ramp_step_ms", "tip_form_wait_ms"):
            check_int(name, getattr(self, name), 0, unit=" (ms)")
        for name in ("poll_interval_s", "scan_start_grace_s"):
            check_real(name, getattr(self, name), 0, strict=False, unit=" s")
        check_real("scan_timeout_factor", self.scan_timeout_factor, 1, strict=False)


class CreatecMicroscope(Commissioned):
    """A Createc STM (STMAFM 4.x) behind the Microscope protocol, in nm, mV, µA/V, A and s.

    Parameters
    ----------
    com : the STMAFM COM object or a stand-in with the same methods (see the module docstring);
        :meth:`connect` makes the real one.
    species : species key or :class:`~atomlib.instrument.Species`; gives the default limits and scan bias.
    limits : SafetyLimits checked before every command; default: the species'.
    options : a :class:`CreatecOptions`; keyword arguments (its field names) override single fields.
    record : a commissioning record to verify now (:meth:`verify_commissioning`, backend ``record_backend``,
        at most ``max_record_age_days`` old); CommissioningError when it does not hold.
    """

    DRIVER = "createc"

    def __init__(
        self,
        com: Any,
        *,
        species: str | Species = "ag",
        limits: SafetyLimits | None = None,
        options: CreatecOptions | None = None,
        record: Any = None,
        record_backend: str = "createc",
        max_record_age_days: float = DEFAULT_MAX_AGE_DAYS,
        **option_values: Any,
    ) -> None:
        if com is None:
            raise ValueError(
                "CreatecMicroscope needs a COM object (com=...); use CreatecMicroscope.connect()"
            )
        self.species = as_species(species)
        self.limits = limits if limits is not None else self.species.limits
        self.options = replace(options or CreatecOptions(), **option_values)
        self.com = com
        # A COM proxy belongs to the thread that created it: refuse calls from any other thread.
        self._thread = threading.get_ident()
        self._closed = False
        if not self.com.stmready():
            raise CreatecError("STMAFM reports stmready() false: is the software running and idle?")
        if record is not None:
            self.verify_commissioning(record, backend=record_backend, max_age_days=max_record_age_days)

    # -- construction ------------------------------------------------------------------------------------
    @classmethod
    def connect(
        cls, *, prog_id: str = PROG_ID, record: Any = None, commissioning: bool = False, **kwargs: Any
    ) -> CreatecMicroscope:
        """Open the STMAFM COM object (Windows, pywin32); ``kwargs`` go to the constructor.

        A live instrument is armed only by a commissioning record (``record=``, verified with read-only
        ``getparam`` queries before anything else is sent); ``commissioning=True`` connects without one, for
        the commissioning notebook that writes it.
        """
        check_can_arm(record, commissioning, "Createc")
        return cls(dispatch_stmafm(prog_id), record=record, **kwargs)

    def instrument_settings(self) -> dict[str, Any]:
        """The calibration (:data:`CALIBRATION_PARAMS`, read with ``getparam``) a commissioning holds for."""
        self._check_usable()
        return {name: self._get(name) for name in CALIBRATION_PARAMS}

    def conventions(self) -> dict[str, Any]:
        """What the driver assumes (module docstring): row 0 = the first line (low y), the backward image
        unmirrored, ``latmanip`` pixels from the first line's low-x end, a positive ``TipForm_Z`` approaches."""
        return {"rows": "first-line-first", "backward_mirrored": False, "pixel_origin": "first-line-start",
                "tip_form_sign": 1}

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
        for v in bias_ramp_mV(present, target_mV, self.options.ramp_steps_per_decade):
            self.com.setparam("Biasvolt.[mV]", v)
            if self.options.ramp_step_ms:
                self.com.waitms(self.options.ramp_step_ms)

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
        frame = self._set_offset(frame, frame.first_line_for(region.center_nm))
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
        timeout = self.options.scan_timeout_factor * max(seconds_per_image, 0.0) + 30.0
        t0 = time.monotonic()
        seen = False
        while True:
            status = int(self.com.scanstatus)
            if status == SCANNING:
                seen = True
            elif seen:
                return
            elif time.monotonic() - t0 > self.options.scan_start_grace_s:
                raise CreatecError(
                    f"scanstart() was not followed by scanstatus == {SCANNING} within "
                    f"{self.options.scan_start_grace_s} s (last status {status})"
                )
            if time.monotonic() - t0 > timeout:
                raise CreatecError(
                    f"scan still running after {timeout:.0f} s (Sec/Image: {seconds_per_image}); "
                    "stop it in STMAFM"
                )
            if self.options.poll_interval_s:
                time.sleep(self.options.poll_interval_s)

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
        first_line = frame.first_line_for(centre)
        region = ScanRegion(tuple(centre), frame.size_nm, frame.num_x)
        half = frame.size_nm / 2
        for corner in (np.asarray(region.center_nm) - half, np.asarray(region.center_nm) + half):
            self.limits.check_point("re-centred frame corner", corner)
        return frame, first_line

    def lateral_manipulation(
        self, start_nm: Any, end_nm: Any, bias_mV: float, conductance_uA_per_V: float
    ) -> Manipulation:
        """Drag the tip from ``start_nm`` to ``end_nm`` (instrument frame, nm) with ``latmanip``.

        The bias is ramped to ``bias_mV`` and back to the imaging bias afterwards (also on errors);
        ``LatmanVolt``/``Latmanlgi`` carry the bias and the current |V|·G. If an end point lies outside the
        present frame, the frame is first moved (at imaging conditions) to centre on the path. The record has
        ``latmandata`` time (s), tip X/Y/Z (nm, instrument frame) and current (A).

        A drag whose two ends round to the same whole pixel is not sent (no bias ramp, no ``latmanip``): the
        record has empty traces and ``metadata["skipped"]`` says why.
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
            px, s_sent, e_sent = self._whole_pixels(moved_frame(frame, move_to), s, e, v, g)
            if np.array_equal(px[0], px[1]):
                return skipped_drag(s, e, v, g, px, s_sent)
            frame = self._set_offset(frame, move_to)
        px, s_sent, e_sent = self._whole_pixels(frame, s, e, v, g)
        if np.array_equal(px[0], px[1]):
            return skipped_drag(s, e, v, g, px, s_sent, frame_moved=move_to is not None)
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
                f"latmandata X/Y run from {[float(tip_x[0]), float(tip_y[0])]} to "
                f"{[float(tip_x[-1]), float(tip_y[-1])]} nm, "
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

    def tip_form(self, position_nm: Any, approach_nm: float) -> dict[str, Any]:
        """Reshape the tip by approaching it ``approach_nm`` towards the sample at ``position_nm``.

        Sets ``TipForm_Z`` to the positive Z approach ``+1000 · approach_Å / Zpiezoconst``, presses
        ``btn_tipform`` at the whole pixel of the point, waits, and sets ``TipForm_Z`` back to its previous
        value (also when ``btn_tipform`` fails). ``0 < approach_nm <= limits.max_tip_form_approach_nm``;
        the point must lie in the allowed frame. Returns what was sent.
        """
        self._check_usable()
        p = np.asarray(position_nm, dtype=float)
        self.limits.check_point("tip-forming point", p)
        d = float(approach_nm)
        if not (math.isfinite(d) and 0 < d <= self.limits.max_tip_form_approach_nm):
            raise SafetyError(
                f"tip-forming approach {d!r} nm is outside the allowed range "
                f"(0, {self.limits.max_tip_form_approach_nm}] nm (SafetyLimits.max_tip_form_approach_nm)"
            )
        frame, move_to = self._plan_points([p])
        if move_to is not None:
            self.limits.check_point(
                "tip-forming point (whole pixels)",
                moved_frame(frame, move_to).from_pixels(np.round(moved_frame(frame, move_to).to_pixels(p))),
            )
            frame = self._set_offset(frame, move_to)
        px = np.round(frame.to_pixels(p)).astype(int)
        self.limits.check_point("tip-forming point (whole pixels)", frame.from_pixels(px))
        z_piezo = self._get("Zpiezoconst")
        if not z_piezo > 0:
            raise CreatecError(f"Zpiezoconst = {z_piezo!r} must be > 0")
        previous = self._get("TipForm_Z")
        tipform_z = 1000.0 * d * 10.0 / z_piezo
        self.com.setparam("TipForm_Z", tipform_z)
        try:
            self.com.btn_tipform(int(px[0]), int(px[1]))
            if self.options.tip_form_wait_ms:
                self.com.waitms(self.options.tip_form_wait_ms)
        finally:
            self.com.setparam("TipForm_Z", previous)
        return {
            "pixels": px.tolist(),
            "TipForm_Z": tipform_z,
            "restored_TipForm_Z": previous,
            "position_nm": frame.from_pixels(px),
        }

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
        return f"CreatecMicroscope({type(self.com).__name__}, species={self.species.key!r})"
