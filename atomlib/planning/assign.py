"""Which adatom goes to which design site, and where the design goes.

* :func:`assign` — the Hungarian algorithm (SciPy ``linear_sum_assignment``) on a cost matrix. The paper used
  the Euclidean distance. Since every move is at most ``max_segment_nm`` long, what a build spends is
  manipulations: the default cost is ⌈d / max_segment⌉ (0 for an adatom already on its site) plus a small
  distance term that breaks ties between assignments with the same count towards shorter total travel (it is
  scaled so that it can never outweigh one manipulation). Adatoms left over can be charged a *parking* cost
  (for example one manipulation for an adatom that sits inside the structure and has to be moved out), which
  lets the assignment choose the spare adatoms that are cheapest to leave where they are.
* :func:`align_design` — the rigid placement (rotation, translation) of a design over the deposited adatoms that
  minimises that assignment cost. The paper's code tried every anchor pair (O(n²m²) placements); here a coarse
  grid of translations per rotation is scored with one assignment each, and the best few are refined on finer
  grids. On a known lattice (``lattice=...``) rotations are the lattice's 60° steps and translations lattice
  vectors, so the placed design stays commensurate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from atomlib.lattice import Lattice

__all__ = [
    "COSTS",
    "Assignment",
    "Placement",
    "align_design",
    "align_on_lattice",
    "assign",
    "cost_matrix",
    "lattice_placements",
    "straight_line_moves",
]

COSTS = ("manipulations", "distance")
"""Assignment costs: manipulations (⌈d/max_segment⌉ + tie-break by distance) or the paper's Euclidean distance."""


def straight_line_moves(distance_nm, max_segment_nm: float = 2.0, tolerance_nm: float = 0.0) -> np.ndarray:
    """Manipulations needed for a straight move of ``distance_nm``: ⌈d / max_segment⌉, 0 within ``tolerance_nm``."""
    d = np.asarray(distance_nm, dtype=float)
    n = np.ceil(np.maximum(d - 1e-9, 0.0) / max_segment_nm)
    return np.where(d <= tolerance_nm, 0.0, np.maximum(n, 1.0))


def cost_matrix(atoms_nm, sites_nm, cost: str = "manipulations", max_segment_nm: float = 2.0,
                tolerance_nm: float = 0.0) -> np.ndarray:
    """``(n_atoms, n_sites)`` assignment cost.

    ``manipulations``: ⌈d/max_segment⌉ (0 within ``tolerance_nm``) + ε·d, with ε = 1/(Σ of the largest
    distance per site + 1) so that the distance term of a whole assignment stays below one manipulation.
    ``distance``: d (nm), the paper's.
    """
    a = np.asarray(atoms_nm, dtype=float).reshape(-1, 2)
    s = np.asarray(sites_nm, dtype=float).reshape(-1, 2)
    d = np.linalg.norm(a[:, None, :] - s[None, :, :], axis=2)
    if cost == "distance":
        return d
    if cost != "manipulations":
        raise ValueError(f"cost must be one of {COSTS}, got {cost!r}")
    eps = 1.0 / (float(d.max(axis=0).sum()) + 1.0) if d.size else 0.0
    return straight_line_moves(d, max_segment_nm, tolerance_nm) + eps * d


@dataclass
class Assignment:
    """Result of :func:`assign`."""

    atom_of_site: np.ndarray
    """``(n_sites,)`` index of the adatom assigned to each site."""
    cost: float
    """Total cost of the site assignments (parking costs not included)."""
    park_cost: float
    """Total parking cost of the adatoms left over."""
    moves_lower_bound: int
    """Σ ⌈d/max_segment⌉ over the assignment: manipulations if every move went straight and succeeded."""
    distance_nm: float
    """Σ straight-line distance over the assignment, nm."""

    def spare(self, n_atoms: int) -> np.ndarray:
        """Indices of the ``n_atoms`` adatoms that got no site."""
        used = np.zeros(int(n_atoms), dtype=bool)
        used[self.atom_of_site] = True
        return np.flatnonzero(~used)


def assign(atoms_nm, sites_nm, *, cost: str = "manipulations", max_segment_nm: float = 2.0,
           tolerance_nm: float = 0.0, park_cost=None, extra_cost=None) -> Assignment:
    """Assign adatoms to design sites (Hungarian algorithm, SciPy ``linear_sum_assignment``).

    Parameters
    ----------
    atoms_nm : ``(n, 2)`` adatom positions, nm.
    sites_nm : ``(m, 2)`` site positions, nm; m ≤ n.
    cost : ``manipulations`` (default) or ``distance`` (the paper's), see :func:`cost_matrix`.
    max_segment_nm : longest single move, nm.
    tolerance_nm : an adatom this close to a site is on it (cost 0), nm.
    park_cost : optional ``(n,)`` cost of leaving each adatom without a site (same units as the cost).
    extra_cost : optional ``(n, m)`` added to the cost matrix (e.g. to keep an adatom that is on its way).

    Raises
    ------
    ValueError
        If there are fewer adatoms than sites.
    """
    a = np.asarray(atoms_nm, dtype=float).reshape(-1, 2)
    s = np.asarray(sites_nm, dtype=float).reshape(-1, 2)
    n, m = len(a), len(s)
    if m > n:
        raise ValueError(f"{m} design sites but only {n} adatoms: need at least as many adatoms as sites")
    if m == 0:
        return Assignment(np.zeros(0, dtype=int), 0.0, 0.0, 0, 0.0)
    C = cost_matrix(a, s, cost, max_segment_nm, tolerance_nm)
    if extra_cost is not None:
        C = C + np.asarray(extra_cost, dtype=float)
    if park_cost is not None and n > m:
        pc = np.asarray(park_cost, dtype=float).reshape(n)
        # One dummy column per spare adatom: the assignment then picks which adatoms stay spare.
        full = np.concatenate([C, np.repeat(pc[:, None], n - m, axis=1)], axis=1)
        rows, cols = linear_sum_assignment(full)
        site_rows = rows[cols < m]
        site_cols = cols[cols < m]
        parked = rows[cols >= m]
        park_total = float(pc[parked].sum())
    else:
        site_rows, site_cols = linear_sum_assignment(C)
        park_total = 0.0
    atom_of_site = np.empty(m, dtype=int)
    atom_of_site[site_cols] = site_rows
    d = np.linalg.norm(a[atom_of_site] - s, axis=1)
    lb = int(straight_line_moves(d, max_segment_nm, tolerance_nm).sum())
    return Assignment(atom_of_site, float(C[atom_of_site, np.arange(m)].sum()), park_total, lb, float(d.sum()))


# -- alignment -------------------------------------------------------------------------------------------------


@dataclass
class Placement:
    """Where a design goes: its sites in the frame of the adatoms, and how it got there."""

    sites_nm: np.ndarray
    """``(m, 2)`` placed site positions, nm."""
    rotation_rad: float
    """Rotation applied to the design's reference positions about their centroid, rad."""
    translation_nm: np.ndarray
    """Where the design's centroid went (free placement) or the lattice translation (on a lattice), nm."""
    assignment: Assignment
    """The assignment at this placement."""
    score: float
    """Total assignment cost + parking cost (what was minimised)."""
    evaluations: int
    """Placements scored."""
    info: dict = field(default_factory=dict)


def _rotate(p: np.ndarray, ang: float) -> np.ndarray:
    c, s = math.cos(ang), math.sin(ang)
    return p @ np.array([[c, s], [-s, c]])


def align_design(atoms_nm, design_nm, *, rotations_rad=None, search_nm: float = 2.5, coarse_step_nm: float = 0.5,
                 fine_step_nm: float = 0.1, keep: int = 3, cost: str = "manipulations", max_segment_nm: float = 2.0,
                 tolerance_nm: float = 0.0, park_cost_fn=None, center_nm=None, forbidden_nm=None,
                 forbidden_radius_nm: float = 0.0) -> Placement:
    """Place a design (rotation + translation) over adatoms to minimise the assignment cost.

    Parameters
    ----------
    atoms_nm : ``(n, 2)`` adatom positions, nm.
    design_nm : ``(m, 2)`` the design's sites in its own frame, nm.
    rotations_rad : rotations to try about the design's centroid, rad; default 0 only (the design as drawn).
    search_nm : translations within ± this of ``center_nm`` are searched, nm.
    center_nm : where the design's centroid goes before the search; default: the adatoms' centroid.
    coarse_step_nm, fine_step_nm : grid steps of the coarse search and of the refinement, nm.
    keep : how many of the best coarse placements are refined.
    park_cost_fn : optional callable ``(atoms, sites) -> (n,)`` parking cost of each adatom for a placement.
    forbidden_nm, forbidden_radius_nm : points no site may come within the radius of (immovable obstacles such
        as dimers), nm; placements that do are scored as impossible.
    Other parameters : as for :func:`assign`.

    Returns
    -------
    Placement
        The best placement found. Scores are integers of manipulations plus the sub-unit distance tie-break, so
        the search returns the fewest straight-line manipulations it saw, then the shortest travel.
    """
    a = np.asarray(atoms_nm, dtype=float).reshape(-1, 2)
    ref = np.asarray(design_nm, dtype=float).reshape(-1, 2)
    ref = ref - ref.mean(axis=0)
    centre = a.mean(axis=0) if center_nm is None else np.asarray(center_nm, dtype=float)
    rots = [0.0] if rotations_rad is None else [float(r) for r in rotations_rad]
    n_eval = 0
    blocked = _blocker(forbidden_nm, forbidden_radius_nm)

    def score(rot: float, t: np.ndarray) -> tuple[float, Assignment, np.ndarray]:
        nonlocal n_eval
        n_eval += 1
        sites = _rotate(ref, rot) + centre + t
        pc = park_cost_fn(a, sites) if park_cost_fn is not None else None
        asg = assign(a, sites, cost=cost, max_segment_nm=max_segment_nm, tolerance_nm=tolerance_nm, park_cost=pc)
        return asg.cost + asg.park_cost + blocked(sites), asg, sites

    def grid(step: float, half: float) -> np.ndarray:
        k = round(half / step)
        g = np.arange(-k, k + 1) * step
        return np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)

    results = []
    for rot in rots:
        for t in grid(coarse_step_nm, search_nm):
            sc, asg, sites = score(rot, t)
            results.append((sc, rot, t, asg, sites))
    results.sort(key=lambda r: r[0])
    best = results[0]
    for sc0, rot, t0, _, _ in results[:keep]:
        for dt in grid(fine_step_nm, coarse_step_nm / 2):
            sc, asg, sites = score(rot, t0 + dt)
            if sc < best[0]:
                best = (sc, rot, t0 + dt, asg, sites)
    sc, rot, t, asg, sites = best
    return Placement(sites, rot, centre + t, asg, sc, n_eval)


def _blocker(forbidden_nm, radius_nm: float):
    """A score penalty (1e6 per site) for sites within ``radius_nm`` of a forbidden point."""
    f = np.zeros((0, 2)) if forbidden_nm is None else np.asarray(forbidden_nm, dtype=float).reshape(-1, 2)
    if len(f) == 0 or radius_nm <= 0:
        return lambda sites: 0.0

    def penalty(sites: np.ndarray) -> float:
        d = np.linalg.norm(sites[:, None] - f[None], axis=2)
        return 1e6 * float((d < radius_nm).any(axis=1).sum())

    return penalty


def lattice_placements(design, lattice: Lattice, center_nm, search_nm: float = 2.5, rotation_steps=(0, 1, 2, 3, 4, 5)):
    """Commensurate placements of a :class:`~atomlib.planning.designs.Design` on ``lattice`` near ``center_nm``.

    Yields ``(rotation_steps, shift_ij, sites_nm)`` for every allowed 60° rotation and every lattice translation
    that puts the design's centroid within ± ``search_nm`` of ``center_nm``.
    """
    V = lattice.vectors_nm
    for k in rotation_steps:
        try:
            base = design.positions_nm(lattice, k)
        except ValueError:
            continue
        want = np.asarray(center_nm, dtype=float) - base.mean(axis=0)
        ij0 = np.linalg.solve(V.T, want)
        r = math.ceil(search_nm / (lattice.a_nm * math.sqrt(3) / 2)) + 1
        for di in range(-r, r + 1):
            for dj in range(-r, r + 1):
                ij = np.round(ij0).astype(int) + (di, dj)
                t = ij @ V
                off = base.mean(axis=0) + t - center_nm
                if np.all(np.abs(off) <= search_nm + 1e-9):
                    yield k, (int(ij[0]), int(ij[1])), base + t


def align_on_lattice(atoms_nm, design, lattice: Lattice, *, center_nm=None, search_nm: float = 2.5,
                     rotation_steps=(0, 1, 2, 3, 4, 5), cost: str = "manipulations", max_segment_nm: float = 2.0,
                     tolerance_nm: float = 0.0, park_cost_fn=None, coarse_cell_nm: float = 1.0,
                     fine_radius_nm: float = 0.75, keep: int = 3, forbidden_nm=None,
                     forbidden_radius_nm: float = 0.0) -> Placement:
    """The best commensurate placement of a design on a lattice (60° rotations × lattice translations).

    A coarse pass scores one lattice translation per ``coarse_cell_nm`` cell of centroid offsets and rotation
    (without parking costs, which change little between neighbours); then every lattice translation within
    ``fine_radius_nm`` of the best ``keep`` is scored with them. ``forbidden_nm`` as for :func:`align_design`.
    """
    a = np.asarray(atoms_nm, dtype=float).reshape(-1, 2)
    centre = a.mean(axis=0) if center_nm is None else np.asarray(center_nm, dtype=float)
    cands = list(lattice_placements(design, lattice, centre, search_nm, rotation_steps))
    if not cands:
        raise ValueError("no commensurate placement: the design cannot be rotated as asked on this lattice")
    n_eval = 0
    blocked = _blocker(forbidden_nm, forbidden_radius_nm)

    def score(sites, park: bool):
        nonlocal n_eval
        n_eval += 1
        pc = park_cost_fn(a, sites) if (park and park_cost_fn is not None) else None
        asg = assign(a, sites, cost=cost, max_segment_nm=max_segment_nm, tolerance_nm=tolerance_nm, park_cost=pc)
        return asg.cost + asg.park_cost + blocked(sites), asg

    cells: dict[tuple, tuple] = {}
    for k, ij, sites in cands:
        off = sites.mean(axis=0) - centre
        key = (k, round(off[0] / coarse_cell_nm), round(off[1] / coarse_cell_nm))
        cells.setdefault(key, (k, ij, sites))
    coarse = []
    for k, ij, sites in cells.values():
        sc, _ = score(sites, False)
        coarse.append((sc, k, ij, sites))
    coarse.sort(key=lambda r: r[0])
    best = None
    done: set[tuple] = set()
    for _, k0, _, sites0 in coarse[:keep]:
        c0 = sites0.mean(axis=0)
        for k, ij, sites in cands:
            if k != k0 or (k, ij) in done or np.linalg.norm(sites.mean(axis=0) - c0) > fine_radius_nm:
                continue
            done.add((k, ij))
            sc, asg = score(sites, True)
            if best is None or sc < best[0]:
                best = (sc, k, ij, sites, asg)
    sc, k, ij, sites, asg = best
    return Placement(sites, k * math.pi / 3, np.asarray(ij @ lattice.vectors_nm), asg, sc, n_eval,
                     {"rotation_steps": int(k), "shift_ij": [int(ij[0]), int(ij[1])]})
