"""A finished build scored against the simulator's truth (evaluation only: the builder never acts on it).

The builder sees the sample only through scans; where the backend also knows the truth (the simulator), the
build's report adds how well the design was really placed: each site's true adatom (one-to-one), errors
against the success threshold a/√3, true dimers, the drift estimate's error and the lattice registry's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from atomlib.instrument import GroundTruth
from atomlib.lattice import Lattice, success_threshold_nm
from atomlib.planning.footprint import CLEAN_RADIUS_NM, Footprint
from atomlib.planning.registry import RegistryEstimate, compare_lattices

__all__ = ["orientation_error_mrad", "score_against_truth"]


def score_against_truth(truth: GroundTruth, sites_nm: np.ndarray, ideal_sites_nm: np.ndarray, drift_nm: np.ndarray,
                        moves: Sequence[dict[str, Any]], registry: RegistryEstimate | None,
                        a_nm: float) -> dict[str, Any]:
    """The truth half of a build's summary.

    Parameters
    ----------
    truth : the backend's truth.
    sites_nm, ideal_sites_nm : ``(k, 2)`` design sites as built (on adsorption sites with a registry) and as
        placed before snapping, surface frame, nm.
    drift_nm : the builder's drift estimate (instrument = surface + drift), nm.
    moves : the builder's move records (``dimer_true`` is read).
    registry : the builder's lattice estimate (surface frame), if any.
    a_nm : lattice constant, nm.

    Returns
    -------
    ``placed_fraction`` (true adatoms within a/√3 of their sites), ``all_within_a_over_sqrt3``, mean and max site
    errors, the same against the unsnapped sites, ``on_design_site_fraction``, ``dimers_formed``,
    ``true_pairs_closer_than_a``, ``drift_error_nm``, ``stray_adatoms_near_footprint`` (true adatoms outside the
    design within :data:`~atomlib.planning.footprint.CLEAN_RADIUS_NM` of its footprint) and ``nearest_stray_nm``; with a registry ``registry_vs_truth`` and
    ``true_orientation_rad``.
    """
    thr = success_threshold_nm(a_nm)
    true_pos = truth.true_adatom_positions_nm()
    sites_instr = sites_nm + drift_nm
    d = np.linalg.norm(sites_instr[:, None] - true_pos[None], axis=2)
    # Each site's adatom: one-to-one (Hungarian) so that one adatom cannot count for two sites.
    r, c = linear_sum_assignment(d)
    err = d[r, c]
    on_site = [bool(np.linalg.norm(truth.true_nearest_site_nm(sites_instr[s_i]) - true_pos[t_j]) < 0.01)
               for s_i, t_j in zip(r, c)]
    ideal_err = np.linalg.norm(ideal_sites_nm[r] + drift_nm - true_pos[c], axis=1)
    pair = np.linalg.norm(true_pos[:, None] - true_pos[None], axis=2)
    pair[np.diag_indices(len(true_pos))] = np.inf
    out: dict[str, Any] = {
        "placed_fraction": float((err < thr).mean()),
        "all_within_a_over_sqrt3": bool((err < thr).all()),
        "mean_site_error_nm": float(err.mean()),
        "max_site_error_nm": float(err.max()),
        "mean_ideal_site_error_nm": float(ideal_err.mean()),
        "on_design_site_fraction": float(np.mean(on_site)) if on_site else None,
        "dimers_formed": int(sum(1 for m in moves if m.get("dimer_true"))),
        "true_pairs_closer_than_a": int((pair < a_nm - 1e-6).sum() // 2),
        "drift_error_nm": float(np.linalg.norm(drift_nm - truth.drift_offset_nm)),
        **_strays(true_pos, np.delete(np.arange(len(true_pos)), c), sites_instr),
    }
    if registry is not None:
        # The estimate lives in the surface frame (the instrument frame at the survey); the truth moved with the
        # drift since: compare at the survey time.
        lat = truth.lattice
        t_lat = Lattice(lat.a_nm, lat.orientation_rad, tuple(np.asarray(lat.offset_nm)))
        est = Lattice(registry.a_nm, registry.orientation_rad,
                      tuple(np.asarray(registry.offset_nm) + drift_nm - truth.drift_offset_nm))
        out["registry_vs_truth"] = compare_lattices(est, t_lat, sites_nm + drift_nm - truth.drift_offset_nm)
        out["true_orientation_rad"] = float(lat.orientation_rad)
    return out


def _strays(true_pos: np.ndarray, spare: np.ndarray, sites_instr: np.ndarray) -> dict[str, Any]:
    """The adatoms outside the design (``spare``: indices into ``true_pos``) within :data:`CLEAN_RADIUS_NM` of
    its footprint (the built structure is clean without any), and the nearest one's distance to it."""
    d = Footprint(sites_instr).distance_nm(true_pos[spare]) if len(spare) else np.zeros(0)
    return {"stray_adatoms_near_footprint": int((d <= CLEAN_RADIUS_NM).sum()), "clean_radius_nm": CLEAN_RADIUS_NM,
            "nearest_stray_nm": float(d.min()) if len(d) else None}


def orientation_error_mrad(orientation_rad: float, truth: Lattice) -> float:
    """An estimated lattice orientation's error against the true lattice's, modulo 60°, in (−30°, 30°], mrad."""
    dd = (orientation_rad - truth.orientation_rad) % (math.pi / 3)
    return 1e3 * (dd - math.pi / 3 if dd > math.pi / 6 else dd)
