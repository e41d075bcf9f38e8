"""A fake STMAFM COM object backed by the simulated microscope: a stand-in for the Createc software.

:class:`FakeCreatecCOM` has exactly the COM methods and the ``scanstatus`` property that
:class:`~atomlib.drivers.createc.CreatecMicroscope` uses, keeps the STMAFM parameters in a dict, converts
pixels/DAC counts back to nm with the conventions of :mod:`atomlib.drivers.createc` (evaluated here
independently of the driver), and records every call in ``calls`` as ``(name, args)``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from atomlib.drivers.createc_dat import DAC_VOLT_PER_COUNT, write_dat
from atomlib.instrument import SafetyError, ScanRegion
from atomlib.sim.twins.common import simulator, tidy

__all__ = ["CREATEC_CONVENTIONS", "CREATEC_DEFAULT_PARAMS", "FakeCOMError", "FakeCreatecCOM"]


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
CREATEC_CONVENTIONS: dict[str, tuple] = {
    "rows": ("first-line-first", "last-line-first"),
    "backward": ("as-forward", "mirrored"),
    "pixel_origin": ("first-line-start", "top-left"),
    "tip_form_sign": (1, -1),
}
"""How the emulated STMAFM may behave, each key's first value the default (the instrument's behaviour as the
driver assumes it). ``rows``: ``scandata`` row 0 is the first scan line (low y) or the last; ``backward``: the
backward image as the forward one or mirrored left-right; ``pixel_origin``: ``latmanip``/``btn_tipform`` pixel
(0, 0) at the first line's low-x end or at the frame's top-left corner (rows counted down from the last line);
``tip_form_sign``: +1 a positive ``TipForm_Z`` approaches the sample, −1 it retracts."""
_DERIVED = ("Length x[A]", "Length y[A]")
_TIP_FORM_MARK_NM = (0.08, 0.25)
"""Height and σ of the cluster of tip material an approach leaves on the surface (what the emulated images
show at the dip point afterwards), nm."""
_DAC_LIMIT = 2**19


class FakeCreatecCOM:
    """A scripted STMAFM COM object backed by a SimulatedMicroscope.

    Parameters
    ----------
    sim : the simulated microscope (default: a new one from ``species``/``tip``/``seed``).
    params : overrides of :data:`CREATEC_DEFAULT_PARAMS`.
    scan_polls : how many ``scanstatus`` reads report 2 (scanning) after ``scanstart()``.
    save_dir : where ``quicksave()`` writes ``.dat`` files (None: nowhere).
    tip_form_changes_tip : ``btn_tipform`` with a positive ``TipForm_Z`` (an approach) gives the simulated tip
        a new random condition.
    convention : how the emulated STMAFM behaves where an instrument might differ from the driver's
        assumptions (:data:`CREATEC_CONVENTIONS`; default: as the driver assumes), to emulate a mis-configured
        or differently-behaving instrument that commissioning must catch.

    An approach (``btn_tipform`` approaching the sample) also leaves a small mound of tip material at the dip
    point in every later image, as a real dip does; a retraction leaves nothing.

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
        convention: dict[str, Any] | None = None,
    ) -> None:
        self.convention = {k: v[0] for k, v in CREATEC_CONVENTIONS.items()}
        for k, v in (convention or {}).items():
            if k not in CREATEC_CONVENTIONS or v not in CREATEC_CONVENTIONS[k]:
                raise ValueError(f"unknown STMAFM convention {k}={v!r}; allowed: {CREATEC_CONVENTIONS}")
            self.convention[k] = v
        self._marks_nm: list[np.ndarray] = []
        self.sim = simulator(sim, species, tip, seed)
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
        """Where image pixel (px, py) is sampled: the first line's low-x end + (px, py) · pitch."""
        off, size, n = self.frame_nm()
        pitch = size / n
        return np.array([off[0] - size / 2 + px * pitch, off[1] + py * pitch])

    def _tip_pixel_to_nm(self, px: float, py: float) -> np.ndarray:
        """Where ``latmanip``/``btn_tipform`` put pixel (px, py), as the ``pixel_origin`` convention says."""
        if self.convention["pixel_origin"] == "top-left":
            return self.pixel_to_nm(px, int(self.params["Num.Y"]) - 1 - py)
        return self.pixel_to_nm(px, py)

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
        _, size, n = self.frame_nm()
        # Image pixel (i, j) is sampled where latmanip pixel (i, j) lies (pixel_to_nm): the region's pixel
        # centres start at the first line's low-x end.
        origin = self.pixel_to_nm(0, 0)
        pitch = size / n
        region = ScanRegion((float(origin[0] + (size - pitch) / 2), float(origin[1] + (size - pitch) / 2)), size, n)
        try:
            scan = self.sim.scan(region, float(self.params["Biasvolt.[mV]"]))
        except SafetyError as exc:
            raise FakeCOMError(f"scanstart refused by the simulated instrument: {exc}") from exc
        self.last_scan = scan
        self._images = (scan.forward_nm, scan.backward_nm)
        if self._marks_nm:
            xs, ys = region.pixel_centers_nm()
            height, sigma = _TIP_FORM_MARK_NM
            marks = sum(height * np.exp(-((xs[None, :] - m[0]) ** 2 + (ys[:, None] - m[1]) ** 2) / (2 * sigma**2))
                        for m in self._marks_nm)
            self._images = (scan.forward_nm + marks, scan.backward_nm + marks)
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
        if self.convention["rows"] == "last-line-first":
            img = img[::-1]
        if channel == 257 and self.convention["backward"] == "mirrored":
            img = img[:, ::-1]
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
        g = tidy(current_pA / (abs(v_mV) * 1e3))
        s, e = self._tip_pixel_to_nm(x0, y0), self._tip_pixel_to_nm(x1, y1)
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
        # TipForm_Z is a Z approach (positive = towards the sample): zero or negative only retracts the tip.
        if self.convention["tip_form_sign"] * float(self.params["TipForm_Z"]) > 0:
            self._marks_nm.append(self._tip_pixel_to_nm(x, y))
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
