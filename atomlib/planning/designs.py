"""Target structures for autonomous assembly, defined in surface-lattice coordinates.

A :class:`Design` is a list of adsorption sites of the Ag(111) surface written as integer lattice coordinates
``(i, j, sublattice)``: position = i·a₁ + j·a₂ (+ the fcc→hcp shift for sublattice 1), with a₁, a₂ the two
primitive vectors (60° apart, length a). Written this way a design is commensurate with the surface by
construction; :meth:`Design.positions_nm` turns it into nm, either in its own nominal frame (for a builder that
does not know the lattice yet, and for the deposit box) or on a given :class:`~atomlib.lattice.Lattice`.

The paper's kagome lattice (Fig. 3c, built from the 8-atom units of Fig. S9) has nearest-neighbour spacing
≈ 2.1 nm; its code placed one unit at (0, 0), (1.1, 1.8), (2.2, 3.6), (3.2, 1.8), (3.1, −1.8), (4.2, 0),
(2.0, −3.6), (1.0, −1.8) nm and shifted neighbouring units by 4.2 nm. Here the nearest-neighbour vector is the
lattice vector 6a₁ + 2a₂ (|·| = √52·a = 2.077 nm, the lattice vector closest to 2.1 nm), so every kagome site is
an fcc site when the design's origin is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from atomlib.lattice import A_AG111_NM, FCC, HCP, Lattice

__all__ = [
    "DESIGNS",
    "KAGOME_NN_IJ",
    "BuildError",
    "Design",
    "DesignError",
    "get_design",
    "honeycomb",
    "kagome",
    "kagome42",
    "kagome_unit",
    "lieb",
    "line",
    "ring",
]

KAGOME_NN_IJ = (6, 2)
"""The kagome nearest-neighbour vector in lattice coordinates (6a₁ + 2a₂, 2.077 nm on Ag(111))."""

# The 8-atom unit of the paper's Fig. S9 in kagome half-lattice coordinates (m, n): position m·b₁ + n·b₂ with
# b₁, b₂ the two nearest-neighbour vectors 60° apart: a hexagon around the hole at (1, 0) plus the two
# triangle tips above and below it. Neighbouring units are shifted by 2·b₁ (4.2 nm) or 2·b₂.
_KAGOME_UNIT_MN = ((0, 0), (0, 1), (0, 2), (1, 1), (2, 0), (2, -1), (2, -2), (1, -1))


class DesignError(ValueError):
    """A design cannot be built as given (sites too close, too many sites, unreachable sites, ...)."""


class BuildError(DesignError):
    """A build cannot start (raised before anything moves): the design, the sample, the scan area or the policy."""


def _rot60_ij(ij: np.ndarray, steps: int) -> np.ndarray:
    """Rotate integer lattice coordinates by ``steps`` × 60° (a₁ → a₂, a₂ → a₂ − a₁)."""
    out = np.array(ij, dtype=np.int64).reshape(-1, 2)
    for _ in range(int(steps) % 6):
        out = np.stack([-out[:, 1], out[:, 0] + out[:, 1]], axis=1)
    return out


@dataclass(frozen=True)
class Design:
    """A target structure: adsorption sites in lattice coordinates.

    Parameters
    ----------
    name : short name (``kagome42``, ...).
    sites_ijs : ``(n, 3)`` integers ``(i, j, sublattice)``; sublattice 0 = fcc, 1 = hcp.
    a_nm : surface lattice constant the design is written for, nm.
    description : one line for humans.
    units : optional grouping of site indices into build units (the kagome's 8-atom units); informative only.
    frame_rotation_rad : rotation applied to the nominal nm frame so that the design looks as intended (the
        kagome's nearest-neighbour vector along +x, as in the paper's figures), rad.
    """

    name: str
    sites_ijs: np.ndarray
    a_nm: float = A_AG111_NM
    description: str = ""
    units: tuple[tuple[int, ...], ...] = field(default=())
    frame_rotation_rad: float = 0.0

    def __post_init__(self) -> None:
        s = np.asarray(self.sites_ijs)
        if s.ndim != 2 or s.shape[1] != 3 or len(s) == 0:
            raise DesignError(f"design {self.name!r}: sites_ijs must be a non-empty (n, 3) integer array, got shape {s.shape}")
        if not np.issubdtype(s.dtype, np.integer):
            if not np.all(np.isfinite(s)) or np.any(s != np.round(s)):
                raise DesignError(f"design {self.name!r}: lattice coordinates must be integers")
            s = np.round(s).astype(np.int64)
        if np.any((s[:, 2] != FCC) & (s[:, 2] != HCP)):
            raise DesignError(f"design {self.name!r}: sublattice must be 0 (fcc) or 1 (hcp), got {sorted(set(s[:, 2].tolist()))}")
        keys = {tuple(r) for r in s.tolist()}
        if len(keys) != len(s):
            raise DesignError(f"design {self.name!r} lists the same site twice ({len(s) - len(keys)} duplicates)")
        if not (math.isfinite(self.a_nm) and self.a_nm > 0):
            raise DesignError(f"design {self.name!r}: a_nm must be > 0, got {self.a_nm!r}")
        s = s.astype(np.int64)
        s.setflags(write=False)
        object.__setattr__(self, "sites_ijs", s)

    # -- geometry ------------------------------------------------------------------------------------------
    @property
    def n_sites(self) -> int:
        """Number of sites (atoms) in the design."""
        return len(self.sites_ijs)

    def positions_nm(self, lattice: Lattice | None = None, rotation_steps: int = 0, shift_ij=(0, 0)) -> np.ndarray:
        """Site positions, nm.

        Parameters
        ----------
        lattice : the surface lattice to put the design on (its orientation and offset); ``None``: the design's
            nominal frame (lattice orientation 0 at the origin, then rotated by ``frame_rotation_rad``).
        rotation_steps : rotate the design by this many 60° steps about its lattice origin (a lattice symmetry).
        shift_ij : translate by this lattice vector (integers).

        Returns
        -------
        numpy.ndarray
            ``(n, 2)`` positions, nm.
        """
        steps = int(rotation_steps) % 6
        sub = self.sites_ijs[:, 2]
        if steps % 2 and np.any(sub == HCP):
            # A 60° rotation about an fcc site maps the hcp hollows onto top sites, which hold no adatom.
            raise DesignError(f"design {self.name!r} has hcp sites: it can be rotated only by multiples of 120°, "
                              f"got {steps} × 60°")
        ij = _rot60_ij(self.sites_ijs[:, :2], steps) + np.asarray(shift_ij, dtype=np.int64)
        lat = lattice if lattice is not None else Lattice(a_nm=self.a_nm)
        ang = steps * math.pi / 3
        c, s_ = math.cos(ang), math.sin(ang)
        shift = lat.hcp_shift_nm @ np.array([[c, s_], [-s_, c]])  # the shift vector rotated with the design
        pos = np.asarray(lat.offset_nm) + ij @ lat.vectors_nm + sub[:, None] * shift
        if lattice is None and self.frame_rotation_rad:
            c, s_ = math.cos(self.frame_rotation_rad), math.sin(self.frame_rotation_rad)
            pos = pos @ np.array([[c, s_], [-s_, c]])
        return pos

    def nominal_positions_nm(self, center_nm=(0.0, 0.0)) -> np.ndarray:
        """Positions in the nominal frame with the bounding-box centre at ``center_nm``, nm."""
        p = self.positions_nm()
        lo, hi = p.min(axis=0), p.max(axis=0)
        return p - (lo + hi) / 2 + np.asarray(center_nm, dtype=float)

    def bounding_box_nm(self, center_nm=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) corners of the nominal placement's bounding box, nm."""
        p = self.nominal_positions_nm(center_nm)
        return p.min(axis=0), p.max(axis=0)

    def min_spacing_nm(self) -> float:
        """Smallest distance between two sites, nm (inf for a single site)."""
        p = self.positions_nm()
        if len(p) < 2:
            return math.inf
        d = np.linalg.norm(p[:, None] - p[None], axis=2)
        d[np.diag_indices(len(p))] = np.inf
        return float(d.min())

    def check(self, min_spacing_nm: float | None = None) -> None:
        """Raise :class:`DesignError` if two sites are closer than ``min_spacing_nm`` (default: a, a dimer)."""
        limit = self.a_nm if min_spacing_nm is None else float(min_spacing_nm)
        p = self.positions_nm()
        if len(p) < 2:
            return
        d = np.linalg.norm(p[:, None] - p[None], axis=2)
        d[np.diag_indices(len(p))] = np.inf
        i, j = np.unravel_index(np.argmin(d), d.shape)
        if d[i, j] < limit - 1e-9:
            what = "a dimer (closer than a)" if d[i, j] < self.a_nm - 1e-9 else "closer than the builder allows"
            raise DesignError(
                f"design {self.name!r}: sites {i} {tuple(int(v) for v in self.sites_ijs[i])} and {j} "
                f"{tuple(int(v) for v in self.sites_ijs[j])} are "
                f"{d[i, j]:.3f} nm apart, {what}; the minimum spacing is {limit:.3f} nm"
            )

    @classmethod
    def from_nm(cls, name: str, points_nm, a_nm: float = A_AG111_NM, description: str = "") -> Design:
        """A design from nm positions in the nominal frame, each rounded to the nearest fcc or hcp site.

        Raises :class:`DesignError` when two points round onto the same site (they were closer than a).
        """
        p = np.asarray(points_nm, dtype=float).reshape(-1, 2)
        if len(p) == 0 or not np.all(np.isfinite(p)):
            raise DesignError(f"design {name!r}: points_nm must be a non-empty finite (n, 2) array")
        lat = Lattice(a_nm=a_nm)
        site, kind = lat.nearest_site(p)
        shift = lat.hcp_shift_nm
        ij = np.linalg.solve(lat.vectors_nm.T, (site - kind[:, None] * shift).T).T
        ijs = np.concatenate([np.round(ij).astype(np.int64), kind[:, None].astype(np.int64)], axis=1)
        keys = [tuple(r) for r in ijs.tolist()]
        if len(set(keys)) != len(keys):
            d = np.linalg.norm(p[:, None] - p[None], axis=2)
            d[np.diag_indices(len(p))] = np.inf
            raise DesignError(
                f"design {name!r}: points closer than the lattice allows round onto the same adsorption site "
                f"(closest pair {d.min():.3f} nm apart; the minimum is a = {a_nm} nm)"
            )
        return cls(name, ijs, a_nm, description)


# -- the designs ---------------------------------------------------------------------------------------------


def _kagome_mn_to_ijs(mn) -> np.ndarray:
    b1 = np.array(KAGOME_NN_IJ)
    b2 = _rot60_ij(b1, 1)[0]
    mn = np.asarray(mn, dtype=np.int64).reshape(-1, 2)
    ij = mn[:, :1] * b1 + mn[:, 1:] * b2
    return np.concatenate([ij, np.zeros((len(ij), 1), dtype=np.int64)], axis=1)


def _kagome_frame_rotation() -> float:
    v = np.array(KAGOME_NN_IJ) @ Lattice().vectors_nm
    return -math.atan2(v[1], v[0])


def kagome(unit_shifts_mn=((0, 0),), drop_mn=(), name: str = "kagome", a_nm: float = A_AG111_NM) -> Design:
    """A kagome patch as the union of 8-atom units (the paper's Fig. S9), nearest neighbours 2.077 nm apart.

    Parameters
    ----------
    unit_shifts_mn : unit positions in half-lattice coordinates (m, n); one unit is shifted from its neighbour
        by (2, 0) (4.2 nm along the nearest-neighbour vector) or (0, 2) (the same, 60° on).
    drop_mn : half-lattice sites (m, n) to leave out.
    """
    mn: list[tuple[int, int]] = []
    units: list[tuple[int, ...]] = []
    index: dict[tuple[int, int], int] = {}
    drop = {tuple(d) for d in drop_mn}
    for sm, sn in unit_shifts_mn:
        members = []
        for m, n in _KAGOME_UNIT_MN:
            key = (m + sm, n + sn)
            if key in drop:
                continue
            if key not in index:
                index[key] = len(mn)
                mn.append(key)
            members.append(index[key])
        units.append(tuple(members))
    return Design(name, _kagome_mn_to_ijs(mn), a_nm,
                  f"kagome lattice, {len(mn)} atoms in {len(units)} 8-atom units, NN 2.077 nm",
                  tuple(units), _kagome_frame_rotation())


def kagome_unit(a_nm: float = A_AG111_NM) -> Design:
    """One 8-atom kagome unit (the paper's Fig. S9)."""
    return kagome(((0, 0),), name="kagome_unit", a_nm=a_nm)


def kagome42(a_nm: float = A_AG111_NM) -> Design:
    """The 42-atom kagome: 4 × 2 units (43 atoms) without the dangling corner tip (the paper's Fig. 3c size)."""
    shifts = tuple((2 * p, 2 * q) for q in range(2) for p in range(4))
    return kagome(shifts, drop_mn=((8, 2),), name="kagome42", a_nm=a_nm)


def line(n: int = 10, step_ij=(7, 0), name: str | None = None, a_nm: float = A_AG111_NM) -> Design:
    """A straight chain of ``n`` atoms along a close-packed row, ``step_ij`` apart (default 7a = 2.016 nm)."""
    k = np.arange(int(n))[:, None]
    ij = k * np.asarray(step_ij, dtype=np.int64)[None]
    return Design(name or f"line{n}", np.concatenate([ij, np.zeros((n, 1), np.int64)], 1), a_nm,
                  f"line of {n} atoms, {np.linalg.norm(np.asarray(step_ij) @ Lattice(a_nm).vectors_nm):.3f} nm apart")


def ring(n: int = 12, radius_nm: float = 4.0, name: str | None = None, a_nm: float = A_AG111_NM) -> Design:
    """A quantum-corral-like ring of ``n`` atoms on a circle of ``radius_nm``, each on its nearest site."""
    t = 2 * math.pi * np.arange(int(n)) / n
    pts = radius_nm * np.stack([np.cos(t), np.sin(t)], 1)
    d = Design.from_nm(name or f"ring{n}", pts, a_nm, f"ring of {n} atoms, radius {radius_nm} nm")
    return d


def honeycomb(cells=(3, 2), name: str | None = None, a_nm: float = A_AG111_NM) -> Design:
    """A honeycomb patch (nearest neighbours 2.077 nm): ``cells`` = (columns, rows) of hexagons."""
    b1 = np.array(KAGOME_NN_IJ)
    b2 = _rot60_ij(b1, 1)[0]
    # Honeycomb of NN vector b: the triangular lattice of period b1 + b2 with a two-site basis.
    A1, A2 = b1 + b2, b2 + _rot60_ij(b2, 1)[0]
    sites = set()
    for p in range(cells[0]):
        for q in range(cells[1]):
            c = p * A1 + q * A2
            for k in range(6):
                v = _rot60_ij(b1, k)[0]
                sites.add(tuple((c + v).tolist()))
    ij = np.array(sorted(sites), dtype=np.int64)
    return Design(name or f"honeycomb{len(ij)}", np.concatenate([ij, np.zeros((len(ij), 1), np.int64)], 1), a_nm,
                  f"honeycomb patch of {cells[0]}×{cells[1]} hexagons ({len(ij)} atoms), NN 2.077 nm",
                  frame_rotation_rad=_kagome_frame_rotation())


def lieb(cells=(3, 3), spacing_nm: float = 2.0, name: str | None = None, a_nm: float = A_AG111_NM) -> Design:
    """A Lieb-lattice patch (square lattice with edge-centre sites), each site on its nearest adsorption site.

    A square lattice is not commensurate with Ag(111): sites are rounded to the nearest fcc/hcp site, which
    moves them by ≤ a/√3.
    """
    pts = set()
    for p in range(cells[0] + 1):
        for q in range(cells[1] + 1):
            pts.add((2 * p, 2 * q))
            if p < cells[0]:
                pts.add((2 * p + 1, 2 * q))
            if q < cells[1]:
                pts.add((2 * p, 2 * q + 1))
    xy = np.array(sorted(pts), dtype=float) * spacing_nm
    return Design.from_nm(name or f"lieb{len(xy)}", xy, a_nm, f"Lieb-lattice patch {cells[0]}×{cells[1]}, {spacing_nm} nm")


DESIGNS = {
    "kagome42": kagome42,
    "kagome_unit": kagome_unit,
    "line10": lambda: line(10),
    "ring12": lambda: ring(12, 4.0),
    "honeycomb": lambda: honeycomb((3, 2)),
    "lieb": lambda: lieb((2, 2)),
}
"""Named designs for the CLI (``--design``)."""


def get_design(name: str | Design) -> Design:
    """A named design (see :data:`DESIGNS`); a Design passes through."""
    if isinstance(name, Design):
        return name
    try:
        return DESIGNS[name]()
    except KeyError:
        raise DesignError(f"unknown design {name!r}; allowed: {sorted(DESIGNS)}") from None
