"""SAC configuration, networks and update (atomlib.agent.sac)."""

import math
from dataclasses import fields

import numpy as np
import pytest
import torch

from atomlib.agent.replay import Batch
from atomlib.agent.sac import SACAgent, SACConfig

# One thread, as the trainer uses: tiny matmuls on several threads only spin (and the results are reproducible).
torch.set_num_threads(1)


def test_defaults_are_the_papers_table_1():
    c = SACConfig()
    assert (c.learning_rate, c.hidden_sizes, c.batch_size, c.buffer_size, c.gamma, c.tau) == (
        3e-4, (256, 256), 64, 1_000_000, 0.9, 0.005)
    assert c.auto_entropy and c.her and c.her_goals == 3 and c.ere and c.ere_eta == 0.994 and c.ere_c_min == 500
    assert c.obs_scale_nm == 2.0
    p = SACConfig.paper()
    assert p == c and p.updates_per_step == 1  # K = episode length
    assert SACConfig.paper(her=False).her is False


def test_recommended_changes_only_what_it_lists():
    from atomlib.agent.sac import RECOMMENDED

    r = SACConfig.recommended()
    changed = {k for k in SACConfig().to_dict() if getattr(r, k) != getattr(SACConfig(), k)}
    assert changed == set(RECOMMENDED)
    assert SACConfig.recommended(ere=True).ere is True
    with pytest.raises(ValueError, match="learning_rate"):
        SACConfig.recommended(learning_rate=-1.0)


def test_every_field_has_a_docstring():
    import inspect

    src = inspect.getsource(SACConfig)
    for f in fields(SACConfig):
        _, _, rest = src.partition(f"    {f.name}:")
        assert rest, f.name
        assert '"""' in rest.split("\n")[1], f"{f.name} lacks a docstring"


@pytest.mark.parametrize("field, value", [
    ("learning_rate", -1e-3), ("learning_rate", float("nan")), ("ere_eta", 0.0), ("ere_eta", 1.5),
    ("ere_c_min", 2_000_000), ("gamma", 1.0), ("tau", 0.0), ("hidden_sizes", ()), ("hidden_sizes", (256, 0)),
    ("batch_size", 0), ("her_goals", -1), ("updates_per_step", 0), ("obs_scale_nm", 0.0), ("init_alpha", 0.0),
    ("log_std_bounds", (2.0, -20.0)), ("buffer_size", 0), ("her", "yes"),
    ("reexplore_drop", -0.1), ("reexplore_drop", 1.5), ("reexplore_window", 0), ("reexplore_episodes", 0),
    ("reexplore_forget", "no"), ("action_frame", "tip"), ("action_frame", "target"), ("end_residual_nm", 0.0),
    ("frame_margin", -0.1), ("state_features", "both"), ("deterministic_polyak", -0.1),
    ("deterministic_polyak", 1.5), ("landing_prior", {"piezo_scale": (1.02, 0.0)}),
    ("landing_prior", {"piezo_scale": (1.02, 0.01), "lag_nm": (0.08, -0.01)}), ("landing_prior", [1.02, 0.01]),
])
def test_invalid_config_fails_at_construction_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"SACConfig.{field}"):
        SACConfig(**{field: value})


def test_a_landing_prior_survives_the_config_round_trip_as_the_json_a_run_folder_holds():
    import json

    c = SACConfig(landing_prior={"piezo_scale": (1.02, 0.0115), "lag_nm": (0.08, 0.0173)})
    back = SACConfig.from_dict(json.loads(json.dumps(c.to_dict())))
    assert back == c and back.landing_prior == {"piezo_scale": [1.02, 0.0115], "lag_nm": [0.08, 0.0173]}


def test_c_min_larger_than_buffer_is_refused():
    with pytest.raises(ValueError, match="ere_c_min.*buffer_size"):
        SACConfig(buffer_size=100, ere_c_min=500)


def test_config_dict_round_trip():
    c = SACConfig(hidden_sizes=(32, 16), her=False, target_entropy=-3.0)
    assert SACConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError, match="bogus"):
        SACConfig.from_dict({**c.to_dict(), "bogus": 1})


def test_a_config_of_an_earlier_version_loads_without_its_removed_and_moved_fields():
    from atomlib.agent.sac import REMOVED_FIELDS

    c = SACConfig.recommended()
    old = {**c.to_dict(), **REMOVED_FIELDS, "checkpoint_every": 10, "end_range_nm": 2.0}
    assert SACConfig.from_dict(old) == c
    for name, value in (("acting_polyak", 0.01), ("actor_input", "distance"), ("reexplore_reset_actor", True)):
        with pytest.raises(ValueError, match=f"SACConfig.{name} = .*removed"):
            SACConfig.from_dict({**old, name: value})


def _agent(seed=0, **kw):
    return SACAgent(SACConfig(**{"hidden_sizes": (32, 32), **kw}), seed=seed, end_range_nm=2.0, start_range_nm=0.4)


def _batch(n=64, seed=0):
    rng = np.random.default_rng(seed)
    f = lambda *s: rng.normal(size=s).astype(np.float32)
    return Batch(f(n, 2), f(n, 2), rng.uniform(-1, 1, (n, 6)).astype(np.float32), f(n), f(n, 2),
                 (rng.random(n) < 0.2).astype(np.float32), n)


def test_actions_are_in_the_box_and_deterministic_is_tanh_of_the_mean():
    ag = _agent()
    obs, goal = np.array([0.1, -0.2]), np.array([1.0, 0.5])
    for _ in range(50):
        a = ag.act(obs, goal)
        assert a.shape == (6,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
    det = ag.act(obs, goal, deterministic=True)
    with torch.no_grad():
        mean, _ = ag.actor(torch.from_numpy(ag.state(obs[None], goal[None])))
    np.testing.assert_allclose(det, np.tanh(mean.numpy()[0]), atol=1e-6)  # the numpy snapshot = the torch actor
    assert np.array_equal(det, ag.act(obs, goal, deterministic=True))


def test_input_is_normalised_by_2_nm():
    ag = _agent()
    np.testing.assert_allclose(ag.state(np.array([2.0, -1.0]), np.array([4.0, 0.0])), [1.0, -0.5, 2.0, 0.0])
    rel = _agent(state_features="relative")
    np.testing.assert_allclose(rel.state(np.array([2.0, -1.0]), np.array([4.0, 0.0])), [1.0, 0.5])
    with pytest.raises(ValueError, match="state_features"):
        SACConfig(state_features="absolute")


def test_same_seed_same_agent_different_seed_different_agent():
    a, b, c = _agent(1), _agent(1), _agent(2)
    x = (np.zeros(2), np.ones(2))
    assert np.array_equal(a.act(*x), b.act(*x))
    assert not np.array_equal(a.act(*x, deterministic=True), c.act(*x, deterministic=True))


def test_log_prob_matches_the_tanh_gaussian_density():
    ag = _agent()
    s = torch.from_numpy(ag.state(np.random.default_rng(0).normal(size=(16, 2)), np.ones((16, 2))).astype(np.float32))
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        a, logp = ag.actor.sample(s, g)
        mean, log_std = ag.actor(s)
    base = torch.distributions.Normal(mean.double(), log_std.exp().double())
    u = torch.atanh(a.double().clamp(-1 + 1e-7, 1 - 1e-7))
    ref = (base.log_prob(u) - torch.log1p(-torch.tanh(u) ** 2)).sum(-1)
    ok = a.abs().max(-1).values < 0.999  # away from saturation, where atanh is ill-conditioned
    np.testing.assert_allclose(logp[ok].double().numpy(), ref[ok].numpy(), atol=2e-3)


def test_update_fits_the_critic_and_moves_targets_by_tau():
    ag = _agent(learning_rate=1e-3)
    b = _batch()
    tgt0 = [p.detach().clone() for p in ag.critic_target.parameters()]
    losses = [ag.update(b)["critic_loss"] for _ in range(200)]
    assert losses[-1] < 0.5 * losses[0]
    moved = sum(float((p - q).abs().sum()) for p, q in zip(ag.critic_target.parameters(), tgt0))
    assert moved > 0 and ag.n_updates == 200


def test_alpha_tracks_the_entropy_target():
    ag = _agent(init_alpha=1.0)
    b = _batch()
    for _ in range(30):
        out = ag.update(b)
    # a fresh policy's entropy is far above −6 nats: α must have come down
    assert out["entropy"] > ag.target_entropy and ag.alpha < 1.0
    fixed = _agent(auto_entropy=False, init_alpha=0.3)
    for _ in range(5):
        fixed.update(b)
    assert math.isclose(fixed.alpha, 0.3, rel_tol=1e-6)


def test_state_dict_round_trip_continues_identically():
    a = _agent(seed=3)
    for _ in range(5):
        a.update(_batch())
    b = _agent(seed=99)
    b.load_state_dict(a.state_dict())
    x = (np.array([0.3, 0.1]), np.array([-1.0, 1.2]))
    assert np.array_equal(a.act(*x), b.act(*x))
    ra, rb = a.update(_batch(seed=5)), b.update(_batch(seed=5))
    assert ra == rb
    assert a.alpha == b.alpha


def test_loading_a_mismatched_agent_fails_clearly():
    big = SACAgent(SACConfig(hidden_sizes=(64, 64)), seed=0)
    small = _agent()
    with pytest.raises(ValueError, match="do not match"):
        small.load_state_dict(big.state_dict())
    other = SACAgent(SACConfig(hidden_sizes=(32, 32)), obs_dim=3, seed=0)
    with pytest.raises(ValueError, match="dims"):
        small.load_state_dict(other.state_dict())
    with pytest.raises(TypeError):
        SACAgent({"learning_rate": 1e-3})


@pytest.mark.parametrize("features, frame, per_dim, auto_entropy, landing", [
    ("paper", "env", False, True, False), ("relative", "env", False, False, False),
    ("relative", "aligned", False, True, False), ("relative", "aligned", True, True, False),
    ("relative", "aligned", True, True, True)])
def test_hand_written_update_matches_the_autograd_reference(features, frame, per_dim, auto_entropy, landing):
    from atomlib.agent import sac_reference

    te = (-3.0, -2.0, -4.0, -1.0, -0.5, -0.7) if per_dim else None
    fast, ref = (_agent(seed=7, hidden_sizes=(24, 16), state_features=features, action_frame=frame,
                        frame_margin=0.1 if frame == "aligned" else 0.0, target_entropy_per_dim=te,
                        auto_entropy=auto_entropy, landing_model=landing) for _ in range(2))
    for ag in (fast, ref):
        if landing:  # a model far from the identity, so that a missing or doubled shift would show
            ag.set_geometry({"piezo_scale": 1.1, "lag_nm": 0.15})
        if per_dim:  # distinct coefficients per component, so that a mix-up would show
            ag.log_alpha.copy_(torch.log(torch.tensor([0.3, 0.1, 0.05, 0.2, 0.6, 0.02])))
        for _ in range(3):
            ag.update(_batch(seed=1))  # away from the initialisation, the same steps for both
    b = _batch(n=40, seed=2)
    if frame == "aligned":  # some rows are clipped to the box, so that their zero gradient is checked too
        off, rot = fast.frame.at(b.observation, b.desired_goal)
        _, raw = fast.frame.to_env(np.ones((40, 6), np.float32), off, rot)
        assert (np.abs(raw) > 1).any()
    out_fast, out_ref = fast.update(b), sac_reference.update(ref, b)
    for k in out_fast:
        assert out_fast[k] == pytest.approx(out_ref[k], rel=1e-4, abs=1e-6), k
    pairs = [*zip(fast.actor.parameters(), ref.actor.parameters()), *zip(fast.critic.parameters(),
             ref.critic.parameters()), (fast.log_alpha, ref.log_alpha)]
    for p, q in pairs:  # the same gradients ...
        if p.grad is None:
            assert q.grad is None and not auto_entropy
            continue
        np.testing.assert_allclose(p.grad.numpy(), q.grad.numpy(), rtol=2e-3, atol=2e-5)
    for p, q in [*pairs, *zip(fast.critic_target.parameters(), ref.critic_target.parameters())]:  # ... and step
        np.testing.assert_allclose(p.detach().numpy(), q.detach().numpy(), rtol=1e-5, atol=1e-6)
    assert fast.n_updates == ref.n_updates == 4
    x = (np.array([0.3, 0.1]), np.array([-1.0, 1.2]))
    np.testing.assert_allclose(fast.act(*x, deterministic=True), ref.act(*x, deterministic=True), atol=1e-5)


def test_reexplore_raises_alpha_to_its_initial_value_and_never_lowers_it():
    ag = _agent(init_alpha=0.1)
    with torch.no_grad():
        ag.log_alpha.fill_(math.log(0.005))  # tuned down, as after a long stationary run
    ag.reexplore()
    assert ag.alpha == pytest.approx(0.1) and ag.target_entropy == -6.0
    with torch.no_grad():
        ag.log_alpha.fill_(math.log(0.5))
    ag.reexplore()
    assert ag.alpha == pytest.approx(0.5)


def test_the_aligned_frame_reads_the_tip_end_range_from_the_env():
    from atomlib.agent import Trainer
    from atomlib.env import AtomManipulationEnv

    env = AtomManipulationEnv(tip="tip1", sim_seed=0, fast=True, end_range_nm=3.0)
    tr = Trainer(env, SACConfig(hidden_sizes=(8,), action_frame="aligned"), seed=0)
    obs, goal = np.array([0.1, -0.2]), np.array([1.0, 0.5])
    a = tr.agent.act(obs, goal, deterministic=True)
    end_nm = a[2:4] * 3.0  # env: ±1 = ±3 nm relative to the adatom
    assert np.linalg.norm(end_nm - (goal - obs)) <= 0.5 * math.sqrt(2) + 1e-5  # the target ± end_residual_nm
    with pytest.raises(ValueError, match="end_range_nm"):
        SACAgent(SACConfig(action_frame="aligned"), seed=0)


def test_aligned_frame_turns_start_and_end_offset_with_the_target_direction():
    ag = _agent(action_frame="aligned", end_residual_nm=0.5)
    obs = np.array([0.1, -0.2])
    for ang in (0.3, 1.9, -2.4):
        u = np.array([np.cos(ang), np.sin(ang)])
        goal = obs + 1.2 * u
        a = ag.act(obs, goal, deterministic=True)
        with torch.no_grad():
            m, _ = ag.actor(torch.from_numpy(ag.state(obs[None], goal[None])))
        t = np.tanh(m.numpy()[0])
        R = np.array([[u[0], -u[1]], [u[1], u[0]]])
        np.testing.assert_allclose(a[0:2], np.clip(R @ t[0:2], -1, 1), atol=1e-6)
        np.testing.assert_allclose(a[2:4], (goal - obs) / 2.0 + 0.25 * (R @ t[2:4]), atol=1e-6)
        np.testing.assert_allclose(a[4:], t[4:], atol=1e-6)
    # the critic's view of an env action inverts the frame exactly (unclipped)
    off, rot = ag.frame.at(obs[None], goal[None])
    tt = np.array([[0.2, -0.3, 0.5, -0.7, 0.1, 0.9]], np.float32)
    env, _ = ag.frame.to_env(tt, off, rot)
    np.testing.assert_allclose(ag.frame.to_frame(env, off, rot), tt, atol=1e-6)
    far = ag.act(obs, np.array([2.5, -2.5]), deterministic=True)  # a target beyond the box: clipped
    assert np.all(np.abs(far) <= 1) and far[2] == 1.0 and far[3] == -1.0


def test_the_aligned_frame_reads_the_position_of_an_observation_with_a_context():
    """With a context after the position (ContextWrapper), the frame turns with target − position, not with the
    context; the update runs on such observations and still matches the autograd reference."""
    from atomlib.agent import sac_reference

    obs_dim = 2 + 9
    fast, ref = (SACAgent(SACConfig(hidden_sizes=(16,), action_frame="aligned", frame_margin=0.1), obs_dim=obs_dim,
                          seed=3, end_range_nm=2.0) for _ in range(2))
    pos, goal = np.array([0.1, -0.2], np.float32), np.array([-0.9, 0.6], np.float32)
    rng = np.random.default_rng(0)
    obs = np.concatenate([pos, rng.uniform(-1, 1, 9).astype(np.float32)])
    off, rot = fast.frame.at(pos, goal)
    u = (goal - pos) / np.linalg.norm(goal - pos)
    np.testing.assert_allclose(rot, u, atol=1e-6)  # the target direction from the position alone
    with torch.no_grad():
        m, _ = fast.actor(torch.from_numpy(fast.state(obs[None], goal[None])))
    want = fast.frame.to_env(np.tanh(m.numpy()[0]), off, rot)[0]
    np.testing.assert_allclose(fast.act(obs, goal, deterministic=True), want, atol=1e-6)
    n = 32
    f = lambda *s: rng.normal(size=s).astype(np.float32)
    b = Batch(f(n, obs_dim), f(n, 2), rng.uniform(-1, 1, (n, 6)).astype(np.float32), f(n), f(n, obs_dim),
              (rng.random(n) < 0.2).astype(np.float32), n)
    out_fast, out_ref = fast.update(b), sac_reference.update(ref, b)
    for k in out_fast:
        assert out_fast[k] == pytest.approx(out_ref[k], rel=1e-4, abs=1e-6), k


def test_the_deterministic_policy_is_the_averaged_actors_and_exploration_the_actors():
    rate = 0.25
    ag, plain = _agent(seed=4, deterministic_polyak=rate), _agent(seed=4)
    avg = [p.detach().clone() for p in ag.actor.parameters()]
    for i in range(3):
        ag.update(_batch(seed=i))
        plain.update(_batch(seed=i))
        avg = [(1 - rate) * q + rate * p.detach() for q, p in zip(avg, ag.actor.parameters())]
    for q, p in zip(avg, ag.actor_avg.parameters()):  # the average moved by `rate` after every update
        np.testing.assert_allclose(p.detach().numpy(), q.numpy(), rtol=1e-5, atol=1e-6)
    obs, goal = np.array([0.1, -0.2]), np.array([1.0, 0.5])
    with torch.no_grad():
        m_avg, _ = ag.actor_avg(torch.from_numpy(ag.state(obs[None], goal[None])))
        m, _ = ag.actor(torch.from_numpy(ag.state(obs[None], goal[None])))
    det = ag.act(obs, goal, deterministic=True)
    np.testing.assert_allclose(det, np.tanh(m_avg.numpy()[0]), atol=1e-6)
    assert np.abs(det - np.tanh(m.numpy()[0])).max() > 1e-4  # ... not the actor's own mean, unless asked for
    np.testing.assert_allclose(ag.act(obs, goal, deterministic=True, averaged=False), np.tanh(m.numpy()[0]),
                               atol=1e-6)
    # the average does not change the learning: same seed, same actor and same exploration as without it
    for p, q in zip(ag.actor.parameters(), plain.actor.parameters()):
        assert torch.equal(p, q)
    assert np.array_equal(ag.act(obs, goal), plain.act(obs, goal))
    # a checkpoint keeps the average; one without it (an agent saved without averaging) starts it at the actor
    b = _agent(seed=9, deterministic_polyak=rate)
    b.load_state_dict(ag.state_dict())
    assert np.array_equal(b.act(obs, goal, deterministic=True), det)
    ag.reexplore()  # a re-exploration restarts the average at the actor
    np.testing.assert_allclose(ag.act(obs, goal, deterministic=True), np.tanh(m.numpy()[0]), atol=1e-6)
    b.load_state_dict(plain.state_dict())
    np.testing.assert_allclose(b.act(obs, goal, deterministic=True), plain.act(obs, goal, deterministic=True),
                               atol=1e-6)


def test_the_landing_model_puts_the_tip_end_where_the_adatom_lands_on_the_target():
    """With a fitted piezo scale k and lag ℓ, the actor's tip-end offset is from s + k(|w| + ℓ)ŵ (w = target − s,
    s the tip start): the end from which the simulator's adatom stops on the target; the critic's view inverts it."""
    k, lag = 1.05, 0.09
    ag = _agent(action_frame="aligned", end_residual_nm=0.5, landing_model=True)
    plain = _agent(action_frame="aligned", end_residual_nm=0.5)
    obs, goal = np.array([0.1, -0.2]), np.array([1.2, 0.4])
    assert np.array_equal(ag.act(obs, goal, deterministic=True), plain.act(obs, goal, deterministic=True))
    ag.set_geometry({"piezo_scale": k, "lag_nm": lag, "n_used": 50})
    off, rot = ag.frame_at(obs[None], goal[None])
    for t in (np.zeros(6, np.float32), np.array([0.3, -0.6, 0.2, -0.1, 0.4, -0.9], np.float32)):
        a = ag.frame.to_env(t[None], off, rot)[0][0]
        s, e = a[0:2] * 0.4, a[2:4] * 2.0
        w = (goal - obs) - s
        model_end = s + k * (np.linalg.norm(w) + lag) * w / np.linalg.norm(w)
        c, sn = rot[0]
        R = np.array([[c, -sn], [sn, c]])
        np.testing.assert_allclose(e, model_end + 0.5 * R @ t[2:4], atol=2e-6)
        if not t.any():  # the aim (the simulator's path end less the lag) is the target itself
            v = (e - s) / k
            np.testing.assert_allclose(s + v - lag * v / np.linalg.norm(v), goal - obs, atol=2e-6)
        np.testing.assert_allclose(ag.frame.to_frame(a[None], off, rot)[0], t, atol=2e-6)
        np.testing.assert_allclose(ag.frame.to_frame(torch.from_numpy(a[None]), torch.from_numpy(off),
                                                     torch.from_numpy(rot)).numpy()[0], t, atol=2e-6)
    # k = 1, ℓ = 0 is no model: the end offset is from the target again
    ag.set_geometry({"piezo_scale": 1.0, "lag_nm": 0.0})
    np.testing.assert_allclose(ag.act(obs, goal, deterministic=True), plain.act(obs, goal, deterministic=True),
                               atol=1e-6)
    # the model goes with the agent's state
    ag.set_geometry({"piezo_scale": k, "lag_nm": lag, "n_used": 50})
    other = _agent(seed=3, action_frame="aligned", end_residual_nm=0.5, landing_model=True)
    other.load_state_dict(ag.state_dict())
    assert other.geometry == ag.geometry
    np.testing.assert_array_equal(other.act(obs, goal, deterministic=True), ag.act(obs, goal, deterministic=True))
    with pytest.raises(ValueError, match="no landing model"):
        other.load_state_dict({k_: v for k_, v in ag.state_dict().items() if k_ != "geometry"})
    with pytest.raises(ValueError, match="no landing model"):
        plain.set_geometry({"piezo_scale": k, "lag_nm": lag})


def test_the_landing_model_needs_the_aligned_frame_and_the_tip_start_range():
    with pytest.raises(ValueError, match="landing_model needs action_frame='aligned'"):
        SACConfig(landing_model=True)
    with pytest.raises(ValueError, match="start_range_nm"):
        SACAgent(SACConfig(action_frame="aligned", landing_model=True), seed=0, end_range_nm=2.0)
    with pytest.raises(ValueError, match="SACConfig.landing_model"):
        SACConfig(action_frame="aligned", landing_model=1)
