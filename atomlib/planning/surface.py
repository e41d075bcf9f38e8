"""The builder's picture of the sample, from scans only: frames, the adatom list and the drift estimate.

Positions are kept in the *surface* frame: the instrument frame at the first survey, corrected for the drift
(instrument = surface + drift) that is measured from adatoms that did not move and, once the registry is
known, from the lattice itself. These are pure functions of that picture; the
:class:`~atomlib.planning.builder.Builder` holds it and calls them after each scan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from atomlib.instrument import ScanRegion
from atomlib.planning.designs import BuildError
from atomlib.planning.registry import RegistryEstimate

__all__ = ["LocalMerge", "dedupe", "enclosing_frame", "merge_local_scan", "survey_drift", "tile_frames"]


def tile_frames(lo: np.ndarray, hi: np.ndarray, *, max_size_nm: float, edge_margin_nm: float, min_size_nm: float,
                pixel_nm: float) -> list[ScanRegion]:
    """Square frames whose interiors (frame less ``edge_margin_nm``) cover the box [lo, hi] (instrument frame), nm.

    Each frame is at most ``max_size_nm`` and at least ``min_size_nm`` wide (unless that exceeds the maximum), at
    the pixel pitch ``pixel_nm``; raises :class:`BuildError` if the largest frame holds nothing beyond its margins.
    """
    m = edge_margin_nm
    max_size = max_size_nm
    if max_size <= 2 * m + 0.5:
        raise BuildError(f"scan frames of at most {max_size:.2f} nm cannot cover anything beyond their "
                         f"{m} nm edge margins")
    ext = np.maximum(np.asarray(hi, float) - np.asarray(lo, float), 0.0)
    n = np.maximum(1, np.ceil(ext / (max_size - 2 * m))).astype(int)
    size = float(min(max_size, max(float(np.max(ext / n)) + 2 * m, min_size_nm)))
    px = math.ceil(size / pixel_nm)
    step = ext / n
    return [ScanRegion((float(lo[0] + (i + 0.5) * step[0]), float(lo[1] + (j + 0.5) * step[1])), size, px)
            for i in range(n[0]) for j in range(n[1])]


def enclosing_frame(points_nm: np.ndarray, edge_margin_nm: float) -> ScanRegion:
    """A notional frame that holds every given point with 5 nm to spare (to merge a whole survey), nm."""
    lo, hi = points_nm.min(axis=0) - 5, points_nm.max(axis=0) + 5
    return ScanRegion(tuple((lo + hi) / 2), float(max(hi - lo)) + 2 * edge_margin_nm, 64)


def dedupe(pos: np.ndarray, min_nm: float, prefer_last: int = 0) -> np.ndarray:
    """Drop points closer than ``min_nm`` to an earlier kept one; the last ``prefer_last`` points (a new scan) are
    considered first, so they win over the old positions they replace."""
    n = len(pos)
    if n < 2:
        return pos
    order = np.r_[np.arange(n - prefer_last, n), np.arange(n - prefer_last)]
    close = np.linalg.norm(pos[:, None] - pos[None], axis=2) < min_nm
    keep = np.zeros(n, dtype=bool)
    for i in order:
        if not (close[i] & keep).any():
            keep[i] = True
    return pos[keep]


@dataclass(frozen=True)
class LocalMerge:
    """The picture after a local scan (see :func:`merge_local_scan`)."""

    atoms_nm: np.ndarray
    """``(n, 2)`` adatoms, surface frame, nm."""
    clusters_nm: np.ndarray
    """``(c, 2)`` bumps of more than one adatom, surface frame, nm."""
    drift_nm: np.ndarray
    """The updated drift (instrument = surface + drift), nm."""
    detections_nm: np.ndarray
    """``(k, 2)`` the scan's detections, surface frame, nm."""
    matched: np.ndarray
    """``(k,)`` which detections are an adatom seen before that should not have moved."""
    n_fewer: int
    """Adatoms seen before inside the frame less those detected now (> 0: some vanished or were missed)."""


def merge_local_scan(atoms_nm: np.ndarray, clusters_nm: np.ndarray, drift_nm: np.ndarray,
                     registry: RegistryEstimate | None, pos_instr: np.ndarray, region: ScanRegion,
                     moved_from: np.ndarray | None, clusters_instr: np.ndarray | None,
                     edge_margin_nm: float) -> LocalMerge:
    """Merge a local scan's detections (instrument frame) into the adatom list and update the drift estimate.

    The drift correction is the median shift of adatoms seen before and now that were not the one moved (the
    adatom at ``moved_from``, surface frame); with a registry it is then locked to the lattice (every adatom sits
    on an adsorption site), which keeps the estimate from wandering over a long build. ``clusters_instr`` None:
    the clusters are left as they are.
    """
    drift = drift_nm
    half = region.size_nm / 2 - edge_margin_nm
    c_surf = np.asarray(region.center_nm) - drift
    inside_old = np.all(np.abs(atoms_nm - c_surf) <= half, axis=1) if len(atoms_nm) else np.zeros(0, bool)
    old_in = atoms_nm[inside_old]
    new = pos_instr - drift
    matched = np.zeros(len(new), dtype=bool)
    static = old_in
    if moved_from is not None and len(old_in):
        static = old_in[np.linalg.norm(old_in - moved_from, axis=1) > 0.05]
    if len(static) and len(new):
        for _ in range(2):  # match, correct the drift, match again with the corrected positions
            d = new[:, None, :] - static[None, :, :]
            dist = np.linalg.norm(d, axis=2)
            j = np.argmin(dist, axis=0)
            ok = dist[j, np.arange(len(static))] < 0.12
            if ok.sum() < 2:
                break
            shift = np.median(d[j[ok], np.flatnonzero(ok)], axis=0)
            drift = drift + shift
            new = pos_instr - drift
        dist = np.linalg.norm(new[:, None, :] - static[None, :, :], axis=2)
        matched = dist.min(axis=1) < 0.12
    if registry is not None and len(new) >= 3:
        site, _ = registry.lattice.nearest_site(new)
        res = new - site
        small = np.linalg.norm(res, axis=1) < 0.06
        if small.sum() >= 3:
            drift = drift + np.median(res[small], axis=0)
            new = pos_instr - drift
    # (the count may also drop because an adatom near the edge was missed; see the merge below)
    # An adatom seen before but not now is gone only where the scan is trustworthy: away from the frame's
    # edges (bumps cut by the edge are fitted badly or missed); nearer the edges it stays until seen elsewhere.
    trust = region.size_nm / 2 - 1.5
    keep_old = ~inside_old
    if len(atoms_nm):
        near_edge = inside_old & ~np.all(np.abs(atoms_nm - c_surf) <= trust, axis=1)
        if near_edge.any() and len(new):
            seen = np.min(np.linalg.norm(atoms_nm[near_edge][:, None] - new[None], axis=2), axis=1) < 0.25
            idx = np.flatnonzero(near_edge)
            keep_old[idx[~seen]] = True
        elif near_edge.any():
            keep_old |= near_edge
    atoms = dedupe(np.concatenate([atoms_nm[keep_old], new]), 0.25, prefer_last=len(new))
    clusters = clusters_nm
    if clusters_instr is not None:
        cin = np.all(np.abs(clusters_nm - c_surf) <= half, axis=1) if len(clusters_nm) else np.zeros(0, bool)
        clusters = dedupe(np.concatenate([clusters_nm[~cin], clusters_instr - drift]), 0.25,
                          prefer_last=len(clusters_instr))
    return LocalMerge(atoms, clusters, drift, new, matched, len(old_in) - len(new))


def survey_drift(atoms_nm: np.ndarray, drift_nm: np.ndarray, pos_instr: np.ndarray) -> np.ndarray | None:
    """After a restart: the drift that maps the stored adatoms (surface frame) onto a new survey's (instrument
    frame), by a vote over pair shifts within 5 nm of the stored drift; None when there is nothing to match."""
    if len(atoms_nm) == 0 or len(pos_instr) == 0:
        return None
    cand = (pos_instr[:, None, :] - atoms_nm[None, :, :]).reshape(-1, 2)
    cand = cand[np.linalg.norm(cand - drift_nm, axis=1) < 5.0]
    if len(cand) == 0:
        return None
    best, best_n = drift_nm, -1
    for c in cand[:: max(1, len(cand) // 2000)]:
        moved = pos_instr - c
        n = int((np.min(np.linalg.norm(moved[:, None] - atoms_nm[None], axis=2), axis=1) < 0.1).sum())
        if n > best_n:
            best, best_n = c, n
    return np.asarray(best, dtype=float)
