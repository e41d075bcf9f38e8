"""Reference policies and their evaluation."""

import numpy as np
import pytest

from atomlib.env import AtomManipulationEnv
from atomlib.policies import FixedPolicy, RandomPolicy, baseline_policy, evaluate_policy, fit_overshoot


def test_baseline_is_the_papers_parameters():
    env = AtomManipulationEnv(tip="tip1", sim_seed=0)
    obs = {"achieved_goal": np.array([0.2, 0.0]), "desired_goal": np.array([1.2, 0.0]), "observation": np.zeros(2)}
    phys = env.action_to_physical(baseline_policy().action(env, obs))
    assert phys["bias_mV"] == pytest.approx(10.0)
    assert phys["conductance_uA_per_V"] == pytest.approx(6.0)
    np.testing.assert_allclose(phys["start_rel_nm"], [0, 0], atol=1e-6)
    np.testing.assert_allclose(phys["end_rel_nm"], [1.1, 0.0], atol=1e-6)  # target extended by 0.1 nm


def test_fixed_policy_clips_to_the_action_box():
    env = AtomManipulationEnv(tip="tip1", sim_seed=0)
    obs = {"achieved_goal": np.zeros(2), "desired_goal": np.array([1.99, 0.0]), "observation": np.zeros(2)}
    a = FixedPolicy(10, 6, 1.05, 0.1).action(env, obs)
    assert np.all(np.abs(a) <= 1.0)


def test_fit_overshoot_recovers_the_policy_geometry():
    env = AtomManipulationEnv(tip="tip1", sim_seed=0)
    fit = fit_overshoot(FixedPolicy(10, 6, 1.02, 0.08), env)
    assert fit["slope"] == pytest.approx(1.02, abs=1e-6)
    assert fit["intercept_nm"] == pytest.approx(0.08, abs=1e-6)


def test_random_policy_is_worse_than_baseline_and_seeded():
    env = AtomManipulationEnv(tip="tip2", sim_seed=1, fast=True)
    rnd = evaluate_policy(RandomPolicy(0), env, 60, 1, progress=False)
    base = evaluate_policy(baseline_policy(), AtomManipulationEnv(tip="tip2", sim_seed=1, fast=True), 60, 1, progress=False)
    assert base["success_rate"] > rnd["success_rate"] + 0.3
    again = evaluate_policy(RandomPolicy(0), AtomManipulationEnv(tip="tip2", sim_seed=1, fast=True), 60, 1, progress=False)
    assert again == rnd


def test_evaluate_rejects_bad_episode_count():
    with pytest.raises(ValueError, match="positive integer"):
        evaluate_policy(baseline_policy(), AtomManipulationEnv(tip="tip1", sim_seed=0), 0)


def test_tuned_policy_is_the_search_on_the_held_out_seed_stream():
    from atomlib.policies import HELD_OUT_SEED_OFFSET, held_out_env, tune_fixed_policy, tuned_policy

    def make():
        return AtomManipulationEnv(tip="tip2", sim_seed=3 + HELD_OUT_SEED_OFFSET, fast=True)

    expected = tune_fixed_policy(make, episodes=4, seed=3 + HELD_OUT_SEED_OFFSET, progress=False)
    assert tuned_policy("tip2", 3, 4, progress=False) == expected
    env = held_out_env("tip2", 3)
    assert env.fast and env.backend.tip.name == "tip2"
