"""The builder's picture of the sample: frame tiling, dedupe, merging a local scan, re-finding the drift."""

import numpy as np
import pytest

from atomlib.instrument import ScanRegion
from atomlib.planning.designs import BuildError
from atomlib.planning.surface import dedupe, merge_local_scan, survey_drift, tile_frames

KW = {"edge_margin_nm": 0.7, "min_size_nm": 8.0, "pixel_nm": 7.0 / 128}


def test_tiles_cover_the_box_within_the_largest_frame():
    lo, hi = np.array([-10.0, -4.0]), np.array([12.0, 4.0])
    tiles = tile_frames(lo, hi, max_size_nm=10.0, **KW)
    assert all(t.size_nm <= 10.0 for t in tiles)
    pts = np.random.default_rng(0).uniform(lo, hi, size=(500, 2))
    inside = [np.all(np.abs(pts - t.center_nm) <= t.size_nm / 2 - 0.7 + 1e-9, axis=1) for t in tiles]
    assert np.any(inside, axis=0).all()


def test_frames_too_small_for_their_margins_are_refused():
    with pytest.raises(BuildError, match="edge margins"):
        tile_frames(np.zeros(2), np.ones(2), max_size_nm=1.5, **KW)


def test_dedupe_keeps_the_new_scans_points():
    pos = np.array([[0.0, 0.0], [2.0, 0.0], [0.1, 0.0]])
    np.testing.assert_array_equal(dedupe(pos, 0.25, prefer_last=1), [[2.0, 0.0], [0.1, 0.0]])
    np.testing.assert_array_equal(dedupe(pos, 0.25), [[0.0, 0.0], [2.0, 0.0]])


def test_a_local_scan_measures_the_drift_from_adatoms_that_did_not_move():
    atoms = np.stack(np.meshgrid(np.arange(4) * 1.5 - 2.25, np.arange(3) * 1.5 - 1.5), -1).reshape(-1, 2)
    shift = np.array([0.04, -0.03])
    seen = atoms.copy()
    seen[0] += [0.0, 0.75]  # the one moved
    m = merge_local_scan(atoms, np.zeros((0, 2)), np.zeros(2), None, seen + shift, ScanRegion((0.0, 0.0), 10.0, 64),
                         atoms[0], None, 0.7)
    np.testing.assert_allclose(m.drift_nm, shift, atol=1e-12)
    assert m.matched.sum() == 11 and not m.matched[0]
    assert m.n_fewer == 0 and len(m.atoms_nm) == 12


def test_a_restart_finds_the_drift_by_a_vote_over_pair_shifts():
    atoms = np.random.default_rng(2).uniform(-5, 5, size=(20, 2))
    assert survey_drift(atoms, np.zeros(2), np.zeros((0, 2))) is None
    np.testing.assert_allclose(survey_drift(atoms, np.zeros(2), atoms + [1.5, -0.7]), [1.5, -0.7])
