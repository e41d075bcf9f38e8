"""A build scored against the simulator's truth."""

import math

import numpy as np
import pytest

from atomlib.instrument import GroundTruth
from atomlib.lattice import Lattice
from atomlib.planning.score import orientation_error_mrad, score_against_truth
from atomlib.sim.microscope import SimulatedMicroscope

A = 0.288


class Truth:
    def __init__(self, positions, drift=(0.0, 0.0)):
        self.positions, self.drift = np.asarray(positions, float), np.asarray(drift, float)
        self.lattice = Lattice(A, 0.1, (0.0, 0.0))

    @property
    def drift_offset_nm(self):
        return self.drift

    def true_adatom_positions_nm(self):
        return self.positions + self.drift

    def true_nearest_site_nm(self, p):
        return self.lattice.nearest_site(np.asarray(p) - self.drift)[0] + self.drift


def test_the_simulator_is_a_build_truth():
    assert isinstance(SimulatedMicroscope(seed=0), GroundTruth)
    assert not isinstance(object(), GroundTruth)


def test_sites_on_their_true_adatoms_score_fully_one_to_one():
    t = Truth([[0.0, 0.0], [1.0, 0.0], [5.0, 5.0]], drift=(0.2, 0.1))
    sites = np.array([[0.0, 0.0], [1.2, 0.0]])  # the second 0.2 nm off its adatom, beyond a/√3 = 0.166 nm
    out = score_against_truth(t, sites, sites, np.array([0.2, 0.1]), [{"dimer_true": True}, {}], None, A)
    assert out["placed_fraction"] == 0.5 and not out["all_within_a_over_sqrt3"]
    assert out["max_site_error_nm"] == pytest.approx(0.2)
    assert out["dimers_formed"] == 1
    assert out["drift_error_nm"] == pytest.approx(0.0)
    assert "registry_vs_truth" not in out


def test_one_adatom_cannot_count_for_two_sites():
    t = Truth([[0.0, 0.0], [3.0, 0.0]])
    sites = np.array([[0.0, 0.0], [0.05, 0.0]])
    out = score_against_truth(t, sites, sites, np.zeros(2), [], None, A)
    assert out["placed_fraction"] == 0.5


def test_orientation_error_wraps_modulo_60_degrees():
    lat = Lattice(A, 0.01, (0.0, 0.0))
    assert orientation_error_mrad(0.01 + math.pi / 3 + 0.002, lat) == pytest.approx(2.0)
    assert orientation_error_mrad(0.01 - 0.003, lat) == pytest.approx(-3.0)
