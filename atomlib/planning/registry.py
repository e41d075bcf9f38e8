"""Lattice registry: the surface lattice's orientation and offset in the instrument frame, from adatom data.

Adatoms on Ag(111) sit on fcc and hcp hollows. Every hollow, and every top site, is a node of one triangular
"site lattice" of spacing a/√3, rotated 30° from the close-packed rows; fcc, hcp and top sites are its three
cosets modulo the surface lattice. Two consequences are used here:

* every manipulation-induced displacement (hollow → hollow) is a vector of the site lattice: the distribution of
  displacements has six peaks at a/√3 (the paper's Fig. 3a), and further peaks at every site-lattice vector.
  The orientation ψ that makes all displacements phase-coherent with the site lattice's reciprocal vectors
  (|G| = 4π/a) is the lattice orientation mod 60° (:func:`orientation_from_displacements`). Displacements do
  not depend on the sample's drift or on where the frame is, and need no atomically resolved image.
* adatom positions in one scan are site-lattice nodes too; their common phase gives the offset, and over the
  tens of nm of a survey scan they pin the orientation to a fraction of a mrad (:func:`fit_lattice`). Of the
  three cosets, two hold adatoms (fcc and hcp) and one stays empty (top): that fixes which nodes are adsorption
  sites. Which of the two occupied cosets is fcc is a guess (the more populated one, as fcc is slightly
  preferred); both are adsorption sites, so snapping design sites does not depend on it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from atomlib.lattice import A_AG111_NM, FCC, Lattice

__all__ = [
    "RegistryEstimate",
    "compare_lattices",
    "estimate_registry",
    "fit_lattice",
    "orientation_from_displacements",
    "registry_score",
    "snap_to_sites",
]

_SQRT3 = math.sqrt(3.0)  # geometry: the hollow sites (fcc and hcp) form a honeycomb of spacing a/√3


def _site_g_vectors(psi_rad: np.ndarray, a_nm: float, scale: float = 1.0) -> np.ndarray:
    """First-shell reciprocal vectors of the site lattice (spacing a/√3, rows at ψ): (..., 3, 2), rad/nm.

    The reciprocal vectors of a triangular lattice with rows at ψ point at ψ + 30° + k·60°; |G| = 4π/(√3 c)
    with c = a/√3, i.e. 4π/a.
    """
    g = 4 * math.pi / (a_nm * scale)
    ang = np.asarray(psi_rad, dtype=float)[..., None] + math.pi / 6 + np.arange(3) * math.pi / 3
    return g * np.stack([np.cos(ang), np.sin(ang)], axis=-1)


def registry_score(points_nm, psi_rad, a_nm: float = A_AG111_NM, weights=None, scale: float = 1.0) -> np.ndarray:
    """Phase coherence of points with the site lattice at orientation(s) ψ: mean over the 3 first-shell G of
    |Σ w·exp(iG·x)|² / (Σ w)², in [0, 1] (1: every point on a site-lattice node). Vectorised over ``psi_rad``."""
    x = np.asarray(points_nm, dtype=float).reshape(-1, 2)
    w = np.ones(len(x)) if weights is None else np.asarray(weights, dtype=float)
    if len(x) == 0 or w.sum() <= 0:
        return np.zeros(np.shape(psi_rad))
    g = _site_g_vectors(psi_rad, a_nm, scale)  # (..., 3, 2)
    phase = np.einsum("...kd,nd->...kn", g, x)
    s = (w * np.exp(1j * phase)).sum(axis=-1)
    return (np.abs(s) ** 2).mean(axis=-1) / w.sum() ** 2


def _best_psi(points: np.ndarray, a_nm: float, lo: float, hi: float, step: float, weights=None) -> tuple[float, float]:
    """Grid search of ψ in [lo, hi) then a parabolic refinement of the best cell; returns (ψ, score)."""
    grid = np.arange(lo, hi, step)
    sc = registry_score(points, grid, a_nm, weights)
    k = int(np.argmax(sc))
    psi = float(grid[k])
    if 0 < k < len(grid) - 1:
        y0, y1, y2 = sc[k - 1], sc[k], sc[k + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            psi += step * 0.5 * (y0 - y2) / den
    return psi, float(registry_score(points, np.array([psi]), a_nm, weights)[0])


def orientation_from_displacements(displacements_nm, a_nm: float = A_AG111_NM, min_length_nm: float | None = None
                                   ) -> tuple[float, float, int]:
    """The surface lattice orientation from manipulation-induced displacements (the paper's Fig. 3a).

    Parameters
    ----------
    displacements_nm : ``(n, 2)`` adatom displacements (after − before) of manipulations, nm. Displacements
        shorter than ``min_length_nm`` (default a/(2√3): the adatom did not move) carry no information and
        are left out.
    a_nm : surface lattice constant, nm.

    Returns
    -------
    orientation_rad : direction of a close-packed row ⟨1-10⟩ (the Lattice's first vector) mod 60°, rad.
    score : phase coherence in [0, 1] at the optimum (≈ 1/n for random vectors; ≫ that for lattice data).
    n_used : number of displacements used.
    """
    d = np.asarray(displacements_nm, dtype=float).reshape(-1, 2)
    d = d[np.all(np.isfinite(d), axis=1)]
    lim = a_nm / (2 * _SQRT3) if min_length_nm is None else float(min_length_nm)
    d = d[np.linalg.norm(d, axis=1) >= lim]
    if len(d) < 3:
        raise ValueError(f"need at least 3 displacements longer than {lim:.3f} nm to estimate the orientation, got {len(d)}")
    # The score's peak width in ψ is ≈ 1/(|G|·|d|): 0.25 mrad steps resolve it for displacements up to 4 nm.
    psi, score = _best_psi(d, a_nm, 0.0, math.pi / 3, 2.5e-4)
    return float((psi - math.pi / 6) % (math.pi / 3)), score, len(d)


@dataclass(frozen=True)
class RegistryEstimate:
    """An estimated surface lattice (in the frame of the positions it was fitted to) and how well it fits."""

    orientation_rad: float
    """Close-packed row direction (Lattice.orientation_rad), rad."""
    offset_nm: tuple[float, float]
    """An fcc (or, if the guess is wrong, hcp) site, nm."""
    a_nm: float
    """Lattice constant used, nm."""
    score: float
    """Phase coherence of the positions with the site lattice, in [0, 1]."""
    n_positions: int
    """Adatom positions used."""
    coset_counts: tuple[int, int, int]
    """Adatoms on the (fcc, hcp, top) cosets of the estimate: top should be ≈ 0."""
    rms_residual_nm: float
    """RMS distance of the inlier positions to their nearest adsorption site of the estimate, nm."""
    orientation_source: str
    """``positions``, ``displacements`` or ``displacements+positions``."""
    displacement_orientation_rad: float | None = None
    """Orientation from displacements alone (mod 60°), rad, when displacements were given."""
    n_displacements: int = 0
    """Displacements used."""

    @property
    def lattice(self) -> Lattice:
        """The estimate as a :class:`~atomlib.lattice.Lattice`."""
        return Lattice(self.a_nm, self.orientation_rad, self.offset_nm)

    def to_dict(self) -> dict:
        """JSON-friendly dict."""
        d = asdict(self)
        d["offset_nm"] = list(self.offset_nm)
        d["coset_counts"] = list(self.coset_counts)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> RegistryEstimate:
        """Inverse of :meth:`to_dict`."""
        d = dict(d)
        d["offset_nm"] = tuple(d["offset_nm"])
        d["coset_counts"] = tuple(d["coset_counts"])
        return cls(**d)


def fit_lattice(positions_nm, a_nm: float = A_AG111_NM, orientation_guess_rad: float | None = None,
                guess_halfwidth_rad: float = 0.02, inlier_nm: float = 0.05) -> RegistryEstimate:
    """Fit the surface lattice (orientation and offset) to adatom positions taken at one time (one scan).

    Parameters
    ----------
    positions_nm : ``(n, 2)`` adatom positions, nm; at least 6, spread over several nm.
    a_nm : lattice constant, nm.
    orientation_guess_rad : prior orientation (e.g. from displacements), searched within ± ``guess_halfwidth_rad``
        (mod 60°); ``None``: a full search over 60°.
    inlier_nm : positions farther than this from the fitted site lattice (unresolved pairs, dimers, misfits) are
        left out of the refit.

    Returns
    -------
    RegistryEstimate
    """
    x = np.asarray(positions_nm, dtype=float).reshape(-1, 2)
    x = x[np.all(np.isfinite(x), axis=1)]
    if len(x) < 6:
        raise ValueError(f"need at least 6 adatom positions to fit the lattice, got {len(x)}")
    xc = x - x.mean(axis=0)  # centred: the score does not depend on it, the offset solve is better conditioned
    span = float(np.max(np.linalg.norm(xc, axis=1)))
    step = min(1e-3, 0.2 / (4 * math.pi / a_nm * max(span, 1.0)))
    if orientation_guess_rad is None:
        # Coarse (steps below half the peak width, ≈ 1/(|G|·span)), then fine around the best.
        coarse = min(2e-3, 0.5 / (4 * math.pi / a_nm * max(span, 1.0)))
        psi, _ = _best_psi(xc, a_nm, 0.0, math.pi / 3, coarse)
        psi, _ = _best_psi(xc, a_nm, psi - 2 * coarse, psi + 2 * coarse, step)
    else:
        centre = (orientation_guess_rad + math.pi / 6) % (math.pi / 3)
        psi, _ = _best_psi(xc, a_nm, centre - guess_halfwidth_rad, centre + guess_halfwidth_rad, step)
    w = np.ones(len(x))
    for _ in range(3):
        g = _site_g_vectors(np.array(psi), a_nm)  # (3, 2)
        s = (w * np.exp(1j * (xc @ g.T)).T).sum(axis=1)  # (3,)
        # Site-lattice node x0 with G_k·x0 = arg S_k for the two independent G (G_2 = G_1 − G_0 follows).
        x0 = np.linalg.solve(g[:2], np.angle(s[:2]))
        c = a_nm / _SQRT3
        c1 = c * np.array([math.cos(psi), math.sin(psi)])
        c2 = c * np.array([math.cos(psi + math.pi / 3), math.sin(psi + math.pi / 3)])
        n12 = np.linalg.solve(np.stack([c1, c2], 1), (xc - x0).T).T
        rn = np.round(n12)
        resid = np.linalg.norm((n12 - rn) @ np.stack([c1, c2]), axis=1)
        w_new = (resid <= inlier_nm).astype(float)
        if w_new.sum() < 6 or np.array_equal(w_new, w):
            break
        w = w_new
        psi, _ = _best_psi(xc, a_nm, psi - 5 * step, psi + 5 * step, step / 5, w)
    keep = w > 0
    # Cosets modulo the surface lattice: (n1 − n2) mod 3 (see the module docstring); the hcp shift is c1.
    coset = ((rn[:, 0] - rn[:, 1]) % 3).astype(int)
    counts = np.bincount(coset[keep], minlength=3)
    top = int(np.argmin(counts))
    occupied = [k for k in range(3) if k != top]
    # With rows at φ = ψ − 30° the hcp site is the fcc site + c1 (coset + 1); with φ + 60° it is + c2 (coset − 1).
    fcc = max(occupied, key=lambda k: (counts[k], -k))
    hcp = next(k for k in occupied if k != fcc)
    phi = psi - math.pi / 6 if (hcp - fcc) % 3 == 1 else psi - math.pi / 6 + math.pi / 3
    # An fcc node: x0 + (fcc coset representative) in fine coordinates, back in the caller's frame.
    offset = x0 + fcc * c1 + x.mean(axis=0)
    lat = Lattice(a_nm, float(phi % (2 * math.pi / 3)), tuple(offset))
    site, _ = lat.nearest_site(x[keep])
    rms = float(np.sqrt(np.mean(np.sum((x[keep] - site) ** 2, axis=1)))) if keep.any() else math.nan
    score = float(registry_score(xc, np.array([psi]), a_nm, w)[0])
    return RegistryEstimate(lat.orientation_rad, lat.offset_nm, a_nm, score, int(keep.sum()),
                            (int(counts[fcc]), int(counts[hcp]), int(counts[top])), rms, "positions")


def estimate_registry(positions_nm, displacements_nm=None, a_nm: float = A_AG111_NM,
                      min_displacements: int = 10) -> RegistryEstimate:
    """Estimate the lattice registry from a scan's adatom positions and, when given, manipulation displacements.

    With at least ``min_displacements`` displacements the orientation comes from their statistics (Fig. 3a) and
    the positions refine it within ±20 mrad and give the offset; otherwise the positions give both.
    """
    disp_orient = None
    n_disp = 0
    source = "positions"
    guess = None
    if displacements_nm is not None and len(np.asarray(displacements_nm).reshape(-1, 2)) >= min_displacements:
        try:
            disp_orient, _, n_disp = orientation_from_displacements(displacements_nm, a_nm)
        except ValueError:
            disp_orient = None
        if disp_orient is not None and n_disp >= min_displacements:
            guess, source = disp_orient, "displacements+positions"
    est = fit_lattice(positions_nm, a_nm, guess)
    return RegistryEstimate(**{**asdict(est), "offset_nm": est.offset_nm, "coset_counts": est.coset_counts,
                               "orientation_source": source, "displacement_orientation_rad": disp_orient,
                               "n_displacements": n_disp})


def snap_to_sites(points_nm, lattice: Lattice) -> tuple[np.ndarray, np.ndarray]:
    """Each point's nearest adsorption site (fcc or hcp) of ``lattice``: positions (nm) and kind codes."""
    return lattice.nearest_site(np.asarray(points_nm, dtype=float), "fcc+hcp")


def _mod60_diff(a: float, b: float) -> float:
    d = (a - b) % (math.pi / 3)
    return d - math.pi / 3 if d > math.pi / 6 else d


def compare_lattices(estimate: Lattice, truth: Lattice, points_nm) -> dict:
    """How an estimated lattice compares with the truth over the points where it is used (e.g. design sites).

    Returns ``orientation_error_mrad`` (mod 60°), ``offset_error_nm`` (mean distance from each point's estimated
    adsorption site to the nearest true adsorption site: 0 when the estimated sites are real sites),
    ``same_site_fraction`` (estimated nearest site is a true adsorption site within 0.01 nm) and
    ``same_kind_fraction`` (and of the same kind, fcc or hcp).
    """
    p = np.asarray(points_nm, dtype=float).reshape(-1, 2)
    est_site, est_kind = estimate.nearest_site(p)
    true_site, true_kind = truth.nearest_site(est_site)
    err = np.linalg.norm(est_site - true_site, axis=1)
    same = err < 0.01
    return {
        "orientation_error_mrad": 1e3 * _mod60_diff(estimate.orientation_rad, truth.orientation_rad),
        "offset_error_nm": float(err.mean()),
        "max_offset_error_nm": float(err.max()),
        "same_site_fraction": float(same.mean()),
        "same_kind_fraction": float((same & (est_kind == true_kind)).mean()),
        "fcc_labelled_fcc": bool(truth.site_kind(np.asarray(estimate.offset_nm)[None], 0.01)[0] == FCC),
    }
