"""Designs in lattice coordinates: the paper's kagome, the others, and the checks that refuse bad ones."""

import math

import numpy as np
import pytest

from atomlib.lattice import FCC, Lattice
from atomlib.planning.designs import DESIGNS, Design, DesignError, get_design, kagome, kagome_unit

A = 0.288


def _nn(p: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    d[np.diag_indices(len(p))] = np.inf
    return d


def test_kagome42_has_42_sites_with_kagome_coordination():
    d = get_design("kagome42")
    assert d.n_sites == 42
    p = d.positions_nm()
    dist = _nn(p)
    nn = dist.min()
    assert nn == pytest.approx(math.sqrt(52) * A, abs=1e-9)  # 6a1 + 2a2 = 2.077 nm
    degree = (dist < nn + 0.01).sum(axis=1)
    assert degree.max() == 4  # kagome: four nearest neighbours in the bulk
    assert degree.min() >= 2
    assert len(d.units) == 8 and all(len(u) <= 8 for u in d.units)


def test_kagome_unit_matches_the_papers_unit():
    # The paper's code: one unit at these positions (nm), nearest neighbours 2.1 nm.
    paper = np.array([(0, 0), (1.1, 1.8), (2.2, 3.6), (3.2, 1.8), (3.1, -1.8), (4.2, 0), (2.0, -3.6), (1.0, -1.8)])
    ours = kagome_unit().positions_nm()
    # Compare as point sets after putting the left-most site at the origin; spacing 2.077 vs 2.1 nm (1 %).
    ours = ours - ours[np.argmin(ours[:, 0])]
    d = np.linalg.norm(paper[:, None] - ours[None], axis=2)
    assert np.all(d.min(axis=1) < 0.15)
    assert np.all(d.min(axis=0) < 0.15)


@pytest.mark.parametrize("name", sorted(DESIGNS))
def test_every_design_lies_on_adsorption_sites_of_any_lattice(name):
    d = get_design(name)
    lat = Lattice(A, 0.4321, (0.123, -0.05))
    for k in (0, 2, 4):
        p = d.positions_nm(lat, k)
        assert np.all(lat.site_kind(p, 1e-6) >= 0)
    assert d.min_spacing_nm() >= A


def test_fcc_designs_rotate_by_60_degrees_onto_fcc_sites():
    d = get_design("kagome42")
    lat = Lattice(A, 0.2, (0.0, 0.1))
    for k in range(6):
        assert np.all(lat.site_kind(d.positions_nm(lat, k), 1e-6) == FCC)
        assert d.positions_nm(lat, k).shape == (42, 2)


def test_design_with_hcp_sites_refuses_a_60_degree_rotation():
    d = Design("mixed", np.array([[0, 0, 0], [7, 0, 1]]))
    d.positions_nm(rotation_steps=2)
    with pytest.raises(DesignError, match="120"):
        d.positions_nm(rotation_steps=1)


def test_sites_closer_than_a_are_refused():
    d = Design("tight", np.array([[0, 0, 0], [0, 0, 1]]))  # fcc and its hcp neighbour: a/√3 apart
    with pytest.raises(DesignError, match="dimer"):
        d.check()
    with pytest.raises(DesignError, match="same adsorption site"):
        Design.from_nm("too close", [[0.0, 0.0], [0.05, 0.0]])
    with pytest.raises(DesignError, match="twice"):
        Design("dup", np.array([[0, 0, 0], [0, 0, 0]]))


def test_from_nm_rounds_onto_sites_and_unknown_names_list_the_allowed_ones():
    d = Design.from_nm("pair", [[0.0, 0.0], [2.0, 0.3]])
    p = d.positions_nm()
    assert np.all(Lattice(A).site_kind(p, 1e-9) >= 0)
    assert np.all(np.linalg.norm(p - [[0.0, 0.0], [2.0, 0.3]], axis=1) <= A / math.sqrt(3) + 1e-9)
    with pytest.raises(DesignError, match="kagome42"):
        get_design("nope")


def test_nominal_frame_puts_the_kagome_row_along_x_and_the_box_around_the_centre():
    d = kagome(((0, 0),))
    p = d.positions_nm()
    # Two sites of the unit lie on the x axis 4.15 nm apart (the paper's (0, 0) and (4.2, 0)).
    on_axis = p[np.abs(p[:, 1]) < 1e-9]
    assert len(on_axis) == 2 and np.ptp(on_axis[:, 0]) == pytest.approx(2 * math.sqrt(52) * A)
    lo, hi = get_design("kagome42").bounding_box_nm((1.0, 2.0))
    assert np.allclose((lo + hi) / 2, (1.0, 2.0))
