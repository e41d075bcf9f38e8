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
from atomlib.sim.presets import TIP_PRESETS, TipCondition, get_species, prior_tip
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


def test_only_tip2_has_a_threshold_in_reach():
    assert TIP_PRESETS["tip2"].excitation_bias_mV == pytest.approx(11.0)
    assert TIP_PRESETS["tip1"].excitation_bias_mV == math.inf
    assert TIP_PRESETS["tip3"].excitation_bias_mV == math.inf
    assert all(prior_tip(k).excitation_bias_mV == math.inf for k in range(20))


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
