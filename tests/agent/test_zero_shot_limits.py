"""benchmarks/measure_zero_shot_limits.py: its bias cap maps onto the env's bias, and its per-manipulation
statistics see tip2's excited hops where the bias is above the apex's threshold and none where the same tip
is given no threshold."""

import importlib.util
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from atomlib.env import AtomManipulationEnv
from atomlib.policies import FixedPolicy
from atomlib.sim.presets import get_tip

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("mzl", ROOT / "benchmarks" / "measure_zero_shot_limits.py")
mzl = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mzl)


@pytest.mark.parametrize("bias", [5.0, 10.0, 12.5, 15.0])
def test_the_bias_cap_is_the_envs_bias(bias):
    env = AtomManipulationEnv(fast=True)
    a = np.zeros(6)
    a[4] = mzl.bias_action(bias, *env.species.bias_mV)
    assert env.action_to_physical(a)["bias_mV"] == pytest.approx(bias)
    assert mzl.bias_action(99.0, *env.species.bias_mV) == 1.0


def test_excited_hops_show_above_tip2s_threshold_and_vanish_without_it():
    pol = FixedPolicy(15.0, 6.0, 1.0, 0.1)  # above tip2's 11 mV threshold

    def stats(override):
        env = AtomManipulationEnv(tip="tip2", sim_seed=3, fast=True)
        out = mzl.run_stats(lambda o: pol.action(env, o), env, 40, 3, tip_override=override)
        env.close()
        return out

    on = stats(None)
    off = stats(replace(get_tip("tip2"), excitation_bias_mV=math.inf))
    assert on["event_share"].get("excited_hops", 0) > 0.2
    assert off["event_share"].get("excited_hops", 0) == 0
    assert off["success_rate"] > on["success_rate"]
    assert on["mean_bias_mV"] == pytest.approx(15.0) and on["mean_conductance_uA_per_V"] == pytest.approx(6.0)


@pytest.mark.parametrize("raw", [False, True])
def test_a_drive_override_shows_the_agent_its_own_drive_unless_raw(raw):
    from atomlib.agent.pretrain import make_context_env

    seen = []

    def pi(obs):
        seen.append(np.asarray(obs["observation"][2:]).reshape(2, -1).copy())
        return np.array([0.0, 0.0, 0.5, 0.0, -0.5, 0.2], np.float32)

    def top(a):
        a[4], a[5] = 1.0, 1.0
        return a

    env = make_context_env("tip1", 0, 2)
    act = mzl.DriveOverride(pi, 2, top, raw=raw)
    obs, _ = env.reset(seed=0)
    a = act(obs)
    assert a[4] == 1.0 and a[5] == 1.0
    obs, *_ = env.step(a)
    act(obs)
    np.testing.assert_allclose(env.memory[0, 6:8], [1.0, 1.0])  # the env's context holds what was sent
    np.testing.assert_allclose(seen[1][0, 6:8], [1.0, 1.0] if raw else [-0.5, 0.2])
    np.testing.assert_allclose(seen[1][1], 0.0)  # the empty slot stays empty
