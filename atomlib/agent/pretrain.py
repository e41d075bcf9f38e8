"""Pretraining one agent across the tip prior, and few-shot fine-tuning from it.

:func:`pretrain` trains one SAC + HER agent (the :class:`~atomlib.agent.train.Trainer`, unchanged) on the fast
simulator while the tip condition changes every ``tip_every`` episodes to the next draw of the prior (domain
randomisation over every parameter of :func:`~atomlib.sim.presets.random_tip`: G₅₀, lag, piezo scale,
direction dependence and its axis, landing spread, hcp weight, side jumps), with the simulator's hazards on
(tip crashes draw a new random tip, pick-ups, spontaneous changes). The agent adapts from recent experience
through :class:`~atomlib.agent.context.ContextWrapper`: the last ``context`` manipulations are part of its
observation. The tips are ``prior:K``, ``prior:K+1``, … (``tip="prior:K"``, default ``prior:0``: a fixed
sequence, so the evaluation's ``prior:1000`` on are never seen by a default run) or fresh draws from the run's
seed (``tip="random"``). The agent places its tip end by a landing model fitted to its own drags on the tip in
use (:data:`PRETRAIN_LANDING`; the tip end is the model's, not learnt from the context): measured, it is what
makes the pretrained agent precise on unseen tips, zero-shot and fine-tuned (docs/investigations/
finetune_precision.md). Zero-shot (no trainer) it aims by the model of the last tip the pretraining fitted;
fine-tuning refits it to the new tip.

:func:`finetune` continues such an agent on one tip (few-shot, online), with its context and its
configuration; :func:`load_pretrained` loads one for evaluation. Both refuse a per-tip agent of ``train`` (its
observation has no context) with an error naming the path.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from atomlib.agent.checkpoint import CheckpointError, load_checkpoint, tensors_to_arrays
from atomlib.agent.context import (
    ContextWrapper,
    adapt_agent,
    check_context_length,
    context_length_of,
    context_width,
)
from atomlib.agent.sac import SACAgent, SACConfig
from atomlib.agent.train import Trainer, load_agent
from atomlib.env import AtomManipulationEnv
from atomlib.sim.presets import PRIOR_PREFIX, check_tip_name, landing_prior, prior_index

__all__ = [
    "FINETUNE",
    "PRETRAIN",
    "PRETRAIN_LANDING",
    "PRETRAIN_LEARNT_END",
    "finetune",
    "load_pretrained",
    "make_context_env",
    "pretrain",
    "pretrain_config",
    "pretrain_schedule",
    "pretrained_policy",
    "tips_seen",
]

PRETRAIN: dict[str, Any] = {
    "episodes": 6000,
    "tip_every": 20,
    "context": 8,
    "tip": "prior:0",
}
"""Defaults of :func:`pretrain` (and of ``python -m atomlib pretrain``): episodes in total, episodes per tip
condition, manipulations in the context, the first tip of the sequence."""

PRETRAIN_LANDING: dict[str, Any] = {
    # the tip end from a landing model (piezo scale and lag) fitted to the agent's own drags on the tip in use,
    # not learnt from the reward and the context: the aim of an agent without it scatters by ~0.1 nm RMS around
    # the target on unseen tips (the tuned policy's: ~0.01), and 50 episodes of fine-tuning do not narrow it
    "landing_model": True,
    # the fit to the episodes since the schedule switched to the tip in use: the whole buffer mixes every tip
    "landing_window": "tip",
    # the actor's offset from the model's end: ±5 pm, the tip end is the model's
    "end_residual_nm": 0.005,
}
"""The part of :data:`PRETRAIN_CONFIG` that makes the pretrained agent place its tip end by a fitted landing model
(docs/investigations/finetune_precision.md: on 23 unseen tips, one seed, zero-shot within 3 pts of the tuned
policy on 21 instead of 10). ``pretrain_config(**PRETRAIN_LEARNT_END)`` is the agent without it, for
comparison."""

PRETRAIN_LEARNT_END: dict[str, Any] = {"landing_model": False, "landing_window": "replay", "end_residual_nm": 0.5}
"""The pretraining configuration before the landing model: the actor learns the tip end from the reward and the
context within ±0.5 nm of the target (the per-tip default)."""

PRETRAIN_CONFIG: dict[str, Any] = {
    # the network input is (position, context, goal): ``relative`` (goal − position) has no room for a context
    "state_features": "paper",
    # a tip switch every few episodes is the point here, not a drop to react to: no re-exploration, no forgetting
    "reexplore_drop": 0.0,
    "reexplore_forget": False,
    **PRETRAIN_LANDING,
}
"""What pretraining changes in :meth:`SACConfig.recommended`, and why."""


FINETUNE: dict[str, Any] = {
    # the pretraining's transitions stay in the buffer (updates on a few new ones alone overfit them: measured,
    # fine-tuning from an empty buffer lost up to 70 pts of success within 50 episodes)
    "keep_replay": True,
    # a landing model (if the agent has one) is fitted to the new tip's drags only, not to the pretraining's, and
    # starts from what the prior the agent was pretrained on says of k and ℓ: 50 episodes' drags alone leave the
    # two traded off against each other, and chains one hop short pull ℓ up (measured over 46 fine-tunings on
    # 23 unseen tips: the model's landing 41.7 -> 19.1 pm RMS off the truth; docs/investigations/finetune_precision.md)
    "config": {"landing_window": "tip", "landing_prior": landing_prior()},
}
"""Defaults of :func:`finetune`: keep the pretrained replay buffer, and what changes in the pretrained config."""


def pretrain_config(**overrides: Any) -> SACConfig:
    """The pretraining configuration: :meth:`SACConfig.recommended` with :data:`PRETRAIN_CONFIG`, then
    ``overrides``."""
    return SACConfig.recommended(**{**PRETRAIN_CONFIG, **overrides})


SCHEDULE_TIPS = 1000
"""Tip conditions in a pretraining schedule: a run covers at most ``SCHEDULE_TIPS × tip_every`` episodes. The
schedule does not depend on the episodes asked for, so a run can be resumed with more (``prior:0`` … ``prior:999``
from the default start: the evaluation's ``prior:1000`` on stay unseen)."""


def pretrain_schedule(tip: str, episodes: int, tip_every: int) -> list[tuple[int, str]]:
    """[(0, tip₀), (tip_every, tip₁), …], :data:`SCHEDULE_TIPS` entries: ``prior:K``, ``prior:K+1``, … for
    ``tip="prior:K"``, ``random`` (a new draw from the simulator's stream) each time for ``tip="random"``;
    ``ValueError`` when ``episodes`` runs past the schedule's end."""
    tip = check_tip_name(tip)
    if not (tip == "random" or tip.startswith(PRIOR_PREFIX)):
        raise ValueError(f"pretraining tip {tip!r}: expected prior:K (the sequence prior:K, prior:K+1, ...) or "
                         "random (fresh draws from the seed)")
    for name, v in (("episodes", episodes), ("tip_every", tip_every)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    if episodes > SCHEDULE_TIPS * tip_every:
        raise ValueError(f"episodes {episodes} run past the pretraining schedule ({SCHEDULE_TIPS} tips of "
                         f"{tip_every} episodes); raise tip_every or pretrain for at most {SCHEDULE_TIPS * tip_every}")
    starts = range(0, SCHEDULE_TIPS * tip_every, tip_every)
    if tip == "random":
        return [(e, "random") for e in starts]
    k0 = prior_index(tip)
    return [(e, f"{PRIOR_PREFIX}{k0 + i}") for i, e in enumerate(starts)]


def make_context_env(tip: str, seed: int, context: int, *, species: str = "ag", fast: bool = True,
                     sim_seed: int | None = None, blind: bool = False) -> ContextWrapper:
    """A simulated env on ``tip`` (``sim_seed``, default ``seed``) with a ``context``-manipulation context
    (``blind``: kept empty, an ablation)."""
    env = AtomManipulationEnv(species=species, tip=tip, sim_seed=seed if sim_seed is None else sim_seed, fast=fast)
    return ContextWrapper(env, context, blind=blind)


def _trainer(env: ContextWrapper, config: SACConfig, seed: int, out_dir, resume: bool, schedule, run_info,
             durable: bool, checkpoint_every: int | None) -> Trainer:
    tr = Trainer(env, config, seed=seed, out_dir=out_dir, resume=resume, tip_schedule=schedule, run_info=run_info,
                 durable=durable, **({} if checkpoint_every is None else {"checkpoint_every": checkpoint_every}))
    adapt_agent(tr.agent)
    return tr


def pretrain(
    out_dir: str | os.PathLike | None,
    *,
    episodes: int = PRETRAIN["episodes"],
    seed: int = 0,
    tip: str = PRETRAIN["tip"],
    tip_every: int = PRETRAIN["tip_every"],
    context: int = PRETRAIN["context"],
    species: str = "ag",
    config: SACConfig | None = None,
    resume: bool = False,
    progress: bool = True,
    durable: bool = True,
    checkpoint_every: int | None = None,
) -> dict[str, Any]:
    """Pretrain one agent across tip conditions of the prior (see the module); returns the trainer's summary
    with the tips it saw.

    ``out_dir`` is a normal run folder (``run.json``, ``checkpoint.pt``, ``log/``): crash-safe, and
    ``resume=True`` continues it exactly (the context is part of the checkpointed env).
    """
    k = check_context_length(context)
    schedule = pretrain_schedule(tip, int(episodes), tip_every)
    config = config if config is not None else pretrain_config()
    env = make_context_env(schedule[0][1], seed, k, species=species)
    info = {"tip": schedule[0][1], "species": species, "fast": True,
            "pretrain": {"tip": check_tip_name(tip), "tip_every": int(tip_every)},
            "context": {"k": k, "obs_dim": context_width(k)}}
    tr = _trainer(env, config, seed, out_dir, resume, schedule, info, durable, checkpoint_every)
    out = tr.run(int(episodes), progress=progress)
    env.close()
    out.update({"seed": seed, "species": species, "context": k, "tip_every": int(tip_every),
                "tips_seen": tips_seen(schedule, tr.episode), "config": config.to_dict()})
    return out


def tips_seen(schedule: Sequence[Sequence[Any]], episodes_done: int) -> list[str]:
    """The tips of a schedule [(episode, tip), …] that started within the first ``episodes_done`` episodes, in
    order (``prior:K`` by K)."""
    names = {str(t) for e, t in schedule if int(e) < episodes_done}
    return sorted(names, key=lambda n: (prior_index(n), "") if n.startswith(PRIOR_PREFIX) else (-1, n))


def pretrained_run(path: str | os.PathLike, what: str = "--init") -> dict[str, Any]:
    """The run parameters of a pretrained agent's checkpoint (file or run folder), its ``context`` checked;
    ``CheckpointError`` naming ``path`` for a missing checkpoint or a per-tip agent (no context)."""
    ck = load_checkpoint(path)
    run = ck.get("run", {}) if isinstance(ck.get("run"), dict) else {}
    dims = ck.get("agent", {}).get("dims")
    ctx = run.get("context")
    if not isinstance(ctx, dict) or "k" not in ctx:
        raise CheckpointError(f"{what} {str(path)!r}: its agent sees (observation, goal, action) widths {dims}, "
                              "without a context of recent manipulations (a per-tip agent of `train`?); give a "
                              "run folder or checkpoint written by `python -m atomlib pretrain`")
    k = check_context_length(ctx["k"])
    if dims is None or int(dims[0]) != context_width(k):
        raise CheckpointError(f"{what} {str(path)!r}: its agent's observation width {dims and dims[0]} does not "
                              f"match its context of {k} manipulations (expected {context_width(k)})")
    return {**run, "context_k": k, "episodes_done": int(ck["episodes_done"])}


def load_pretrained(path: str | os.PathLike) -> tuple[SACAgent, dict[str, Any]]:
    """The pretrained agent of ``path`` (adapted to its context, :func:`~atomlib.agent.context.adapt_agent`)
    and its run parameters (``context_k`` among them)."""
    run = pretrained_run(path, "pretrained agent")
    agent, _ = load_agent(path)
    return adapt_agent(agent), run


def pretrained_policy(agent: SACAgent, *, guard: bool = True, online_landing: bool = True) -> Any:
    """The pretrained (or fine-tuned) ``agent``'s deterministic policy as evaluations and builds use it: with
    ``guard``, its bias capped below an excitation threshold identified from the tip's own manipulations
    (:class:`~atomlib.agent.excitation.GuardedPolicy`; measured, it is what keeps a context agent below a
    threshold tip's V_exc, which the agent alone reacts to for one manipulation only); with ``online_landing``
    (an agent with a landing model), its landing model refitted after every manipulation to the tip's drags
    (:class:`~atomlib.agent.online_landing.OnlineLandingModel`, the prior the agent's config names or
    fine-tuning's), starting from the prior's mean for a pretrained agent and from its own model for one
    fine-tuned with a prior (its fine-tuning's posterior for the tip). Measured zero-shot on 23 unseen tips, 1000
    episodes each: the mean error within 2 pm of the tuned policy's on 21 tips against 13 with the last
    pretraining tip's model, the nearest-site rate within 2 pts on 20 against 10. It changes the agent's landing
    model in place. Each call makes a fresh guard and model: one per tip met."""
    from atomlib.agent.excitation import GuardedPolicy
    from atomlib.agent.online_landing import OnlineLandingModel

    pi = agent.policy(deterministic=True)
    landing = None
    if online_landing and agent.config.landing_model:
        # an agent fine-tuned with a prior holds the posterior for its tip: the online fit goes on from it;
        # a pretrained one holds the last pretraining tip's model, no better than any other tip's: the prior's mean
        own = agent.config.landing_prior is not None and agent.geometry is not None
        landing = OnlineLandingModel(agent, agent.config.landing_prior or FINETUNE["config"]["landing_prior"],
                                     centre=agent.geometry if own else None)
    if not guard and landing is None:
        return pi
    k = context_length_of(agent.obs_dim, agent.goal_dim)
    return GuardedPolicy(pi, k, position_dim=agent.goal_dim, landing=landing, cap=guard)


def finetune(
    init: str | os.PathLike,
    out_dir: str | os.PathLike | None,
    *,
    tip: str,
    episodes: int,
    seed: int = 0,
    species: str = "ag",
    fast: bool = True,
    tip_schedule: str | Sequence[tuple[int, str]] | None = None,
    resume: bool = False,
    progress: bool = True,
    durable: bool = True,
    checkpoint_every: int | None = None,
    keep_replay: bool = FINETUNE["keep_replay"],
    config_overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train the pretrained agent of ``init`` on ``tip`` for ``episodes`` episodes in total (few-shot
    fine-tuning): its context length, its weights, optimiser state (learning rate included) and α, its
    configuration with :data:`FINETUNE` ``["config"]`` and ``config_overrides`` applied, and (``keep_replay``)
    its replay buffer, to which the new tip's transitions are added. ``resume=True`` continues ``out_dir`` from
    its own checkpoint (``init`` must be the same)."""
    run = pretrained_run(init)
    k = run["context_k"]
    ck = load_checkpoint(init)
    try:
        config = SACConfig.from_dict({**ck["config"], **FINETUNE["config"], **(config_overrides or {})})
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"--init {str(init)!r}: its config cannot be fine-tuned: {exc}") from None
    env = make_context_env(check_tip_name(tip), seed, k, species=species, fast=fast)
    info = {"tip": tip, "species": species, "fast": bool(fast),
            "init": {"path": str(Path(init).resolve()), "episodes_done": run["episodes_done"],
                     "keep_replay": bool(keep_replay)},
            "context": {"k": k, "obs_dim": context_width(k)}}
    tr = _trainer(env, config, seed, out_dir, resume, tip_schedule, info, durable, checkpoint_every)
    if tr.episode == 0:  # a fresh run (not a resumed one): start from the pretrained agent
        try:
            tr.agent.load_state_dict(ck["agent"])
            if keep_replay:
                tr.buffer.load_state_dict(tensors_to_arrays(ck["replay"]))
        except (KeyError, ValueError) as exc:
            raise CheckpointError(f"--init {str(init)!r} does not fit this env's agent: {exc}") from None
    out = tr.run(int(episodes), progress=progress)
    env.close()
    out.update({"seed": seed, "species": species, "fast": bool(fast), "init": str(init), "context": k,
                "init_episodes": run["episodes_done"]})
    return out
