"""Where the design goes: checks before a build, the site tolerance, the parking cost and the placement.

All in the surface frame, nm (see :mod:`atomlib.planning.surface`).
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any

import numpy as np

from atomlib.instrument import SafetyLimits
from atomlib.lattice import success_threshold_nm
from atomlib.planning.assign import align_design, align_on_lattice, assign, straight_line_moves
from atomlib.planning.designs import BuildError, Design, DesignError
from atomlib.planning.footprint import Footprint
from atomlib.planning.records import BuildConfig
from atomlib.planning.registry import RegistryEstimate

__all__ = ["check_atoms", "check_design", "park_cost", "place_design", "site_tolerance_nm"]

_SQRT3 = math.sqrt(3.0)  # geometry: adjacent fcc and hcp hollow sites are a/√3 apart


def park_cost(atoms: np.ndarray, sites: np.ndarray, keep_clear_nm: float, max_segment_nm: float = 2.0) -> np.ndarray:
    """The cost of moving each adatom out of the keep-clear zone (closer than ``keep_clear_nm`` to the sites'
    footprint, :class:`~atomlib.planning.footprint.Footprint`), in manipulations: a straight move out of the zone
    in steps of ``max_segment_nm`` (at least one), plus a tie-break by how far it has to go; 0 outside the zone."""
    if len(sites) == 0:
        return np.zeros(len(atoms))
    exit_nm = Footprint(sites).exit_nm(atoms, keep_clear_nm)
    return np.where(exit_nm > 0, straight_line_moves(exit_nm, max_segment_nm) + 1e-3 * exit_nm, 0.0)


def site_tolerance_nm(registry: str, a_nm: float) -> float:
    """An adatom this close to its site is on it: half the hollow spacing a/√3 with a registry (it is on that
    very site; vision errors are ~0.01 nm), else 97 % of the paper's success threshold a/√3 (margin for vision)."""
    if registry != "none":
        return a_nm / (2 * _SQRT3)
    return 0.97 * success_threshold_nm(a_nm)


def place_design(atoms: np.ndarray, clusters: np.ndarray, design: Design, registry: RegistryEstimate | None,
                 center_nm: np.ndarray, cfg: BuildConfig, a_nm: float) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Choose where the design goes among the adatoms seen (surface frame) and, with a registry, put its sites on
    adsorption sites; no site within reach of a cluster (a dimer cannot be moved). The placement minimises the
    manipulations of the site moves plus those that move spare adatoms out of the keep-clear zone.

    Returns the sites, the ideal sites (before snapping to the lattice), nm, and the placement's record:
    ``moves_lower_bound`` and ``parking_lower_bound`` (straight moves in steps of ``max_segment_nm`` to the sites
    and out of the zone, at this placement), ``atoms_to_move`` (adatoms that must move at this placement) and
    ``one_move_lower_bound`` (the fewest adatoms that must move, over every placement searched: one straight move
    each, however long, is the least any build of this deposition can spend), and the paper's assignment for
    comparison and the alignment found.
    """
    nominal = design.nominal_positions_nm(center_nm)
    tol = site_tolerance_nm(cfg.registry, a_nm)

    def search(cost: str, max_segment_nm: float) -> tuple[np.ndarray, np.ndarray, Any]:
        # Clusters (dimers) cannot be moved: no site may lie within their obstacle radius.
        kw = {"cost": cost, "max_segment_nm": max_segment_nm, "tolerance_nm": tol,
              "park_cost_fn": partial(park_cost, keep_clear_nm=cfg.keep_clear_nm, max_segment_nm=max_segment_nm),
              "forbidden_nm": clusters, "forbidden_radius_nm": cfg.safety_radius_nm + 0.4}
        if cfg.registry == "lattice" and registry is not None:
            pl = align_on_lattice(atoms, design, registry.lattice, center_nm=nominal.mean(axis=0),
                                  search_nm=cfg.search_nm if cfg.align else 0.3, **kw)
            return pl.sites_nm, pl.sites_nm.copy(), pl
        pl = align_design(atoms, nominal, search_nm=cfg.search_nm, center_nm=nominal.mean(axis=0), **kw) \
            if cfg.align else None
        ideal = pl.sites_nm if pl is not None else nominal
        sites = registry.lattice.nearest_site(ideal)[0] if cfg.registry == "snap" and registry is not None \
            else ideal.copy()
        return sites, ideal, pl

    def to_move(sites: np.ndarray) -> int:
        # Unlimited reach: every site without an adatom on it and every spare in the zone costs one move.
        asg = assign(atoms, sites, max_segment_nm=math.inf, tolerance_nm=tol,
                     park_cost=park_cost(atoms, sites, cfg.keep_clear_nm, math.inf))
        return asg.moves_lower_bound + round(asg.park_cost)

    paper = assign(atoms, nominal, cost="distance", max_segment_nm=cfg.max_segment_nm, tolerance_nm=tol)
    info: dict[str, Any] = {"paper_assignment_moves_lower_bound": paper.moves_lower_bound}
    sites, ideal, pl = search(cfg.cost, cfg.max_segment_nm)
    if pl is not None:
        info.update(pl.info if cfg.registry == "lattice" and registry is not None else
                    {"rotation_rad": pl.rotation_rad, "translation_nm": pl.translation_nm.tolist()})
    asg = assign(atoms, sites, cost=cfg.cost, max_segment_nm=cfg.max_segment_nm, tolerance_nm=tol,
                 park_cost=park_cost(atoms, sites, cfg.keep_clear_nm, cfg.max_segment_nm))
    info["moves_lower_bound"] = asg.moves_lower_bound
    info["assignment_distance_nm"] = asg.distance_nm
    info["parking_lower_bound"] = round(asg.park_cost)
    info["atoms_to_move"] = to_move(sites)
    info["one_move_lower_bound"] = min(info["atoms_to_move"], to_move(search("manipulations", math.inf)[0]))
    return sites, ideal, info


def check_design(design: Design, cfg: BuildConfig, limits: SafetyLimits, center_nm: np.ndarray, a_nm: float) -> None:
    """Refuse (:class:`BuildError`), before anything is scanned or moved, a design that cannot be built: sites
    closer than a (a dimer) or than the safety radius (unreachable once a neighbour is placed), or outside the
    tip's frame ``limits`` when centred at ``center_nm``."""
    try:
        design.check()
    except DesignError as exc:
        raise BuildError(str(exc)) from None
    spacing = design.min_spacing_nm()
    if spacing < cfg.safety_radius_nm:
        raise BuildError(
            f"design {design.name!r}: sites only {spacing:.3f} nm apart, closer than the planner's safety "
            f"radius {cfg.safety_radius_nm} nm: the second of two such sites could never be reached without "
            f"risking a dimer (lower BuildConfig.safety_radius_nm, at least a = {a_nm} nm, or space the sites)"
        )
    lo, hi = design.bounding_box_nm(center_nm)
    for corner in (lo - cfg.search_nm - 1, hi + cfg.search_nm + 1):
        off = np.abs(corner - np.asarray(limits.frame_center_nm))
        if np.any(off > limits.frame_half_width_nm):
            raise BuildError(
                f"design {design.name!r} placed at {center_nm.tolist()} nm reaches {corner.round(2).tolist()} nm, "
                f"outside the tip's allowed frame (centre {list(limits.frame_center_nm)} ± {limits.frame_half_width_nm} nm): "
                "those sites are unreachable"
            )


def check_atoms(design: Design, n_atoms_seen: int) -> None:
    """Refuse, after the survey and before anything moves, a design with more sites than adatoms."""
    if design.n_sites > n_atoms_seen:
        raise BuildError(
            f"design {design.name!r} has {design.n_sites} sites but the survey found only "
            f"{n_atoms_seen} adatoms: deposit more or build a smaller design"
        )
