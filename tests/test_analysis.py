"""atomlib.analysis: episode tables, rolling statistics, windows, fits and the agent's action samples."""

import numpy as np
import pandas as pd
import pytest

from atomlib import analysis


def make_log(n_episodes=6, steps=(1, 3), tips=None):
    """A small episode log: episode k has steps[k % 2] steps; the last step of even episodes succeeds."""
    rows = []
    for ep in range(n_episodes):
        n = steps[ep % 2]
        for st in range(n):
            last = st == n - 1
            rows.append({"episode": ep, "step": st, "tip": (tips or {}).get(ep, "tip1"), "reward": 1.0 + st,
                         "success": bool(last and ep % 2 == 0), "error_nm": 0.5 - 0.1 * st + 0.01 * ep,
                         "bias_mV": 10.0 + st, "conductance_uA_per_V": 4.0 + ep})
    return pd.DataFrame(rows)


def test_episode_table_sums_and_last_step():
    log = make_log().sample(frac=1.0, random_state=0)  # order must not matter
    t = analysis.episode_table(log)
    assert t["episode"].tolist() == list(range(6))
    assert t["length"].tolist() == [1, 3, 1, 3, 1, 3]
    assert t.loc[1, "return"] == pytest.approx(1 + 2 + 3)
    assert t.loc[1, "error_nm"] == pytest.approx(0.5 - 0.2 + 0.01)  # of the last step
    assert t["success"].tolist() == [True, False] * 3
    assert t.loc[1, "bias_mV"] == pytest.approx(11.0)
    assert t.loc[3, "conductance_uA_per_V"] == pytest.approx(7.0)
    with pytest.raises(ValueError, match="reward"):
        analysis.episode_table(log.drop(columns="reward"))


def test_rolling_stats_trailing_window():
    mean, std = analysis.rolling_stats([0, 2, 4, 6], window=2)
    np.testing.assert_allclose(mean, [0, 1, 3, 5])
    np.testing.assert_allclose(std, [0, 1, 1, 1])  # population std; the first window of one is 0, not NaN
    with pytest.raises(ValueError, match="window"):
        analysis.rolling_stats([1.0], window=0)


def test_tip_changes_lists_first_and_changes():
    eps = pd.DataFrame({"episode": [3, 0, 1, 2, 4], "tip": ["tip2", "tip1", "tip1", "tip2", "tip3"]})
    assert analysis.tip_changes(eps) == [(0, "tip1"), (2, "tip2"), (4, "tip3")]
    with pytest.raises(ValueError, match="tip"):
        analysis.tip_changes(eps.drop(columns="tip"))


def test_best_window_picks_block_and_breaks_ties_by_error():
    n = 30
    success = np.zeros(n, bool)
    success[5:10] = True  # a perfect block with large errors
    success[20:25] = True  # an equally perfect block with small errors: wins the tie
    err = np.full(n, 0.5)
    err[5:10], err[20:25] = 0.15, 0.05
    eps = pd.DataFrame({"episode": np.arange(n), "success": success, "error_nm": err})
    best = analysis.best_window(eps, window=5)
    assert best["episode"].tolist() == [20, 21, 22, 23, 24]
    with pytest.raises(ValueError, match="at least window=50"):
        analysis.best_window(eps, window=50)
    with pytest.raises(ValueError, match="error_nm"):
        analysis.best_window(eps.drop(columns="error_nm"), window=5)


def test_nearest_site_probabilities():
    p = analysis.nearest_site_probabilities([0.05, 0.05])  # below a/(2√3): on the nearest site for sure
    assert p == {"fcc": 1.0, "fcc_hcp": 1.0, "mean_error_nm": pytest.approx(0.05), "n": 2}
    q = analysis.nearest_site_probabilities([0.16])  # just below a/√3: fcc+hcp almost never nearest
    assert q["fcc_hcp"] < q["fcc"] < 1
    with pytest.raises(ValueError, match="non-empty"):
        analysis.nearest_site_probabilities([])


def test_fit_linear_recovers_known_line():
    x = np.linspace(-2, 2, 50)
    fit = analysis.fit_linear(x, 1.02 * x + 0.08)
    assert fit["slope"] == pytest.approx(1.02) and fit["intercept"] == pytest.approx(0.08)
    with pytest.raises(ValueError, match="same length"):
        analysis.fit_linear([1, 2], [1])


def test_overshoot_sign():
    log = pd.DataFrame({
        "target_x_nm": [2.0, 2.0, 5.0], "target_y_nm": [1.0, 1.0, 0.0],
        "atom_before_x_nm": [1.0, 1.0, 5.0], "atom_before_y_nm": [1.0, 1.0, 0.0],
        "atom_after_x_nm": [2.5, 1.5, 5.0], "atom_after_y_nm": [3.0, 1.0, 0.0],  # past (sideways ignored), short
    })
    o = analysis.overshoot_along_target(log)
    np.testing.assert_allclose(o[:2], [0.5, -0.5])
    assert np.isnan(o[2])  # already on the target: no direction
    with pytest.raises(ValueError, match="atom_after_x_nm"):
        analysis.overshoot_along_target(log.drop(columns="atom_after_x_nm"))


@pytest.fixture(scope="module")
def agent_env():
    from atomlib.agent.sac import SACAgent, SACConfig
    from atomlib.env import AtomManipulationEnv

    return SACAgent(SACConfig(hidden_sizes=(8,)), 2, 2, 6, seed=1), AtomManipulationEnv(fast=True, sim_seed=0)


def test_agent_action_samples_ranges_and_determinism(agent_env):
    agent, env = agent_env
    a = analysis.agent_action_samples(agent, env, n=50, seed=3)
    agent.act(np.zeros(2), np.ones(2))  # using the agent in between must not change the table
    b = analysis.agent_action_samples(agent, env, n=50, seed=3)
    pd.testing.assert_frame_equal(a, b)
    c = analysis.agent_action_samples(agent, env, n=50, seed=4)
    assert not np.allclose(a["target_x_nm"], c["target_x_nm"])
    assert list(a.columns[:2]) == ["target_x_nm", "target_y_nm"]
    assert {f"{p}{f}" for p in ("mean_", "sto_") for f in analysis.ACTION_FIELDS} <= set(a.columns)
    r = np.hypot(a["target_x_nm"], a["target_y_nm"])
    assert r.min() >= env.min_target_nm and r.max() < env.max_target_nm
    lo, hi = env.species.bias_mV
    assert a["sto_bias_mV"].between(lo, hi).all() and a["mean_bias_mV"].between(lo, hi).all()
    assert not np.allclose(a["mean_end_x_nm"], a["sto_end_x_nm"])  # the stochastic action is sampled
    # The mean action is the agent's deterministic action mapped to physical units.
    t = a.loc[0, ["target_x_nm", "target_y_nm"]].to_numpy(float)
    phys = env.action_to_physical(agent.act(np.zeros(2), t, deterministic=True))
    assert a.loc[0, "mean_end_x_nm"] == pytest.approx(phys["end_rel_nm"][0], abs=1e-6)
    assert a.loc[0, "mean_conductance_uA_per_V"] == pytest.approx(phys["conductance_uA_per_V"], abs=1e-6)
    d = analysis.tip_end_overshoot(a)
    u = a[["target_x_nm", "target_y_nm"]].to_numpy() / r.to_numpy()[:, None]
    np.testing.assert_allclose(d, np.einsum("ij,ij->i", a[["mean_end_x_nm", "mean_end_y_nm"]].to_numpy(), u) - r)
