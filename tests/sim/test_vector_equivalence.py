"""The vector env is the single fast env in distribution: the baseline policy's success rate, steps and error
distributions over 2000 episodes each agree within statistical error (statistical, so marked slow).

Bounds: success and nearest-site rates by a two-proportion z-test (|z| < 3.5), mean steps by Welch's t
(|t| < 3.5), the observed final errors of successful episodes and the true final errors of all by two-sample
Kolmogorov–Smirnov tests (p > 0.001). With fixed seeds each check is deterministic; the bounds say how
unlikely a pass would be if the two differed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import ks_2samp

from atomlib.env import AtomManipulationEnv
from atomlib.policies import baseline_policy
from atomlib.vector_env import AtomManipulationVectorEnv, evaluate_vector, fixed_actions

pytestmark = pytest.mark.slow

EPISODES = 2000


def _single_episodes(make_env, episodes: int, seed: int) -> dict[str, np.ndarray]:
    """Per-episode outcomes of the baseline on single fast envs; ``make_env(k)`` gives the env of episode k
    (a new env starts a new seeded run)."""
    policy = baseline_policy()
    cols: dict[str, list] = {"success": [], "error_nm": [], "true_error_nm": [], "steps": [], "on_nearest_site": []}
    env, made_for = None, None
    for k in range(episodes):
        want = make_env(k)
        if want is not made_for:
            env, made_for = want(), want
            obs, info = env.reset(seed=seed + k)
        else:
            obs, info = env.reset()
        for t in range(1, env.max_steps + 1):
            obs, _, term, trunc, info = env.step(policy.action(env, obs))
            if term or trunc:
                break
        cols["success"].append(bool(term))
        cols["error_nm"].append(info["error_nm"])
        cols["true_error_nm"].append(info["true_error_nm"])
        cols["steps"].append(t)
        cols["on_nearest_site"].append(info["true_on_nearest_site"])
    return {k: np.asarray(v) for k, v in cols.items()}


def _z(a: np.ndarray, b: np.ndarray) -> float:
    p = (a.sum() + b.sum()) / (len(a) + len(b))
    se = math.sqrt(max(p * (1 - p) * (1 / len(a) + 1 / len(b)), 1e-12))
    return float((a.mean() - b.mean()) / se)


def _welch(a: np.ndarray, b: np.ndarray) -> float:
    return float((a.mean() - b.mean()) / math.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b)))


def _assert_same_distribution(single: dict[str, np.ndarray], vec: dict[str, np.ndarray]) -> dict[str, float]:
    s_ok, v_ok = single["success"].astype(bool), vec["success"].astype(bool)
    stats = {
        "success_single": float(s_ok.mean()), "success_vector": float(v_ok.mean()),
        "z_success": _z(s_ok, v_ok),
        "z_nearest": _z(single["on_nearest_site"][s_ok], vec["on_nearest_site"][v_ok]),
        "t_steps": _welch(single["steps"].astype(float), vec["steps"].astype(float)),
        "ks_p_error_successes": float(ks_2samp(single["error_nm"][s_ok], vec["error_nm"][v_ok]).pvalue),
        "ks_p_true_error_all": float(ks_2samp(single["true_error_nm"], vec["true_error_nm"]).pvalue),
    }
    assert abs(stats["z_success"]) < 3.5, stats
    assert abs(stats["z_nearest"]) < 3.5, stats
    assert abs(stats["t_steps"]) < 3.5, stats
    assert stats["ks_p_error_successes"] > 1e-3, stats
    assert stats["ks_p_true_error_all"] > 1e-3, stats
    return stats


@pytest.mark.parametrize("tip", ["tip1", "tip3"])
def test_baseline_on_a_named_tip_matches_the_single_env(tip):
    make = lambda: AtomManipulationEnv(tip=tip, sim_seed=300, fast=True)
    single = _single_episodes(lambda k: make, EPISODES, 300)
    vec = evaluate_vector(fixed_actions, AtomManipulationVectorEnv(500, tip=tip, sim_seed=301), EPISODES, 301)
    stats = _assert_same_distribution(single, vec)
    # both are the calibrated simulator: tip1 ≈ 92 %, tip3 ≈ 68 % (SIMULATOR.md)
    assert abs(stats["success_vector"] - {"tip1": 0.92, "tip3": 0.68}[tip]) < 0.03 + 2 * vec["success_stderr"]


def test_baseline_over_prior_tips_matches_the_single_env():
    # 200 tips of the prior's fixed sequence, 10 episodes on each: sub-env i of the vector env carries prior:(i % 200)
    tips = [f"prior:{k}" for k in range(200)]
    makers = {k: (lambda k=k: AtomManipulationEnv(tip=tips[k], sim_seed=400 + k, fast=True)) for k in range(200)}
    single = _single_episodes(lambda ep: makers[ep // 10], EPISODES, 400)
    venv = AtomManipulationVectorEnv(EPISODES, tip=[tips[i % 200] for i in range(EPISODES)], sim_seed=401)
    vec = evaluate_vector(fixed_actions, venv, EPISODES, 401)
    stats = _assert_same_distribution(single, vec)
    assert 0.2 < stats["success_single"] < 0.95, stats  # a mixture of good and bad tips, not a degenerate one
