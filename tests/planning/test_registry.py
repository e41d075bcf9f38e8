"""Lattice registry from displacement statistics (Fig. 3a) and from adatom positions, against known lattices."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from atomlib.instrument import ScanRegion
from atomlib.lattice import Lattice
from atomlib.planning.registry import (
    compare_lattices,
    estimate_registry,
    fit_lattice,
    orientation_from_displacements,
    registry_score,
    snap_to_sites,
)
from atomlib.sim.microscope import SimulatedMicroscope
from atomlib.vision import locate_adatoms

A = 0.288


def _random_sites(lat: Lattice, n: int, rng, half_nm: float = 10.0) -> np.ndarray:
    """n distinct random fcc/hcp sites of ``lat`` in a box."""
    site, _ = lat.nearest_site(rng.uniform(-half_nm, half_nm, size=(n, 2)))
    return site


def _mod60_err(a: float, b: float) -> float:
    d = (a - b) % (math.pi / 3)
    return min(d, math.pi / 3 - d)


def test_orientation_from_displacements_finds_the_rows():
    rng = np.random.default_rng(1)
    lat = Lattice(A, 0.7, (0.1, 0.2))
    start = _random_sites(lat, 60, rng)
    # Manipulations: hops to a site 0.3–2 nm away along a random direction (both fcc and hcp landings).
    step = rng.uniform(0.3, 2.0, 60)[:, None] * np.stack([np.cos(t := rng.uniform(0, 2 * np.pi, 60)), np.sin(t)], 1)
    end, _ = lat.nearest_site(start + step)
    disp = end - start + rng.normal(0, 0.015, size=(60, 2))  # vision noise of two positions
    o, score, n = orientation_from_displacements(disp, A)
    assert n >= 55
    assert _mod60_err(o, lat.orientation_rad) < 2e-3
    assert score > 0.3
    # Vectors that are not lattice displacements give no coherent peak.
    _, score_random, _ = orientation_from_displacements(rng.uniform(-2, 2, size=(60, 2)), A)
    assert score_random < 0.2


def test_orientation_from_displacements_needs_data():
    with pytest.raises(ValueError, match="at least 3"):
        orientation_from_displacements(np.zeros((10, 2)))


@settings(max_examples=12, deadline=None)
@given(st.floats(0, math.pi / 3 - 1e-3), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.integers(0, 2**31))
def test_fit_lattice_recovers_any_lattice_from_positions(phi, ox, oy, seed):
    rng = np.random.default_rng(seed)
    truth = Lattice(A, phi, (ox, oy))
    pos = _random_sites(truth, 50, rng) + rng.normal(0, 0.01, size=(50, 2))
    est = fit_lattice(pos, A)
    cmp = compare_lattices(est.lattice, truth, rng.uniform(-10, 10, size=(40, 2)))
    assert cmp["same_site_fraction"] == 1.0
    assert abs(cmp["orientation_error_mrad"]) < 1.0
    assert est.coset_counts[2] == 0  # no adatom on a top site
    assert est.score > 0.5


def test_fit_lattice_ignores_outliers_and_uses_a_prior_orientation():
    rng = np.random.default_rng(4)
    truth = Lattice(A, 0.3, (0.05, -0.1))
    pos = np.concatenate([_random_sites(truth, 50, rng), rng.uniform(-10, 10, size=(8, 2))])
    est = fit_lattice(pos, A, orientation_guess_rad=0.3 + 0.005)
    assert compare_lattices(est.lattice, truth, pos[:50])["same_site_fraction"] == 1.0
    assert est.n_positions <= 50 + 5  # a random point lies within 0.05 nm of a site-lattice node 1 time in 3
    with pytest.raises(ValueError, match="at least 6"):
        fit_lattice(pos[:3])


def test_registry_score_peaks_at_the_true_orientation():
    rng = np.random.default_rng(2)
    truth = Lattice(A, 0.5, (0.0, 0.0))
    pos = _random_sites(truth, 40, rng)
    psi = np.array([0.5 + math.pi / 6, 0.5 + math.pi / 6 + 0.05])
    s = registry_score(pos, psi, A)
    assert s[0] > 0.9 and s[1] < 0.2


def test_estimate_on_a_simulated_survey_matches_the_simulators_lattice():
    m = SimulatedMicroscope(tip="tip2", seed=3)
    m.deposit_random(40, (-7, -7), (7, 7))
    scan = m.scan(ScanRegion((0.0, 0.0), 16.0, 292))
    est = estimate_registry(locate_adatoms(scan), a_nm=A)
    truth = Lattice(A, m.lattice.orientation_rad, tuple(np.asarray(m.lattice.offset_nm) + m.drift_offset_nm))
    cmp = compare_lattices(est.lattice, truth, m.true_adatom_positions_nm())
    assert cmp["same_site_fraction"] == 1.0
    assert abs(cmp["orientation_error_mrad"]) < 1.0
    assert est.orientation_source == "positions"


def test_estimate_uses_displacements_for_the_orientation_when_given():
    rng = np.random.default_rng(5)
    truth = Lattice(A, 1.0, (0.2, 0.0))
    pos = _random_sites(truth, 40, rng)
    a, b = _random_sites(truth, 30, rng), _random_sites(truth, 30, rng)
    est = estimate_registry(pos, b - a, A)
    assert est.orientation_source == "displacements+positions"
    assert est.displacement_orientation_rad is not None
    assert _mod60_err(est.displacement_orientation_rad, truth.orientation_rad) < 2e-3


def test_snap_to_sites_lands_on_adsorption_sites_within_a_over_sqrt3():
    lat = Lattice(A, 0.2, (0.1, 0.1))
    pts = np.random.default_rng(0).uniform(-3, 3, size=(100, 2))
    site, kind = snap_to_sites(pts, lat)
    assert np.all(lat.site_kind(site, 1e-9) >= 0)
    assert np.all(np.linalg.norm(site - pts, axis=1) <= A / math.sqrt(3) + 1e-9)
    assert set(np.unique(kind)) <= {0, 1}
