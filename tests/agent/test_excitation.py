"""The excitation guard: a bias ceiling identified from the tip's own misses, applied to a context policy."""

import math
import pickle

import numpy as np
import pytest

from atomlib.agent.context import ITEM_FEATURES, context_item, push_item, with_context
from atomlib.agent.excitation import BIAS_INDEX, ExcitationGuard, GuardedPolicy


def feed(guard, pairs):
    for bias, missed in pairs:
        guard.record(bias, missed)


def test_no_evidence_no_ceiling():
    g = ExcitationGuard()
    assert g.ceiling() is None
    feed(g, [(1.0, False)] * 10)  # only one side of every ceiling
    assert g.ceiling() is None


def test_misses_above_a_bias_set_the_ceiling_just_above_the_bias_that_worked():
    g = ExcitationGuard()
    # a threshold tip: 15 mV (1.0) misses, 7 mV (-0.6) succeeds; every ceiling in [-0.5, 0.9] splits them alike
    feed(g, [(1.0, True), (-0.6, False)] * 4)
    assert math.isclose(g.ceiling(), -0.5, abs_tol=1e-9)


def test_the_ceiling_is_the_change_point_of_the_miss_rate():
    g = ExcitationGuard()
    # 5.5 and 9.5 mV work, 11.5 mV misses, 13.5 mV misses: the step lies between 9.5 and 11.5 mV
    feed(g, [(-0.9, False), (-0.1, False), (0.3, True), (0.7, True)] * 5)
    assert math.isclose(g.ceiling(), -0.1, abs_tol=1e-9)
    # 9.5 mV now misses more often than it works: the step moves below it
    feed(g, [(-0.1, True), (-0.9, False)] * 10)
    assert math.isclose(g.ceiling(), -0.9, abs_tol=1e-9)


def test_equal_miss_rates_set_no_ceiling():
    g = ExcitationGuard()
    feed(g, [(1.0, True), (1.0, False), (-0.6, True), (-0.6, False)] * 6)
    assert g.ceiling() is None


def test_lower_bias_missing_more_sets_no_ceiling():
    g = ExcitationGuard()  # a tip whose chain needs the drive
    feed(g, [(1.0, False), (-0.6, True)] * 6)
    assert g.ceiling() is None


def test_too_few_on_either_side_sets_no_ceiling():
    g = ExcitationGuard(min_each=4)
    feed(g, [(1.0, True), (-0.6, False)] * 3)
    assert g.ceiling() is None
    g.record(1.0, True)
    g.record(-0.6, False)
    assert g.ceiling() is not None


def test_weak_evidence_sets_no_ceiling():
    g = ExcitationGuard(min_each=2, llr_min=3.0)
    feed(g, [(1.0, True), (1.0, False), (1.0, True), (-0.6, False), (-0.6, False)])
    (row,) = [r for r in g.evidence() if math.isclose(r["ceiling"], -0.5)]
    assert 0 < row["llr"] < 3.0 and g.ceiling() is None


def test_the_window_ages_old_evidence_out_and_a_drive_needing_tip_lifts_the_cap():
    g = ExcitationGuard(window=16)
    feed(g, [(1.0, True), (-0.6, False)] * 4)
    assert g.ceiling() is not None
    feed(g, [(-0.6, True)] * 6)  # a tip change: now the low bias misses
    assert g.ceiling() is None
    g2 = ExcitationGuard(window=16)
    feed(g2, [(1.0, True), (-0.6, False)] * 4)
    feed(g2, [(1.0, False), (-0.6, False)] * 8)  # a new tip without a threshold fills the window
    assert g2.ceiling() is None
    g.clear()
    assert len(g.history) == 0 and g.ceiling() is None


def test_evidence_counts_add_up():
    g = ExcitationGuard(ceilings=[0.0])
    feed(g, [(0.5, True), (0.5, False), (-0.5, False)])
    (row,) = g.evidence()
    assert (row["n_above"], row["misses_above"], row["n_below"], row["misses_below"]) == (2, 1, 1, 0)
    assert row["jump"] == pytest.approx((1.5 / 3) - (0.5 / 2))
    assert row["llr"] == pytest.approx(2 * math.log(0.5) - (math.log(1 / 3) + 2 * math.log(2 / 3)))


@pytest.mark.parametrize("kwargs", [{"window": 1}, {"window": 2.5}, {"min_each": 0}, {"min_jump": 1.0},
                                    {"min_jump": -0.1}, {"llr_min": float("nan")}, {"llr_min": -1},
                                    {"ceilings": []}, {"ceilings": [0.0, 1.5]}, {"ceilings": [float("inf")]},
                                    {"probe": 2.0}, {"probe_miss_rate": 0.0}, {"probe_within": -1}, {"recent": 1}, {"recent": 500}])
def test_bad_settings_are_refused_by_name(kwargs):
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=name):
        ExcitationGuard(**kwargs)


def test_the_guard_pickles_to_plain_types():
    g = ExcitationGuard(window=40)
    feed(g, [(1.0, True), (-0.6, False)] * 4)
    state = g.__getstate__()
    assert isinstance(state["history"], list) and isinstance(state["ceilings"], list)
    h = pickle.loads(pickle.dumps(g))
    assert h.ceiling() == g.ceiling() and h.history.maxlen == 40


class ThresholdTip:
    """A stand-in env loop: the policy always proposes full bias; a manipulation above 0 misses."""

    def __init__(self, k):
        self.k = k
        self.memory = np.zeros((k, ITEM_FEATURES), np.float32)

    def obs(self):
        return with_context({"observation": np.zeros(2, np.float32), "achieved_goal": np.zeros(2),
                             "desired_goal": np.ones(2)}, self.memory)

    def step(self, action):
        success = action[BIAS_INDEX] <= 0.0
        info = {"tip_start_nm": np.zeros(2), "tip_end_nm": np.ones(2), "adatom_nm": np.ones(2) * success,
                "is_success": bool(success)}
        push_item(self.memory, context_item(info, action, np.zeros(2), 0.5, 2.0))
        return success


def stubborn(obs):
    """Reacts to the newest context item only, as the pretrained agent does on a threshold tip: a lower bias
    after a miss, full bias after anything else."""
    newest = np.asarray(obs["observation"])[2:2 + ITEM_FEATURES]
    bias = -0.6 if newest[0] > 0 and newest[8] < 0.5 else 1.0
    return np.array([0, 0, 0, 0, bias, 0.5], np.float32)


def test_guarded_policy_caps_a_policy_that_forgets_its_misses():
    k = 4
    tip = ThresholdTip(k)
    calls = []

    def counted(obs):
        calls.append(1)
        return stubborn(obs)

    pi = GuardedPolicy(counted, k)
    outcomes = [tip.step(pi(tip.obs())) for _ in range(40)]
    # without the guard: every second manipulation misses; with it, after the evidence, none does
    assert not all(outcomes[:8])
    assert all(outcomes[-20:])
    assert pi.capped >= 20 and pi.guard.ceiling() is not None and pi.guard.ceiling() <= 0.0
    assert len(calls) == 40
    pi.reset()
    assert pi.guard.ceiling() is None


def test_unguarded_stubborn_policy_keeps_missing():
    """The stand-in's control: the same loop without the guard misses on every second manipulation."""
    tip = ThresholdTip(4)
    outcomes = [tip.step(stubborn(tip.obs())) for _ in range(40)]
    assert sum(outcomes[-20:]) == 10


def test_guarded_policy_refuses_another_context_length():
    pi = GuardedPolicy(lambda o: np.zeros(6, np.float32), 4)
    with pytest.raises(ValueError, match="context of 2 manipulations"):
        pi({"observation": np.zeros(2 + 2 * ITEM_FEATURES, np.float32)})


def test_asking_again_without_acting_records_nothing():
    """A builder probes the policy's reach between manipulations: the same context must not count twice."""
    tip = ThresholdTip(4)
    pi = GuardedPolicy(stubborn, 4)
    for _ in range(6):
        a = pi(tip.obs())
        for _ in range(5):  # probes, not sent
            pi(tip.obs())
        tip.step(a)
    pi(tip.obs())
    assert len(pi.guard.history) == 6


def test_a_bias_just_above_the_threshold_is_found_by_a_second_step():
    g = ExcitationGuard(probe=None)
    # 15 mV misses always, 11.5 mV a third of the time, 9.5 mV and below never: one step alone would cap at
    # 11.5 mV (the big contrast is 11.5 against 13.5 and up); the step within the rest brings it below 11.5
    feed(g, [(1.0, True), (0.3, False), (0.3, True), (0.3, False), (-0.1, False), (-0.9, False)] * 8)
    assert g.ceiling() < 0.3


def test_the_probe_caps_at_the_baseline_bias_until_there_is_evidence_below():
    g = ExcitationGuard()
    feed(g, [(1.0, True)] * 3 + [(1.0, False)])
    assert g.ceiling() == 0.0  # misses 3 of 4 at 15 mV, nothing known below: try 10 mV
    feed(g, [(0.0, True)] * 4)  # 10 mV misses as well: no threshold to see; the agent drives as it wants
    assert g.ceiling() is None
    h = ExcitationGuard()
    feed(h, [(1.0, True), (1.0, False), (1.0, False), (1.0, False)])  # a quarter: not worth a probe
    assert h.ceiling() is None
    assert ExcitationGuard(probe=None).ceiling() is None


def test_the_probe_is_tried_among_a_tips_first_manipulations_only():
    g = ExcitationGuard(probe_within=10)
    feed(g, [(1.0, False)] * 8)
    feed(g, [(1.0, True)] * 4)  # 12 manipulations: too late for a probe
    assert g.ceiling() is None
    g.clear()
    feed(g, [(1.0, True)] * 4)
    assert g.ceiling() == 0.0


def test_a_run_of_misses_after_a_good_stretch_forgets_the_stretch():
    """A tip change from a threshold tip to one that needs the drive: the capped low bias starts missing."""
    g = ExcitationGuard(recent=10)
    feed(g, [(1.0, True), (-0.6, False)] * 4 + [(-0.6, False)] * 40)
    assert g.ceiling() is not None and len(g.history) == 48
    feed(g, [(-0.6, True)] * 9 + [(-0.6, False)])  # the new tip: 9 of 10 miss at the low bias
    assert len(g.history) == 10 and g.ceiling() is None


def test_ordinary_scatter_of_misses_forgets_nothing():
    g = ExcitationGuard(recent=10)
    rng = np.random.default_rng(0)
    for _ in range(300):
        g.record(float(rng.choice([-0.6, 1.0])), bool(rng.random() < 0.5))
    assert len(g.history) >= 60  # a window of 120: nothing was dropped in the last stretch at least


def test_forgetting_after_a_change_does_not_restart_the_probe():
    g = ExcitationGuard(probe_within=30, recent=10)
    feed(g, [(1.0, False)] * 25)
    feed(g, [(1.0, True)] * 10)  # a run of misses: the good stretch is forgotten, 10 left
    assert len(g.history) < 25 and g.recorded == 35
    assert g.ceiling() is None  # 35 manipulations in: no probe, whatever the window holds
