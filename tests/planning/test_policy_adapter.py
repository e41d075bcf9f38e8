"""The policy a build uses: from its spec, its reach, and one call in the env's convention."""

import numpy as np
import pytest

from atomlib.planning.designs import BuildError
from atomlib.planning.policy_adapter import PolicyDriver, make_policy, policy_reach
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
