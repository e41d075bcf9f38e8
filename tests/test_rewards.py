"""atomlib.rewards: Eq. 1, the lost-adatom penalty, the alternative reward's term, the goal-env form."""

import ast
from pathlib import Path

import numpy as np
import pytest

from atomlib.lattice import A_AG111_NM, success_threshold_nm
from atomlib.rewards import LOST_REWARD, compute_reward, directional_term, reward_eq1, step_reward

A = A_AG111_NM
THR = success_threshold_nm(A)


def test_reward_eq1_matches_the_paper():
    # success: +1 plus the shaping term −Δε/a
    assert reward_eq1(0.5, 0.1) == pytest.approx(1 + 0.4 / A)
    # failure that moved closer: −1 + a positive shaping term
    assert reward_eq1(1.0, 0.5) == pytest.approx(-1 + 0.5 / A)
    # the threshold itself is a failure (ε ≥ a/√3 → −1)
    assert reward_eq1(THR, THR) == pytest.approx(-1.0)
    r = reward_eq1(np.array([1.0, 1.0]), np.array([0.1, 0.9]))
    assert r.shape == (2,) and r[0] > 0 > r[1]


def test_reward_eq1_takes_another_success_radius():
    assert reward_eq1(0.25, 0.25) == -1.0  # 0.25 nm > a/√3
    assert reward_eq1(0.25, 0.25, threshold_nm=0.3) == 1.0


def test_directional_term_sign_and_scale():
    # moving 0.1 nm along the target direction pays 0.1/a; sideways 0; backwards negative
    start, target = np.zeros((3, 2)), np.tile([1.0, 0.0], (3, 1))
    t = directional_term(start, [[0.1, 0], [0, 0.1], [-0.1, 0]], target, A)
    assert t == pytest.approx([0.1 / A, 0.0, -0.1 / A])
    # it keeps paying past the target: the overshoot the paper saw
    assert directional_term([[0.9, 0]], [[1.4, 0]], [[1.0, 0]], A)[0] > 0
    assert directional_term([[0, 0]], [[0.1, 0]], [[0.0, 0]], A)[0] == 0.0


def test_step_reward_is_eq1_on_the_errors_and_lost_where_lost():
    prev = np.array([[0.0, 0.0], [0.0, 0.0], [0.3, 0.0]])
    ach = np.array([[0.9, 0.0], [0.2, 0.0], [0.3, 0.0]])
    des = np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    r = step_reward(prev, ach, des, a_nm=A, lost=[False, False, True])
    assert r.dtype == np.float64 and r.shape == (3,)
    np.testing.assert_array_equal(r[:2], reward_eq1([1.0, 1.0], np.linalg.norm(ach - des, axis=1)[:2], A))
    assert r[2] == LOST_REWARD == -2.0
    # the penalty does not depend on the goal, nor on the directional term
    assert step_reward([0, 0], [5.0, 5.0], [0.1, 0.0], lost=True, directional_weight=3.0)[0] == LOST_REWARD
    # a single transition gives a length-1 array
    assert step_reward([0, 0], [0.9, 0.0], [1.0, 0.0]).shape == (1,)


def test_step_reward_directional_weight():
    prev, ach, des = [[0.0, 0.0]], [[0.5, 0.0]], [[1.0, 0.0]]
    plain = step_reward(prev, ach, des, a_nm=A)
    np.testing.assert_array_equal(step_reward(prev, ach, des, a_nm=A, directional_weight=2.0),
                                  plain + 2.0 * directional_term(prev, ach, des, A))


def test_compute_reward_accepts_each_info_form():
    ach = np.array([[0.5, 0.1], [1.2, 0.0]])
    des = np.array([[1.0, 0.0], [1.0, 0.0]])
    infos = [{"prev_achieved_goal": np.array([0.0, 0.0])},
             {"prev_achieved_goal": np.array([0.8, 0.0]), "adatom_lost": True}]
    as_list = compute_reward(ach, des, infos)
    as_arrays = compute_reward(ach, des, {"prev_achieved_goal": np.array([[0.0, 0.0], [0.8, 0.0]]),
                                          "adatom_lost": np.array([False, True])})
    np.testing.assert_array_equal(as_list, as_arrays)
    assert as_list[1] == LOST_REWARD
    one = compute_reward(ach[0], des[0], infos[0])
    assert isinstance(one, float) and one == as_list[0]
    assert compute_reward(np.zeros((0, 2)), np.zeros((0, 2)), []).shape == (0,)


def test_rewards_is_a_leaf_module():
    import atomlib.rewards

    tree = ast.parse(Path(atomlib.rewards.__file__).read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert {m for m in imported if m.startswith("atomlib")} <= {"atomlib.lattice"}
    assert imported - {"__future__", "collections.abc", "typing", "numpy", "atomlib.lattice"} == set()
