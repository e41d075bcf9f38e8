"""Ag(111) surface geometry: adsorption sites, nearest sites and the precision limits of the paper.

The fcc hollow sites form a triangular lattice with lattice constant ``a`` (0.288 nm for Ag(111)); the hcp
hollows sit at a/√3 from them along ⟨11-2⟩, so fcc + hcp together form a honeycomb with nearest-neighbour
distance a/√3 = 0.1663 nm. Top sites (above first-layer atoms) complete the picture but are not adsorption sites.

References: the paper's Fig. 1b and Methods ("Probability of atom occupying the nearest site"), SIMULATOR.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np

A_AG111_NM = 0.288
"""Surface lattice constant of Ag(111), nm."""

SiteKinds = Literal["fcc", "hcp", "fcc+hcp", "top"]
FCC, HCP, TOP = 0, 1, 2
KIND_NAMES = ("fcc", "hcp", "top")


def _sector_mean_distance(inradius: float, n_sides: int) -> float:
    """Mean distance from the centre of a regular n-gon of the given inradius, over its area (closed form)."""
    alpha = math.pi / n_sides
    sec, tan = 1 / math.cos(alpha), math.tan(alpha)
    int_sec3 = 0.5 * (sec * tan + math.log(sec + tan))
    return 2 * inradius / 3 * int_sec3 / tan


def success_threshold_nm(a_nm: float = A_AG111_NM) -> float:
    """The paper's success threshold and worst-case error a/√3, nm."""
    return a_nm / math.sqrt(3)


def mean_nearest_distance_nm(kinds: Literal["fcc", "fcc+hcp"] = "fcc", a_nm: float = A_AG111_NM) -> float:
    """Mean distance from a uniformly random point to its nearest site (the precision floor), nm.

    fcc only: the Voronoi cell is a hexagon of inradius a/2 → 0.1011 nm for Ag(111).
    fcc + hcp: the honeycomb's Voronoi cell is a triangle of inradius a/(2√3) → 0.0765 nm.
    """
    if kinds == "fcc":
        return _sector_mean_distance(a_nm / 2, 6)
    if kinds == "fcc+hcp":
        return _sector_mean_distance(a_nm / (2 * math.sqrt(3)), 3)
    raise ValueError(f"kinds must be 'fcc' or 'fcc+hcp', got {kinds!r}")


MEAN_NEAREST_FCC_NM = mean_nearest_distance_nm("fcc")
MEAN_NEAREST_FCC_HCP_NM = mean_nearest_distance_nm("fcc+hcp")
MAX_ERROR_NM = success_threshold_nm()


def p_nearest_given_error(error_nm, kinds: Literal["fcc", "fcc+hcp"] = "fcc", a_nm: float = A_AG111_NM):
    """P(adatom is on the site nearest to the target | error ε), closed form (paper Methods, Fig. 2c).

    fcc only: 1 for ε ≤ a/2, then 1 − (6/π)·arccos((a/2)/ε), 0 for ε ≥ a/√3.
    fcc + hcp: 1 for ε ≤ a/(2√3), then 1 − (3/π)·arccos((a/(2√3))/ε), 0 for ε ≥ a/√3.
    Accepts scalars or arrays (nm); returns the same shape.
    """
    eps = np.asarray(error_nm, dtype=float)
    if np.any(eps < 0) or not np.all(np.isfinite(eps)):
        raise ValueError("error_nm must be finite and >= 0")
    if kinds == "fcc":
        r, n = a_nm / 2, 6
    elif kinds == "fcc+hcp":
        r, n = a_nm / (2 * math.sqrt(3)), 3
    else:
        raise ValueError(f"kinds must be 'fcc' or 'fcc+hcp', got {kinds!r}")
    with np.errstate(divide="ignore", invalid="ignore"):
        p = 1 - (n / math.pi) * np.arccos(np.clip(r / np.where(eps > 0, eps, 1.0), -1, 1))
    p = np.where(eps <= r, 1.0, np.clip(p, 0.0, 1.0))
    p = np.where(eps >= success_threshold_nm(a_nm), 0.0, p)
    return p if p.ndim else float(p)


def integrated_p_nearest(errors_nm, kinds: Literal["fcc", "fcc+hcp"] = "fcc", a_nm: float = A_AG111_NM) -> float:
    """The paper's Eq. 2: ∫ p(ε) P(nearest | ε) dε estimated from observed errors (their mean of P)."""
    errors = np.asarray(errors_nm, dtype=float).ravel()
    if errors.size == 0:
        raise ValueError("integrated_p_nearest needs at least one error value")
    return float(np.mean(p_nearest_given_error(errors, kinds, a_nm)))


@dataclass(frozen=True)
class Lattice:
    """An Ag(111)-like surface lattice of given orientation and offset.

    Parameters
    ----------
    a_nm : lattice constant, nm.
    orientation_rad : angle of the first lattice vector (a close-packed ⟨1-10⟩ row) from the x axis, rad.
    offset_nm : position of one fcc site, nm.
    """

    a_nm: float = A_AG111_NM
    orientation_rad: float = 0.0
    offset_nm: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.a_nm) and self.a_nm > 0):
            raise ValueError(f"Lattice.a_nm must be > 0, got {self.a_nm!r}")
        if not math.isfinite(self.orientation_rad):
            raise ValueError(f"Lattice.orientation_rad must be finite, got {self.orientation_rad!r}")
        off = tuple(float(v) for v in self.offset_nm)
        if len(off) != 2 or not all(math.isfinite(v) for v in off):
            raise ValueError(f"Lattice.offset_nm must be a finite (x, y) pair, got {self.offset_nm!r}")
        object.__setattr__(self, "offset_nm", off)

    @cached_property
    def vectors_nm(self) -> np.ndarray:
        """The two primitive vectors (rows), 60° apart, nm."""
        p = self.orientation_rad
        return self.a_nm * np.array([[math.cos(p), math.sin(p)], [math.cos(p + math.pi / 3), math.sin(p + math.pi / 3)]])

    @cached_property
    def _inverse(self) -> np.ndarray:
        return np.linalg.inv(self.vectors_nm.T)

    @cached_property
    def hcp_shift_nm(self) -> np.ndarray:
        """Vector from an fcc site to its hcp neighbour (a/√3 long), nm."""
        return self.vectors_nm.sum(axis=0) / 3

    @property
    def row_directions_rad(self) -> np.ndarray:
        """The three close-packed row directions ⟨1-10⟩ (mod π), rad."""
        return (self.orientation_rad + np.arange(3) * math.pi / 3) % math.pi

    def _to_frac(self, points_nm: np.ndarray) -> np.ndarray:
        return (np.asarray(points_nm, dtype=float) - np.asarray(self.offset_nm)) @ self._inverse.T

    def sites_near(self, center_nm, radius_nm: float, kinds: SiteKinds = "fcc+hcp") -> tuple[np.ndarray, np.ndarray]:
        """All sites within ``radius_nm`` of ``center_nm``: positions (m, 2) nm and kind codes (FCC/HCP/TOP)."""
        c = np.asarray(center_nm, dtype=float)
        uv = self._to_frac(c[None])[0]
        n = int(math.ceil(radius_nm / (self.a_nm * math.sqrt(3) / 2))) + 2
        i, j = np.meshgrid(np.arange(-n, n + 1) + math.floor(uv[0]), np.arange(-n, n + 1) + math.floor(uv[1]))
        base = np.asarray(self.offset_nm) + np.stack([i.ravel(), j.ravel()], axis=1) @ self.vectors_nm
        shift = self.hcp_shift_nm
        wanted = {"fcc": (FCC,), "hcp": (HCP,), "fcc+hcp": (FCC, HCP), "top": (TOP,)}
        if kinds not in wanted:
            raise ValueError(f"kinds must be one of {sorted(wanted)}, got {kinds!r}")
        pos, kind = [], []
        for k in wanted[kinds]:
            pos.append(base + k * shift)
            kind.append(np.full(len(base), k))
        pos, kind = np.concatenate(pos), np.concatenate(kind)
        keep = np.linalg.norm(pos - c, axis=1) <= radius_nm
        return pos[keep], kind[keep]

    def nearest_site(self, points_nm, kinds: Literal["fcc", "hcp", "fcc+hcp"] = "fcc+hcp") -> tuple[np.ndarray, np.ndarray]:
        """Nearest adsorption site to each point: positions (same shape as ``points_nm``) and kind codes."""
        pts = np.asarray(points_nm, dtype=float)
        flat = pts.reshape(-1, 2)
        frac = self._to_frac(flat)
        fl = np.floor(frac)
        d = np.arange(-1, 3)
        di, dj = np.meshgrid(d, d)
        cand_ij = fl[:, None, :] + np.stack([di.ravel(), dj.ravel()], axis=1)[None]  # (N, 16, 2)
        base = np.asarray(self.offset_nm) + cand_ij @ self.vectors_nm
        ks = {"fcc": (FCC,), "hcp": (HCP,), "fcc+hcp": (FCC, HCP)}
        if kinds not in ks:
            raise ValueError(f"kinds must be one of {sorted(ks)}, got {kinds!r}")
        cands = np.concatenate([base + k * self.hcp_shift_nm for k in ks[kinds]], axis=1)
        cand_kind = np.concatenate([np.full(base.shape[1], k) for k in ks[kinds]])
        dist = np.linalg.norm(cands - flat[:, None, :], axis=2)
        best = np.argmin(dist, axis=1)
        site = cands[np.arange(len(flat)), best]
        return site.reshape(pts.shape), cand_kind[best].reshape(pts.shape[:-1])

    def site_kind(self, points_nm, tol_nm: float = 0.01) -> np.ndarray:
        """Kind code of the fcc/hcp site each point sits on, or -1 where it is farther than ``tol_nm`` from any."""
        site, kind = self.nearest_site(points_nm)
        off = np.linalg.norm(np.asarray(points_nm, dtype=float) - site, axis=-1)
        return np.where(off <= tol_nm, kind, -1)
