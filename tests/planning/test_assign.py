"""Hungarian assignment (manipulation-count and distance costs) and design placement."""

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from atomlib.lattice import Lattice
from atomlib.planning.assign import align_design, align_on_lattice, assign, cost_matrix, straight_line_moves
from atomlib.planning.designs import get_design


def _brute(C: np.ndarray) -> float:
    n, m = C.shape
    return min(sum(C[p[j], j] for j in range(m)) for p in itertools.permutations(range(n), m))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31), st.integers(3, 5))
def test_assignment_is_optimal_for_both_costs(seed, m):
    rng = np.random.default_rng(seed)
    atoms = rng.uniform(-5, 5, (m + 1, 2))
    sites = rng.uniform(-5, 5, (m, 2))
    for cost in ("distance", "manipulations"):
        a = assign(atoms, sites, cost=cost)
        C = cost_matrix(atoms, sites, cost)
        assert sorted(set(a.atom_of_site.tolist())) == sorted(a.atom_of_site.tolist())  # one adatom per site
        assert a.cost == pytest.approx(_brute(C), abs=1e-9)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31))
def test_counting_manipulations_never_needs_more_moves_than_the_papers_distance_cost(seed):
    rng = np.random.default_rng(seed)
    atoms = rng.uniform(-8, 8, (30, 2))
    sites = rng.uniform(-6, 6, (20, 2))
    ours = assign(atoms, sites, cost="manipulations")
    paper = assign(atoms, sites, cost="distance")
    assert ours.moves_lower_bound <= paper.moves_lower_bound
    # The distance tie-break cannot outweigh one manipulation: the cost's integer part is the count.
    assert math.floor(ours.cost + 1e-9) == ours.moves_lower_bound


def test_straight_line_moves_counts_segments_of_2_nm():
    assert straight_line_moves([0.0, 0.05, 0.3, 2.0, 2.01, 5.9], 2.0, tolerance_nm=0.1).tolist() == [0, 0, 1, 1, 2, 3]


def test_more_sites_than_adatoms_is_an_error():
    with pytest.raises(ValueError, match="at least as many adatoms"):
        assign(np.zeros((2, 2)), np.ones((3, 2)))


def test_parking_cost_keeps_the_cheap_spares():
    # Two adatoms for one site: the one inside the structure (parking cost 1) takes the site.
    atoms = np.array([[0.5, 0.0], [-0.6, 0.0]])
    sites = np.array([[0.0, 0.0]])
    a = assign(atoms, sites, park_cost=np.array([0.0, 1.0]))
    assert a.atom_of_site.tolist() == [1] and a.park_cost == 0.0
    assert a.spare(2).tolist() == [0]


def test_align_design_finds_the_offset_of_a_displaced_copy():
    design = get_design("kagome_unit").nominal_positions_nm()
    rng = np.random.default_rng(0)
    atoms = np.concatenate([design + (1.3, -0.8), rng.uniform(-15, 15, (5, 2)) + 30])
    pl = align_design(atoms, design, search_nm=2.5, center_nm=design.mean(axis=0), fine_step_nm=0.1)
    assert pl.assignment.moves_lower_bound == 0  # every site on an adatom (within the default 0 tolerance: ~0)
    assert np.allclose(pl.sites_nm, design + (1.3, -0.8), atol=0.06)
    assert pl.evaluations < 300  # no brute force over anchor pairs


def test_align_on_lattice_keeps_the_design_commensurate_and_avoids_forbidden_spots():
    d = get_design("kagome_unit")
    lat = Lattice(0.288, 0.37, (0.05, 0.1))
    truth = d.positions_nm(lat, 2, (3, -2))
    rng = np.random.default_rng(1)
    atoms = np.concatenate([truth, rng.uniform(-20, 20, (4, 2)) + 40])
    pl = align_on_lattice(atoms, d, lat, center_nm=truth.mean(axis=0), search_nm=2.0, tolerance_nm=0.05)
    assert np.all(lat.site_kind(pl.sites_nm, 1e-6) >= 0)
    assert pl.assignment.moves_lower_bound == 0
    # A forbidden point (a dimer) on one of the sites pushes the placement elsewhere.
    pl2 = align_on_lattice(atoms, d, lat, center_nm=truth.mean(axis=0), search_nm=2.0, tolerance_nm=0.05,
                           forbidden_nm=truth[:1], forbidden_radius_nm=1.0)
    assert np.min(np.linalg.norm(pl2.sites_nm - truth[0], axis=1)) >= 1.0
