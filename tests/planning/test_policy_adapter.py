"""The policy a build uses: from its spec, its reach, and one call in the env's convention."""

import numpy as np
import pytest

from atomlib.planning.designs import BuildError
from atomlib.planning.policy_adapter import PolicyDriver, make_policy, policy_reach
from atomlib.planning.records import BuildConfig
from atomlib.policies import FixedPolicy, baseline_policy
from atomlib.sim.microscope import SimulatedMicroscope


def test_specs_give_policies_and_bad_ones_are_refused(tmp_path):
    assert make_policy("baseline") == baseline_policy()
    f = lambda obs: np.zeros(6)
    assert make_policy(f) is f
    with pytest.raises(TypeError, match="policy must be"):
        make_policy(3)
    with pytest.raises(BuildError, match="neither"):
        make_policy(str(tmp_path / "missing"))


def test_reach_is_limited_by_the_tip_end_box_per_axis():
    reach = policy_reach(FixedPolicy(10, 6, 1.0, 0.1), end_range_nm=2.0)
    np.testing.assert_allclose(reach(np.array([[1.0, 0.0], [np.sqrt(0.5), np.sqrt(0.5)]])),
                               [1.9, 2.0 / np.sqrt(0.5) - 0.1])


def test_driver_turns_a_relative_target_into_the_policys_manipulation():
    drv = PolicyDriver(FixedPolicy(10, 6, 1.0, 0.1), SimulatedMicroscope(seed=0))
    phys, action = drv.physical(np.array([1.0, 0.0]))
    assert action.shape == (6,)
    np.testing.assert_allclose(phys["end_rel_nm"], [1.1, 0.0], atol=1e-6)
    assert phys["bias_mV"] == pytest.approx(10.0)


def test_a_context_policy_sees_the_builds_last_manipulations_newest_first():
    from atomlib.agent.context import ITEM_FEATURES, context_item
    from atomlib.planning.policy_adapter import ContextPolicy

    seen = []

    def inner(obs):
        seen.append(np.asarray(obs["observation"]).copy())
        return np.zeros(6, np.float32)

    pol = ContextPolicy(inner, 2)
    drv = PolicyDriver(pol, SimulatedMicroscope(seed=0))
    drv.physical(np.array([1.0, 0.0]))
    assert seen[-1].shape == (2 + 2 * ITEM_FEATURES,) and not seen[-1][2:].any()  # empty before any move
    a1, a2 = np.full(6, 0.5), np.full(6, -0.5)
    drv.record(a1, np.array([1.0, 1.0]), np.array([1.0, 1.0]), np.array([2.1, 1.0]), np.array([2.0, 1.0]), True, False)
    drv.record(a2, np.array([2.0, 1.0]), np.array([2.0, 1.0]), np.array([2.0, 0.4]), np.array([2.0, 0.6]), False,
               False)
    drv.physical(np.array([0.0, 1.0]))
    ctx = seen[-1][2:].reshape(2, ITEM_FEATURES)
    info = {"tip_start_nm": [2.0, 1.0], "tip_end_nm": [2.0, 0.4], "adatom_nm": [2.0, 0.6], "is_success": False}
    np.testing.assert_allclose(ctx[0], context_item(info, a2, np.array([2.0, 1.0]), drv.env.start_range_nm,
                                                    drv.env.end_range_nm))
    assert ctx[1][0] == 1.0 and ctx[1][8] == 1.0  # the older one: filled, reached its target
    # a plain policy ignores what the build tells it
    PolicyDriver(FixedPolicy(10, 6, 1.0, 0.1), SimulatedMicroscope(seed=0)).record(a1, *np.zeros((4, 2)), True, False)


def test_a_pretrained_agents_run_folder_builds_with_its_context(tmp_path):
    from atomlib.agent.pretrain import pretrain, pretrain_config
    from atomlib.agent.excitation import GuardedPolicy
    from atomlib.planning.policy_adapter import ContextPolicy
    from atomlib.planning.sim_build import run_build

    pretrain(tmp_path / "pre", episodes=2, seed=0, tip_every=2, context=3,
             config=pretrain_config(hidden_sizes=(16, 16)), progress=False, durable=False)
    pol = make_policy(str(tmp_path / "pre"))
    assert isinstance(pol, ContextPolicy) and pol.k == 3
    assert isinstance(pol.policy, GuardedPolicy)  # its bias capped below a threshold the build's misses show
    cfg = BuildConfig(max_manipulations=4)
    s = run_build("kagome_unit", pol, "tip2", 0, progress=False, config=cfg)
    assert s["manipulations"] == 4
    assert (pol.memory[:, 0] == 1.0).all()  # the build's manipulations filled its context
    # the guard saw each manipulation once, however often the builder asked the policy in between
    assert len(pol.policy.guard.history) in (3, 4)
