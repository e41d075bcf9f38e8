"""benchmarks/bench_tip_change.py: the pairs it parses, the 'back within N pts' criterion on known curves, that
a run really switches the simulated tip (and, asked to, empties the context) at the change, and the script end
to end on a tiny agent (a smoke test, not a measurement)."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from atomlib.agent.pretrain import make_context_env

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("bench_tip_change", ROOT / "benchmarks" / "bench_tip_change.py")
btc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(btc)


def test_pairs_of_presets_and_prior_tips():
    assert btc.parse_pairs("tip1:tip2, prior:1000:prior:1001,prior:7:tip3") == [
        ("tip1", "tip2"), ("prior:1000", "prior:1001"), ("prior:7", "tip3")]
    assert len(btc.parse_pairs(btc.DEFAULT_PAIRS)) == 8


@pytest.mark.parametrize("bad", ["tip1", "tip1:tip2:tip3", "prior:abc:tip1", "tip1:nosuchtip", ""])
def test_a_bad_pair_is_refused_naming_it(bad):
    with pytest.raises(ValueError) as exc:
        btc.parse_pairs(bad)
    assert repr(bad) in str(exc.value) or "no tip pairs" in str(exc.value)


def test_trailing_success_uses_only_the_episodes_after_the_change():
    np.testing.assert_allclose(btc.trailing_success([0, 1, 1, 0, 1], 3), [0, 0.5, 2 / 3, 2 / 3, 2 / 3])
    np.testing.assert_allclose(btc.trailing_success([1, 0], 1), [1, 0])


def test_recovery_is_the_first_episode_from_which_the_trailing_success_stays_up():
    curve = [0.0, 0.0, 0.0] + [1.0] * 10
    assert btc.recovery_episode(curve, 1.0, 3.0, window=1) == 4
    assert btc.recovery_episode(curve, 1.0, 3.0, window=3) == 6  # window 4..6 is the first all-ones one
    assert btc.recovery_episode([1.0] * 5, 1.0) == 1
    # 0.97 is within 3 pts of 1.0; 0.96 is not
    assert btc.recovery_episode([0.97] * 5, 1.0, 3.0, window=1) == 1
    assert btc.recovery_episode([0.96] * 5, 1.0, 3.0, window=1) is None
    # up, then a lasting dip: not back (it has to stay)
    assert btc.recovery_episode([1.0] * 5 + [0.0] * 5, 1.0, 3.0, window=2) is None
    # a dip in the middle moves the episode past it
    assert btc.recovery_episode([1, 1, 0, 1, 1, 1], 1.0, 3.0, window=1) == 4


def test_a_pair_summary_from_known_runs():
    before, after = 4, 40
    change = np.ones((2, before + after))
    change[:, before:before + 5] = 0.0  # five failures right after the change, then all succeed
    control = np.ones((2, before + after))
    row = btc.summarise_pair(change, control, before, 1.0, 3.0, 1)
    assert row["before_change_success"] == 1.0 and row["settled_success"] == 1.0
    assert row["after_change_success_by_episode"][:6] == [0, 0, 0, 0, 0, 1]
    assert len(row["after_change_success_by_episode"]) == btc.CURVE_EPISODES
    assert row["back_at_tuned_episode"] == 6 and row["back_at_settled_episode"] == 6
    assert row["control_back_at_settled_episode"] == 1  # the control never dips
    noisy = control.copy()
    noisy[:, before + 20] = 0.0  # one bad episode in the control: its own criterion is not met before it
    assert btc.summarise_pair(change, noisy, before, 1.0, 3.0, 1)["control_back_at_settled_episode"] == 22
    assert row["back_within_3pts_in_30"] and row["control_within_3pts"]
    assert row["success_after_30"] == 1.0 and row["level_from_episode"] == 31
    # the tuned policy 10 pts above what the agent settles at: the change curve itself is back at 1.0
    row = btc.summarise_pair(change, control * 0.9, before, 1.0, 3.0, 1)
    assert row["back_at_tuned_episode"] == 6 and row["back_within_3pts_in_30"] and not row["control_within_3pts"]
    slow = change.copy()
    slow[:, before:] = 0.9
    row = btc.summarise_pair(slow, control, before, 1.0, 3.0, 1)
    assert row["back_at_tuned_episode"] is None and not row["back_within_3pts_in_30"]
    assert row["settled_gap_to_tuned_pts"] == 0.0 and row["after_30_gap_to_tuned_pts"] == -10.0


def test_the_bar_is_the_level_from_episode_31_not_a_window_that_must_never_dip():
    before, after = 2, 100
    change = np.ones((4, before + after))
    change[:, before + 31] = 0.0  # every run fails once after episode 30: level 69/70, within 3 pts of 1.0
    control = np.ones_like(change)
    row = btc.summarise_pair(change, control, before, 1.0, 3.0, 1)
    # one-episode window: it dips to 0 at episode 32, so the diagnostic puts "back" at 33, past 30
    assert row["back_at_tuned_episode"] == 33
    assert row["back_within_3pts_in_30"] and row["success_after_30"] == pytest.approx(69 / 70, abs=1e-4)
    # failures only within the first 30 episodes after the change do not count against it
    early = np.ones_like(change)
    early[:, before:before + 30] = 0.0
    assert btc.summarise_pair(early, control, before, 1.0, 3.0, 1)["back_within_3pts_in_30"]
    # a level 4 pts below the tuned one from episode 31 on is not back
    late = np.ones_like(change)
    late[:, before + 30:before + 33] = 0.0  # 3 of 70 fail: 0.957
    assert not btc.summarise_pair(late, control, before, 1.0, 3.0, 1)["back_within_3pts_in_30"]


def test_the_level_after_30_and_its_standard_error_across_runs():
    runs = np.zeros((2, 5 + 40))
    runs[0, 5 + 30:] = 1.0  # run 0 succeeds from episode 31 on, run 1 never
    level, se, first = btc.level_after(runs, 5, 10)
    assert first == 31 and level == 0.5 and se == pytest.approx(0.5)
    # a short run (8 episodes after the change, window 3): its last 3 episodes
    short = np.zeros((1, 2 + 8))
    short[0, -3:] = 1.0
    assert btc.level_after(short, 2, 3) == (1.0, 0.0, 6)


def test_bars_name_the_missed_pairs_and_the_worst():
    def row(a, b, first30, after30, control_ok=True):
        return {"from": a, "to": b, "after_change_success_first_30": first30, "tuned_success": 1.0,
                "after_30_gap_to_tuned_pts": round(100 * (after30 - 1.0), 2), "back_at_tuned_episode": None,
                "back_within_3pts_in_30": after30 >= 0.97, "control_within_3pts": control_ok}

    out = btc.bars([row("tip1", "tip2", 0.8, 0.85, False), row("tip2", "tip3", 0.99, 1.0),
                    row("tip3", "tip1", 0.7, 0.9)])
    z = out["zero_shot"]
    assert not z["met"] and z["missed_on"] == ["tip1->tip2", "tip3->tip1"] and z["control_missed_on"] == ["tip1->tip2"]
    # the worst pair by the bar's own number (the level after 30), not by the first 30 episodes
    assert z["worst_pair"]["pair"] == "tip1->tip2" and z["worst_pair"]["after_30_gap_to_tuned_pts"] == -15.0
    assert z["worst_pair"]["first_30_minus_tuned_pts"] == -20.0
    assert set(out) == {"zero_shot"}
    assert btc.bars([row("tip2", "tip3", 0.99, 1.0)])["zero_shot"]["met"]


class _Recorder:
    """A stand-in agent with a context of 2 manipulations: the baseline action always, and the context it saw at
    each step."""

    def __init__(self):
        from atomlib.agent.context import context_width

        self.contexts = []
        self.goal_dim, self.obs_dim = 2, context_width(2)
        self.config = SimpleNamespace(landing_model=False)  # it aims where the baseline does: no landing model

    def policy(self, deterministic=True):
        def pi(obs):
            self.contexts.append(np.asarray(obs["observation"][2:]).copy())
            return np.array([0.0, 0.0, 0.5, 0.0, 0.0, 0.0], np.float32)
        return pi


@pytest.mark.parametrize("clear", [False, True])
def test_a_run_switches_the_tip_at_the_change_and_clears_the_context_only_when_asked(clear):
    envs, agent = [], _Recorder()

    def make_env(tip, seed, k):
        envs.append(make_context_env(tip, seed, k))
        return envs[-1]

    before = 3
    out = btc.change_run(agent, 2, "tip1", "tip3", before, 2, 5, clear=clear, make_env=make_env)
    assert out.shape == (5,) and set(np.unique(out)) <= {0.0, 1.0}
    names = [name for _, name in envs[0].unwrapped.backend.tip_history]
    assert names[0] == "tip1" and names[-1] == "tip3" and names.count("tip3") == 1
    # the same run without the change makes the same steps up to it (same seed, same actions): their count is
    # the index of the first step after the change
    ref = _Recorder()
    btc.change_run(ref, 2, "tip1", "tip1", before, 0, 5)
    ctx = agent.contexts[len(ref.contexts)]
    np.testing.assert_array_equal(agent.contexts[: len(ref.contexts)], ref.contexts)
    assert (not ctx.any()) if clear else ctx.any()


@pytest.mark.slow  # a tiny pretraining, a tuned search and a few runs, one of them online (~30-60 s loaded)
def test_bench_tip_change_quick_prints_the_pair_and_the_bars():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_tip_change.py"), "--quick"], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=600, check=True)
    out = json.loads(res.stdout)
    (row,) = out["per_pair"]
    assert (row["from"], row["to"]) == ("tip1", "tip2")
    for part in (row, row["context_cleared"], row["online"]):
        assert 0.0 <= part["after_change_success_first_30"] <= 1.0
        assert len(part["after_change_success_by_episode"]) == out["after"]  # 8 episodes after, fewer than 30
    assert set(out["bars"]) == {"zero_shot", "context_cleared", "online"}
    assert out["bars"]["zero_shot"]["worst_pair"]["pair"] == "tip1->tip2"
