"""The Microscope protocol, its result types, and SafetyLimits (DESIGN.md seam 1).

Every backend — the simulator, Createc, Nanonis — implements :class:`Microscope`. Physical units are in the
names: ``_nm``, ``_mV``, ``_uA_per_V``, ``_A``, ``_s``. Every command passes :class:`SafetyLimits` before
anything is sent; a refused command raises :class:`SafetyError` and nothing partial happens.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "ScanRegion",
    "Scan",
    "Manipulation",
    "Microscope",
    "GroundTruth",
    "SafetyLimits",
    "SafetyError",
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

    limits: "SafetyLimits"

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
    """Optional: backends that know the truth (the simulator). Used for evaluation only, never by the agent."""

    def true_adatom_positions_nm(self) -> np.ndarray:
        """``(n, 2)`` true adatom positions in the instrument frame, nm."""
        ...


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
                     "damage_bias_mV", "damage_conductance_uA_per_V"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise SafetyError(f"SafetyLimits.{name} must be a finite positive number, got {v!r}")
        lowest_current = self.bias_mV[0] * 1e-3 * self.conductance_uA_per_V[0] * 1e-6
        if lowest_current > self.max_current_A:
            raise SafetyError(
                f"SafetyLimits are inconsistent: the smallest allowed bias × conductance gives "
                f"{lowest_current:.3g} A, above max_current_A={self.max_current_A:.3g} A"
            )
        if self.bias_mV[1] >= self.damage_bias_mV and self.conductance_uA_per_V[1] >= self.damage_conductance_uA_per_V:
            # Allowed, but then the combination check below refuses the corner; nothing to do here.
            pass

    # -- checks ---------------------------------------------------------------------------------------------
    def _check_point(self, what: str, p: np.ndarray) -> None:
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
        self._check_point("tip start", s)
        self._check_point("tip end", e)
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
            self._check_point("scan frame corner", corner)
