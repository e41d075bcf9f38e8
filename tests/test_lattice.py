"""Tests of atomlib.lattice: Ag(111) site geometry and the paper's precision limits.

Expected values come from geometry (SIMULATOR.md "Geometric limits", the paper's Methods), and from
independent brute-force Monte-Carlo estimates, never from running the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, optimize

from atomlib.lattice import (
    A_AG111_NM,
    FCC,
    HCP,
    MAX_ERROR_NM,
    MEAN_NEAREST_FCC_HCP_NM,
    MEAN_NEAREST_FCC_NM,
    Lattice,
    integrated_p_nearest,
    mean_nearest_distance_nm,
    p_nearest_given_error,
    success_threshold_nm,
)

A = A_AG111_NM
SQRT3 = math.sqrt(3.0)
# A rotated and offset lattice: nothing may rely on the lattice sitting at the origin along x.
SKEW = Lattice(orientation_rad=0.4137, offset_nm=(0.1234, -0.0567))


def _all_sites(lattice: Lattice, radius_nm: float, kinds: str) -> tuple[np.ndarray, np.ndarray]:
    """Every site of ``kinds`` in a disk around the origin, built directly from the primitive vectors."""
    v = lattice.vectors_nm
    n = int(radius_nm / A) + 4
    i, j = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1))
    base = np.asarray(lattice.offset_nm) + np.stack([i.ravel(), j.ravel()], axis=1) @ v
    shift = (v[0] + v[1]) / 3.0
    parts = {"fcc": [(base, FCC)], "fcc+hcp": [(base, FCC), (base + shift, HCP)]}[kinds]
    pos = np.concatenate([p for p, _ in parts])
    kind = np.concatenate([np.full(len(p), k) for p, k in parts])
    keep = np.linalg.norm(pos, axis=1) <= radius_nm
    return pos[keep], kind[keep]


# -- the precision floors ---------------------------------------------------------------------------------

def test_floor_constants_match_the_paper():
    assert round(MEAN_NEAREST_FCC_NM, 4) == 0.1011
    assert round(MEAN_NEAREST_FCC_HCP_NM, 4) == 0.0765
    assert round(MAX_ERROR_NM, 4) == 0.1663
    assert success_threshold_nm() == pytest.approx(A / SQRT3)


@pytest.mark.parametrize("kinds", ["fcc", "fcc+hcp"])
def test_mean_nearest_distance_matches_monte_carlo(kinds):
    rng = np.random.default_rng(1)
    pts = rng.uniform(-7.0, 7.0, size=(120_000, 2))
    site, _ = SKEW.nearest_site(pts, kinds=kinds)
    d = np.linalg.norm(pts - site, axis=1)
    closed = mean_nearest_distance_nm(kinds)
    assert abs(d.mean() - closed) < 5e-4  # equal to 3 decimals; MC standard error ~1e-4
    # The worst case is a/√3 for both site sets, and uniform points come close to it.
    assert d.max() <= A / SQRT3 + 1e-12
    assert d.max() > 0.97 * A / SQRT3


def test_mean_nearest_distance_scales_with_lattice_constant():
    for kinds in ("fcc", "fcc+hcp"):
        doubled = mean_nearest_distance_nm(kinds, a_nm=2 * A)
        assert doubled == pytest.approx(2 * mean_nearest_distance_nm(kinds))


def test_mean_nearest_distance_rejects_unknown_kinds():
    with pytest.raises(ValueError, match="top"):
        mean_nearest_distance_nm("top")  # type: ignore[arg-type]


# -- P(nearest | ε) ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("kinds, r_full", [("fcc", A / 2), ("fcc+hcp", A / (2 * SQRT3))])
def test_p_nearest_endpoints(kinds, r_full):
    assert p_nearest_given_error(0.0, kinds) == 1.0
    assert p_nearest_given_error(r_full, kinds) == 1.0
    assert p_nearest_given_error(0.999 * r_full, kinds) == 1.0
    assert p_nearest_given_error(1.01 * r_full, kinds) < 1.0
    assert p_nearest_given_error(A / SQRT3, kinds) == 0.0
    assert p_nearest_given_error(0.3, kinds) == 0.0
    # Continuous at both ends of the falling part.
    assert p_nearest_given_error(r_full * (1 + 1e-9), kinds) == pytest.approx(1.0, abs=1e-3)
    assert p_nearest_given_error(A / SQRT3 * (1 - 1e-9), kinds) == pytest.approx(0.0, abs=1e-3)


@pytest.mark.parametrize("kinds", ["fcc", "fcc+hcp"])
def test_p_nearest_is_monotone_and_keeps_shape(kinds):
    eps = np.linspace(0.0, 0.25, 501)
    p = p_nearest_given_error(eps, kinds)
    assert p.shape == eps.shape
    assert np.all(np.diff(p) <= 1e-12)
    assert np.all((p >= 0) & (p <= 1))
    assert isinstance(p_nearest_given_error(0.12, kinds), float)
    assert p_nearest_given_error(eps.reshape(3, 167), kinds).shape == (3, 167)


def test_p_nearest_closed_forms_from_the_docs():
    for eps in (0.146, 0.155, 0.163):
        assert p_nearest_given_error(eps, "fcc") == pytest.approx(1 - 6 / math.pi * math.acos(A / 2 / eps))
    for eps in (0.09, 0.12, 0.16):
        assert p_nearest_given_error(eps, "fcc+hcp") == pytest.approx(
            1 - 3 / math.pi * math.acos(A / (2 * SQRT3) / eps)
        )


@pytest.mark.parametrize("bad", [-0.01, math.nan, math.inf, [0.1, -1e-6]])
def test_p_nearest_rejects_bad_errors(bad):
    with pytest.raises(ValueError):
        p_nearest_given_error(bad)


def test_p_nearest_rejects_unknown_kinds():
    with pytest.raises(ValueError, match="hcp"):
        p_nearest_given_error(0.1, "hcp")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "kinds, eps_values",
    [("fcc", (0.150, 0.158, 0.163)), ("fcc+hcp", (0.090, 0.110, 0.140, 0.160))],
)
def test_p_nearest_matches_brute_force_monte_carlo(kinds, eps_values):
    """Brute force, independent of nearest_site: targets uniform in a disk, every (target, site) pair counted.

    P(nearest | ε) is the chance that an adatom sitting on a site at distance ε from the target sits on the
    target's nearest site. For uniform targets, the (target, site) pairs at distance in [ε−δ, ε+δ] sample
    exactly that situation; the nearest site of each target is found by an exhaustive argmin over all sites.
    """
    rng = np.random.default_rng(7)
    sites, _ = _all_sites(SKEW, 1.05, kinds)  # covers every site within a/√3 + δ of a target
    n = 100_000
    r = 0.8 * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * math.pi, n)
    targets = np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
    half = 0.003
    pair_d, pair_nearest = [], []
    for chunk in np.array_split(targets, 5):  # keeps the (targets × sites) matrix small
        d = np.linalg.norm(chunk[:, None, :] - sites[None, :, :], axis=2)
        is_nearest = np.zeros_like(d, dtype=bool)
        is_nearest[np.arange(len(chunk)), np.argmin(d, axis=1)] = True
        close = d <= max(eps_values) + half
        pair_d.append(d[close])
        pair_nearest.append(is_nearest[close])
    d, is_nearest = np.concatenate(pair_d), np.concatenate(pair_nearest)
    for eps in eps_values:
        in_bin = np.abs(d - eps) <= half
        assert in_bin.sum() > 5000
        mc = is_nearest[in_bin].mean()
        closed = p_nearest_given_error(d[in_bin], kinds).mean()  # bin-averaged closed form
        assert abs(mc - closed) < 0.02, (eps, mc, closed)


def test_nearest_site_agrees_with_exhaustive_search():
    rng = np.random.default_rng(3)
    for kinds in ("fcc", "fcc+hcp"):
        sites, skind = _all_sites(SKEW, 2.5, kinds)
        pts = rng.uniform(-1.5, 1.5, size=(3000, 2))
        best = np.argmin(np.linalg.norm(pts[:, None] - sites[None], axis=2), axis=1)
        got, gkind = SKEW.nearest_site(pts, kinds=kinds)
        np.testing.assert_allclose(got, sites[best], atol=1e-9)
        np.testing.assert_array_equal(gkind, skind[best])


# -- the paper's 93 % and 61 % ----------------------------------------------------------------------------

def _truncated_rayleigh_sigma(mean_nm: float, cut_nm: float) -> float:
    def tmean(s):
        num = integrate.quad(lambda e: e * e / s**2 * math.exp(-e * e / (2 * s * s)), 0, cut_nm)[0]
        return num / (1 - math.exp(-cut_nm**2 / (2 * s * s)))

    return optimize.brentq(lambda s: tmean(s) - mean_nm, 0.01, 1.0)


def test_paper_93_and_61_percent_from_truncated_rayleigh():
    """Successful episodes (error < a/√3) with mean error 0.089 nm, modelled as a truncated Rayleigh."""
    cut = A / SQRT3
    s = _truncated_rayleigh_sigma(0.089, cut)
    z = 1 - math.exp(-cut**2 / (2 * s * s))

    def pdf(e):
        return e / s**2 * math.exp(-e * e / (2 * s * s)) / z

    brk = [A / 2, A / (2 * SQRT3)]
    p_fcc = integrate.quad(lambda e: pdf(e) * p_nearest_given_error(e, "fcc"), 0, cut, points=brk)[0]
    p_both = integrate.quad(lambda e: pdf(e) * p_nearest_given_error(e, "fcc+hcp"), 0, cut, points=brk)[0]
    assert p_fcc == pytest.approx(0.93, abs=0.01)
    assert p_both == pytest.approx(0.61, abs=0.015)

    # The library's Eq. 2 estimator on samples of the same distribution (inverse CDF) agrees.
    u = np.random.default_rng(0).uniform(0, 1, 200_000)
    errors = np.sqrt(-2 * s * s * np.log(1 - u * z))
    assert errors.max() < cut
    assert errors.mean() == pytest.approx(0.089, abs=5e-4)
    assert integrated_p_nearest(errors, "fcc") == pytest.approx(p_fcc, abs=0.005)
    assert integrated_p_nearest(errors, "fcc+hcp") == pytest.approx(p_both, abs=0.005)


def test_integrated_p_nearest_rejects_empty():
    with pytest.raises(ValueError, match="at least one"):
        integrated_p_nearest([])


# -- site geometry ----------------------------------------------------------------------------------------

def test_primitive_vectors_and_hcp_shift():
    v = SKEW.vectors_nm
    assert np.linalg.norm(v, axis=1) == pytest.approx([A, A])
    assert math.degrees(math.acos(v[0] @ v[1] / A**2)) == pytest.approx(60.0)
    assert math.atan2(v[0, 1], v[0, 0]) == pytest.approx(SKEW.orientation_rad)
    assert np.linalg.norm(SKEW.hcp_shift_nm) == pytest.approx(A / SQRT3)
    rows = np.sort(SKEW.row_directions_rad)
    assert np.diff(rows) == pytest.approx([math.pi / 3, math.pi / 3])


def test_fcc_sites_form_a_triangular_lattice_of_spacing_a():
    c = np.array([0.3, -0.2])
    pos, kind = SKEW.sites_near(c, 1.2, kinds="fcc")
    assert np.all(kind == FCC)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    np.fill_diagonal(d, np.inf)
    assert d.min() == pytest.approx(A)
    interior = np.linalg.norm(pos - c, axis=1) < 1.2 - A - 1e-6
    assert interior.sum() > 10
    # Interior fcc sites have exactly six fcc neighbours at a.
    assert np.all(np.sum(np.isclose(d[interior], A), axis=1) == 6)
    # Density of a triangular lattice: 2 / (√3 a²) per nm².
    assert len(pos) == pytest.approx(math.pi * 1.2**2 * 2 / (SQRT3 * A * A), rel=0.08)


def test_hcp_sites_sit_a_over_sqrt3_from_three_fcc_sites():
    c = np.array([-0.4, 0.9])
    fcc, _ = SKEW.sites_near(c, 1.5, kinds="fcc")
    hcp, hk = SKEW.sites_near(c, 1.0, kinds="hcp")
    assert len(hcp) > 5 and np.all(hk == HCP)
    d = np.linalg.norm(hcp[:, None] - fcc[None], axis=2)
    assert d.min(axis=1) == pytest.approx(np.full(len(hcp), A / SQRT3))
    assert np.all(np.sum(np.isclose(d, A / SQRT3), axis=1) == 3)
    # Top sites are neither fcc nor hcp: site_kind says -1 there.
    top, tk = SKEW.sites_near(c, 0.6, kinds="top")
    assert len(top) > 0
    assert np.all(SKEW.site_kind(top) == -1)


def test_sites_near_returns_exactly_the_sites_in_the_radius():
    rng = np.random.default_rng(5)
    c = np.array([2.7, -1.3])
    radius = 0.9
    pos, kind = SKEW.sites_near(c, radius)
    assert np.all(np.linalg.norm(pos - c, axis=1) <= radius + 1e-12)
    assert set(np.unique(kind)) == {FCC, HCP}
    # Complete: the nearest site of any point well inside the disk is among them.
    ang = rng.uniform(0, 2 * math.pi, 2000)
    rr = (radius - A / SQRT3) * np.sqrt(rng.uniform(0, 1, 2000))
    pts = c + np.stack([rr * np.cos(ang), rr * np.sin(ang)], axis=1)
    near, _ = SKEW.nearest_site(pts)
    dist = np.linalg.norm(near[:, None] - pos[None], axis=2).min(axis=1)
    assert dist.max() < 1e-9
    # And no duplicates.
    assert len(np.unique(np.round(pos, 9), axis=0)) == len(pos)


def test_sites_near_rejects_unknown_kinds():
    with pytest.raises(ValueError, match="kinds"):
        SKEW.sites_near((0, 0), 1.0, kinds="bridge")  # type: ignore[arg-type]


def test_nearest_site_shapes():
    site, kind = SKEW.nearest_site(np.array([0.31, 0.07]))
    assert site.shape == (2,) and np.shape(kind) == ()
    pts = np.array([[0.31, 0.07], [1.0, -2.0], [5.0, 5.0]])
    site, kind = SKEW.nearest_site(pts)
    assert site.shape == (3, 2) and kind.shape == (3,)
    assert np.all(SKEW.site_kind(site) == kind)
    site3, kind3 = SKEW.nearest_site(pts.reshape(1, 3, 2))
    assert site3.shape == (1, 3, 2) and kind3.shape == (1, 3)


def test_nearest_site_is_translation_covariant_and_idempotent():
    rng = np.random.default_rng(11)
    pts = rng.uniform(-3, 3, size=(500, 2))
    site, kind = SKEW.nearest_site(pts)
    shift = 3 * SKEW.vectors_nm[0] - 2 * SKEW.vectors_nm[1]
    site2, kind2 = SKEW.nearest_site(pts + shift)
    np.testing.assert_allclose(site2, site + shift, atol=1e-9)
    np.testing.assert_array_equal(kind2, kind)
    again, _ = SKEW.nearest_site(site)
    np.testing.assert_allclose(again, site, atol=1e-12)


def test_nearest_site_kinds_filter():
    pts = np.random.default_rng(2).uniform(-2, 2, size=(400, 2))
    _, k_fcc = SKEW.nearest_site(pts, kinds="fcc")
    _, k_hcp = SKEW.nearest_site(pts, kinds="hcp")
    assert np.all(k_fcc == FCC) and np.all(k_hcp == HCP)
    with pytest.raises(ValueError, match="kinds"):
        SKEW.nearest_site(pts, kinds="top")  # type: ignore[arg-type]


def test_site_kind_tolerance():
    fcc = np.asarray(SKEW.offset_nm)
    hcp = fcc + SKEW.hcp_shift_nm
    assert SKEW.site_kind(fcc) == FCC
    assert SKEW.site_kind(hcp) == HCP
    assert SKEW.site_kind(fcc + [0.005, 0.0]) == FCC
    assert SKEW.site_kind(fcc + [0.02, 0.0]) == -1
    assert SKEW.site_kind((fcc + hcp) / 2) == -1  # bridge between fcc and hcp


@pytest.mark.parametrize(
    "kwargs",
    [
        {"a_nm": 0.0},
        {"a_nm": -0.288},
        {"a_nm": math.nan},
        {"orientation_rad": math.inf},
        {"offset_nm": (0.0, math.nan)},
        {"offset_nm": (0.0, 1.0, 2.0)},
    ],
)
def test_lattice_rejects_invalid_parameters(kwargs):
    with pytest.raises(ValueError, match="Lattice"):
        Lattice(**kwargs)
