"""The success curves: whether a run that learnt the task kept it."""

import math

import numpy as np
import pytest

from atomlib.agent.curves import learnt_stability


def test_a_late_collapse_is_the_worst_window_after_learning():
    s = [False] * 50 + [True] * 400 + [False] * 30 + [True] * 70
    out = learnt_stability(s, window=100, reach=0.95)
    assert out["reached_episode"] == 145  # the window of episodes 45-144 holds 95 successes
    assert out["worst_after"] == pytest.approx(0.70)
    assert out["worst_after_episode"] == 480  # the window ending with the 30 failures (episodes 380-479)
    assert out["last"] == pytest.approx(0.70)


def test_a_dip_before_learning_does_not_count():
    s = [True] * 60 + [False] * 100 + [True] * 200
    out = learnt_stability(s, window=50, reach=0.95)
    assert out["reached_episode"] == 50
    assert out["worst_after"] == 0.0
    s = [False] * 100 + [True] * 200
    assert learnt_stability(s, window=50)["worst_after"] == pytest.approx(0.96)  # the first window at 95 % or more


def test_never_reached_and_too_short():
    out = learnt_stability(np.r_[np.ones(40), np.zeros(80)].astype(bool), window=50)
    assert out["reached_episode"] is None and out["worst_after"] is None and out["last"] == 0.0
    assert math.isnan(learnt_stability([True] * 10, window=50)["last"])


@pytest.mark.parametrize("kw", [{"window": 0}, {"window": 2.5}, {"reach": 0.0}, {"reach": 1.5}])
def test_bad_arguments_are_named(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        learnt_stability([True] * 10, **kw)
