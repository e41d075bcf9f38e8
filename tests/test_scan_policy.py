"""Tests of the scan policy (atomlib.scan_policy) and of the env's use of it."""

from __future__ import annotations

import math
import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch

import atomlib  # noqa: F401  (registers the env)
from atomlib.classifier import (
    ClassifierConfig,
    MovementClassifier,
)
from atomlib.classifier_data import simulate_labelled_traces
from atomlib.env import AtomManipulationEnv
from atomlib.lattice import A_AG111_NM
from atomlib.policies import FixedPolicy, RandomPolicy, baseline_policy, tune_fixed_policy
from atomlib.scan_policy import ScanDecision, ScanPolicy, ScanPolicyBase, ScanPolicyProtocol
from atomlib.sim.trace import synth_current_trace
from atomlib.traces import EmpiricalFormula, TraceError, validate_trace

torch.set_num_threads(1)

THR = A_AG111_NM / math.sqrt(3)


class FixedProb:
    """A stand-in classifier: always the same P(moved); refuses bad traces like the real one."""

    def __init__(self, p: float) -> None:
        self.p = p
        self.calls = 0
        self.updates: list[tuple[list, np.ndarray]] = []

    def predict_proba(self, trace):
        validate_trace(trace)
        self.calls += 1
        return self.p

    def update(self, traces, labels):
        self.updates.append((traces, np.asarray(labels)))
        return {"n_new": len(traces)}


def _quiet(seed=0):
    return synth_current_trace(1500, [], 10.0, 6.0, np.random.default_rng(seed))


def _spiky(seed=0):
    tr = _quiet(seed)
    tr[700:706] += tr.mean() * np.array([0.0, 0.8, 0.6, 0.4, 0.2, 0.1])
    return tr


def never_scan():
    """A policy that only scans when the episode ends."""
    return ScanPolicy(FixedProb(0.0), formula=None, random_scan_prob=0.0, seed=0)


# -- the rule -------------------------------------------------------------------------------------------------
def test_each_rule_triggers_a_scan_and_nothing_else_does():
    quiet, spiky = _quiet(), _spiky()
    d = ScanPolicy(FixedProb(0.9), formula=None, random_scan_prob=0.0).decide(quiet)
    assert d.scan and d.reason == "cnn" and d.probability == 0.9 and d.cnn_moved
    d = ScanPolicy(FixedProb(0.1), formula=EmpiricalFormula(4.0), random_scan_prob=0.0).decide(spiky)
    assert d.scan and d.reason == "formula" and d.formula_moved and not d.cnn_moved
    d = ScanPolicy(FixedProb(0.1), formula=EmpiricalFormula(4.0), random_scan_prob=0.0).decide(quiet)
    assert not d.scan and d.reason == "none" and d.probability == 0.1 and d.formula_moved is False
    d = ScanPolicy(FixedProb(0.1), formula=None, random_scan_prob=1.0).decide(quiet)
    assert d.scan and d.reason == "random"
    d = never_scan().decide(quiet, episode_end=True)
    assert d.scan and d.reason == "episode_end" and d.probability == 0.0  # the probability is still logged
    d = ScanPolicy(None, formula=None, random_scan_prob=0.0).decide(quiet)
    assert not d.scan and d.probability is None


def test_random_scans_have_probability_p_and_are_seeded():
    quiet = _quiet()
    pol = ScanPolicy(FixedProb(0.0), formula=None, random_scan_prob=0.3, seed=5)
    scans = np.array([pol.decide(quiet).scan for _ in range(3000)])
    assert abs(scans.mean() - 0.3) < 0.03
    again = ScanPolicy(FixedProb(0.0), formula=None, random_scan_prob=0.3, seed=5)
    np.testing.assert_array_equal(scans, [again.decide(quiet).scan for _ in range(3000)])
    other = ScanPolicy(FixedProb(0.0), formula=None, random_scan_prob=0.3, seed=6)
    assert not np.array_equal(scans, [other.decide(quiet).scan for _ in range(3000)])
    assert pol.counts["decisions"] == 3000 and pol.counts["random"] == int(scans.sum())


@pytest.mark.parametrize("bad", [np.array([]), np.array([1e-8]), np.r_[np.full(100, 6e-8), np.nan], np.arange(100),
                                 np.ones((3, 100))])
def test_an_unreadable_trace_means_scan(bad):
    """The documented decision: a trace that cannot be classified is never taken as "did not move"."""
    d = never_scan().decide(bad)
    assert d.scan and d.reason == "invalid_trace" and d.probability is None
    with pytest.raises(TraceError):
        MovementClassifier(ClassifierConfig(channels=1)).predict_proba(bad)


def test_bad_policy_arguments_raise():
    with pytest.raises(ValueError, match="random_scan_prob"):
        ScanPolicy(None, random_scan_prob=1.5)
    with pytest.raises(TypeError, match="predict_proba"):
        ScanPolicy(object())
    with pytest.raises(ValueError, match="learn=True"):
        ScanPolicy(None, learn=True)
    with pytest.raises(ValueError, match="update_every"):
        ScanPolicy(FixedProb(0.5), learn=True, update_every=0)
    with pytest.raises(TypeError, match="decide"):
        AtomManipulationEnv(tip="tip1", sim_seed=0, scan_policy=object())


def test_the_env_drives_any_scan_policy_protocol_and_refuses_other_objects():
    class EveryOther(ScanPolicyBase):
        """Decides only; the base class's no-op defaults cover the rest of the protocol."""

        def __init__(self):
            self.n = 0

        def decide(self, current_A, *, episode_end=False, **path):
            self.n += 1
            scan = episode_end or self.n % 2 == 0
            return ScanDecision(scan, "every_other" if scan else "none", None, None, None, False)

    assert isinstance(never_scan(), ScanPolicyProtocol) and isinstance(EveryOther(), ScanPolicyProtocol)
    env = AtomManipulationEnv(tip="tip1", sim_seed=2, scan_policy=EveryOther())
    env.reset(seed=2)
    scanned = [env.step(np.zeros(6, np.float32))[4]["scanned"] for _ in range(4)]
    assert scanned == [False, True, False, True]

    class DecideOnly:
        def decide(self, current_A, **kw):
            return ScanDecision(True, "always", None, None, None, False)

    with pytest.raises(TypeError, match="ScanPolicyProtocol"):
        AtomManipulationEnv(tip="tip1", sim_seed=0, scan_policy=DecideOnly())
    with pytest.raises(NotImplementedError, match="decide"):
        ScanPolicyBase().decide(np.zeros(64))


# -- the env with a scan policy -------------------------------------------------------------------------------
def _rollout(env, seed, episodes=3, actions_seed=1):
    rng = np.random.default_rng(actions_seed)
    out = []
    obs, _ = env.reset(seed=seed)
    for _ in range(episodes):
        for _ in range(env.max_steps):
            obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 6).astype(np.float32))
            out.append((obs["achieved_goal"].copy(), r, info["scanned"], info["true_adatom_nm"].copy()))
            if term or trunc:
                break
        obs, _ = env.reset()
    return out


def test_default_env_still_scans_after_every_manipulation():
    env = AtomManipulationEnv(tip="tip1", sim_seed=3)
    rows = _rollout(env, 3)
    assert all(s for _, _, s, _ in rows)
    obs, info = env.reset(seed=3)
    _, _, _, _, info = env.step(env.action_space.sample())
    # info exactly as before the scan policy existed (the episode log reads a missing probability as NaN)
    assert "classifier_prob" not in info and "scan_reason" not in info and info["scans"] >= 1


def test_a_policy_that_always_scans_changes_nothing():
    """p = 1: the same scans as the default env, so the very same episodes."""
    a = _rollout(AtomManipulationEnv(tip="tip3", sim_seed=4), 4)
    b = _rollout(AtomManipulationEnv(tip="tip3", sim_seed=4,
                                     scan_policy=ScanPolicy(None, formula=None, random_scan_prob=1.0, seed=0)), 4)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1] == y[1]
        np.testing.assert_array_equal(x[3], y[3])


def test_no_scan_means_unchanged_state_and_no_success():
    env = AtomManipulationEnv(tip="tip2", sim_seed=6, scan_policy=never_scan())
    obs0, _ = env.reset(seed=6, options={"target_rel_nm": [0.9, 0.4]})
    pol = baseline_policy()
    obs, r, term, trunc, info = env.step(pol.action(env, obs0))
    # the manipulation really succeeded (truth) but no scan was taken: nothing is declared
    assert info["true_error_nm"] < THR
    assert not info["scanned"] and info["scans"] == 0 and info["scan_reason"] == "none"
    assert not term and not trunc and not info["is_success"]
    np.testing.assert_array_equal(obs["achieved_goal"], obs0["achieved_goal"])
    assert r == pytest.approx(-1.0)  # ε unchanged: −Δε/a = 0, and not a success
    assert info["classifier_prob"] == 0.0
    for t in range(2, 6):
        obs, r, term, trunc, info = env.step(np.zeros(6, np.float32))
        if t < 5:
            assert not info["scanned"] and not (term or trunc)
    # the N-th step ends the episode: it is scanned, and the outcome is what the scan shows
    assert info["scanned"] and info["scan_reason"] == "episode_end" and info["scans"] >= 1
    assert term or trunc
    assert info["error_nm"] == pytest.approx(info["true_error_nm"], abs=0.03)


def test_trained_classifier_sees_the_move_and_success_comes_at_once(small_classifier):
    env = AtomManipulationEnv(tip="tip2", sim_seed=6,
                              scan_policy=ScanPolicy(small_classifier, random_scan_prob=0.0, seed=0))
    obs, _ = env.reset(seed=6, options={"target_rel_nm": [0.9, 0.4]})
    obs, r, term, trunc, info = env.step(baseline_policy().action(env, obs))
    assert info["scanned"] and info["scan_reason"] in ("cnn", "formula") and info["classifier_prob"] > 0.5
    assert term and info["is_success"]
    p_move = info["classifier_prob"]
    # and a manipulation that cannot touch the adatom looks less like a move (a tip instability during it can
    # still look like a hop: docs/TRACES.md)
    obs, _ = env.reset(seed=7, options={"target_rel_nm": [1.0, 0.0]})
    obs, r, term, trunc, info = env.step(np.array([1, 1, 1, 1, -1, -1], dtype=np.float32))
    assert info["classifier_prob"] < p_move


def test_same_seeds_same_episodes_with_a_scan_policy(small_classifier):
    def make():
        return AtomManipulationEnv(tip="tip3", sim_seed=8,
                                   scan_policy=ScanPolicy(small_classifier, random_scan_prob=0.3, seed=2))
    a, b = _rollout(make(), 8, episodes=4), _rollout(make(), 8, episodes=4)
    assert [x[2] for x in a] == [x[2] for x in b]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1] == y[1]
    assert not all(x[2] for x in a)  # some scans were skipped


def test_gymnasium_make_check_env_and_pickle_with_a_scan_policy(small_classifier):
    from gymnasium.utils.env_checker import check_env

    env = gym.make("atomlib/AtomManipulation-v0", tip="tip1", sim_seed=0,
                   scan_policy=ScanPolicy(FixedProb(0.2), random_scan_prob=0.3, seed=0))
    env.reset(seed=0)
    check_env(AtomManipulationEnv(tip="tip1", sim_seed=1, scan_policy=ScanPolicy(FixedProb(0.2), random_scan_prob=0.5,
                                                                                 seed=1)), skip_render_check=True)
    env = AtomManipulationEnv(tip="tip1", sim_seed=9, scan_policy=ScanPolicy(small_classifier, seed=3))
    env.reset(seed=9)
    clone = pickle.loads(pickle.dumps(env))
    a = np.array([0, 0, 0.4, 0.2, 0.5, 0.5], dtype=np.float32)
    o1, _, _, _, i1 = env.step(a)
    o2, _, _, _, i2 = clone.step(a)
    np.testing.assert_array_equal(o1["achieved_goal"], o2["achieved_goal"])
    assert i1["classifier_prob"] == i2["classifier_prob"] and i1["scanned"] == i2["scanned"]


def test_continued_training_gets_labels_only_from_scan_to_scan():
    stub = FixedProb(0.0)
    # scan at random half the time: some labels, some skipped; learn from what two scans in a row show
    pol = ScanPolicy(stub, formula=None, random_scan_prob=0.5, seed=4, learn=True, update_every=5)
    env = AtomManipulationEnv(tip="tip2", sim_seed=10, scan_policy=pol)
    obs, _ = env.reset(seed=10)
    labelled, fresh = [], True
    miss = np.array([1, 1, 1, 1, -1, -1], dtype=np.float32)  # a tip path that never touches the adatom
    for k in range(60):
        before = obs["achieved_goal"].copy()
        obs, r, term, trunc, info = env.step(baseline_policy().action(env, obs) if k % 2 else miss)
        if info["scanned"] and fresh:
            labelled.append(bool(np.linalg.norm(obs["achieved_goal"] - before) > 0.1))
        fresh = info["scanned"]
        if term or trunc:
            obs, _ = env.reset()
            fresh = True
    assert pol.counts["labelled"] == len(labelled) and len(labelled) >= 10
    got = np.concatenate([y for _, y in stub.updates])
    assert len(stub.updates) == len(labelled) // 5
    np.testing.assert_array_equal(got, labelled[: len(got)])
    assert got.any() and not got.all()  # the baseline on tip2 moves the adatom, the misses do not
    assert all(len(x) == 5 for x, _ in stub.updates)


def test_reuse_end_scan_saves_the_reset_scan():
    pol = ScanPolicy(FixedProb(0.0), formula=None, random_scan_prob=0.0, seed=0, reuse_end_scan=True)
    env = AtomManipulationEnv(tip="tip2", sim_seed=11, scan_policy=pol)
    obs, info = env.reset(seed=11)
    assert info["scans"] >= 1 and info["reused_end_scan"] is False
    for _ in range(5):
        obs, r, term, trunc, info = env.step(baseline_policy().action(env, obs))
        if term or trunc:
            break
    assert info["scanned"]
    end_pos = info["adatom_nm"].copy()  # where the episode-end scan saw the adatom (instrument frame)
    obs, info = env.reset()
    assert info["scans"] == 0 and info["reused_end_scan"]
    np.testing.assert_array_equal(info["adatom_nm"], end_pos)
    np.testing.assert_array_equal(obs["achieved_goal"], [0.0, 0.0])
    assert np.linalg.norm(info["adatom_nm"] - info["true_adatom_nm"]) < 0.05
    obs, info = env.reset(seed=12)  # a seeded reset restarts the simulator: it must look again
    assert info["scans"] >= 1 and not info["reused_end_scan"]
    # off by default
    env2 = AtomManipulationEnv(tip="tip2", sim_seed=11, scan_policy=never_scan())
    env2.reset(seed=11)
    for _ in range(5):
        *_, term, trunc, info = env2.step(np.zeros(6, np.float32))
    assert env2.reset()[1]["scans"] >= 1


# -- fixtures and the slow statistical checks ----------------------------------------------------------------
@pytest.fixture(scope="module")
def small_classifier():
    clf = MovementClassifier(ClassifierConfig(channels=4, epochs=3), seed=0)
    clf.fit(simulate_labelled_traces(1200, seed=21))
    return clf


@pytest.fixture(scope="module")
def pretrained():
    """The classifier at a test-sized budget: 4 000 simulated traces of tip1–3."""
    clf = MovementClassifier(ClassifierConfig(channels=8, epochs=6), seed=0)
    clf.fit(simulate_labelled_traces(4000, tips=("tip1", "tip2", "tip3"), seed=0))
    return clf


@pytest.mark.slow
@pytest.mark.parametrize("tip", ["tip1", "tip2", "tip3", "random"])
def test_held_out_accuracy_per_tip_well_above_chance(pretrained, tip):
    from atomlib.sim.presets import random_tip

    cond = random_tip(np.random.default_rng(77), name="unseen") if tip == "random" else tip
    test = simulate_labelled_traces(500, tips=(cond,), seed=500)
    m = pretrained.evaluate(test.traces, test.labels)
    assert m["n_moved"] >= 50 and m["n_stayed"] >= 50, m
    # the traces are as hard as the paper's (docs/TRACES.md: 80 ± 5 % pooled with the paper's budget, measured
    # by benchmarks/bench_paper_cnn.py). Where a tip's moves show (tip1, tip2) the CNN must find them; on tip3
    # and an unseen tip most moves are one or two hops of weak contrast that barely show (the calibration's
    # tip3 TPR is 0.22 at 10 000 traces), and what must hold is that a still adatom is not called moved.
    if tip in ("tip1", "tip2"):
        assert m["accuracy"] >= 0.65 and m["tpr"] >= 0.4 and m["tnr"] >= 0.6, (tip, m)
    else:
        assert m["accuracy"] >= 0.65 and m["tnr"] >= 0.8, (tip, m)


def _paired_run(policy, tip, episodes, seed, scan_policy):
    """Success per episode and scan bookkeeping, each episode reset with its own seed."""
    env = AtomManipulationEnv(tip=tip, sim_seed=seed, scan_policy=scan_policy)
    succ, scanned, moved = [], [], []
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        prev = info["true_adatom_nm"]
        for _ in range(env.max_steps):
            obs, r, term, trunc, info = env.step(policy.action(env, obs))
            scanned.append(info["scanned"])
            moved.append(np.linalg.norm(info["true_adatom_nm"] - prev) > 0.1)
            prev = info["true_adatom_nm"]
            if term or trunc:
                break
        succ.append(info["is_success"])
    return np.array(succ), np.array(scanned), np.array(moved)


@pytest.mark.slow
def test_scan_policy_keeps_success_and_skips_scans(pretrained):
    """≥ 500 episodes on the same seeds: success within 1 point of scanning every time.

    An untrained agent (random actions) then takes ≤ 0.8 scans per manipulation; the tuned fixed policy moves
    the adatom nearly every time, so nearly every manipulation needs its scan, but after the manipulations that
    did not move it the scans stay below every time (random scans, the CNN's false alarms, the formula's
    noise spikes, episode ends).
    """
    n = 500
    for name, tip, pol in (("random", "tip3", RandomPolicy(seed=1)), ("tuned", "tip1", None)):
        if pol is None:
            make = lambda tip=tip: AtomManipulationEnv(tip=tip, sim_seed=200, fast=True)
            pol, _ = tune_fixed_policy(make, episodes=150, seed=200, progress=False)
        if isinstance(pol, RandomPolicy):
            a = _paired_run(RandomPolicy(seed=1), tip, n, 300, None)
            b = _paired_run(RandomPolicy(seed=1), tip, n, 300, ScanPolicy(pretrained, random_scan_prob=0.2, seed=1))
        else:
            assert isinstance(pol, FixedPolicy)
            a = _paired_run(pol, tip, n, 300, None)
            b = _paired_run(pol, tip, n, 300, ScanPolicy(pretrained, random_scan_prob=0.2, seed=1))
        assert abs(a[0].mean() - b[0].mean()) <= 0.01 + 1e-9, (name, a[0].mean(), b[0].mean())  # 5 of 500 is 1 pt
        assert a[1].all()
        scans_per_manip = b[1].mean()
        missed = np.mean(~b[1][b[2]])  # moves left unscanned
        avoidable = ~b[2]
        if name == "random":
            assert scans_per_manip <= 0.8, scans_per_manip  # measured 0.70
        # A move the CNN misses is still scanned at random (p = 0.2) or at the episode's end, so the moves left
        # unscanned are at most the CNN's misses on this tip's traces times 1 − p (plus sampling slack).
        test = simulate_labelled_traces(500, tips=(tip,), seed=600)
        tpr = pretrained.evaluate(test.traces, test.labels)["tpr"]
        assert missed <= 0.8 * (1.0 - tpr) + 0.05, (name, missed, tpr)
        # After a manipulation that left the adatom in place a scan comes from the 20 % random scans, from the
        # CNN's false alarms (its TNR is ~0.9 on these traces), from the formula (at c = 2 it fires on the
        # largest noise spike of about half the traces, moved or not: docs/TRACES.md) and from the episode's
        # end (a failed last manipulation is one of them): 1 − 0.8·0.9·0.5 ≈ 0.64 and the ends, below scanning
        # every time (1.0); measured 0.56 for the tuned policy, 0.70 for random actions.
        assert b[1][avoidable].mean() <= 0.8, (name, b[1][avoidable].mean())
