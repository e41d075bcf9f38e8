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
    ("log_std_bounds", (2.0, -20.0)), ("checkpoint_every", 0), ("buffer_size", 0), ("her", "yes"),
    ("reexplore_drop", -0.1), ("reexplore_drop", 1.5), ("reexplore_window", 0), ("reexplore_episodes", 0),
    ("reexplore_target_entropy", float("nan")), ("reexplore_ere", "yes"),
    ("reexplore_reset_actor", 1), ("reexplore_forget", "no"), ("reexplore_updates_per_step", 0),
    ("action_frame", "tip"), ("end_residual_nm", 0.0), ("end_range_nm", float("inf")), ("frame_margin", -0.1),
    ("smooth_reg", -1.0), ("smooth_sigma_nm", 0.0), ("actor_input", "goal"),
])
def test_invalid_config_fails_at_construction_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"SACConfig.{field}"):
        SACConfig(**{field: value})


def test_c_min_larger_than_buffer_is_refused():
    with pytest.raises(ValueError, match="ere_c_min.*buffer_size"):
        SACConfig(buffer_size=100, ere_c_min=500)


def test_config_dict_round_trip():
    c = SACConfig(hidden_sizes=(32, 16), her=False, target_entropy=-3.0)
    assert SACConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError, match="bogus"):
        SACConfig.from_dict({**c.to_dict(), "bogus": 1})


def _agent(seed=0, **kw):
    return SACAgent(SACConfig(**{"hidden_sizes": (32, 32), **kw}), seed=seed)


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
    both = _agent(state_features="both")
    assert both.state_dim == 6 and both.act(np.zeros(2), np.ones(2)).shape == (6,)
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


@pytest.mark.parametrize("features, mean_reg, frame, per_dim", [
    ("paper", 0.0, "env", False), ("relative", 0.0, "env", False), ("relative", 0.05, "env", False),
    ("relative", 0.0, "target", False), ("relative", 0.0, "aligned", False), ("relative", 0.0, "aligned", True),
    ("relative", 0.0, "aligned", "smooth"), ("relative", 0.0, "aligned", "distance")])
def test_hand_written_gradients_match_autograd(features, mean_reg, frame, per_dim):
    smooth = 0.7 if per_dim in ("smooth", "distance") else 0.0
    actor_input = "distance" if per_dim == "distance" else "state"
    per_dim = bool(per_dim)
    import copy

    margin = 0.1 if frame == "aligned" else 0.0
    te = (-3.0, -2.0, -4.0, -1.0, -0.5, -0.7) if per_dim else None
    ag = _agent(seed=7, hidden_sizes=(24, 16), state_features=features, mean_reg=mean_reg, action_frame=frame,
                frame_margin=margin, target_entropy_per_dim=te, smooth_reg=smooth, actor_input=actor_input)
    if per_dim:  # distinct coefficients per component, so that a mix-up would show
        ag.log_alpha = torch.log(torch.tensor([0.3, 0.1, 0.05, 0.2, 0.6, 0.02]))
    for _ in range(3):
        ag.update(_batch(seed=1))  # away from the initialisation
    b = _batch(n=40, seed=2)
    gen_state = ag.torch_gen.get_state()
    actor, critic, target = (copy.deepcopy(m) for m in (ag.actor, ag.critic, ag.critic_target))
    for m in (actor, critic):
        m.requires_grad_(True)
    alpha = ag.log_alpha.exp().clone()
    got = []

    def capture(layers, grads):
        got.append([g.clone() for pair in grads for g in pair])

    ag._set_grads = capture
    ag.update(b)
    # the same losses through autograd, with the same noise draws
    B = len(b.reward)
    s = torch.from_numpy(ag.state(b.observation, b.desired_goal))
    s2 = torch.from_numpy(ag.state(b.next_observation, b.desired_goal))
    g = torch.Generator().set_state(gen_state)
    if actor_input == "state":
        x, x2 = s, s2
    else:  # the actor sees |target - adatom| / 2 nm only
        x = torch.from_numpy(np.linalg.norm(b.desired_goal - b.observation, axis=1, keepdims=True) / 2.0)
        x2 = torch.from_numpy(np.linalg.norm(b.desired_goal - b.next_observation, axis=1, keepdims=True) / 2.0)
        assert x.shape == (B, 1) and ag.actor_dim == 1
    mean, log_std = actor(torch.cat([x, x2]))
    eps = torch.randn(mean.shape, generator=g)
    s_near = x + 0.05 * torch.randn(x.shape, generator=g)  # smooth_sigma_nm 0.1 / obs_scale_nm 2
    u = mean + log_std.exp() * eps
    squashed = torch.tanh(u)
    logp_dim = torch.distributions.Normal(mean, log_std.exp()).log_prob(u) - torch.log1p(-squashed.pow(2) + 1e-12)
    logp = (logp_dim * alpha).sum(-1) if per_dim else alpha * logp_dim.sum(-1)  # the entropy bonus α log π
    act, a = squashed, torch.from_numpy(b.action)
    if frame != "env":
        # an independent reference: explicit 2x2 matrices per row, env = clamp(off + M t), critic sees M^-1 (env - off)
        def mats(o, gl):
            d = torch.from_numpy(gl - o)
            n = d.norm(dim=1, keepdim=True)
            u = d / n if frame == "aligned" else torch.tensor([[1.0, 0.0]]).expand(len(d), 2)
            R = torch.stack([torch.stack([u[:, 0], -u[:, 1]], 1), torch.stack([u[:, 1], u[:, 0]], 1)], 1)
            M = torch.zeros(len(d), 6, 6)
            M[:, 0:2, 0:2], M[:, 2:4, 2:4] = (1 + margin) * R, 0.25 * R
            M[:, 4, 4] = M[:, 5, 5] = 1 + margin
            off = torch.zeros(len(d), 6)
            off[:, 2:4] = d / 2.0
            return M, off
        M1, off1 = mats(b.observation, b.desired_goal)
        M2, off2 = mats(b.next_observation, b.desired_goal)
        M, off = torch.cat([M1, M2]), torch.cat([off1, off2])
        raw = off + (M @ squashed.unsqueeze(-1)).squeeze(-1)
        assert (raw.abs() > 1).any()  # the clipped rows' gradient is checked too
        act = torch.linalg.solve(M, (raw.clamp(-1, 1) - off).unsqueeze(-1)).squeeze(-1)
        a = torch.linalg.solve(M1, (a - off1).unsqueeze(-1)).squeeze(-1)
    with torch.no_grad():
        y = torch.from_numpy(b.reward) + 0.9 * (1 - torch.from_numpy(b.terminated)) * (
            target(s2, act[B:]).min(0).values - logp[B:])
    critic_loss = (critic(s, a) - y).pow(2).mean(1).sum()
    actor_loss = (logp[:B] - critic(s, act[:B]).min(0).values).mean()
    actor_loss = actor_loss + mean_reg * mean[:B].pow(2).sum(-1).mean()
    if smooth:
        actor_loss = actor_loss + smooth * (mean[:B] - actor(s_near)[0]).pow(2).sum(-1).mean()
    ref_c = torch.autograd.grad(critic_loss, list(critic.parameters()))
    ref_a = torch.autograd.grad(actor_loss, list(actor.parameters()))
    for mine, ref in ((got[0], ref_c), (got[1], ref_a)):  # critic, then actor
        assert len(mine) == len(ref)
        for m, r in zip(mine, ref):
            np.testing.assert_allclose(m.numpy(), r.numpy(), rtol=2e-3, atol=2e-5)


def test_reexplore_raises_the_entropy_target_and_alpha_then_restores_the_target():
    c = SACConfig(hidden_sizes=(8,), init_alpha=0.1, target_entropy=-18.0, reexplore_target_entropy=-6.0)
    ag = SACAgent(c, seed=0)
    with torch.no_grad():
        ag.log_alpha.fill_(math.log(0.005))  # tuned down, as after a long stationary run
    ag.reexplore(True)
    assert ag.target_entropy == -6.0 and ag.alpha == pytest.approx(0.1)
    st = ag.state_dict()
    ag2 = SACAgent(c, seed=1)
    ag2.load_state_dict(st)
    assert ag2.target_entropy == -6.0  # a resumed run keeps re-exploring
    ag.reexplore(False)
    assert ag.target_entropy == -18.0 and ag.alpha == pytest.approx(0.1)  # α is left to its loss
    with torch.no_grad():
        ag.log_alpha.fill_(math.log(0.5))
    ag.reexplore(True)
    assert ag.alpha == pytest.approx(0.5)  # never lowered


def test_reset_actor_reinitialises_the_actor_and_its_adam_moments_only():
    c = SACConfig(hidden_sizes=(16,), reexplore_reset_actor=True)
    ag = SACAgent(c, seed=0)
    rng = np.random.default_rng(0)
    n = 32
    batch = Batch(rng.normal(size=(n, 2)).astype(np.float32), rng.normal(size=(n, 2)).astype(np.float32),
                  rng.uniform(-1, 1, (n, 6)).astype(np.float32), rng.normal(size=n).astype(np.float32),
                  rng.normal(size=(n, 2)).astype(np.float32), np.zeros(n, np.float32), n)
    for _ in range(3):
        ag.update(batch)
    actor_before = [p.clone() for p in ag.actor.parameters()]
    critic_before = [p.clone() for p in ag.critic.parameters()]
    a_before = ag.act(np.zeros(2), np.ones(2), deterministic=True)
    ag.reexplore(True)
    assert all(not torch.equal(p, q) for p, q in zip(ag.actor.parameters(), actor_before))
    assert all(torch.equal(p, q) for p, q in zip(ag.critic.parameters(), critic_before))
    assert all(p not in ag.optimizer.state for p in ag.actor.parameters())
    assert all(p in ag.optimizer.state for p in ag.critic.parameters())
    assert not np.allclose(ag.act(np.zeros(2), np.ones(2), deterministic=True), a_before)  # the snapshot follows
    ag.update(batch)  # Adam starts the actor's moments afresh
    assert all(p in ag.optimizer.state for p in ag.actor.parameters())


def test_target_frame_puts_the_tip_end_on_the_target_plus_a_bounded_offset():
    ag = _agent(action_frame="target", end_residual_nm=0.5)
    obs, goal = np.array([0.1, -0.2]), np.array([1.0, 0.5])
    for _ in range(50):
        a = ag.act(obs, goal)
        assert np.all(np.abs(a) <= 1)
        end_nm = a[2:4] * 2.0  # env: ±1 = ±2 nm relative to the adatom
        assert np.all(np.abs(end_nm - (goal - obs)) <= 0.5 + 1e-5)
    det = ag.act(obs, goal, deterministic=True)
    with torch.no_grad():
        mean, _ = ag.actor(torch.from_numpy(ag.state(obs[None], goal[None])))
    t = np.tanh(mean.numpy()[0])
    np.testing.assert_allclose(det[[0, 1, 4, 5]], t[[0, 1, 4, 5]], atol=1e-6)
    np.testing.assert_allclose(det[2:4], (goal - obs) / 2.0 + 0.25 * t[2:4], atol=1e-6)
    # a target beyond the box: the action is clipped, never outside [-1, 1]
    far = ag.act(obs, np.array([2.5, -2.5]), deterministic=True)
    assert far[2] == 1.0 and far[3] == -1.0


def test_target_frame_refuses_an_env_with_another_tip_end_range():
    from atomlib.agent import Trainer
    from atomlib.env import AtomManipulationEnv

    env = AtomManipulationEnv(tip="tip1", sim_seed=0, fast=True, end_range_nm=3.0)
    with pytest.raises(ValueError, match="end_range_nm"):
        Trainer(env, SACConfig(hidden_sizes=(8,), action_frame="target"), seed=0)
    Trainer(env, SACConfig(hidden_sizes=(8,), action_frame="target", end_range_nm=3.0), seed=0)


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
    off, rot = ag.frame(obs[None], goal[None])
    tt = np.array([[0.2, -0.3, 0.5, -0.7, 0.1, 0.9]], np.float32)
    env, _ = ag._apply_frame(tt, off, rot)
    np.testing.assert_allclose(ag._unapply_frame(env, off, rot), tt, atol=1e-6)
