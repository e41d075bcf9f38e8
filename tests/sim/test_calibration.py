"""The simulator's calibration against the paper (SIMULATOR.md): statistical, so marked slow.

Baseline success per tip (paper Fig. 2d,e): tip1 92 % ± 3, tip2 ≥ 99 %, tip3 68 % ± 3, measured through the
full env (rendered scans + vision). With fewer episodes than the 2000 of the closing note, the band widens by
two standard errors of the sample so the test keeps the same false-alarm rate.
"""

import math

import pytest

from atomlib.env import AtomManipulationEnv
from atomlib.lattice import MEAN_NEAREST_FCC_HCP_NM
from atomlib.policies import baseline_policy, evaluate_policy, tune_fixed_policy

pytestmark = pytest.mark.slow

EPISODES = 600


def _band(p: float, n: int) -> float:
    return 2 * math.sqrt(p * (1 - p) / n)


@pytest.mark.parametrize("tip,target,tol", [("tip1", 0.92, 0.03), ("tip3", 0.68, 0.03)])
def test_baseline_success_matches_paper(tip, target, tol):
    res = evaluate_policy(baseline_policy(), AtomManipulationEnv(tip=tip, sim_seed=100), EPISODES, 100, progress=False)
    band = tol + _band(target, EPISODES)
    assert abs(res["success_rate"] - target) <= band, (tip, res["success_rate"], target, band)


def test_baseline_tip2_is_near_perfect():
    res = evaluate_policy(baseline_policy(), AtomManipulationEnv(tip="tip2", sim_seed=101), EPISODES, 101, progress=False)
    assert res["success_rate"] >= 0.99 - _band(0.99, EPISODES), res


@pytest.mark.parametrize("tip", ["tip1", "tip2", "tip3"])
def test_tuned_policy_is_near_optimal(tip):
    make = lambda: AtomManipulationEnv(tip=tip, sim_seed=200, fast=True)  # noqa: E731
    policy, search = tune_fixed_policy(make, episodes=150, seed=200, progress=False)
    res = evaluate_policy(policy, AtomManipulationEnv(tip=tip, sim_seed=201), 400, 201, progress=False)
    assert res["success_rate"] >= 0.97 - _band(0.97, 400), (tip, res, search["best"])
    assert MEAN_NEAREST_FCC_HCP_NM <= res["mean_error_nm"] <= 0.095, res
    # the fitted tip geometry is the simulator's own piezo scale and lag, measured, not read
    from atomlib.sim.presets import get_tip

    t = get_tip(tip)
    assert search["geometry_fit"]["piezo_scale"] == pytest.approx(t.piezo_scale, abs=0.02)
    assert search["geometry_fit"]["lag_nm"] == pytest.approx(t.lag_nm, abs=0.03)
