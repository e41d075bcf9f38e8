"""Tests of atomlib.sim.physics: capture, drive, hop chain, landing and dimers (SIMULATOR.md steps 1–4).

Statistical tests use fixed seeds and tolerances of several standard errors; expected values come from the
model as SIMULATOR.md states it (r_cap, W, lag, piezo scale, hop advance), not from running the code.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import numpy as np
import pytest

from atomlib.lattice import Lattice
from atomlib.sim.physics import (
    PhysicsConstants,
    direction_hardness,
    drive,
    hop_probability,
    simulate_manipulation,
)
from atomlib.sim.presets import TIP_PRESETS, get_species, random_tip

A = 0.288
SQRT3 = math.sqrt(3.0)
LAT = Lattice(a_nm=A, orientation_rad=0.21, offset_nm=(0.05, -0.03))
AG = get_species("ag")
CO_HB = get_species("co_highbias")
TIP1 = TIP_PRESETS["tip1"]
# Overwhelming drive (G₅₀ tiny): every hop succeeds; without side jumps the chain is deterministic.
STRONG = replace(TIP1, name="strong", g50_uA_per_V=0.01, side_jump=0.0)
QUIET = PhysicsConstants(pickup_rate=0.0, tip_change_rate=0.0)
EASY = LAT.orientation_rad  # along a close-packed ⟨1-10⟩ row
HARD = LAT.orientation_rad + math.pi / 6  # along ⟨11-2⟩


def _unit(theta: float) -> np.ndarray:
    return np.array([math.cos(theta), math.sin(theta)])


def _site(p) -> np.ndarray:
    return LAT.nearest_site(np.asarray(p, dtype=float))[0]


def _aim(s, end, tip) -> np.ndarray:
    """SIMULATOR.md step 4: P = s + (e − s)/k − ℓ·û."""
    s, end = np.asarray(s, float), np.asarray(end, float)
    cmd = end - s
    return s + cmd / tip.piezo_scale - tip.lag_nm * cmd / np.linalg.norm(cmd)


# -- step 1: capture -------------------------------------------------------------------------------------

def test_capture_probability_falls_with_distance_from_the_path():
    rng = np.random.default_rng(0)
    atom = _site((0.3, 0.2))
    u, n = _unit(EASY + 0.3), _unit(EASY + 0.3 + math.pi / 2)
    frac = {}
    trials = 300
    for d in (0.0, 0.10, 0.18, 0.22, 0.26, 0.30, 1.0):
        s = atom - 0.5 * u + d * n  # the path passes the atom at perpendicular distance d
        moved = sum(
            simulate_manipulation(atom[None], s, s + 1.5 * u, 10.0, 6.0, TIP1, AG, LAT, rng, QUIET)
            .moved_index is not None
            for _ in range(trials)
        )
        frac[d] = moved / trials
    values = list(frac.values())
    assert all(b <= a + 0.05 for a, b in zip(values, values[1:])), frac
    assert frac[0.0] > 0.97
    assert frac[0.22] == pytest.approx(0.5, abs=0.1)  # r_cap ≈ 0.22 nm is where P(capture) = 1/2
    assert frac[0.30] < 0.1
    assert frac[1.0] == 0.0


def test_atom_1nm_from_the_path_never_moves():
    rng = np.random.default_rng(1)
    atom = _site((0.0, 0.0))
    u, n = _unit(HARD), _unit(HARD + math.pi / 2)
    for _ in range(300):
        s = atom - u + n
        out = simulate_manipulation(atom[None], s, s + 3 * u, 15.0, 6.0, STRONG, AG, LAT, rng)
        assert out.moved_index is None and out.n_hops == 0
        np.testing.assert_array_equal(out.positions_nm, atom[None])


def test_zero_length_path_moves_nothing():
    atom = _site((0.0, 0.0))
    out = simulate_manipulation(atom[None], atom, atom, 10.0, 6.0, STRONG, AG, LAT, np.random.default_rng(0))
    assert out.moved_index is None
    np.testing.assert_array_equal(out.positions_nm, atom[None])


# -- step 4: landing near the aim point ------------------------------------------------------------------

def test_strong_drive_lands_within_a_over_sqrt3_of_the_aim_point():
    rng = np.random.default_rng(2)
    along, across, dist = [], [], []
    for _ in range(400):
        atom = _site(rng.uniform(-2, 2, 2))
        s = atom + rng.normal(0.0, 0.02, 2)
        theta = rng.uniform(0, 2 * math.pi)
        u, n = _unit(theta), _unit(theta + math.pi / 2)
        end = s + rng.uniform(0.4, 2.0) * u
        out = simulate_manipulation(atom[None], s, end, 10.0, 6.0, STRONG, AG, LAT, rng, QUIET)
        assert out.moved_index == 0 and not out.chain_broken
        off = out.positions_nm[0] - _aim(s, end, STRONG)
        along.append(off @ u)
        across.append(off @ n)
        dist.append(np.linalg.norm(off))
    dist = np.array(dist)
    assert np.mean(dist <= A / SQRT3 + 1e-9) >= 0.97
    assert dist.max() <= PhysicsConstants().landing_radius_nm + 1e-9
    # Unbiased around the aim point: the lag ℓ and scale k are in the right place (SE ≈ 0.004 nm).
    assert abs(np.mean(along)) < 0.015
    assert abs(np.mean(across)) < 0.015


def test_lag_and_piezo_scale_set_the_landing_point():
    """With an exaggerated tip (k = 1.2, ℓ = 0.2 nm) the along-track landing is ≈ |cmd|/k − ℓ."""
    tip = replace(STRONG, piezo_scale=1.2, lag_nm=0.2)
    rng = np.random.default_rng(3)
    lengths, reach = [], []
    for _ in range(300):
        atom = _site(rng.uniform(-2, 2, 2))
        theta = rng.uniform(0, 2 * math.pi)
        u = _unit(theta)
        length = rng.uniform(0.5, 3.0)
        out = simulate_manipulation(atom[None], atom, atom + length * u, 10.0, 6.0, tip, AG, LAT, rng, QUIET)
        lengths.append(length)
        reach.append((out.positions_nm[0] - atom) @ u)
    slope, intercept = np.polyfit(lengths, reach, 1)
    assert slope == pytest.approx(1 / 1.2, abs=0.03)
    assert intercept == pytest.approx(-0.2, abs=0.03)


# -- step 3: hop chain ------------------------------------------------------------------------------------

@pytest.mark.parametrize("theta, advance_nm", [(EASY, A / 2), (HARD, A / (2 * SQRT3) * 1.5)])
def test_hop_count_matches_the_zigzag_advance(theta, advance_nm):
    """≈ 0.144 nm per hop along ⟨1-10⟩ and ≈ 0.125 nm along ⟨11-2⟩ (SIMULATOR.md step 3)."""
    rng = np.random.default_rng(4)
    u = _unit(theta)
    for _ in range(20):
        atom = _site(rng.uniform(-1, 1, 2))
        out = simulate_manipulation(atom[None], atom, atom + 2.0 * u, 10.0, 6.0, STRONG, AG, LAT, rng, QUIET)
        advance = (out.positions_nm[0] - atom) @ u
        assert advance > 1.5
        assert abs(out.n_hops - advance / advance_nm) <= 2.0, (out.n_hops, advance / advance_nm)
        assert len(out.hop_fractions) == out.n_hops
        assert np.all((out.hop_fractions >= 0) & (out.hop_fractions <= 1))
        assert np.all(np.diff(out.hop_fractions) >= -1e-12)  # no side jumps: the chain only advances


def test_every_final_position_is_an_fcc_or_hcp_site():
    rng = np.random.default_rng(5)
    hazards = PhysicsConstants(pickup_rate=0.3)  # exercise the pick-up relocation too
    tips = [TIP_PRESETS[k] for k in ("tip1", "tip2", "tip3")] + [random_tip(rng) for _ in range(3)]
    pos = np.array([_site((0, 0)), _site((1.5, 0.3)), _site((-0.8, 1.4))])
    kinds_seen = set()
    for i in range(300):
        k = int(rng.integers(len(pos)))
        s = pos[k] + rng.normal(0, 0.05, 2)
        end = s + rng.uniform(-1.5, 1.5, 2)
        v, g = rng.uniform(5, 15), rng.uniform(3, 6)
        out = simulate_manipulation(pos, s, end, v, g, tips[i % len(tips)], AG, LAT, rng, hazards)
        pos = out.positions_nm
        kinds = LAT.site_kind(pos, tol_nm=1e-6)
        assert np.all(kinds != -1), (i, pos, out.events)
        kinds_seen.update(kinds.tolist())
    assert kinds_seen == {0, 1}  # both fcc and hcp sites are reached


# -- step 2: drive ----------------------------------------------------------------------------------------

def test_direction_hardness_is_zero_on_rows_and_one_on_11_2():
    for m in range(6):
        assert direction_hardness(EASY + m * math.pi / 3, LAT, TIP1) == pytest.approx(0.0, abs=1e-12)
        assert direction_hardness(HARD + m * math.pi / 3, LAT, TIP1) == pytest.approx(1.0)


def test_drive_follows_the_documented_formula():
    g50, gamma = TIP1.g50_uA_per_V * AG.g50_scale, AG.gamma_bias
    for v, g, th in [(10.0, 6.0, EASY), (5.0, 3.0, HARD), (-15.0, 4.5, EASY + 0.3)]:
        h = 0.5 * (1 - math.cos(6 * (th - LAT.orientation_rad)))
        expected = math.log(g / g50) + gamma * math.log(abs(v) / AG.v_ref_mV) - TIP1.a_dir * h
        assert drive(v, g, th, TIP1, AG, LAT) == pytest.approx(expected)
        p = hop_probability(v, g, th, TIP1, AG, LAT)
        assert p == pytest.approx(1 / (1 + math.exp(-expected / PhysicsConstants().hop_width)))


def test_easy_direction_hops_more_likely_than_hard():
    v, g = np.meshgrid(np.linspace(5, 15, 11), np.linspace(3, 6, 7))
    for tip in TIP_PRESETS.values():
        p_easy = hop_probability(v, g, EASY, tip, AG, LAT)
        p_hard = hop_probability(v, g, HARD, tip, AG, LAT)
        assert np.all(p_easy > p_hard)
        gap = drive(10.0, 6.0, EASY, tip, AG, LAT) - drive(10.0, 6.0, HARD, tip, AG, LAT)
        assert gap == pytest.approx(tip.a_dir)


def test_easy_direction_manipulations_succeed_more_often():
    rng = np.random.default_rng(6)
    n = 300
    broken = {}
    for name, theta in (("easy", EASY), ("hard", HARD)):
        u = _unit(theta)
        count = 0
        for _ in range(n):
            atom = _site(rng.uniform(-1, 1, 2))
            end = atom + 1.2 * u
            out = simulate_manipulation(atom[None], atom, end, 10.0, 6.0, TIP1, AG, LAT, rng, QUIET)
            count += out.chain_broken
        broken[name] = count / n
    p = (broken["easy"] + broken["hard"]) / 2
    se = math.sqrt(2 * p * (1 - p) / n)
    assert broken["hard"] - broken["easy"] > 4 * se, broken


def test_higher_bias_and_conductance_raise_hop_probability():
    g = np.linspace(3, 6, 31)
    v = np.linspace(5, 15, 41)
    for tip in TIP_PRESETS.values():
        for theta in (EASY, HARD):
            assert np.all(np.diff(hop_probability(10.0, g, theta, tip, AG, LAT)) > 0)
            assert np.all(np.diff(hop_probability(v, 6.0, theta, tip, AG, LAT)) > 0)
            # Only |V| matters.
            assert hop_probability(-12.0, 5.0, theta, tip, AG, LAT) == pytest.approx(
                hop_probability(12.0, 5.0, theta, tip, AG, LAT))
    # Differences of the drive are exactly ln(G₂/G₁) and γ·ln(V₂/V₁).
    assert drive(10, 6, EASY, TIP1, AG, LAT) - drive(10, 3, EASY, TIP1, AG, LAT) == pytest.approx(math.log(2))
    assert drive(15, 6, EASY, TIP1, AG, LAT) - drive(5, 6, EASY, TIP1, AG, LAT) == pytest.approx(
        AG.gamma_bias * math.log(3))


def test_electron_regime_rises_steeply_above_2_2_volts():
    v = np.arange(1500.0, 3001.0, 5.0)
    g_mid = float(np.mean(CO_HB.conductance_uA_per_V))
    p = hop_probability(v, g_mid, EASY, TIP1, CO_HB, LAT)
    assert np.all(np.diff(p) > 0)
    assert p[0] < 0.05 and p[-1] > 0.95
    steepest = v[np.argmax(np.diff(p))]
    assert 2100.0 <= steepest <= 2600.0
    v10, v90 = v[np.searchsorted(p, 0.1)], v[np.searchsorted(p, 0.9)]
    assert v90 - v10 < 800.0
    assert v10 > 1900.0  # below ~2 V hardly anything hops
    # Conductance still helps, but far less than the bias over its range.
    pg = hop_probability(2300.0, np.array(CO_HB.conductance_uA_per_V), EASY, TIP1, CO_HB, LAT)
    assert pg[1] > pg[0]


# -- dimers -----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("theta", [EASY, HARD, EASY + 0.4])
def test_path_into_another_adatom_makes_a_dimer(theta):
    rng = np.random.default_rng(7)
    u = _unit(theta)
    for _ in range(20):
        a0 = _site(rng.uniform(-1, 1, 2))
        b0 = _site(a0 + 0.75 * u)
        pos = np.array([a0, b0])
        out = simulate_manipulation(pos, a0, a0 + 1.6 * u, 10.0, 6.0, STRONG, AG, LAT, rng, QUIET)
        assert out.moved_index == 0
        assert out.dimer_with == 1 and "dimer" in out.events
        np.testing.assert_array_equal(out.positions_nm[1], b0)  # the other adatom stays put
        assert np.linalg.norm(out.positions_nm[0] - b0) < A


def test_no_dimer_when_the_other_adatom_is_far_from_the_path():
    rng = np.random.default_rng(8)
    u, n = _unit(EASY), _unit(EASY + math.pi / 2)
    for _ in range(50):
        a0 = _site(rng.uniform(-1, 1, 2))
        b0 = _site(a0 + 0.75 * u + 1.0 * n)
        pos = np.array([a0, b0])
        out = simulate_manipulation(pos, a0, a0 + 1.6 * u, 10.0, 6.0, STRONG, AG, LAT, rng, QUIET)
        assert out.dimer_with is None and "dimer" not in out.events
        assert np.linalg.norm(out.positions_nm[0] - out.positions_nm[1]) >= A


# -- determinism ------------------------------------------------------------------------------------------

def _run(seed: int):
    atom = _site((0.1, 0.1))
    return simulate_manipulation(atom[None], atom, atom + [1.3, 0.4], 10.0, 6.0, TIP1, AG, LAT,
                                 np.random.default_rng(seed))


def test_same_seed_same_outcome():
    outcomes = []
    for seed in range(10):
        a, b = _run(seed), _run(seed)
        np.testing.assert_array_equal(a.positions_nm, b.positions_nm)
        np.testing.assert_array_equal(a.hop_fractions, b.hop_fractions)
        assert (a.events, a.n_hops, a.chain_broken, a.moved_index) == (b.events, b.n_hops, b.chain_broken,
                                                                       b.moved_index)
        outcomes.append((tuple(np.round(a.positions_nm.ravel(), 6)), tuple(a.events), a.n_hops))
    assert len(set(outcomes)) > 1  # and the seed matters


def test_input_positions_are_not_modified():
    pos = np.array([_site((0, 0)), _site((2, 2))])
    before = pos.copy()
    rng = np.random.default_rng(0)
    simulate_manipulation(pos, pos[0], pos[0] + [1.0, 0.0], 10.0, 6.0, STRONG, AG, LAT, rng)
    np.testing.assert_array_equal(pos, before)


def test_far_adatoms_raise_no_numerical_warning():
    """A logistic capture edge evaluated with np.exp overflows for adatoms ≳ 14 nm from the path."""
    pos = np.array([_site((0, 0)), _site((20.0, 0.0))])  # a second adatom 20 nm away (assembly fields)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = simulate_manipulation(pos, pos[0], pos[0] + [0.0, 1.0], 10.0, 6.0, TIP1, AG, LAT,
                                    np.random.default_rng(0))
    np.testing.assert_array_equal(out.positions_nm[1], pos[1])
