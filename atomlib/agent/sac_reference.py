"""One SAC update written with autograd, top to bottom: the specification of :meth:`SACAgent.update`.

:meth:`atomlib.agent.sac.SACAgent.update` computes the same step with hand-written gradients, which is faster on
a CPU at these network sizes (``benchmarks/bench_update.py``); the tests check that the two give the same
gradients and the same parameters after an update. Read this one to see what the agent does.

The losses are SAC's (Haarnoja et al. 2018, v2 with automatic entropy; CleanRL's ``sac_continuous_action.py``
and Stable-Baselines3's ``SAC.train`` are the same algorithm), with two differences from those two:

* all three losses are computed from the pre-update parameters and stepped together (SAC's reference
  implementation, softlearning), where CleanRL and SB3 step the critic before computing the actor's loss;
* with ``action_frame="aligned"`` the actor's tanh output is mapped to the env's action and clipped to the box
  (:mod:`atomlib.agent.frame`), and the critic sees every action mapped back into the frame of the goal.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = ["update"]


def update(agent: Any, batch: Any) -> dict[str, float]:
    """One SAC gradient step of ``agent`` (a :class:`~atomlib.agent.sac.SACAgent`) on ``batch`` (a
    :class:`~atomlib.agent.replay.Batch`), through autograd; draws the same noise from ``agent.torch_gen``."""
    c, actor, critic, target = agent.config, agent.actor, agent.critic, agent.critic_target
    B = len(batch.reward)
    s, s2, a, r, done = agent.batch_tensors(batch)
    actor_params, critic_params = list(actor.parameters()), list(critic.parameters())
    for p in (*actor_params, *critic_params, agent.log_alpha):
        p.requires_grad_(True)
    alpha = agent.log_alpha.exp().detach()

    # The squashed Gaussian policy at s and s' (one pass, one noise draw), reparameterised: a = tanh(μ + σ ε).
    mean, log_std = actor(torch.cat([s, s2]))
    eps = torch.randn(mean.shape, generator=agent.torch_gen, dtype=mean.dtype)
    u = mean + log_std.exp() * eps
    pi = torch.tanh(u)
    # log π per component: the Gaussian's, minus log(1 − tanh²u) = 2(log 2 − u − softplus(−2u)) (SB3's form)
    logp_dim = (-0.5 * eps.pow(2) - log_std - 0.5 * np.log(2 * np.pi)
                - 2.0 * (np.log(2.0) - u - torch.nn.functional.softplus(-2.0 * u)))
    bonus = (logp_dim * alpha).sum(-1) if agent.per_dim_alpha else alpha * logp_dim.sum(-1)  # α log π

    # The actions as the critic sees them: in the frame of the goal, the policy's clipped as the env would.
    a_pi = pi
    if agent.frame is not None:
        f = agent.frame
        off, rot = (torch.from_numpy(np.concatenate(z)) for z in zip(
            agent.frame_at(batch.observation, batch.desired_goal),
            agent.frame_at(batch.next_observation, batch.desired_goal)))
        a = f.to_frame(a, off[:B], rot[:B])
        a_pi = f.to_frame(f.to_env(pi, off, rot)[0], off, rot)

    # Critic loss: Σ over both heads of mean (Q(s, a) − y)², y from the target critics and the policy at s'.
    with torch.no_grad():
        y = r + c.gamma * (1.0 - done) * (target(s2, a_pi[B:]).min(0).values - bonus[B:])
    critic_loss = (critic(s, a) - y).pow(2).mean(1).sum()
    # Actor loss: mean(α log π(ã|s) − min_h Q_h(s, ã)) (through the critics, but only the actor's gradient is kept).
    actor_loss = (bonus[:B] - critic(s, a_pi[:B]).min(0).values).mean()
    # α loss: −mean(log α · (log π + H̄)), per component with target_entropy_per_dim.
    logp_pi = logp_dim[:B].detach() if agent.per_dim_alpha else logp_dim[:B].sum(-1).detach()
    alpha_loss = -(agent.log_alpha * (logp_pi + agent.target_entropy)).mean(0).sum()

    agent.optimizer.zero_grad(set_to_none=True)
    critic_loss.backward(inputs=critic_params)
    actor_loss.backward(inputs=actor_params)
    if c.auto_entropy:
        alpha_loss.backward(inputs=[agent.log_alpha])
    agent.optimizer.step()
    with torch.no_grad():  # the target critics follow by Polyak averaging
        for p_t, p in zip(target.parameters(), critic_params, strict=True):
            p_t.lerp_(p, c.tau)
    for p in (*actor_params, *critic_params, agent.log_alpha):
        p.requires_grad_(False)
    agent.n_updates += 1
    agent.refresh_policy()
    return {"critic_loss": float(critic_loss.detach()), "actor_loss": float(actor_loss.detach()), "alpha": agent.alpha,
            "entropy": float(-logp_dim[:B].detach().sum(-1).mean())}
