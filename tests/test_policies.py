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


# -- the landing model's fit with a prior ------------------------------------------------------------
def _drags(rng, n, k, lag, broken=0.4):
    """Drags as a fine-tuning of the pretrained agent makes them (measured on 30 of them): travel 0.8–2.4 nm,
    the landing ~0.06 nm about the model along the path; of the ``broken`` share, a third one hop (0.167 nm)
    short, the rest stopped anywhere along the path."""
    travel = rng.uniform(0.8, 2.4, n)
    moved = travel / k - lag + rng.normal(0.0, 0.06, n)
    u = rng.random(n)
    moved[u < broken / 3] -= 0.167
    early = (u >= broken / 3) & (u < broken)
    moved[early] = rng.uniform(0.0, 0.8, int(early.sum())) * travel[early]
    return travel, moved


def test_a_prior_on_the_drag_fit_predicts_the_landing_better_from_a_fine_tunings_few_drags():
    from atomlib.policies import fit_landing_model
    from atomlib.sim.presets import PRIOR_LAG_NM, PRIOR_PIEZO_SCALE, landing_prior

    rng = np.random.default_rng(5)
    grid = np.array([0.6, 1.0, 1.4, 1.8])
    err = {"drags alone": [], "with the prior": []}
    for _ in range(200):
        k, lag = rng.uniform(*PRIOR_PIEZO_SCALE), rng.uniform(*PRIOR_LAG_NM)
        travel, moved = _drags(rng, 60, k, lag)
        for name, fit in (("drags alone", fit_landing_model(travel, moved)),
                          ("with the prior", fit_landing_model(travel, moved, prior=landing_prior()))):
            if fit is not None:
                err[name].append((grid / fit["piezo_scale"] - fit["lag_nm"]) - (grid / k - lag))
    rms = {name: float(np.sqrt(np.mean(np.square(e)))) for name, e in err.items()}
    assert len(err["with the prior"]) == 200
    assert rms["with the prior"] < 0.8 * rms["drags alone"], rms


def test_the_drag_fit_with_a_prior_is_the_prior_without_drags_and_the_data_with_many():
    from atomlib.policies import fit_landing_model
    from atomlib.sim.presets import landing_prior

    prior = landing_prior()
    none = fit_landing_model(np.zeros(0), np.zeros(0), prior=prior)
    assert none["piezo_scale"] == pytest.approx(1.02) and none["lag_nm"] == pytest.approx(0.08)
    assert none["n_used"] == 0
    grid = np.linspace(0.8, 2.4, 9)

    def off_pm(fit, k, lag):  # worst error of the model's landing over the drags' travels, pm
        return 1000 * float(np.max(np.abs((grid / fit["piezo_scale"] - fit["lag_nm"]) - (grid / k - lag))))

    # a tip at the prior's edge (k 1.04, lag 0.05 nm, 1.7 sd from its mean): 3000 followed drags outweigh the prior
    travel, moved = _drags(np.random.default_rng(1), 3000, 1.04, 0.05, broken=0.0)
    fit = fit_landing_model(travel, moved, prior=prior)
    assert off_pm(fit, 1.04, 0.05) < 8 and off_pm(fit, 1.04, 0.05) < 0.5 * off_pm(none, 1.04, 0.05)
    # one far outside it (k 1.08, lag 0.02): most of the way from the prior to the data
    travel, moved = _drags(np.random.default_rng(1), 3000, 1.08, 0.02, broken=0.0)
    fit = fit_landing_model(travel, moved, prior=prior)
    assert off_pm(fit, 1.08, 0.02) < 0.25 * off_pm(none, 1.08, 0.02)


def test_with_a_prior_chains_that_broke_near_the_end_no_longer_pull_the_lag_up():
    from atomlib.policies import fit_landing_model
    from atomlib.sim.presets import landing_prior

    # tip1's geometry (the prior's mean) and 40 % broken chains, as the fine-tuning drags on tip1 hold them
    travel, moved = _drags(np.random.default_rng(1), 3000, 1.02, 0.08)
    alone = fit_landing_model(travel, moved)
    fit = fit_landing_model(travel, moved, prior=landing_prior())
    assert alone["lag_nm"] > 0.1  # the one-hop-short chains inside the 0.3 nm window about moved = travel
    assert fit["lag_nm"] == pytest.approx(0.08, abs=0.01) and fit["piezo_scale"] == pytest.approx(1.02, abs=0.005)


def test_drags_along_path_reads_travel_and_the_move_along_it_and_leaves_out_short_or_unknown_drags():
    from atomlib.policies import drags_along_path

    start = np.array([[-0.1, 0.0], [0.0, 0.0], [0.0, -0.2], [0.0, 0.0]])
    end = np.array([[1.1, 0.0], [0.1, 0.1], [0.0, 1.0], [1.0, 0.0]])
    disp = np.array([[0.9, 0.3], [0.05, 0.05], [0.02, 1.0], [np.nan, np.nan]])
    travel, moved = drags_along_path(start, end, disp)
    # the second drag is 0.14 nm (too short for its direction), the fourth's landing is unknown
    np.testing.assert_allclose(travel, [1.2, 1.2])
    np.testing.assert_allclose(moved, [1.0, 1.2])  # from the tip start, along the path; the side step ignored


@pytest.mark.parametrize("bad", [None, {}, {"piezo_scale": (1.02, 0.01)}, {"piezo_scale": (0.0, 0.01), "lag_nm": (0.08, 0.01)},
                                 {"piezo_scale": (1.02, 0.01), "lag_nm": (0.08, float("nan"))},
                                 {"piezo_scale": (1.02, 0.01), "lag_nm": "0.08"},
                                 {"piezo_scale": "12", "lag_nm": (0.08, 0.01)}])
def test_a_bad_landing_prior_is_refused_naming_it(bad):
    from atomlib.policies import check_landing_prior

    with pytest.raises(ValueError, match="landing_prior must be") as exc:
        check_landing_prior(bad, "landing_prior")
    assert repr(bad) in str(exc.value)
