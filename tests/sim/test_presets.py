"""Species/regime presets: Ag/Ag(111) and Co/Ag(111) in the close-proximity and high-bias regimes."""

import numpy as np
import pytest

from atomlib.env import AtomManipulationEnv
from atomlib.policies import FixedPolicy, evaluate_policy
from atomlib.sim.presets import SPECIES_PRESETS, get_species


def test_presets_exist_with_their_action_ranges():
    assert set(SPECIES_PRESETS) == {"ag", "co_close", "co_highbias"}
    assert get_species("ag").bias_mV == (5.0, 15.0) and get_species("ag").conductance_uA_per_V == (3.0, 6.0)
    hb = get_species("co_highbias")
    assert hb.bias_mV == (1500.0, 3000.0)
    assert hb.conductance_uA_per_V == pytest.approx((0.008, 0.024))  # 8–24 nA/V
    assert hb.drive == "electron"


def test_high_bias_regime_moves_atoms_only_above_threshold():
    low = FixedPolicy(bias_mV=1600.0, conductance_uA_per_V=0.016, scale=1.02, overshoot_nm=0.08)
    high = FixedPolicy(bias_mV=3000.0, conductance_uA_per_V=0.016, scale=1.02, overshoot_nm=0.08)
    r_low = evaluate_policy(low, AtomManipulationEnv(species="co_highbias", tip="tip2", sim_seed=0, fast=True), 40, 0,
                            progress=False)
    r_high = evaluate_policy(high, AtomManipulationEnv(species="co_highbias", tip="tip2", sim_seed=0, fast=True), 40, 0,
                             progress=False)
    assert r_high["success_rate"] > r_low["success_rate"] + 0.5, (r_low, r_high)


def test_co_close_proximity_runs_with_ag_ranges():
    # 10 mV: tip2's apex excites the adatom under it into random hops above 11 mV (TipCondition.excitation_bias_mV)
    env = AtomManipulationEnv(species="co_close", tip="tip2", sim_seed=0)
    res = evaluate_policy(FixedPolicy(10.0, 6.0, 1.02, 0.08), env, 20, 0, progress=False)
    assert res["success_rate"] > 0.8


def test_high_bias_with_high_conductance_is_refused_by_safety():
    from atomlib.instrument import SafetyError
    from atomlib.sim.microscope import SimulatedMicroscope

    m = SimulatedMicroscope(species="co_highbias", tip="tip1", seed=0)
    before = m.true_adatom_positions_nm().copy()
    with pytest.raises(SafetyError, match="damages tip and sample|exceeds max_current"):
        m.lateral_manipulation([0, 0], [1, 0], 2500.0, 6.0)
    np.testing.assert_array_equal(before, m.true_adatom_positions_nm())


def test_the_landing_prior_is_the_mean_and_spread_of_the_prior_tips_k_and_lag():
    from atomlib.sim.presets import landing_prior, prior_tip

    p = landing_prior()
    ks = np.array([prior_tip(i).piezo_scale for i in range(400)])
    lags = np.array([prior_tip(i).lag_nm for i in range(400)])
    assert p["piezo_scale"][0] == pytest.approx(ks.mean(), abs=0.002)
    assert p["piezo_scale"][1] == pytest.approx(ks.std(), rel=0.1)
    assert p["lag_nm"][0] == pytest.approx(lags.mean(), abs=0.003)
    assert p["lag_nm"][1] == pytest.approx(lags.std(), rel=0.1)
