"""The design's footprint and the keep-clear zone around it: distances, parking costs, the lower bounds."""

import math

import numpy as np
import pytest

from atomlib.planning.designs import get_design
from atomlib.planning.footprint import CLEAN_RADIUS_NM, Footprint
from atomlib.planning.placement import park_cost, place_design
from atomlib.planning.records import BuildConfig

A = 0.288
SQUARE = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]])


def test_signed_distance_is_negative_inside_and_the_distance_to_the_edge_outside():
    fp = Footprint(np.vstack([SQUARE, [[2.0, 2.0]]]))  # an inner site is not a hull vertex
    assert len(fp.vertices_nm) == 4
    d = fp.signed_distance_nm([[2.0, 2.0], [0.5, 2.0], [5.0, 2.0], [5.0, 5.0]])
    assert d == pytest.approx([-2.0, -0.5, 1.0, math.sqrt(2)])
    assert fp.distance_nm([[2.0, 2.0], [5.0, 2.0]]) == pytest.approx([0.0, 1.0])


def test_exit_is_how_far_a_point_must_go_to_leave_the_zone():
    fp = Footprint(SQUARE)
    assert fp.exit_nm([[2.0, 2.0], [4.5, 2.0], [6.0, 2.0]], 1.0) == pytest.approx([3.0, 0.5, 0.0])


def test_degenerate_footprints_are_a_point_and_a_segment():
    assert Footprint([[1.0, 1.0]]).distance_nm([[4.0, 5.0]]) == pytest.approx([5.0])
    line = Footprint([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])
    assert len(line.vertices_nm) == 2
    assert line.signed_distance_nm([[1.5, 0.0], [1.5, 2.0], [5.0, 0.0]]) == pytest.approx([0.0, 2.0, 2.0])


@pytest.mark.parametrize("sites", [np.zeros((0, 2)), [[0.0, np.nan]]])
def test_a_footprint_needs_finite_sites(sites):
    with pytest.raises(ValueError, match="at least one finite site"):
        Footprint(sites)


def test_an_adatom_in_a_kagome_hole_must_be_parked_though_it_is_2_nm_from_every_site():
    sites = get_design("kagome42").nominal_positions_nm()
    d = np.linalg.norm(sites[:, None] - sites[None], axis=2)
    # a point of the footprint's interior farthest from every site: the middle of a hexagonal hole
    grid = np.stack(np.meshgrid(np.linspace(-6, 6, 121), np.linspace(-3, 3, 61)), -1).reshape(-1, 2)
    fp = Footprint(sites)
    inside = grid[fp.signed_distance_nm(grid) < -1.5]
    hole = inside[np.argmax(np.min(np.linalg.norm(inside[:, None] - sites[None], axis=2), axis=1))]
    assert np.min(np.linalg.norm(sites - hole, axis=1)) > 1.5 * CLEAN_RADIUS_NM
    assert d[d > 0].min() == pytest.approx(2.077, abs=0.01)
    cost = park_cost(hole[None], sites, CLEAN_RADIUS_NM, 2.0)[0]
    exit_nm = fp.exit_nm(hole[None], CLEAN_RADIUS_NM)[0]
    assert math.floor(cost) == math.ceil(exit_nm / 2.0) >= 2
    far = sites.max(axis=0) + [0.0, 1.2]  # above the top row: outside the zone
    assert park_cost(far[None], sites, CLEAN_RADIUS_NM, 2.0)[0] == 0.0


def _placement(atoms, sites_design="kagome_unit"):
    d = get_design(sites_design)
    cfg = BuildConfig(registry="none")
    return place_design(np.asarray(atoms, float), np.zeros((0, 2)), d, None, np.zeros(2), cfg, A)


def test_lower_bounds_count_one_move_per_adatom_that_must_move():
    d = get_design("kagome_unit")
    sites = d.nominal_positions_nm()
    far = sites.max(axis=0) + 6.0
    # every site but one already filled, its adatom 3 nm away (2 segments), a spare in the middle of the unit
    atoms = np.vstack([sites[1:], sites[:1] + [3.0, 0.0], sites.mean(axis=0) + [0.05, 0.0], far])
    placed, _, info = _placement(atoms)
    assert np.allclose(placed, sites, atol=1e-6)  # the nominal placement is the cheapest
    assert info["atoms_to_move"] == 2 and info["one_move_lower_bound"] <= 2
    assert info["moves_lower_bound"] + info["parking_lower_bound"] >= info["atoms_to_move"]
    assert info["moves_lower_bound"] == 2 and info["parking_lower_bound"] >= 1
