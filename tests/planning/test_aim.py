"""Aiming a move against the policy's landing offset: the model, and what it saves in a build."""

import numpy as np
import pytest

from atomlib.planning.accounting import manipulation_breakdown
from atomlib.planning.aim import AimModel
from atomlib.planning.records import BuildConfig
from atomlib.planning.sim_build import run_build
from atomlib.policies import baseline_policy


def _feed(model, n, length, along, across, direction=(1.0, 0.0)):
    u = np.asarray(direction, float) / np.linalg.norm(direction)
    w = np.array([-u[1], u[0]])
    for _ in range(n):
        x = np.array([3.0, -1.0])
        aim = x + length * u
        model.add(x, aim, aim + along * u + across * w)


def test_a_systematic_offset_is_aimed_against_in_the_frame_of_the_move():
    m = AimModel(shrink=0.0)
    _feed(m, 5, 1.6, 0.07, 0.17)
    x = np.zeros(2)
    # another direction: the offset turns with the move (left of it), the move's length picks it
    t = np.array([0.0, 1.6])
    np.testing.assert_allclose(m.aim(x, t), t - 0.07 * np.array([0.0, 1.0]) - 0.17 * np.array([-1.0, 0.0]))
    # a move of another length has seen no such offset
    np.testing.assert_array_equal(m.aim(x, np.array([0.0, 0.5])), [0.0, 0.5])


def test_no_correction_from_too_few_moves_too_small_an_offset_or_wild_landings():
    m = AimModel(min_samples=3, shrink=0.0)
    _feed(m, 2, 1.6, 0.0, 0.17)
    np.testing.assert_array_equal(m.aim(np.zeros(2), [1.6, 0.0]), [1.6, 0.0])
    small = AimModel(shrink=0.0)
    _feed(small, 5, 1.6, 0.0, 0.03)
    np.testing.assert_array_equal(small.aim(np.zeros(2), [1.6, 0.0]), [1.6, 0.0])
    wild = AimModel(shrink=0.0)
    assert not wild.add([0, 0], [1.6, 0], [0.2, 0.9])  # a broken chain, not the policy's offset
    assert not wild.add([0, 0], [1.6, 0], [np.nan, np.nan])
    assert wild.length_nm == []


def test_the_median_ignores_a_few_random_hops_and_shrinks_with_few_samples():
    m = AimModel(shrink=1.0)
    _feed(m, 4, 1.6, 0.0, 0.17)
    _feed(m, 1, 1.6, 0.3, -0.2)  # an excited hop somewhere else
    aimed = m.aim(np.zeros(2), [1.6, 0.0])
    np.testing.assert_allclose(aimed, [1.6, -0.17 * 5 / 6])


def test_learned_again_from_a_builds_move_records():
    recs = [{"atom_before_nm": [0, 0], "aim_nm": [1.6, 0.0], "target_nm": [1.6, 0.2], "atom_after_nm": [1.6, 0.17]}
            for _ in range(4)] + [{"atom_before_nm": [0, 0], "target_nm": [1.6, 0], "atom_after_nm": [9, 9],
                                   "lost": True}]
    m = AimModel.from_moves(recs, shrink=0.0)
    assert len(m.length_nm) == 4
    np.testing.assert_allclose(m.offset(1.6), [0.0, 0.17])


def test_bad_settings_are_refused_naming_them():
    with pytest.raises(ValueError, match="window_nm"):
        AimModel(window_nm=0)
    with pytest.raises(TypeError, match="aim_correction"):
        BuildConfig(aim_correction="yes")


class SkewedBaseline:
    """The paper's baseline, but a move longer than 1 nm is sent 0.2 nm to the left of its target (a policy
    that lands one hollow off on long moves, as the pipeline's agent does on tip2)."""

    def __init__(self):
        self.base = baseline_policy()

    def action(self, env, obs):
        v = np.asarray(obs["desired_goal"], float) - np.asarray(obs["achieved_goal"], float)
        d = float(np.linalg.norm(v))
        w = np.array([-v[1], v[0]]) / max(d, 1e-9)
        return self.base.action(env, {**obs, "desired_goal": obs["desired_goal"] + (0.2 * w if d > 1.0 else 0.0)})


def test_a_build_aims_against_a_policys_offset_and_misses_less():
    runs = {}
    for aim in (False, True):
        r = run_build("kagome42", SkewedBaseline(), "tip2", 0, progress=False, return_result=True,
                      config=BuildConfig(aim_correction=aim))
        runs[aim] = (r.summary, manipulation_breakdown(r.moves, r.summary["site_tolerance_nm"]))
    (off, b_off), (on, b_on) = runs[False], runs[True]
    assert on["status"] == off["status"] == "complete"
    assert b_on["misses"] <= 0.6 * b_off["misses"]
    assert on["manipulations"] < off["manipulations"]
    assert b_on["sites_hit_first_final_move"] > b_off["sites_hit_first_final_move"]
