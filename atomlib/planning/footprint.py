"""A design's footprint: the area it covers, and how far each point lies from it.

A built structure is clean (the paper's Fig. 3c) when no adatom outside the design lies within
:data:`CLEAN_RADIUS_NM` of its footprint. The footprint is the convex hull of the design's sites: an adatom in a
hole of the kagome (2 nm from every site) sits inside the structure as much as one beside a site does, so the
distance to the nearest site alone would let it stay. Degenerate designs (one site, sites on a line) have a point
or a segment as their hull.

All in one frame (the builder's surface frame), nm.
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["CLEAN_RADIUS_NM", "Footprint"]

CLEAN_RADIUS_NM = 1.0
"""A clean build has no adatom outside the design closer than this to its footprint, nm."""


def _cross(o, a, b) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


@functools.lru_cache(maxsize=64)
def _hull_cached(key: bytes) -> np.ndarray:
    p = np.unique(np.frombuffer(key).reshape(-1, 2), axis=0)
    if len(p) <= 2:
        return p
    pts = [tuple(q) for q in p.tolist()]

    def half(seq):
        out: list[tuple] = []
        for q in seq:
            while len(out) >= 2 and _cross(out[-2], out[-1], q) <= 1e-12:
                out.pop()
            out.append(q)
        return out

    lower, upper = half(pts), half(pts[::-1])
    h = np.array(lower[:-1] + upper[:-1])
    return h if len(h) >= 2 else p[[0, -1]]


def _hull(points: np.ndarray) -> np.ndarray:
    """Vertices of the convex hull, counter-clockwise (Andrew's monotone chain); 1 or 2 for degenerate sets
    (the builder asks for the same sites' hull again and again: cached)."""
    h = _hull_cached(np.ascontiguousarray(np.round(points, 9), dtype=float).tobytes())
    h.flags.writeable = False
    return h


class Footprint:
    """The convex hull of a set of sites, with signed distances to it (negative inside)."""

    def __init__(self, sites_nm) -> None:
        s = np.asarray(sites_nm, dtype=float).reshape(-1, 2)
        if len(s) == 0 or not np.all(np.isfinite(s)):
            raise ValueError(f"a footprint needs at least one finite site, got {len(s)} sites")
        self.vertices_nm = _hull(s)
        v = self.vertices_nm
        if len(v) >= 3:
            self._a, self._b = v, np.roll(v, -1, axis=0)
        elif len(v) == 2:
            self._a, self._b = v[:1], v[1:]
        else:
            self._a, self._b = v, v

    def signed_distance_nm(self, points_nm) -> np.ndarray:
        """Distance of each point to the footprint's edge: positive outside, negative inside (how deep), nm."""
        p = np.asarray(points_nm, dtype=float).reshape(-1, 2)
        e = self._b - self._a  # (k, 2)
        ee = np.maximum(np.einsum("ij,ij->i", e, e), 1e-18)
        w = p[:, None, :] - self._a[None]  # (n, k, 2)
        t = np.clip(np.einsum("nkj,kj->nk", w, e) / ee, 0.0, 1.0)
        d = np.linalg.norm(w - t[..., None] * e[None], axis=2).min(axis=1)
        if len(self.vertices_nm) < 3:
            return d
        cross = e[None, :, 0] * w[..., 1] - e[None, :, 1] * w[..., 0]
        inside = np.all(cross >= 0, axis=1)
        return np.where(inside, -d, d)

    def distance_nm(self, points_nm) -> np.ndarray:
        """Distance of each point to the footprint, 0 inside it, nm."""
        return np.maximum(self.signed_distance_nm(points_nm), 0.0)

    def exit_nm(self, points_nm, radius_nm: float) -> np.ndarray:
        """How far each point has to go to lie ``radius_nm`` or more from the footprint (0 if it does), nm."""
        return np.maximum(radius_nm - self.signed_distance_nm(points_nm), 0.0)
