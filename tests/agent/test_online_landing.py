"""The landing model refitted online from the drags a pretrained agent makes (zero-shot system identification)."""

from types import SimpleNamespace

import numpy as np
import pytest

from atomlib.agent.context import ITEM_FEATURES, context_item, push_item, with_context
from atomlib.agent.excitation import GuardedPolicy
from atomlib.agent.online_landing import OnlineLandingModel
from atomlib.sim.presets import landing_prior

START_RANGE, END_RANGE = 0.4, 2.0


class StandInAgent:
    """What the model needs of an agent: the config flag, the action ranges and set_geometry."""

    def __init__(self, landing_model=True):
        self.config = SimpleNamespace(landing_model=landing_model)
        self.start_range_nm, self.end_range_nm = START_RANGE, END_RANGE
        self.geometry = None

    def set_geometry(self, geometry):
        self.geometry = dict(geometry)


def drag_item(rng, k, lag, *, broken=False):
    """The context item of one drag in a random direction: the adatom follows to travel/k − ℓ along the path
    (a lattice-scale scatter across and along it), or a broken chain stops short."""
    angle = rng.uniform(0, 2 * np.pi)
    u, v = np.array([np.cos(angle), np.sin(angle)]), np.array([-np.sin(angle), np.cos(angle)])
    before = rng.uniform(-3, 3, 2)
    start = rng.uniform(-0.2, 0.2) * u + rng.uniform(-0.1, 0.1) * v
    travel = rng.uniform(0.6, 1.8)
    along = rng.uniform(0.1, 0.6) * travel if broken else travel / k - lag + rng.normal(0, 0.04)
    moved = start + along * u + rng.normal(0, 0.03) * v
    info = {"tip_start_nm": before + start, "tip_end_nm": before + start + travel * u,
            "adatom_nm": before + moved, "is_success": not broken}
    return context_item(info, np.zeros(6), before, START_RANGE, END_RANGE)


def landing_off_pm(geometry, k, lag, travels=(0.6, 1.0, 1.4, 1.8)):
    t = np.asarray(travels)
    return 1000 * float(np.max(np.abs((t / geometry["piezo_scale"] - geometry["lag_nm"]) - (t / k - lag))))


def test_made_and_cleared_the_agent_aims_with_the_priors_mean():
    agent = StandInAgent()
    model = OnlineLandingModel(agent, landing_prior())
    assert agent.geometry["piezo_scale"] == pytest.approx(1.02) and agent.geometry["lag_nm"] == pytest.approx(0.08)
    rng = np.random.default_rng(0)
    for _ in range(30):
        model.record(drag_item(rng, 1.06, 0.03))
    assert agent.geometry["piezo_scale"] != pytest.approx(1.02, abs=1e-3)
    model.clear()
    assert model.drags == [] and agent.geometry["piezo_scale"] == pytest.approx(1.02)


def test_a_model_fitted_to_the_tip_already_is_where_the_online_fit_starts():
    agent, rng = StandInAgent(), np.random.default_rng(4)
    fitted = {"piezo_scale": 1.035, "lag_nm": 0.1, "n_used": 40}
    model = OnlineLandingModel(agent, landing_prior(), centre=fitted)
    assert agent.geometry["piezo_scale"] == pytest.approx(1.035) and agent.geometry["lag_nm"] == pytest.approx(0.1)
    assert model.prior["piezo_scale"][1] == pytest.approx(landing_prior()["piezo_scale"][1])  # the prior's spread
    for _ in range(100):
        model.record(drag_item(rng, 1.035, 0.1))
    assert landing_off_pm(agent.geometry, 1.035, 0.1) < 5
    with pytest.raises(ValueError, match="centre must be"):
        OnlineLandingModel(agent, landing_prior(), centre={"piezo_scale": 0.0, "lag_nm": 0.1})


def test_the_model_finds_a_tip_far_from_the_priors_mean_and_leaves_broken_chains_out():
    agent, rng = StandInAgent(), np.random.default_rng(1)
    k, lag = 1.04, 0.11  # a corner of the prior's range: 1.7 sd from its mean in each
    model = OnlineLandingModel(agent, landing_prior())
    start_off = landing_off_pm(agent.geometry, k, lag)
    for i in range(150):
        model.record(drag_item(rng, k, lag, broken=i % 3 == 0))
    assert start_off > 40
    assert landing_off_pm(agent.geometry, k, lag) < 0.25 * start_off
    assert 80 <= agent.geometry["n_used"] <= 110  # the 50 broken chains out, the followed ones in


def test_the_window_ages_an_old_tip_out():
    agent, rng = StandInAgent(), np.random.default_rng(2)
    model = OnlineLandingModel(agent, landing_prior(), window=60)
    for _ in range(60):
        model.record(drag_item(rng, 1.0, 0.05))
    old = landing_off_pm(agent.geometry, 1.04, 0.11)
    for _ in range(60):
        model.record(drag_item(rng, 1.04, 0.11))
    assert len(model.drags) == 60
    assert old > 80 and landing_off_pm(agent.geometry, 1.04, 0.11) < 0.25 * old


def test_an_empty_context_slot_is_no_drag():
    agent = StandInAgent()
    model = OnlineLandingModel(agent, landing_prior())
    model.record(np.zeros(ITEM_FEATURES, np.float32))
    assert model.drags == []


@pytest.mark.parametrize("kwargs, match", [({"window": 0}, "window must be"), ({"window": 2.5}, "window must be"),
                                           ({"prior": {"piezo_scale": [1.02, 0.01]}}, "prior must be")])
def test_bad_settings_are_refused_by_name(kwargs, match):
    args = {"prior": landing_prior(), **kwargs}
    with pytest.raises(ValueError, match=match):
        OnlineLandingModel(StandInAgent(), args.pop("prior"), **args)


def test_an_agent_without_a_landing_model_is_refused():
    with pytest.raises(ValueError, match="landing_model is False"):
        OnlineLandingModel(StandInAgent(landing_model=False), landing_prior())


def test_the_guarded_policy_hands_each_manipulation_to_the_model_once():
    """Probing the policy between manipulations (a builder's reach) must not add a drag twice."""
    k, rng = 4, np.random.default_rng(3)
    agent = StandInAgent()
    model = OnlineLandingModel(agent, landing_prior())
    pi = GuardedPolicy(lambda obs: np.zeros(6, np.float32), k, landing=model)
    memory = np.zeros((k, ITEM_FEATURES), np.float32)

    def obs():
        return with_context({"observation": np.zeros(2, np.float32), "achieved_goal": np.zeros(2),
                             "desired_goal": np.ones(2)}, memory)

    for _ in range(12):
        pi(obs())
        pi(obs())  # a probe, not sent
        push_item(memory, drag_item(rng, 1.04, 0.05))
    pi(obs())
    assert len(model.drags) == 12
    pi.reset()
    assert model.drags == [] and agent.geometry["piezo_scale"] == pytest.approx(1.02)


def test_the_guarded_policy_without_its_cap_leaves_the_bias_alone():
    k = 2
    memory = np.zeros((k, ITEM_FEATURES), np.float32)
    pi = GuardedPolicy(lambda obs: np.array([0, 0, 0, 0, 1.0, 0], np.float32), k, cap=False)
    for _ in range(30):  # full bias always misses: a guard that capped would lower it
        o = with_context({"observation": np.zeros(2, np.float32), "achieved_goal": np.zeros(2),
                          "desired_goal": np.ones(2)}, memory)
        a = pi(o)
        assert a[4] == 1.0
        info = {"tip_start_nm": np.zeros(2), "tip_end_nm": np.ones(2), "adatom_nm": np.zeros(2), "is_success": False}
        push_item(memory, context_item(info, a, np.zeros(2), START_RANGE, END_RANGE))
    assert pi.capped == 0
