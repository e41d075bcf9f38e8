"""AtomManipulationEnv: the gymnasium contract, the reward, determinism, bad input."""

import math
import pickle
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest

import atomlib  # noqa: F401  (registers the env)
from atomlib.env import ENV_ID, AtomManipulationEnv
from atomlib.lattice import A_AG111_NM, success_threshold_nm
from atomlib.rewards import LOST_REWARD, directional_term
from atomlib.vector_env import AtomManipulationVectorEnv

A = A_AG111_NM
THR = success_threshold_nm(A)


def test_registered_and_make_works():
    env = gym.make("atomlib/AtomManipulation-v0", tip="tip2", sim_seed=0)
    obs, _info = env.reset(seed=0)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    assert env.observation_space.contains(obs)
    d = np.linalg.norm(obs["desired_goal"] - obs["achieved_goal"])
    assert A <= d < 2.0 + 1e-9
    env.close()


def test_gymnasium_check_env_passes_with_rendering():
    from gymnasium.utils.env_checker import check_env

    # through gym.make, so the checker also makes the env in every declared render mode from its spec
    env = gym.make(ENV_ID, tip="tip1", sim_seed=1, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        check_env(env.unwrapped, skip_render_check=False)
    env.close()


def test_sb3_check_env_passes():
    sb3 = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3.check_env(AtomManipulationEnv(tip="tip1", sim_seed=2, render_mode="rgb_array"), warn=True)


def _rollout(seed: int, n_episodes: int = 3):
    env = AtomManipulationEnv(tip="tip3", sim_seed=seed)
    rng = np.random.default_rng(123)
    out = []
    obs, _ = env.reset(seed=seed)
    for _ in range(n_episodes):
        for _ in range(env.max_steps):
            obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 6).astype(np.float32))
            out.append((obs["achieved_goal"].copy(), obs["desired_goal"].copy(), r, info["true_adatom_nm"].copy()))
            if term or trunc:
                break
        obs, _ = env.reset()
    return out


def test_same_seed_same_episodes_and_different_seed_differs():
    a, b, c = _rollout(7), _rollout(7), _rollout(8)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x[0], y[0])
        np.testing.assert_array_equal(x[1], y[1])
        assert x[2] == y[2]
        np.testing.assert_array_equal(x[3], y[3])
    assert any(not np.array_equal(x[1], y[1]) for x, y in zip(a, c))


def test_reset_seed_reproduces_on_same_instance():
    env = AtomManipulationEnv(tip="tip1", sim_seed=3)
    o1, _ = env.reset(seed=11)
    env.step(env.action_space.sample())
    env2 = AtomManipulationEnv(tip="tip1", sim_seed=3)
    o2, _ = env2.reset(seed=11)
    np.testing.assert_array_equal(o1["desired_goal"], o2["desired_goal"])


def test_compute_reward_batched_equals_step_reward():
    env = AtomManipulationEnv(tip="tip2", sim_seed=4)
    obs, _ = env.reset(seed=4)
    achieved, desired, infos, rewards = [], [], [], []
    for _ in range(20):
        a = env.action_space.sample()
        obs, r, term, trunc, info = env.step(a)
        achieved.append(obs["achieved_goal"])
        desired.append(obs["desired_goal"])
        infos.append(info)
        rewards.append(r)
        if term or trunc:
            obs, _ = env.reset()
    batch = env.compute_reward(np.array(achieved), np.array(desired), infos)
    np.testing.assert_allclose(batch, rewards)
    # dict-of-arrays info (our own HER buffer's form) gives the same
    info_dict = {"prev_achieved_goal": np.array([i["prev_achieved_goal"] for i in infos])}
    np.testing.assert_allclose(env.compute_reward(np.array(achieved), np.array(desired), info_dict), rewards)
    # single transition
    assert env.compute_reward(achieved[0], desired[0], infos[0]) == pytest.approx(rewards[0])


def test_success_terminates_and_step_limit_truncates():
    env = AtomManipulationEnv(tip="tip2", sim_seed=5)
    env.reset(seed=5, options={"target_rel_nm": [1.0, 0.0]})
    # a useless action far from the adatom: tip path never touches it, so it cannot succeed
    a = np.array([1, 1, 1, 1, -1, -1], dtype=np.float32)
    for t in range(5):
        _obs, r, term, trunc, info = env.step(a)
        assert not term
        assert trunc == (t == 4)
        assert r < 0
    assert info["error_nm"] == pytest.approx(1.0, abs=0.05)


def test_baseline_action_succeeds_on_good_tip():
    from atomlib.policies import baseline_policy

    env = AtomManipulationEnv(tip="tip2", sim_seed=6)
    obs, _ = env.reset(seed=6, options={"target_rel_nm": [0.9, 0.4]})
    obs, r, term, _trunc, info = env.step(baseline_policy().action(env, obs))
    assert term and info["is_success"] and r > 0
    assert info["true_error_nm"] < THR
    assert abs(info["error_nm"] - info["true_error_nm"]) < 0.03  # vision, not truth, drives the env


@pytest.mark.parametrize("bad", [np.full(6, 1.5), np.array([0, 0, 0, 0, 0, np.nan]), np.zeros(5)])
def test_bad_actions_raise_naming_the_range(bad):
    env = AtomManipulationEnv(tip="tip1", sim_seed=0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"\[-1, 1\]|shape"):
        env.step(bad)


def test_action_mapping_uses_the_species_ranges():
    env = AtomManipulationEnv(tip="tip1", sim_seed=0)
    lo = env.action_to_physical(-np.ones(6))
    hi = env.action_to_physical(np.ones(6))
    assert (lo["bias_mV"], hi["bias_mV"]) == (5.0, 15.0)
    assert (lo["conductance_uA_per_V"], hi["conductance_uA_per_V"]) == (3.0, 6.0)
    np.testing.assert_allclose(hi["start_rel_nm"], [0.4, 0.4])
    np.testing.assert_allclose(hi["end_rel_nm"], [2.0, 2.0])
    a = env.physical_to_action([0.1, -0.2], [1.0, 0.5], 12.0, 4.5)
    back = env.action_to_physical(a)
    assert back["bias_mV"] == pytest.approx(12.0) and back["conductance_uA_per_V"] == pytest.approx(4.5)
    co = AtomManipulationEnv(species="co_highbias", tip="tip1", sim_seed=0)
    assert co.action_to_physical(np.ones(6))["bias_mV"] == 3000.0


def test_unknown_names_raise():
    with pytest.raises(ValueError, match="unknown tip 'tip9'"):
        AtomManipulationEnv(tip="tip9")
    with pytest.raises(ValueError, match="unknown species"):
        AtomManipulationEnv(species="Au")
    with pytest.raises(TypeError, match="Microscope protocol"):
        AtomManipulationEnv(backend=object())


def test_env_pickles_and_continues_identically():
    env = AtomManipulationEnv(tip="tip1", sim_seed=9)
    env.reset(seed=9)
    clone = pickle.loads(pickle.dumps(env))
    a = np.array([0, 0, 0.4, 0.2, 0.5, 0.5], dtype=np.float32)
    o1 = env.step(a)[0]
    o2 = clone.step(a)[0]
    np.testing.assert_array_equal(o1["achieved_goal"], o2["achieved_goal"])


def test_fast_mode_needs_truth_and_is_close_to_vision():
    from atomlib.instrument import SafetyLimits

    class NoTruth:
        limits = SafetyLimits()

        def scan(self, region, bias_mV):
            raise AssertionError

        def lateral_manipulation(self, *a):
            raise AssertionError

        def close(self):
            pass

    with pytest.raises(ValueError, match="fast=True"):
        AtomManipulationEnv(backend=NoTruth(), fast=True)
    env = AtomManipulationEnv(tip="tip1", sim_seed=1, fast=True)
    _obs, info = env.reset(seed=1)
    assert np.linalg.norm(info["adatom_nm"] - info["true_adatom_nm"]) < 0.06


def test_lost_adatom_earns_the_lost_reward_and_compute_reward_agrees():
    env = AtomManipulationEnv(tip="tip1", sim_seed=1, fast=True)
    env.reset(seed=1)
    env.backend.place_adatoms(np.zeros((0, 2)))  # the adatom is gone
    obs, r, term, trunc, info = env.step(np.zeros(6, np.float32))
    assert info["adatom_lost"] and trunc and not term
    assert r == LOST_REWARD == -2.0
    assert env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info) == r
    # a HER buffer that keeps only the goals relabels with Eq. 1 (no lost flag to honour)
    goals_only = {"prev_achieved_goal": info["prev_achieved_goal"]}
    assert env.compute_reward(obs["achieved_goal"], obs["desired_goal"], goals_only) == pytest.approx(-1.0)


def test_directional_weight_adds_the_alternative_term():
    base = AtomManipulationEnv(tip="tip1", sim_seed=0, fast=True)
    alt = AtomManipulationEnv(tip="tip1", sim_seed=0, fast=True, directional_weight=2.0)
    ach = np.array([[0.5, 0.1], [1.2, 0.0]])
    des = np.array([[1.0, 0.0], [1.0, 0.0]])
    info = [{"prev_achieved_goal": np.array([0.0, 0.0])}, {"prev_achieved_goal": np.array([0.8, 0.0])}]
    term = directional_term([[0, 0], [0.8, 0]], ach, des, base.a_nm)
    expect = base.compute_reward(ach, des, info) + 2.0 * term
    np.testing.assert_array_equal(alt.compute_reward(ach, des, info), expect)
    assert isinstance(alt.compute_reward(ach[0], des[0], info[0]), float)
    lost = [{**i, "adatom_lost": True} for i in info]
    np.testing.assert_array_equal(alt.compute_reward(ach, des, lost), [LOST_REWARD, LOST_REWARD])


@pytest.mark.parametrize("weight", [-1, math.nan, math.inf, "1", True])
def test_bad_directional_weight_raises(weight):
    with pytest.raises(ValueError, match="directional_weight"):
        AtomManipulationEnv(tip="tip1", sim_seed=0, fast=True, directional_weight=weight)


def test_every_argument_is_documented_in_the_docstring():
    import inspect

    doc = AtomManipulationEnv.__doc__
    arguments = doc[doc.index("## Arguments"):doc.index("## Version history")]
    for name in inspect.signature(AtomManipulationEnv.__init__).parameters:
        if name != "self":
            assert f"{name} :" in arguments or f"{name}," in arguments, name


@pytest.mark.parametrize("bad", [np.zeros(6, dtype=complex) + 0.5j, np.array(["0"] * 6), np.array([None] * 6)])
def test_non_real_actions_are_refused_not_truncated(bad):
    env = AtomManipulationEnv(tip="tip1", sim_seed=0, fast=True)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be real numbers"):
        env.step(bad)


def test_a_drag_the_driver_skipped_is_not_judged_by_the_scan_policy():
    """A driver reports a drag it did not send (both ends on one instrument pixel) with an empty trace and
    metadata "skipped": the scan policy, which cannot judge an empty trace, is not asked; the adatom stays where
    it was; on the episode's last step the outcome is scanned as always."""
    from dataclasses import replace

    from atomlib.scan_policy import ScanDecision, ScanPolicyBase
    from atomlib.sim.microscope import SimulatedMicroscope

    class SkippingScope(SimulatedMicroscope):
        def lateral_manipulation(self, start_nm, end_nm, bias_mV, conductance_uA_per_V):
            m = super().lateral_manipulation(start_nm, start_nm, bias_mV, conductance_uA_per_V)
            empty = np.zeros(0)
            return replace(m, current_A=empty, tip_x_nm=empty, tip_y_nm=empty, tip_z_nm=empty, time_s=empty,
                           metadata={"skipped": "both ends on pixel (3, 4)"})

    class Judge(ScanPolicyBase):
        calls = 0

        def decide(self, current_A, **kw):
            Judge.calls += 1
            return ScanDecision(scan=True, reason="asked")

    env = AtomManipulationEnv(backend=SkippingScope(tip="tip1", seed=0), scan_policy=Judge(), max_steps=2)
    obs, _ = env.reset(seed=0)
    before = obs["achieved_goal"].copy()
    obs, _, term, trunc, info = env.step(np.zeros(6, dtype=np.float32))
    assert Judge.calls == 0 and not info["scanned"] and not term and not trunc
    assert info["manipulation_metadata"]["skipped"].startswith("both ends")
    np.testing.assert_array_equal(obs["achieved_goal"], before)
    _, _, _, trunc, info = env.step(np.zeros(6, dtype=np.float32))
    assert trunc and info["scanned"] and Judge.calls == 0


@pytest.mark.parametrize("bad, message", [
    ({"max_steps": 0}, "max_steps must be a positive integer, got 0"),
    ({"max_steps": True}, "max_steps must be a positive integer, got True"),
    ({"min_target_nm": 2.0, "max_target_nm": 1.0}, "need 0 < min_target_nm < max_target_nm, got 2.0, 1.0"),
    ({"start_range_nm": float("nan")}, "start_range_nm must be > 0, got nan"),
    ({"fast_noise_nm": -0.1}, "fast_noise_nm must be >= 0, got -0.1"),
    ({"directional_weight": -1.0}, "directional_weight must be a finite number >= 0, got -1.0"),
])
def test_single_and_vector_env_refuse_the_same_bad_episode_settings_with_the_same_words(bad, message):
    for make in (lambda: AtomManipulationEnv(fast=True, **bad),
                 lambda: AtomManipulationVectorEnv(num_envs=2, sim_seed=0, **bad)):
        with pytest.raises(ValueError, match=re.escape(message)):
            make()


@pytest.mark.parametrize("fast", [True, False])
def test_without_a_scan_policy_every_manipulation_is_looked_at_in_fast_mode_too(fast):
    env = AtomManipulationEnv(fast=fast, scan_pixels=32)
    env.reset(seed=3)
    _, _, _, _, info = env.step(env.action_space.sample())
    assert info["scanned"] is True
    assert (info["scans"] == 0) == fast  # fast mode looks without rendering a frame
