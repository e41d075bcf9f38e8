"""Commissioning a microscope: check, at the instrument, every convention the drivers rely on, and record it.

The drivers (:mod:`atomlib.drivers`) follow conventions that public sources do not settle (HARDWARE.md,
"Conventions"): which signal is Z and in what unit, which way up the image rows come, whether the backward
image is mirrored, where ``latmanip`` pixel (0, 0) lies, which sign of ``TipForm_Z`` approaches the sample,
whether the Z controller regulates a positive set-point at negative bias. A convention that is wrong at an
instrument does not fail loudly: the tip goes somewhere else. :class:`Commissioning` checks each one with the
instrument itself (an adatom as the known feature), each check giving PASS, FAIL or SKIP (not applicable to this
driver) with what it saw, and :meth:`Commissioning.write_record` writes the record
(:mod:`atomlib.drivers.commissioning_record`) that arms the instrument: passing only when no check failed.

The checks, in order (each needs the one before it; one that cannot run is a FAIL):

=================  ==========================================================================================
``z_channel``      a scan gives a topography image (Nanonis: the slot of ``z_channel_name`` in the signal list,
                   and the image's reply names it) in nm: an adatom's apparent height is 0.02–1 nm
``row_order``      the adatom, imaged at the centre of one frame, is found at the same place in a frame shifted
                   by a quarter frame in x and y (rows stored the other way up move it by twice the shift in y,
                   mirrored columns in x)
``backward_scan``  the backward image shows the adatom where the forward image does (a mirrored backward
                   image moves it by twice its distance from the frame's centre line)
``pixel_origin``   a short deliberate drag from the adatom moves it along the drag (image pixel and
                   manipulation pixel are the same place); an origin elsewhere drags empty surface
``tip_form_sign``  Createc: the smallest dip, away from the adatoms, leaves a mark in the next image (an
                   approach touches the surface; an inverted sign retracts and leaves nothing)
``setpoint_sign``  Nanonis: at negative imaging bias the current regulates to the imaging set-point's magnitude
=================  ==========================================================================================

A commissioning in a dry run rehearses the sequence on the dry run's simulated instrument; its record says so
and arms nothing. The tolerances are a few pixels: each wrong convention moves the adatom by nanometres.
"""

from __future__ import annotations

import datetime as dt
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from atomlib.backends import command_mode
from atomlib.data.store import write_json
from atomlib.drivers.commissioning_record import SCHEMA, CommissioningError
from atomlib.drivers.createc import CreatecError, CreatecMicroscope
from atomlib.drivers.nanonis import NanonisChannelError, NanonisConventionError, NanonisMicroscope
from atomlib.instrument import Scan, ScanRegion
from atomlib.vision import locate_adatoms, remove_background

__all__ = ["CHECKS", "CheckResult", "Commissioning"]

CHECKS = ("z_channel", "row_order", "backward_scan", "pixel_origin", "tip_form_sign", "setpoint_sign")
"""The checks, in the order they run."""
_HEIGHT_NM = (0.02, 1.0)
"""An adatom's apparent height in a topography image in nm lies in this range (in Å or m it would not)."""
_MARK_NM = 0.02
"""Smallest height change at the dip point that counts as a mark left by the dip, nm."""


@dataclass(frozen=True)
class CheckResult:
    """One check's outcome: ``status`` PASS, FAIL or SKIP, and what it saw."""

    name: str
    status: str
    saw: str

    def __str__(self) -> str:
        return f"{self.status} {self.name}: {self.saw}"


def _fmt(p: Any) -> str:
    return "(" + ", ".join(f"{v:+.3f}" for v in np.asarray(p, dtype=float)) + ") nm"


def _height_at(scan: Scan, p: np.ndarray, radius_nm: float) -> float:
    """Highest levelled forward-image height within ``radius_nm`` of ``p``, nm."""
    img = remove_background(scan.forward_nm)
    xs, ys = scan.region.pixel_centers_nm()
    near = (xs[None, :] - p[0]) ** 2 + (ys[:, None] - p[1]) ** 2 <= radius_nm**2
    return float(img[near].max()) if near.any() else float("nan")


class Commissioning:
    """The commissioning checks on one open driver (module docstring), run one call each, in order.

    Parameters
    ----------
    scope : an open Createc or Nanonis driver (a dry run, an emulator, or the instrument opened with
        ``commissioning=True``).
    backend : the :mod:`atomlib.backends` name it was opened as (the record is for that backend only).
    center_nm : centre of the first frame: put an isolated adatom near it, nm.
    scan_size_nm, scan_pixels : the frames imaged (the paper's 7 nm, 128 px).
    drag_nm : length of the deliberate drag along +x, nm.
    tip_form_dip_nm : the smallest dip of the tip-form check (Createc ``TipForm_Z`` approach), nm.
    drag_attempts : a drag that does not move the adatom is tried again up to this many times (a manipulation
        does not always succeed; a wrong pixel origin never does).
    """

    def __init__(
        self,
        scope: Any,
        backend: str,
        *,
        center_nm: tuple[float, float] = (0.0, 0.0),
        scan_size_nm: float = 7.0,
        scan_pixels: int = 128,
        drag_nm: float = 1.0,
        tip_form_dip_nm: float = 0.2,
        drag_attempts: int = 5,
    ) -> None:
        if not isinstance(scope, CreatecMicroscope | NanonisMicroscope):
            raise TypeError(
                f"commissioning checks a Createc or Nanonis driver (a dry run, an emulator or the instrument), "
                f"not {scope!r}: the simulator has no conventions to check"
            )
        if not (math.isfinite(drag_nm) and 0 < drag_nm <= scope.limits.max_travel_nm):
            raise ValueError(f"drag_nm={drag_nm!r} must be in (0, max_travel_nm={scope.limits.max_travel_nm}] nm")
        self.scope, self.backend = scope, str(backend)
        self.dry_run = command_mode(scope) == "DRY-RUN"
        self.first = ScanRegion(tuple(center_nm), scan_size_nm, scan_pixels)
        self.drag_nm, self.tip_form_dip_nm, self.drag_attempts = float(drag_nm), float(tip_form_dip_nm), drag_attempts
        self.tolerance_nm = max(2 * self.first.pixel_nm, 0.1)
        self.results: dict[str, CheckResult] = {}
        self.atom_nm: np.ndarray | None = None  # the known feature, where the latest image shows it
        self.frame: ScanRegion | None = None  # the shifted frame of the later checks
        self._last: Scan | None = None  # the latest image of that frame

    # -- helpers -------------------------------------------------------------------------------------------
    def _done(self, name: str, status: str, saw: str) -> CheckResult:
        self.results[name] = CheckResult(name, status, saw)
        return self.results[name]

    def _needs(self, name: str, *before: str) -> CheckResult | None:
        """A FAIL for ``name`` if a check it builds on did not pass, else None."""
        for b in before:
            if b not in self.results or self.results[b].status != "PASS":
                return self._done(name, "FAIL", f"not run: it needs a passing {b} check first")
        return None

    def _scan(self, region: ScanRegion) -> Scan:
        return self.scope.scan(region, self.scope.species.scan_bias_mV)

    @staticmethod
    def _atoms(scan: Scan, image: np.ndarray) -> np.ndarray:
        """Adatoms in one image alone (its own forward/backward pairing would hide a mirrored backward)."""
        return locate_adatoms(Scan(image, image, scan.region, scan.bias_mV))

    @staticmethod
    def _nearest(atoms: np.ndarray, p: np.ndarray) -> np.ndarray | None:
        if len(atoms) == 0:
            return None
        return atoms[int(np.argmin(np.linalg.norm(atoms - p, axis=1)))]

    def describe_instrument(self) -> str:
        """The instrument's own settings as it reports them (piezo constants, gains, signal list, frame)."""
        lines = [f"{self.backend} ({command_mode(self.scope)}), species {self.scope.species.key}"]
        for k, v in self.scope.instrument_settings().items():
            if isinstance(v, list):
                v = f"{len(v)} signals: " + ", ".join(f"{i}: {n}" for i, n in enumerate(v) if not n.startswith(
                    ("Input", "Internal")))
            lines.append(f"  {k} = {v}")
        if isinstance(self.scope, CreatecMicroscope):
            f = self.scope.read_frame()
            lines.append(f"  frame: {f.num_x} × {f.num_y} px, {f.size_nm:.4g} nm, first line centred at "
                         f"{_fmt(f.offset_nm)} (OffsetX {f.offset_x_dac:g}, OffsetY {f.offset_y_dac:g} DAC)")
        else:
            lines += [f"  {k} = {v}" for k, v in self.scope.read_state().items()]
        lines.append(f"  limits: {self.scope.limits}")
        return "\n".join(lines)

    # -- the checks ----------------------------------------------------------------------------------------
    def check_z_channel(self) -> CheckResult:
        """A topography image in nm: the adatom nearest the first frame's centre, and its apparent height."""
        try:
            scan = self._scan(self.first)
        except (NanonisChannelError, CreatecError, ValueError) as exc:
            return self._done("z_channel", "FAIL", f"no topography image: {exc}")
        where = scan.metadata.get("z_channel", "scandata channels 1/257, unit 4 (nm)")
        atom = self._nearest(self._atoms(scan, scan.forward_nm), np.asarray(self.first.center_nm))
        if atom is None:
            return self._done("z_channel", "FAIL", f"image from {where}, but no adatom in it: centre the frame "
                                                   "(center_nm) on an isolated adatom")
        h = _height_at(scan, atom, 2 * self.first.pixel_nm)
        self.atom_nm = atom
        ok = _HEIGHT_NM[0] <= h <= _HEIGHT_NM[1]
        return self._done("z_channel", "PASS" if ok else "FAIL",
                          f"image from {where}; adatom at {_fmt(atom)}, apparent height {h:.3f} nm"
                          + ("" if ok else f", outside {list(_HEIGHT_NM)} nm: is the channel Z, in nm?"))

    def check_row_order(self) -> CheckResult:
        """The adatom at the first frame's centre stays put in a frame shifted by a quarter frame."""
        if (r := self._needs("row_order", "z_channel")) is not None:
            return r
        shift = np.full(2, self.first.size_nm / 4)
        self.frame = ScanRegion(tuple(self.atom_nm + shift), self.first.size_nm, self.first.pixels)
        scan = self._scan(self.frame)
        seen = self._nearest(self._atoms(scan, scan.forward_nm), self.atom_nm)
        if seen is None:
            return self._done("row_order", "FAIL", f"no adatom in the frame shifted by {_fmt(shift)}")
        d = seen - self.atom_nm
        ok = bool(np.all(np.abs(d) <= self.tolerance_nm))
        hint = "" if ok else "; " + " and ".join(
            w for w, bad in (("columns mirrored (x)", abs(d[0]) > self.tolerance_nm),
                             ("rows the other way up (y)", abs(d[1]) > self.tolerance_nm)) if bad
        ) + f": a flipped axis moves it by twice the shift, {2 * shift[0]:.2f} nm"
        self.atom_nm, self._last = seen, scan
        return self._done("row_order", "PASS" if ok else "FAIL",
                          f"adatom at {_fmt(seen - d)} in a frame centred on it, at {_fmt(seen)} in one shifted by "
                          f"{_fmt(shift)}: moved {_fmt(d)} (tolerance {self.tolerance_nm:.3f} nm){hint}")

    def check_backward_scan(self) -> CheckResult:
        """The backward image shows the adatom where the forward image does."""
        if (r := self._needs("backward_scan", "row_order")) is not None:
            return r
        back = self._nearest(self._atoms(self._last, self._last.backward_nm), self.atom_nm)
        if back is None:
            return self._done("backward_scan", "FAIL", "no adatom in the backward image")
        d = back - self.atom_nm
        ok = bool(np.linalg.norm(d) <= self.tolerance_nm)
        return self._done("backward_scan", "PASS" if ok else "FAIL",
                          f"forward image: adatom at {_fmt(self.atom_nm)}, backward: {_fmt(back)}, apart {_fmt(d)}"
                          + ("" if ok else "; the backward image is mirrored (or shifted) on this instrument"))

    def check_pixel_origin(self) -> CheckResult:
        """A drag from where the image shows the adatom moves it along the drag."""
        if (r := self._needs("pixel_origin", "backward_scan")) is not None:
            return r
        sp = self.scope.species
        bias, g = float(np.mean(sp.bias_mV)), float(sp.conductance_uA_per_V[1])
        step = np.array([self.drag_nm, 0.0])
        start = self.atom_nm.copy()
        notes = []
        for attempt in range(1, self.drag_attempts + 1):
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                self.scope.lateral_manipulation(self.atom_nm, self.atom_nm + step, bias, g)
            notes += [str(w.message) for w in caught]
            scan = self._scan(self.frame)
            after = self._nearest(self._atoms(scan, scan.forward_nm), self.atom_nm + step)
            moved = np.zeros(2) if after is None else after - self.atom_nm
            along = float(moved @ step) / self.drag_nm
            if after is not None and along >= min(0.5 * sp.a_nm, 0.3 * self.drag_nm):
                self.atom_nm, self._last = after, scan
                return self._done("pixel_origin", "PASS",
                                  f"drag {attempt} of {_fmt(step)} from the adatom at {_fmt(start)} moved it by "
                                  f"{_fmt(after - start)}, {along:.3f} nm along the drag")
            if after is not None and np.linalg.norm(after - self.atom_nm) <= self.tolerance_nm:
                self.atom_nm = after
        return self._done("pixel_origin", "FAIL",
                          f"{self.drag_attempts} drags of {_fmt(step)} from the adatom at {_fmt(start)} ({bias:g} mV, "
                          f"{g:g} µA/V) did not move it along the drag (last seen at {_fmt(self.atom_nm)}): the "
                          "manipulation pixels are not where the image pixels are"
                          + (f"; the driver warned: {notes[-1]}" if notes else ""))

    def check_tip_form_sign(self) -> CheckResult:
        """Createc: the smallest dip, away from the adatoms, leaves a mark where it was made."""
        if not isinstance(self.scope, CreatecMicroscope):
            return self._done("tip_form_sign", "SKIP", "this driver does not form tips")
        if (r := self._needs("tip_form_sign", "pixel_origin")) is not None:
            return r
        atoms = self._atoms(self._last, self._last.forward_nm)
        c, half = np.asarray(self.frame.center_nm), self.frame.size_nm / 2 - 1.0
        grid = np.stack(np.meshgrid(np.linspace(-half, half, 9), np.linspace(-half, half, 9)), -1).reshape(-1, 2) + c
        far = np.min(np.linalg.norm(grid[:, None] - atoms[None], axis=2), axis=1) if len(atoms) else np.ones(len(grid))
        point = grid[int(np.argmax(far))]
        radius = 3 * self.frame.pixel_nm
        before = _height_at(self._last, point, radius)
        sent = self.scope.tip_form(point, self.tip_form_dip_nm)
        after = _height_at(self._scan(self.frame), point, radius)
        ok = after - before >= _MARK_NM
        return self._done("tip_form_sign", "PASS" if ok else "FAIL",
                          f"a {self.tip_form_dip_nm:g} nm dip (TipForm_Z = {sent['TipForm_Z']:.4g}) at {_fmt(point)} "
                          f"changed the height there by {after - before:+.3f} nm"
                          + ("" if ok else f" (a dip leaves ≥ {_MARK_NM} nm): no mark, so the tip did not touch — "
                                           "TipForm_Z's sign is inverted on this instrument (positive retracts)?"))

    def check_setpoint_sign(self) -> CheckResult:
        """Nanonis: at negative imaging bias the Z controller regulates to the set-point's magnitude."""
        if not isinstance(self.scope, NanonisMicroscope):
            return self._done("setpoint_sign", "SKIP", "this driver sets no imaging set-point (the Createc "
                                                       "manipulation current, Latmanlgi, is a magnitude)")
        bias = -abs(self.scope.species.scan_bias_mV)
        want = self.scope.options.imaging_current_A
        try:
            i = self.scope.current_at_bias(bias)
        except NanonisConventionError as exc:
            return self._done("setpoint_sign", "FAIL", str(exc))
        return self._done("setpoint_sign", "PASS", f"at {bias:g} mV the current is {i:.3g} A at the imaging "
                                                   f"set-point {want:.3g} A: the magnitude is regulated")

    def driver_verdict(self, path: str | Path) -> str:
        """What the driver says of the record at ``path`` when asked to arm with it (nothing is armed here)."""
        armed = self.scope.commissioning
        try:
            rec = self.scope.verify_commissioning(path, backend=self.backend)
        except CommissioningError as exc:
            return f"REFUSED by the driver: {exc}"
        finally:
            self.scope.commissioning = armed  # a verdict, not an arming: the scope stays as it was
        return f"VERIFIED by the driver: record of {rec['created_utc']} matches the instrument"

    def run_all(self) -> list[CheckResult]:
        """Every check of :data:`CHECKS`, in order."""
        return [getattr(self, f"check_{name}")() for name in CHECKS]

    # -- the record ----------------------------------------------------------------------------------------
    def record(self, species: str | None = None) -> dict[str, Any]:
        """The commissioning record of the checks run so far (a check not run counts as failed)."""
        checks = [self.results.get(n, CheckResult(n, "FAIL", "not run")) for n in CHECKS]
        return {
            "schema": SCHEMA,
            "backend": self.backend,
            "driver": self.scope.DRIVER,
            "dry_run": self.dry_run,
            "created_utc": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "species": species or self.scope.species.key,
            "settings": self.scope.instrument_settings(),
            "conventions": self.scope.conventions(),
            "checks": [{"name": c.name, "status": c.status, "saw": c.saw} for c in checks],
            "passed": all(c.status != "FAIL" for c in checks),
        }

    def write_record(self, path: str | Path, species: str | None = None) -> str:
        """Write the record to ``path`` atomically (a failed one too: it replaces an older passing record, so
        the instrument cannot be armed on what no longer holds); returns a one-line summary."""
        rec = self.record(species)
        write_json(path, rec)
        failed = [c["name"] for c in rec["checks"] if c["status"] == "FAIL"]
        if failed:
            return f"FAILED: {', '.join(failed)}; record written to {path}, it arms nothing"
        what = "a dry-run rehearsal, it arms nothing" if self.dry_run else f"arm with it: arm(scope, {str(path)!r})"
        return f"PASSED: every check; record written to {path} ({what})"
