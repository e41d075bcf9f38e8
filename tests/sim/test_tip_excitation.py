"""Tests of the apex's inelastic-excitation threshold (TipCondition.excitation_bias_mV, docs/TIPS.md).

Above the threshold the adatom held under the tip end makes a Poisson number of random hops, mean
``excitation_hops_per_mV · (|V| − V_exc) · G / 6 µA/V``; below it nothing changes, draw for draw. tip2 (the apex
reshaped after the paper's crash) has V_exc = 11 mV: the paper's baseline at 10 mV never meets it.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from atomlib.env import AtomManipulationEnv
from atomlib.lattice import Lattice
from atomlib.policies import FixedPolicy, evaluate_policy
from atomlib.sim.physics import PhysicsConstants, simulate_manipulation
from atomlib.sim.presets import (
    EXCITATION_SHARE,
    TIP_PRESETS,
    EXCITATION_BIAS_RANGE_mV,
    EXCITATION_HOPS_RANGE_PER_mV,
    TipCondition,
    get_species,
    prior_tip,
    random_tip_excitation,
)
from atomlib.sim.vector import LatticeBatch, TipBatch, simulate_manipulations

A = 0.288
LAT = Lattice(a_nm=A, orientation_rad=0.21, offset_nm=(0.05, -0.03))
AG = get_species("ag")
QUIET = PhysicsConstants(pickup_rate=0.0, tip_change_rate=0.0)
# every hop of the chain succeeds and lands on one site: what moves the adatom beyond it is the excitation
STRONG = replace(TIP_PRESETS["tip2"], name="strong", g50_uA_per_V=0.01, side_jump=0.0, landing_sigma_nm=0.002,
                 w_hcp=1.0)


def _drags(tip, bias_mV, n, seed, g=6.0):
    rng = np.random.default_rng(seed)
    a = LAT.nearest_site(np.zeros(2))[0]
    return [simulate_manipulation(a, a, a + np.array([1.0, 0.3]), bias_mV, g, tip, AG, LAT, rng, QUIET)
            for _ in range(n)]


def test_of_the_presets_only_tip2_has_a_threshold_in_reach():
    assert TIP_PRESETS["tip2"].excitation_bias_mV == pytest.approx(11.0)
    assert TIP_PRESETS["tip1"].excitation_bias_mV == math.inf
    assert TIP_PRESETS["tip3"].excitation_bias_mV == math.inf


def test_the_prior_draws_a_threshold_for_its_share_of_apexes_in_the_documented_ranges():
    tips = [prior_tip(k) for k in range(600)]
    with_v = [t for t in tips if math.isfinite(t.excitation_bias_mV)]
    share = len(with_v) / len(tips)
    assert abs(share - EXCITATION_SHARE) < 4 * math.sqrt(EXCITATION_SHARE * (1 - EXCITATION_SHARE) / len(tips))
    v = np.array([t.excitation_bias_mV for t in with_v])
    kappa = np.array([t.excitation_hops_per_mV for t in with_v])
    assert EXCITATION_BIAS_RANGE_mV[0] <= v.min() and v.max() <= EXCITATION_BIAS_RANGE_mV[1]
    assert v.min() < 9.0 and v.max() > 19.0  # spread over the range, not a constant
    assert EXCITATION_HOPS_RANGE_PER_mV[0] <= kappa.min() and kappa.max() <= EXCITATION_HOPS_RANGE_PER_mV[1]
    assert np.median(kappa) == pytest.approx(1.0, abs=0.15)  # log-uniform in 0.5-2: median sqrt(0.5 * 2)
    assert {t.excitation_hops_per_mV for t in tips if t not in with_v} == {TipCondition.excitation_hops_per_mV}


def test_the_threshold_leaves_every_other_parameter_of_a_prior_tip_as_it_was():
    """Thresholds come from a generator of their own: a prior tip's other parameters, trace included, are the
    ones drawn before thresholds existed (values of prior:0 and prior:1001 from then)."""
    before = {0: (1.433908133405934, 0.42333689598772034, 0.07394180140446811),
              1001: (4.546968909689771, 0.46894870743118483, 0.04055329565639796)}
    for k, (g50, contrast, feedback_s) in before.items():
        t = prior_tip(k)
        assert (t.g50_uA_per_V, t.trace.contrast, t.trace.feedback_time_s) == (g50, contrast, feedback_s)
    assert math.isfinite(prior_tip(1001).excitation_bias_mV)  # one that did draw a threshold


def test_random_tip_excitation_makes_three_draws_whatever_it_draws():
    for seed in range(20):
        rng, ref = np.random.default_rng(seed), np.random.default_rng(seed)
        random_tip_excitation(rng)
        ref.uniform(size=3)
        assert rng.bit_generator.state == ref.bit_generator.state


def test_below_the_threshold_nothing_changes_draw_for_draw():
    off = replace(STRONG, excitation_bias_mV=math.inf)
    for v in (5.0, 10.0, 10.5):
        on_out, off_out = _drags(STRONG, v, 50, 3), _drags(off, v, 50, 3)
        assert [o.positions_nm.tolist() for o in on_out] == [o.positions_nm.tolist() for o in off_out]
        assert not any("excited_hops" in o.events for o in on_out)


def test_excited_hops_are_poisson_with_the_documented_mean():
    n = 2000
    off = _drags(replace(STRONG, excitation_bias_mV=math.inf), 13.0, 1, 0)[0]
    chain_hops = off.n_hops  # the deterministic chain and landing of this drag
    for v, g in ((13.0, 6.0), (15.0, 3.0)):
        lam = STRONG.excitation_hops_per_mV * (v - STRONG.excitation_bias_mV) * g / 6.0
        extra = np.array([o.n_hops - chain_hops for o in _drags(STRONG, v, n, 1, g=g)], float)
        assert abs(extra.mean() - lam) < 4 * math.sqrt(lam / n), (v, g, extra.mean(), lam)
        assert abs(np.mean(extra == 0) - math.exp(-lam)) < 4 * math.sqrt(math.exp(-lam) / n)


def test_excited_hops_go_to_neighbouring_sites():
    end = _drags(replace(STRONG, excitation_bias_mV=math.inf), 15.0, 1, 0)[0].positions_nm[0]
    for o in _drags(STRONG, 15.0, 200, 2):
        p = o.positions_nm[0]
        site, _ = LAT.nearest_site(p)
        assert np.allclose(site, p, atol=1e-9)  # still on an adsorption site
        k = o.n_hops - _drags(replace(STRONG, excitation_bias_mV=math.inf), 15.0, 1, 0)[0].n_hops
        assert np.linalg.norm(p - end) <= k * A / math.sqrt(3) + 1e-9


def test_the_electron_driven_regime_is_not_excited():
    co = get_species("co_highbias")
    rng = np.random.default_rng(0)
    a = LAT.nearest_site(np.zeros(2))[0]
    for _ in range(50):
        o = simulate_manipulation(a, a, a + np.array([1.0, 0.0]), 2500.0, 0.016, STRONG, co, LAT, rng, QUIET)
        assert "excited_hops" not in o.events


def test_bad_thresholds_are_refused():
    for bad in (0.0, -1.0, float("nan"), "11"):
        with pytest.raises(ValueError, match="excitation_bias_mV"):
            TipCondition(excitation_bias_mV=bad)
    with pytest.raises(ValueError, match="excitation_hops_per_mV"):
        TipCondition(excitation_hops_per_mV=-0.1)


def test_the_batch_has_the_single_simulators_excitation():
    n = 3000
    a = LAT.nearest_site(np.zeros(2))[0]
    s, e = np.tile(a, (n, 1)), np.tile(a + np.array([1.0, 0.3]), (n, 1))
    lat = LatticeBatch.of([LAT] * n, QUIET.landing_radius_nm)
    out = simulate_manipulations(s.copy(), s, e, np.full(n, 14.0), np.full(n, 6.0), TipBatch.of([STRONG] * n), AG,
                                 lat, np.random.default_rng(4), QUIET)
    singles = _drags(STRONG, 14.0, n, 5)
    for vec_v, single_v in ((out.n_hops.astype(float), np.array([o.n_hops for o in singles], float)),
                            (np.linalg.norm(out.positions_nm - e, axis=1),
                             np.linalg.norm(np.array([o.positions_nm[0] for o in singles]) - e, axis=1))):
        se = math.sqrt(vec_v.var() / n + single_v.var() / n)
        assert abs(vec_v.mean() - single_v.mean()) < 3.5 * se, (vec_v.mean(), single_v.mean(), se)


def test_tip2_fails_the_high_bias_that_tip1_rewards():
    # the tip change of the paper's Fig. 2a,b in one line: the baseline's 10 mV is perfect on tip2, the highest
    # bias an agent learns on tip1 (it helps there) costs episodes on tip2
    def success(tip, v):
        env = AtomManipulationEnv(tip=tip, sim_seed=7, fast=True)
        return evaluate_policy(FixedPolicy(v, 6.0, 1.0, 0.1), env, 200, 7, progress=False)["success_rate"]

    assert success("tip2", 10.0) >= 0.98
    assert success("tip2", 15.0) <= 0.88
    assert success("tip1", 15.0) >= success("tip1", 10.0)
