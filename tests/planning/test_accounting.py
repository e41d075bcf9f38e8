"""Where a build's manipulations go: every manipulation in one class, misses by cause."""

import numpy as np

from atomlib.planning.accounting import CLASSES, manipulation_breakdown, reach_legs
from atomlib.planning.sim_build import run_build

TOL = 0.083


def rec(before, target, after, *, site=0, kind="site", final=True, events=(), bias=10.0):
    err = float(np.linalg.norm(np.subtract(after, target)))
    return {"kind": kind, "site": site, "final": final, "atom_before_nm": list(before), "target_nm": list(target),
            "atom_after_nm": list(after), "error_nm": err, "lost": False, "events_true": list(events),
            "bias_mV": bias}


def test_each_manipulation_is_in_one_class_and_misses_have_their_cause():
    moves = [
        rec([0, 0], [1.5, 0], [1.5, 0], site=0),  # first try, hit
        rec([5, 0], [7, 0], [7.1, 0], site=1, final=False),  # first leg of a long move
        rec([7.1, 0], [8, 0], [8.17, 0], site=1, events=["excited_hops"], bias=13.0),  # its last leg misses
        rec([8.17, 0], [8, 0], [8, 0], site=1, bias=8.6),  # the correction
        rec([0, 5], [0, 6], [0, 6.17], site=2),  # a landing miss ...
        rec([0, 6.17], [0, 6], [0, 6], site=2),  # ... corrected
        rec([3, 3], [3, 5], [3, 5.2], kind="park", site=-1),  # a spare parked (its spot has slack)
        rec([1.5, 0], [1.5, 0.2], [1.5, 0.2], site=0),  # site 0, filled before, met again
    ]
    b = manipulation_breakdown(moves, TOL, excitation_bias_mV=11.0)
    assert sum(b[c] for c in CLASSES) == b["manipulations"] == len(moves)
    assert (b["first"], b["leg"], b["after_miss"], b["again"]) == (4, 1, 2, 1)
    assert b["misses_by_cause"] == {"excited_hops": 1, "landing": 1} and b["misses"] == 2
    assert b["after_miss_by_cause"] == {"excited_hops": 1, "landing": 1}
    assert b["sites_hit_first_final_move"] == 1 and b["sites_missed_first_final_move"] == 2
    assert b["site_final_retries"] == 3 and b["intermediate_legs"] == 1 and b["park_manipulations"] == 1
    assert b["above_excitation_bias"] == 1


def test_a_leg_that_lands_off_its_waypoint_is_a_miss_and_without_truth_its_cause_is_unknown():
    moves = [rec([0, 0], [2, 0], [2.5, 0], final=False), rec([2.5, 0], [3, 0], [3, 0])]
    for m in moves:
        del m["events_true"]
    b = manipulation_breakdown(moves, TOL)
    assert (b["first"], b["after_miss"]) == (1, 1)
    assert b["misses_by_cause"] == {"unknown": 1}
    assert "above_excitation_bias" not in b


def test_a_real_builds_classes_add_up():
    r = run_build("kagome_unit", "baseline", "tip2", 0, progress=False, return_result=True)
    b = manipulation_breakdown(r.moves, r.summary["site_tolerance_nm"])
    assert sum(b[c] for c in CLASSES) == r.summary["manipulations"]
    assert b["first"] >= r.summary["atoms_to_move"] - 1
    assert all(isinstance(e, str) for m in r.moves for e in m["events_true"])


def test_reach_legs_per_direction():
    np.testing.assert_array_equal(reach_legs([0.0, 1.0, 2.0, 2.1, 4.5], np.tile([1.0, 0.0], (5, 1)), 2.0),
                                  [0, 1, 1, 2, 3])
    np.testing.assert_array_equal(reach_legs([1.9], np.array([[1.0, 0.0]]), lambda u: np.full(len(u), 1.8)), [2])
