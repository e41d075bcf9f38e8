"""Physics-free facts shared by the hardware drivers and the simulator (DESIGN.md seam 1).

* the :class:`Microscope` protocol every backend — the simulator, Createc, Nanonis — implements, its records
  (:class:`ScanRegion`, :class:`Scan`, :class:`Manipulation`) and the optional :class:`GroundTruth` protocol;
* :class:`SafetyLimits`: every command passes them before anything is sent; a refused command raises
  :class:`SafetyError` and nothing partial happens;
* :func:`bias_ramp_mV`: how every backend changes the bias (log steps, never a jump);
* :class:`Species` / :data:`SPECIES`: what an instrument must know of an adatom/surface/regime (lattice
  constant, action ranges, scan bias, default SafetyLimits). The drive physics of each species lives in
  :mod:`atomlib.sim.presets`, which extends these facts.

Physical units are in the names: ``_nm``, ``_mV``, ``_uA_per_V``, ``_A``, ``_s``. This module imports only
numpy, the standard library and :mod:`atomlib.lattice`: both the drivers and the simulator build on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from atomlib.lattice import A_AG111_NM, Lattice

__all__ = [
    "SPECIES",
    "GroundTruth",
    "Manipulation",
    "Microscope",
    "SafetyError",
    "SafetyLimits",
    "Scan",
    "ScanRegion",
    "Species",
    "as_species",
    "bias_ramp_mV",
    "check_int",
    "check_real",
]


class SafetyError(ValueError):
    """A command (or a SafetyLimits configuration) is outside what is allowed; nothing was sent."""


@dataclass(frozen=True)
class ScanRegion:
    """A square-pixel scan frame.

    Parameters
    ----------
    center_nm : (x, y) centre of the frame in the instrument frame, nm.
    size_nm : edge length of the (square) frame, nm. The paper's scans are 7 nm.
    pixels : pixels per line and lines per frame. The paper's scans are 128.
    """

    center_nm: tuple[float, float]
    size_nm: float = 7.0
    pixels: int = 128

    def __post_init__(self) -> None:
        cx, cy = (float(v) for v in self.center_nm)
        if not (math.isfinite(cx) and math.isfinite(cy)):
            raise ValueError(f"ScanRegion.center_nm must be finite, got {self.center_nm!r}")
        object.__setattr__(self, "center_nm", (cx, cy))
        if not (math.isfinite(self.size_nm) and self.size_nm > 0):
            raise ValueError(f"ScanRegion.size_nm must be > 0, got {self.size_nm!r}")
        if int(self.pixels) != self.pixels or self.pixels < 8:
            raise ValueError(f"ScanRegion.pixels must be an integer >= 8, got {self.pixels!r}")
        object.__setattr__(self, "pixels", int(self.pixels))

    @property
    def pixel_nm(self) -> float:
        """Pixel pitch, nm."""
        return self.size_nm / self.pixels

    @property
    def origin_nm(self) -> np.ndarray:
        """Lower-left corner (x, y) of the frame, nm."""
        return np.asarray(self.center_nm) - self.size_nm / 2

    def pixel_centers_nm(self) -> tuple[np.ndarray, np.ndarray]:
        """x coordinates of the columns and y coordinates of the rows (row 0 at the frame's low-y edge), nm."""
        idx = (np.arange(self.pixels) + 0.5) * self.pixel_nm
        x0, y0 = self.origin_nm
        return x0 + idx, y0 + idx

    def contains(self, point_nm: Any, margin_nm: float = 0.0) -> bool:
        """Whether a point lies inside the frame shrunk by ``margin_nm`` on each side."""
        p = np.asarray(point_nm, dtype=float)
        half = self.size_nm / 2 - margin_nm
        return bool(np.all(np.abs(p - np.asarray(self.center_nm)) <= half))


@dataclass
class Scan:
    """A topographic scan: forward and backward images of the same frame.

    ``forward_nm`` / ``backward_nm`` are ``(pixels, pixels)`` float arrays of apparent height in nm, indexed
    ``[row, column]`` with row 0 at the frame's low-y edge and column 0 at its low-x edge (both images in the
    same orientation; the backward image is *not* mirrored).
    """

    forward_nm: np.ndarray
    backward_nm: np.ndarray
    region: ScanRegion
    bias_mV: float
    time_s: float = 0.0
    metadata: dict[str, Any] = field(default_factory=dict)


@dataclass
class Manipulation:
    """The record of one lateral manipulation.

    ``current_A`` is the tunnelling current sampled along the tip path; ``tip_x_nm``/``tip_y_nm``/``tip_z_nm``
    the tip position at the same samples, ``time_s`` their times (from the start of the manipulation).
    """

    start_nm: np.ndarray
    end_nm: np.ndarray
    bias_mV: float
    conductance_uA_per_V: float
    current_A: np.ndarray
    tip_x_nm: np.ndarray
    tip_y_nm: np.ndarray
    tip_z_nm: np.ndarray
    time_s: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Microscope(Protocol):
    """What atomlib needs from a microscope. Coordinates are in the instrument frame, nm."""

    limits: SafetyLimits

    def scan(self, region: ScanRegion, bias_mV: float) -> Scan:
        """Take a forward + backward topographic scan of ``region`` at ``bias_mV``."""
        ...

    def lateral_manipulation(
        self, start_nm: Any, end_nm: Any, bias_mV: float, conductance_uA_per_V: float
    ) -> Manipulation:
        """Move the tip from ``start_nm`` to ``end_nm`` at the given bias and tunnelling conductance."""
        ...

    def close(self) -> None:
        """Release the connection; idempotent."""
        ...


@runtime_checkable
class GroundTruth(Protocol):
    """Optional: backends that know the truth (the simulator). Used for evaluation and scoring only, never by
    the agent. Positions are in the instrument frame, nm, except ``lattice`` (the surface frame: instrument =
    surface + ``drift_offset_nm``)."""

    lattice: Lattice
    """The true adsorption lattice, surface frame."""

    @property
    def drift_offset_nm(self) -> np.ndarray:
        """Where the surface origin appears in the instrument frame now, nm."""
        ...

    def true_adatom_positions_nm(self) -> np.ndarray:
        """``(n, 2)`` true adatom positions in the instrument frame, nm."""
        ...

    def true_nearest_site_nm(self, point_nm: np.ndarray) -> np.ndarray:
        """The adsorption site nearest to ``point_nm``, nm."""
        ...


@runtime_checkable
class SeedableBackend(Protocol):
    """Optional: a backend with randomness of its own (a simulator's noise, physics and tip changes) that can be
    seeded. The env seeds such a backend on ``reset(seed=...)``; an instrument has no randomness and no ``seed``."""

    def seed(self, seed: int | None) -> None:
        """Re-seed the backend's random generator (its sample: adatoms, tip, lattice, stays as it is)."""


def _check_range(name: str, lo: float, hi: float) -> None:
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise SafetyError(f"SafetyLimits.{name} must be finite, got ({lo!r}, {hi!r})")
    if lo > hi:
        raise SafetyError(f"SafetyLimits.{name} is inconsistent: low {lo!r} > high {hi!r}")


@dataclass(frozen=True)
class SafetyLimits:
    """Limits checked before every command to a microscope (and the simulator).

    Parameters
    ----------
    bias_mV : (low, high) allowed manipulation bias magnitude range, mV.
    conductance_uA_per_V : (low, high) allowed manipulation conductance range, µA/V.
    max_current_A : largest allowed set-point current |V·G| during a manipulation, A.
    max_travel_nm : longest allowed tip path of one manipulation, nm.
    frame_center_nm, frame_half_width_nm : the square the tip may visit (instrument frame), nm.
    scan_bias_mV : (low, high) allowed scan bias magnitude, mV.
    max_scan_size_nm : largest allowed scan frame, nm.
    damage_bias_mV, damage_conductance_uA_per_V : a manipulation with |V| ≥ damage_bias_mV *and*
        G ≥ damage_conductance_uA_per_V damages tip and sample and is always refused.
    max_tip_form_approach_nm : deepest allowed tip-forming approach (the tip moved towards the sample), nm.
        The default, 5.5 nm, is the deepest approach the paper's own instrument code uses (20–55 Å).
    max_tip_speed_nm_per_s : fastest allowed lateral tip speed of a manipulation (Nanonis follow-me), nm/s.
        The default, 10 nm/s, is ten times the drivers' and the simulator's drag speed (1 nm/s).
    """

    bias_mV: tuple[float, float] = (1.0, 20.0)
    conductance_uA_per_V: tuple[float, float] = (0.5, 10.0)
    max_current_A: float = 200e-9
    max_travel_nm: float = 4.0
    frame_center_nm: tuple[float, float] = (0.0, 0.0)
    frame_half_width_nm: float = 1000.0
    scan_bias_mV: tuple[float, float] = (10.0, 2000.0)
    max_scan_size_nm: float = 200.0
    damage_bias_mV: float = 500.0
    damage_conductance_uA_per_V: float = 0.1
    max_tip_form_approach_nm: float = 5.5
    max_tip_speed_nm_per_s: float = 10.0

    def __post_init__(self) -> None:
        _check_range("bias_mV", *self.bias_mV)
        _check_range("conductance_uA_per_V", *self.conductance_uA_per_V)
        _check_range("scan_bias_mV", *self.scan_bias_mV)
        if self.bias_mV[0] < 0 or self.conductance_uA_per_V[0] <= 0 or self.scan_bias_mV[0] < 0:
            raise SafetyError(
                "SafetyLimits ranges are magnitudes: bias_mV and scan_bias_mV must be >= 0 and "
                f"conductance_uA_per_V > 0, got {self.bias_mV}, {self.scan_bias_mV}, {self.conductance_uA_per_V}"
            )
        fc = tuple(self.frame_center_nm)
        if len(fc) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in fc):
            raise SafetyError(f"SafetyLimits.frame_center_nm must be a finite (x, y) pair in nm, got {self.frame_center_nm!r}")
        for name in ("max_current_A", "max_travel_nm", "frame_half_width_nm", "max_scan_size_nm",
                     "damage_bias_mV", "damage_conductance_uA_per_V", "max_tip_form_approach_nm",
                     "max_tip_speed_nm_per_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise SafetyError(f"SafetyLimits.{name} must be a finite positive number, got {v!r}")
        lowest_current = self.bias_mV[0] * 1e-3 * self.conductance_uA_per_V[0] * 1e-6
        if lowest_current > self.max_current_A:
            raise SafetyError(
                f"SafetyLimits are inconsistent: the smallest allowed bias × conductance gives "
                f"{lowest_current:.3g} A, above max_current_A={self.max_current_A:.3g} A"
            )

    # -- checks ---------------------------------------------------------------------------------------------
    def check_point(self, what: str, p: np.ndarray) -> None:
        """Raise :class:`SafetyError` unless ``p`` is a finite (x, y) inside the square the tip may visit."""
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise SafetyError(f"{what} must be a finite (x, y) pair in nm, got {p!r}")
        off = np.abs(p - np.asarray(self.frame_center_nm))
        if np.any(off > self.frame_half_width_nm):
            raise SafetyError(
                f"{what}={p.tolist()} nm is outside the allowed frame: centre {list(self.frame_center_nm)} nm "
                f"± {self.frame_half_width_nm} nm"
            )

    def check_manipulation(self, start_nm: Any, end_nm: Any, bias_mV: float, conductance_uA_per_V: float) -> None:
        """Raise :class:`SafetyError` unless the lateral manipulation is allowed."""
        s = np.asarray(start_nm, dtype=float)
        e = np.asarray(end_nm, dtype=float)
        self.check_point("tip start", s)
        self.check_point("tip end", e)
        v = float(bias_mV)
        g = float(conductance_uA_per_V)
        if not math.isfinite(v) or not (self.bias_mV[0] <= abs(v) <= self.bias_mV[1]):
            raise SafetyError(f"bias {v!r} mV is outside the allowed |V| range {list(self.bias_mV)} mV")
        if not math.isfinite(g) or not (self.conductance_uA_per_V[0] <= g <= self.conductance_uA_per_V[1]):
            raise SafetyError(
                f"conductance {g!r} µA/V is outside the allowed range {list(self.conductance_uA_per_V)} µA/V"
            )
        current = abs(v) * 1e-3 * g * 1e-6
        if current > self.max_current_A:
            raise SafetyError(
                f"set-point current |V·G| = {current:.3g} A (bias {v} mV × {g} µA/V) exceeds "
                f"max_current_A={self.max_current_A:.3g} A"
            )
        if abs(v) >= self.damage_bias_mV and g >= self.damage_conductance_uA_per_V:
            raise SafetyError(
                f"bias {v} mV with conductance {g} µA/V damages tip and sample "
                f"(refused when |V| >= {self.damage_bias_mV} mV and G >= {self.damage_conductance_uA_per_V} µA/V)"
            )
        travel = float(np.linalg.norm(e - s))
        if travel > self.max_travel_nm:
            raise SafetyError(f"tip travel {travel:.3f} nm exceeds max_travel_nm={self.max_travel_nm} nm")

    def check_scan(self, region: ScanRegion, bias_mV: float) -> None:
        """Raise :class:`SafetyError` unless the scan is allowed."""
        v = float(bias_mV)
        if not math.isfinite(v) or not (self.scan_bias_mV[0] <= abs(v) <= self.scan_bias_mV[1]):
            raise SafetyError(f"scan bias {v!r} mV is outside the allowed |V| range {list(self.scan_bias_mV)} mV")
        if region.size_nm > self.max_scan_size_nm:
            raise SafetyError(f"scan size {region.size_nm} nm exceeds max_scan_size_nm={self.max_scan_size_nm} nm")
        c = np.asarray(region.center_nm, dtype=float)
        h = region.size_nm / 2
        for corner in (c + [-h, -h], c + [h, h]):
            self.check_point("scan frame corner", corner)


# -- option validation (shared by every driver's options) ---------------------------------------------------


def check_int(name: str, value: Any, minimum: int, unit: str = "") -> None:
    """ValueError unless ``value`` is an integer >= ``minimum``; ``unit`` (e.g. ``" (ms)"``) ends the message."""
    if int(value) != value or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}{unit}, got {value!r}")


def check_real(name: str, value: float, minimum: float, *, strict: bool, unit: str = "") -> None:
    """ValueError unless ``value`` is finite and > ``minimum`` (``strict``) or >= ``minimum``."""
    ok = math.isfinite(value) and (value > minimum if strict else value >= minimum)
    if not ok:
        raise ValueError(f"{name} must be {'>' if strict else '>='} {minimum}{unit}, got {value!r}")


# -- bias ramps ----------------------------------------------------------------------------------------------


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
    check_int("steps_per_decade", steps_per_decade, 1)
    check_real("flip_mV", flip_mV, 0, strict=True)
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


# -- species facts -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Species:
    """What an instrument must know of an adatom/surface/regime: geometry, action ranges, limits.

    The simulator's :class:`~atomlib.sim.presets.SpeciesPreset` extends it with the drive physics.
    """

    key: str
    """Short name used in configs (``ag``, ``co_close``, ``co_highbias``)."""
    label: str
    """Human-readable name."""
    a_nm: float
    """Surface lattice constant, nm."""
    bias_mV: tuple[float, float]
    """Manipulation bias range of the action, mV."""
    conductance_uA_per_V: tuple[float, float]
    """Manipulation conductance range of the action, µA/V."""
    scan_bias_mV: float = 500.0
    """Imaging bias, mV (the paper's scans: 500 mV)."""
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    """What any command for this species may do."""

    def __post_init__(self) -> None:
        o = f"{type(self).__name__}({self.key})"
        for name in ("bias_mV", "conductance_uA_per_V"):
            lo, hi = getattr(self, name)
            if not (0 < lo < hi):
                raise ValueError(f"{o}.{name} must be 0 < low < high, got {(lo, hi)}")
            lim = getattr(self.limits, name)
            if lo < lim[0] or hi > lim[1]:
                raise ValueError(f"{o}.{name}={(lo, hi)} lies outside its SafetyLimits {lim}")


_PULLING_LIMITS = SafetyLimits(
    bias_mV=(1.0, 20.0), conductance_uA_per_V=(0.5, 10.0), max_current_A=200e-9, max_travel_nm=4.0
)

SPECIES: dict[str, Species] = {
    "ag": Species(
        key="ag", label="Ag on Ag(111)", a_nm=A_AG111_NM, bias_mV=(5.0, 15.0),
        conductance_uA_per_V=(3.0, 6.0), limits=_PULLING_LIMITS,
    ),
    "co_close": Species(
        key="co_close", label="Co on Ag(111), close proximity", a_nm=A_AG111_NM, bias_mV=(5.0, 15.0),
        conductance_uA_per_V=(3.0, 6.0), limits=_PULLING_LIMITS,
    ),
    "co_highbias": Species(
        key="co_highbias", label="Co on Ag(111), high bias", a_nm=A_AG111_NM, bias_mV=(1500.0, 3000.0),
        conductance_uA_per_V=(0.008, 0.024),
        limits=SafetyLimits(bias_mV=(1.0, 3500.0), conductance_uA_per_V=(0.002, 10.0), max_current_A=200e-9,
                            max_travel_nm=4.0, damage_bias_mV=500.0, damage_conductance_uA_per_V=0.1,
                            scan_bias_mV=(10.0, 3500.0)),
    ),
}
"""The instrument facts of each species/regime, by key (the simulator's presets extend these)."""


def as_species(key: str | Species) -> Species:
    """The species facts for ``key``; a :class:`Species` (or SpeciesPreset) passes through."""
    if isinstance(key, Species):
        return key
    try:
        return SPECIES[key]
    except KeyError:
        raise ValueError(f"unknown species {key!r}; allowed: {sorted(SPECIES)}") from None
