"""benchmarks/bench_aim.py: the aim point it reads from a tip path is the one the simulator's hop chain heads for,
so the tuned policy's geometry (tip end = k·target + k·ℓ along it) aims at the target, and an agent's is measured."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from atomlib.env import AtomManipulationEnv
from atomlib.policies import FixedPolicy
from atomlib.sim.presets import get_tip

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_aim", ROOT / "benchmarks" / "bench_aim.py")
bench_aim = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_aim)


@pytest.mark.parametrize("tip_name", ["tip1", "tip3"])
def test_the_tips_own_geometry_aims_at_the_target_and_an_overshoot_shows_along(tip_name):
    env, tip = AtomManipulationEnv(fast=True), get_tip(tip_name)
    k, lag = tip.piezo_scale, tip.lag_nm
    exact, long = FixedPolicy(15.0, 6.0, k, k * lag), FixedPolicy(15.0, 6.0, k, k * lag + 0.05)
    for t in (np.array([0.8, 0.3]), np.array([-0.4, -1.2])):
        obs = {"desired_goal": t, "achieved_goal": np.zeros(2)}
        np.testing.assert_allclose(bench_aim.aim_offset(env, tip, t, exact.action(env, obs)), 0.0, atol=1e-5)
        # 0.05 nm more tip travel along the target direction lands 0.05 / k further along it, none across
        np.testing.assert_allclose(bench_aim.aim_offset(env, tip, t, long.action(env, obs)), [0.05 / k, 0.0],
                                   atol=1e-5)


def test_aim_stats_of_a_constant_offset_and_its_linear_correction():
    env, tip = AtomManipulationEnv(fast=True), get_tip("tip1")
    k, lag = tip.piezo_scale, tip.lag_nm
    pol = FixedPolicy(15.0, 6.0, k, k * lag + 0.03 * k)  # aims 0.03 nm past every target
    s = bench_aim.aim_stats(lambda t: pol.action(env, {"desired_goal": t, "achieved_goal": np.zeros(2)}), "tip1",
                            n=200)
    # below the last fifth of the distances the tip end stays inside the action box (2 nm), beyond it is clipped
    np.testing.assert_allclose(s["along_mean_by_distance_fifth_nm"][:4], 0.03, atol=2e-4)
    assert s["along_mean_by_distance_fifth_nm"][4] < 0.03 and s["across_rms_nm"] < 1e-3
    assert s["rms_after_linear_distance_correction_nm"] < 0.5 * s["rms_nm"]  # most of a fixed offset is removed


def test_short_agent_run_prints_aim_per_checkpoint():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_aim.py"), "--episodes", "4", "--every",
                          "2", "--targets", "20"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
                         check=True).stdout
    res = json.loads(out)
    assert [r["episodes"] for r in res["agent"]] == [2, 4]
    for row in res["agent"]:
        for name in ("averaged", "actor"):
            assert row[name]["rms_nm"] >= max(abs(row[name]["along_mean_nm"]), abs(row[name]["across_mean_nm"]))
