"""Soft actor-critic (Haarnoja et al. 2018) with the paper's Table 1, readable top to bottom.

The one configuration of the agent is :class:`SACConfig` (SAC, HER, ERE and the training loop's settings, each
default written once: the paper's); :meth:`SACConfig.recommended` applies atomlib's measured improvements
(:data:`RECOMMENDED`). :class:`SACAgent` holds the networks, the Adam optimiser, log α and the agent's random
generators; :meth:`SACAgent.update` is one gradient step on a minibatch from
:class:`~atomlib.agent.replay.ReplayBuffer`. :mod:`atomlib.agent.sac_reference` is the same update written with
autograd, the specification this one is tested against.

The agent's input is, by default, the paper's 4-D state (adatom x, y and target x, y, nm relative to the
episode's start); ``state_features="relative"`` uses target − adatom instead. Either is divided by 2 nm, as the
paper's code did, so that the inputs are of order one.

Speed (a method developer runs thousands of episodes, on a CPU): the twin critics are one batched module (one
matmul per layer for both), the gradients of these small ReLU MLPs are written out by hand instead of recording
an autograd graph per update (``benchmarks/bench_update.py`` measures the difference), Adam is the fused kernel,
the target networks move with one ``torch._foreach_lerp_``, and action selection runs the actor in numpy on a
weight snapshot (a 1-row torch forward costs more in dispatch than in arithmetic).
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np
import torch
from torch import nn

from atomlib.agent.frame import AlignedFrame
from atomlib.agent.networks import LOG2, Actor, TwinQ, mlp_backward, mlp_forward

__all__ = ["RECOMMENDED", "REMOVED_FIELDS", "SACAgent", "SACConfig"]


@dataclass(frozen=True)
class SACConfig:
    """Every hyper-parameter of the agent and its training loop.

    The field defaults are the paper's configuration (Table 1, the Methods' HER and ERE, SAC's reference values
    where the paper is silent): ``SACConfig()`` is the paper's agent. :meth:`recommended` is atomlib's improved
    configuration, :data:`RECOMMENDED` lists its changes and why.
    """

    learning_rate: float = 3e-4
    """Adam learning rate of actor, critics and α (Table 1)."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layer widths of actor and critics, ReLU between them (Table 1: 2 × 256)."""
    batch_size: int = 64
    """Transitions sampled per update, before HER adds its relabelled ones (Table 1)."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity, transitions (Table 1)."""
    gamma: float = 0.9
    """Discount γ (Table 1)."""
    tau: float = 0.005
    """Target smoothing coefficient τ (Table 1)."""
    auto_entropy: bool = True
    """Tune the entropy coefficient α automatically (SAC v2); False keeps α = ``init_alpha``."""
    init_alpha: float = 1.0
    """Initial entropy coefficient α (SAC's reference implementation)."""
    target_entropy: float | None = None
    """Entropy target of the automatic tuning, nats; None means −(action dimensions) (SAC's heuristic)."""
    target_entropy_per_dim: tuple[float, ...] | None = None
    """One entropy coefficient α per action component, each tuned to its own target (nats, one per component;
    overrides ``target_entropy``); None: one α for the policy's total entropy (SAC). With one α, a component that
    does not matter under the current tip (bias and conductance under tip2) gets no exploration once α is small,
    so after a tip change the critic has no data on it; its own target keeps it explored."""
    log_std_bounds: tuple[float, float] = (-20.0, 2.0)
    """Clamp of the actor's log standard deviation (SAC's reference implementation)."""
    her: bool = True
    """Hindsight Experience Replay, 'future' strategy (Methods)."""
    her_goals: int = 3
    """Most relabelled goals per sampled transition, each added to the minibatch (Methods: up to three)."""
    ere: bool = True
    """Emphasizing Recent Experience sampling (Methods); False samples uniformly from the whole buffer."""
    ere_eta: float = 0.994
    """ERE's η in c_k = max(N·η^(k·1000/K), c_min) (Methods)."""
    ere_c_min: int = 500
    """ERE's c_min, the smallest window, transitions (Methods)."""
    updates_per_step: int = 1
    """Rounds of the paper's K = (episode length) updates after each episode (Methods: one round)."""
    learning_starts: int = 0
    """Transitions stored before the first update (0: update from the first episode on, as the paper)."""
    obs_scale_nm: float = 2.0
    """The network input is the state in nm divided by this (the paper's code: 2 nm)."""
    state_features: str = "paper"
    """Network input: ``paper`` = (observation, desired goal), the paper's 4-D state; ``relative`` = desired goal −
    observation (the task is translation invariant)."""
    reexplore_drop: float = 0.0
    """Re-explore when the success rate of the last ``reexplore_window`` episodes falls more than this below the
    best such rate since the last re-exploration (0 disables; see :mod:`atomlib.agent.reexplore`). A reaction to
    a performance drop read from the success alone (a tip change is the case it is meant for): an entropy bonus
    tuned down to a near-deterministic policy leaves the action components that did not matter under the old tip
    wherever they drifted, and little moves them again; a re-exploration raises α to at least ``init_alpha``."""
    reexplore_window: int = 50
    """Episodes of the rolling success that :attr:`reexplore_drop` watches."""
    reexplore_episodes: int = 150
    """How long a re-exploration lasts, episodes (no new one starts within it)."""
    reexplore_forget: bool = False
    """From a re-exploration on, sample only the transitions stored since the watched window began (those of the
    old conditions contradict the new ones: the state does not say which tip made them)."""
    settled_lr_scale: float = 1.0
    """Once the success rate of the last ``reexplore_window`` episodes reaches ``settled_success``, the Adam
    learning rate of actor, critics and α is multiplied by this, until the next re-exploration restores it (1
    keeps it constant, the paper; :mod:`atomlib.agent.reexplore`). A learnt, near-deterministic policy follows
    every step the critic takes: at the rate that learnt it fast, the updates keep moving it off what it learnt."""
    settled_success: float = 0.9
    """Success rate over the last ``reexplore_window`` episodes from which ``settled_lr_scale`` applies."""
    action_frame: str = "env"
    """Coordinates of the actor's tanh outputs (and of the critic's action input). ``env``: the env's normalised
    action itself (the paper). ``aligned``: the tip end is an offset from the target within ±``end_residual_nm``,
    tip start and offset along and across the adatom → target direction (:mod:`atomlib.agent.frame`). The replay
    buffer stores the env's action, and the critic sees it mapped back into the frame of the (possibly
    relabelled) goal, so HER needs no change. The entropy is the actor's own."""
    end_residual_nm: float = 0.5
    """Half-range of the tip end's offset from the target, nm, with ``action_frame="aligned"``."""
    frame_margin: float = 0.0
    """With ``action_frame="aligned"``: the actor's range for the tip start, bias and conductance is the env's
    widened by this fraction and then clipped to the box, so that the policy can sit exactly on a limit (a tanh
    mean never reaches ±1; tip3 needs bias and conductance at their maxima)."""

    landing_model: bool = False
    """Online system identification, with ``action_frame="aligned"``: after each episode the trainer fits the tip's
    piezo scale k and the adatom's lag ℓ (moved = travel/k − ℓ along the tip path) to the agent's own
    manipulations in the replay window (those where the adatom followed the tip), as the tuned policy's
    :func:`~atomlib.policies.fit_tip_geometry` does with its probe drags, and the actor's tip-end offset is from
    the end that this model says lands the adatom on the target (:mod:`atomlib.agent.frame`). The critic's Q is
    nearly flat over the last few tens of pm of the aim, so an aim learnt from the reward alone scatters by
    ~0.025 nm from one target direction to the next; the regression reads the aim from every manipulation's
    outcome. The actor's offset from the model's end still spans ±``end_residual_nm``; a learnt offset scatters
    as the aim did (``benchmarks/bench_aim.py``, tip1: the aim's RMS error 0.027 nm with ±0.1 nm, 0.015 with
    ±0.02, 0.010 with ±0.005, the tuned policy's 0.010), so pair it with a small one (0.005 nm: the tip end is
    then the model's, and the actor learns the tip start, bias and conductance)."""

    landing_window: str = "replay"
    """Which manipulations the landing model is fitted to. ``replay``: those of the window the updates sample.
    ``tip``: those of this run's trailing episodes on the tip in use (by the simulator's tip name): in pretraining
    the episodes since the schedule switched to it, in fine-tuning those since fine-tuning began (the pretrained
    buffer holds every tip of the prior: a model fitted to all of them is their mean, not this tip's)."""
    landing_prior: dict[str, tuple[float, float]] | None = None
    """With ``landing_model``: what is known of k and ℓ before the tip's first drag,
    ``{"piezo_scale": [mean, sd], "lag_nm": [mean, sd]}`` (the range of tips the agent is meant for; the
    simulator's prior: :func:`atomlib.sim.presets.landing_prior`). The model is then the posterior mean given the
    prior and the drags (:func:`atomlib.policies.fit_drag_geometry`), from the first drag on; None: the drags
    alone, from 20 followed ones on. Fine-tuning's ~50 episodes leave k and ℓ traded off against each other
    without it."""
    recent_share: float = 0.0
    """Share of each batch's stored transitions drawn from this run's trailing episodes on the tip in use (the
    ``tip`` window of ``landing_window``), the rest from the whole window as before (0: off). In fine-tuning, 50
    episodes are ~1 % of a pretrained buffer: without it they are ~1 % of every batch too."""

    deterministic_polyak: float = 0.0
    """The deterministic policy (tanh of the mean: evaluation, the mean actions of Fig. S5) is that of an
    exponential moving average of the actor's weights, moved by this fraction towards the actor after every
    update (0: the actor itself, as SAC). Exploration always uses the actor. Against the jitter that stochastic
    gradient steps on the landing's random outcomes leave in the actor's mean."""

    def __post_init__(self) -> None:
        def bad(name: str, allowed: str) -> ValueError:
            return ValueError(f"SACConfig.{name} must be {allowed}, got {getattr(self, name)!r}")

        def finite(v: Any) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        def pos_int(v: Any) -> bool:
            return isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1

        if not (finite(self.learning_rate) and self.learning_rate > 0):
            raise bad("learning_rate", "a finite number > 0")
        hs = tuple(self.hidden_sizes)
        if len(hs) < 1 or not all(pos_int(h) for h in hs):
            raise bad("hidden_sizes", "a non-empty sequence of positive integers")
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in hs))
        for name in ("batch_size", "buffer_size", "ere_c_min", "updates_per_step", "reexplore_window",
                     "reexplore_episodes"):
            if not pos_int(getattr(self, name)):
                raise bad(name, "a positive integer")
        if not (isinstance(self.her_goals, (int, np.integer)) and not isinstance(self.her_goals, bool) and self.her_goals >= 0):
            raise bad("her_goals", "an integer >= 0")
        if not (isinstance(self.learning_starts, (int, np.integer)) and self.learning_starts >= 0):
            raise bad("learning_starts", "an integer >= 0")
        if not (finite(self.gamma) and 0.0 <= self.gamma < 1.0):
            raise bad("gamma", "in [0, 1)")
        if not (finite(self.tau) and 0.0 < self.tau <= 1.0):
            raise bad("tau", "in (0, 1]")
        if not (finite(self.init_alpha) and self.init_alpha > 0):
            raise bad("init_alpha", "a finite number > 0")
        if self.target_entropy is not None and not finite(self.target_entropy):
            raise bad("target_entropy", "None or a finite number")
        if self.target_entropy_per_dim is not None:
            te = tuple(self.target_entropy_per_dim)
            if not te or not all(finite(v) for v in te):
                raise bad("target_entropy_per_dim", "None or a non-empty sequence of finite numbers (nats)")
            object.__setattr__(self, "target_entropy_per_dim", tuple(float(v) for v in te))
        lo, hi = self.log_std_bounds
        if not (finite(lo) and finite(hi) and lo < hi):
            raise bad("log_std_bounds", "(low, high) with low < high, both finite")
        object.__setattr__(self, "log_std_bounds", (float(lo), float(hi)))
        if not (finite(self.ere_eta) and 0.0 < self.ere_eta <= 1.0):
            raise bad("ere_eta", "in (0, 1]")
        if self.ere_c_min > self.buffer_size:
            raise ValueError(
                f"SACConfig.ere_c_min must be <= buffer_size ({self.buffer_size}), got {self.ere_c_min!r}"
            )
        if self.batch_size > self.buffer_size:
            raise ValueError(f"SACConfig.batch_size must be <= buffer_size ({self.buffer_size}), got {self.batch_size!r}")
        if not (finite(self.obs_scale_nm) and self.obs_scale_nm > 0):
            raise bad("obs_scale_nm", "a finite number > 0 (nm)")
        if not (finite(self.deterministic_polyak) and 0.0 <= self.deterministic_polyak <= 1.0):
            raise bad("deterministic_polyak", "in [0, 1] (0: the actor itself)")
        if not (finite(self.reexplore_drop) and 0.0 <= self.reexplore_drop <= 1.0):
            raise bad("reexplore_drop", "in [0, 1] (0 disables)")
        if not (finite(self.settled_lr_scale) and 0.0 < self.settled_lr_scale <= 1.0):
            raise bad("settled_lr_scale", "in (0, 1] (1 keeps the learning rate constant)")
        if not (finite(self.settled_success) and 0.0 < self.settled_success <= 1.0):
            raise bad("settled_success", "a success rate in (0, 1]")
        if self.action_frame not in ("env", "aligned"):
            raise bad("action_frame", "'env' or 'aligned'")
        if not (finite(self.frame_margin) and 0.0 <= self.frame_margin <= 1.0):
            raise bad("frame_margin", "in [0, 1]")
        if not (finite(self.end_residual_nm) and self.end_residual_nm > 0):
            raise bad("end_residual_nm", "a finite number > 0 (nm)")
        if not isinstance(self.landing_model, (bool, np.bool_)):
            raise bad("landing_model", "True or False")
        if self.landing_model and self.action_frame != "aligned":
            raise ValueError("SACConfig.landing_model needs action_frame='aligned' (the model sets the tip end's "
                             f"offset in that frame), got action_frame={self.action_frame!r}")
        if self.landing_window not in ("replay", "tip"):
            raise bad("landing_window", "'replay' or 'tip'")
        if self.landing_prior is not None:
            from atomlib.policies import check_landing_prior

            object.__setattr__(self, "landing_prior", {
                key: list(v) for key, v in check_landing_prior(self.landing_prior, "SACConfig.landing_prior").items()})
        if not (finite(self.recent_share) and 0.0 <= self.recent_share < 1.0):
            raise bad("recent_share", "in [0, 1) (0: off)")
        if self.state_features not in ("paper", "relative"):
            raise bad("state_features", "'paper' or 'relative'")
        for name in ("her", "ere", "auto_entropy", "reexplore_forget"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise bad(name, "True or False")

    @classmethod
    def paper(cls, **overrides: Any) -> SACConfig:
        """The paper's exact configuration (Table 1 and Methods), with ``overrides`` applied."""
        return replace(cls(), **overrides)

    @classmethod
    def recommended(cls, **overrides: Any) -> SACConfig:
        """atomlib's configuration: the paper's with the changes in :data:`RECOMMENDED`, then ``overrides``."""
        return replace(cls(), **{**RECOMMENDED, **overrides})

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (tuples as lists)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SACConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError`` naming them.

        A config saved by an earlier atomlib may hold the fields of :data:`REMOVED_FIELDS`: at the value listed
        there (the agent this version still is) they are dropped, at any other value refused. Its
        ``checkpoint_every`` (now an argument of the trainer) and ``end_range_nm`` (now read from the env) are
        dropped.
        """
        kw = dict(d)
        for k in ("checkpoint_every", "end_range_nm"):
            kw.pop(k, None)
        for k, kept in REMOVED_FIELDS.items():
            if k in kw and kw.pop(k) != kept:
                raise ValueError(f"SACConfig.{k} = {d[k]!r}: this option was removed (benchmarks/RESULTS.md says "
                                 f"what it did and what was measured); only {kept!r}, its default, can be loaded")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(kw) - names)
        if unknown:
            raise ValueError(f"unknown SACConfig fields {unknown}; allowed: {sorted(names)}")
        for k in ("hidden_sizes", "log_std_bounds", "target_entropy_per_dim"):
            if kw.get(k) is not None:
                kw[k] = tuple(kw[k])
        return cls(**kw)


REMOVED_FIELDS: dict[str, Any] = {
    "mean_reg": 0.0, "smooth_reg": 0.0, "smooth_sigma_nm": 0.1, "acting_polyak": 0.0, "actor_input": "state",
    "reexplore_target_entropy": None, "reexplore_ere": False, "reexplore_updates_per_step": None,
    "reexplore_her_goals": None, "reexplore_reset_actor": False, "reexplore_reset_critic": False,
}
"""Options of earlier versions that no measured configuration used, with the value that meant "off"
(``benchmarks/RESULTS.md`` records each and what was measured)."""

RECOMMENDED: dict[str, Any] = {
    # The task is translation invariant: feeding target − adatom lets every later manipulation of an episode use
    # what the first ones taught (the paper's absolute 4-D state learns each offset separately).
    "state_features": "relative",
    # ... and nearly rotation invariant: the actor gives the tip end as an offset from the target, tip start and
    # offset along/across the target direction, so the correction (lag, piezo scale) is one number for every
    # direction and exploration stays where manipulations can succeed. Largest gain (benchmarks/bench_agent.py,
    # 5 seeds: episodes to the tuned policy's success and error 139-232 on tip1, was 397-800).
    "action_frame": "aligned",
    # The actor's range for start, bias and conductance is twice the box, clipped: it can sit exactly on a limit
    # (tip3 needs bias and conductance at their maxima; a tanh mean never reaches ±1) and still keep entropy.
    "frame_margin": 1.0,
    # One α per action component: bias and conductance keep −0.7 nats each (half their widened range, i.e. the
    # whole box, while they do not matter; all of it inside the clipped maximum when they do), the geometry −3.
    # With one α, a component that does not matter under the current tip stops being explored, and after a
    # tip2 → tip3 change the critic had no data on it (adaptation within 300 episodes: 0/5 seeds, now 4/5).
    "target_entropy_per_dim": (-3.0, -3.0, -3.0, -3.0, -0.7, -0.7),
    # Notice a tip change from the success alone and learn from the new transitions only (the old tip's ones
    # contradict them: the state does not say which tip made them); α is raised for the re-exploration.
    "reexplore_drop": 0.3,
    "reexplore_forget": True,
    # Once the success holds at 90 %, smaller steps (a third) until the next re-exploration: at the full rate the
    # updates move a learnt, near-deterministic policy off what it learnt (Co high-bias regime, from the same
    # agent after 900 episodes: 78-84 % over the next 100 episodes at the full rate, 97-99 % at a third).
    "settled_lr_scale": 0.3,
    # One relabelled goal per transition instead of three: HER relabels a drag whose hop chain broke early as a
    # success for where the atom stopped, which hides the value of high bias and conductance.
    "her_goals": 1,
    # Four rounds of updates per episode and a faster Adam step: the critic resolves the landing position to
    # ~0.03 nm within a few hundred episodes (one round at 3e-4 needs thousands).
    "updates_per_step": 4,
    "learning_rate": 1e-3,
    # Start with little entropy bonus (α = 1 keeps the first ~200 episodes random).
    "init_alpha": 0.1,
    # ERE sends most of the extra updates to the newest c_min transitions; with a stationary tip that costs
    # precision (measured: 2/5 seeds instead of 5/5 and 4/5 reach the tuned policy's success and error).
    "ere": False,
    # The deterministic policy is an average of the actor over its last ~2000 updates (Polyak-Ruppert): the actor's
    # mean tip end wanders by ~0.03-0.04 nm (RMS) from one 100 episodes to the next at lr 1e-3 (Adam's step does not
    # shrink with the noisy gradients of the landing's random outcomes), as much as it is off the best one; on tip1,
    # held-out seed 101, the deterministic error went 0.090 -> 0.082 nm and the nearest-site rate 61 -> 75 %
    # (averaging rates 0.002 / 0.001 / 0.0002: 0.089 / 0.086 / 0.091 nm; the slowest averages in the early policy).
    "deterministic_polyak": 0.0005,
    # 2 × 64 instead of Table 1's 2 × 256: the same data efficiency and precision (5 seeds each) in a quarter of
    # the wall time (15-20 s per 1000 episodes on one core).
    "hidden_sizes": (64, 64),
}
"""What :meth:`SACConfig.recommended` changes relative to the paper, and why (measured on the simulator)."""


# -- the agent ----------------------------------------------------------------------------------------------
@dataclass
class _NumpyActor:
    """The actor's weights as float32 numpy arrays, for cheap one-row forward passes."""

    weights: list[np.ndarray] = field(default_factory=list)
    biases: list[np.ndarray] = field(default_factory=list)


class SACAgent:
    """SAC networks, optimisers, α and random generators.

    Parameters
    ----------
    config : the hyper-parameters.
    obs_dim, goal_dim, action_dim : widths of the env's ``observation``, goals and action (2, 2, 6 here).
    seed : seeds the network initialisation, the action noise and the replay sampling.
    end_range_nm : the env's tip-end range (``AtomManipulationEnv.end_range_nm``: action ±1 = ±this many nm);
        needed with ``action_frame="aligned"``.
    start_range_nm : the env's tip-start range (``start_range_nm``); needed with ``landing_model``.
    """

    def __init__(self, config: SACConfig, obs_dim: int = 2, goal_dim: int = 2, action_dim: int = 6,
                 seed: int | None = 0, *, end_range_nm: float | None = None,
                 start_range_nm: float | None = None) -> None:
        if not isinstance(config, SACConfig):
            raise TypeError(f"config must be a SACConfig, got {type(config).__name__}")
        self.config = c = config
        self.obs_dim, self.goal_dim, self.action_dim = int(obs_dim), int(goal_dim), int(action_dim)
        if c.state_features != "paper" and self.obs_dim != self.goal_dim:
            raise ValueError(f"state_features={c.state_features!r} needs observation and goal of the same width, "
                             f"got {self.obs_dim} and {self.goal_dim}")
        self.state_dim = self.obs_dim + self.goal_dim if c.state_features == "paper" else self.goal_dim
        self.end_range_nm = None if end_range_nm is None else float(end_range_nm)
        self.frame: AlignedFrame | None = None
        if c.action_frame == "aligned":
            if end_range_nm is None:
                raise ValueError("action_frame='aligned' needs the env's tip-end range: pass end_range_nm")
            self.frame = AlignedFrame(self.action_dim, c.frame_margin, c.end_residual_nm, end_range_nm)
        if c.landing_model and not (start_range_nm is not None and math.isfinite(start_range_nm)
                                    and start_range_nm > 0):
            raise ValueError(f"landing_model needs the env's tip-start range: pass start_range_nm (nm > 0), got "
                             f"{start_range_nm!r}")
        self.start_range_nm = None if start_range_nm is None else float(start_range_nm)
        self.geometry: dict[str, float] | None = None
        """The landing model in use (``piezo_scale``, ``lag_nm``, ``n_used``; :meth:`set_geometry`), or None."""
        seq = np.random.SeedSequence(seed)
        torch_seed, np_seed = seq.generate_state(2, dtype=np.uint64)
        self.torch_gen = torch.Generator().manual_seed(int(torch_seed))
        self.rng = np.random.default_rng(np.random.SeedSequence(int(np_seed)))
        self.actor = Actor(self.state_dim, self.action_dim, c.hidden_sizes, c.log_std_bounds, self.torch_gen)
        self.critic = TwinQ(self.state_dim, self.action_dim, c.hidden_sizes, self.torch_gen)
        self.critic_target = TwinQ(self.state_dim, self.action_dim, c.hidden_sizes, self.torch_gen)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.per_dim_alpha = c.target_entropy_per_dim is not None
        if self.per_dim_alpha and len(c.target_entropy_per_dim) != self.action_dim:
            raise ValueError(f"SACConfig.target_entropy_per_dim has {len(c.target_entropy_per_dim)} entries, the action "
                             f"has {self.action_dim} components")
        if self.per_dim_alpha:
            self.log_alpha = torch.full((self.action_dim,), math.log(c.init_alpha))
            self.target_entropy = torch.tensor(c.target_entropy_per_dim, dtype=torch.float32)
        else:
            self.log_alpha = torch.tensor(math.log(c.init_alpha))
            self.target_entropy = float(-self.action_dim if c.target_entropy is None else c.target_entropy)
        # fused=True: one kernel per optimiser step instead of a dozen per tensor (same arithmetic as Adam).
        # One Adam for actor, critics and log α: Adam is elementwise, so this is exactly three Adams with the same
        # hyper-parameters, in one fused kernel call per update instead of three optimiser steps.
        self.optimizer = torch.optim.Adam(
            [{"params": list(self.actor.parameters())}, {"params": list(self.critic.parameters())},
             {"params": [self.log_alpha]}], lr=c.learning_rate, fused=True)
        self._critic_params = list(self.critic.parameters())
        for p in (*self.actor.parameters(), *self.critic.parameters()):
            p.requires_grad_(False)  # gradients are written by hand (see update)
        self._target_params = list(self.critic_target.parameters())
        # the averaged actor of the deterministic policy (None: the actor itself)
        self.actor_avg: Actor | None = copy.deepcopy(self.actor) if c.deterministic_polyak > 0 else None
        self.n_updates = 0
        self._np_actor = self._np_actor_det = _NumpyActor()
        self._stale = True

    # -- acting ----------------------------------------------------------------------------------------
    def state(self, observation: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        """The network input (``state_features``) / obs_scale_nm, float32, (..., state_dim)."""
        o, g = np.asarray(observation, np.float32), np.asarray(desired_goal, np.float32)
        parts = [o, g] if self.config.state_features == "paper" else [g - o]
        return np.concatenate(parts, axis=-1) / np.float32(self.config.obs_scale_nm)

    def frame_at(self, observation: np.ndarray, desired_goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The aligned frame's map (offset, rotation) in states (observation, goal), (..., ·).

        The frame needs the adatom position, the observation's first ``goal_dim`` components (the whole
        observation on the bare env; with :class:`~atomlib.agent.context.ContextWrapper` a context of earlier
        manipulations follows it, which is no position)."""
        return self.frame.at(np.asarray(observation)[..., : self.goal_dim], desired_goal)

    def to_env_action(self, squashed: np.ndarray, observation: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        """The env action for the actor's tanh output in state (observation, goal): float32 in [−1, 1]."""
        if self.frame is None:
            return np.asarray(squashed, np.float32)
        off, rot = self.frame_at(observation, desired_goal)
        return self.frame.to_env(np.asarray(squashed, np.float32), off, rot)[0].astype(np.float32)

    def set_geometry(self, geometry: dict[str, float] | None) -> None:
        """Use a fitted landing model (``piezo_scale``, ``lag_nm``; ``landing_model``) for the tip end from now on;
        None: the offset from the target again (before the first fit)."""
        if geometry is not None and not self.config.landing_model:
            raise ValueError("this agent has no landing model (SACConfig.landing_model is False)")
        self.geometry = None if geometry is None else {k: float(v) for k, v in geometry.items()}
        if self.frame is not None:
            self.frame.set_geometry(None if geometry is None else geometry["piezo_scale"],
                                    0.0 if geometry is None else geometry["lag_nm"], self.start_range_nm)

    def refresh_policy(self) -> None:
        """Copy the actor's weights (and the averaged actor's) into the numpy snapshots that :meth:`act` uses
        (done lazily after updates)."""

        def snapshot(actor: Actor) -> _NumpyActor:
            layers = actor.net.layers
            return _NumpyActor([layer.weight.detach()[0].numpy().copy() for layer in layers],
                               [layer.bias.detach()[0, 0].numpy().copy() for layer in layers])

        self._np_actor = snapshot(self.actor)
        self._np_actor_det = self._np_actor if self.actor_avg is None else snapshot(self.actor_avg)
        self._stale = False

    def act(self, observation: np.ndarray, desired_goal: np.ndarray, deterministic: bool = False, *,
            averaged: bool = True) -> np.ndarray:
        """The normalised action for one state, float32 in [−1, 1]^action_dim (tanh of the mean if deterministic:
        of the averaged actor's with ``deterministic_polyak`` > 0, unless ``averaged`` is False)."""
        if self._stale:  # updated since the last snapshot (a round of updates refreshes it once)
            self.refresh_policy()
        x = self.state(observation, desired_goal)
        net = self._np_actor_det if deterministic and averaged else self._np_actor
        for i, (w, b) in enumerate(zip(net.weights, net.biases)):
            x = x @ w + b
            if i < len(net.weights) - 1:
                np.maximum(x, 0.0, out=x)
        mean, log_std = x[: self.action_dim], x[self.action_dim:]
        if deterministic:
            return self.to_env_action(np.tanh(mean), observation, desired_goal)
        lo, hi = self.config.log_std_bounds
        std = np.exp(np.clip(log_std, lo, hi))
        u = mean + std * self.rng.standard_normal(self.action_dim).astype(np.float32)
        return self.to_env_action(np.tanh(u), observation, desired_goal)

    def policy(self, deterministic: bool = True, *, averaged: bool = True):
        """A callable ``obs dict -> action`` for :func:`atomlib.policies.evaluate_policy` (``averaged``: see
        :meth:`act`)."""

        def pi(obs: dict[str, np.ndarray]) -> np.ndarray:
            return self.act(obs["observation"], obs["desired_goal"], deterministic=deterministic, averaged=averaged)

        return pi

    def reexplore(self) -> None:
        """Start a re-exploration (:mod:`atomlib.agent.reexplore`): α becomes at least ``init_alpha``; its loss
        tunes it down again as the policy's entropy exceeds the target. The averaged actor of the deterministic
        policy restarts at the actor: an average over the old conditions' policy is none for the new ones."""
        with torch.no_grad():
            self.log_alpha.clamp_(min=math.log(self.config.init_alpha))
            if self.actor_avg is not None:
                self.actor_avg.load_state_dict(self.actor.state_dict())
        self._stale = True

    def scale_learning_rate(self, scale: float) -> None:
        """Set the Adam learning rate of actor, critics and α to ``scale`` × ``config.learning_rate`` (the
        trainer's settled phase, :attr:`SACConfig.settled_lr_scale`); Adam's moment estimates are kept."""
        for group in self.optimizer.param_groups:
            group["lr"] = self.config.learning_rate * float(scale)

    @property
    def alpha(self) -> float:
        """The entropy coefficient α now (with ``target_entropy_per_dim``: the mean of the components' α)."""
        return float(self.log_alpha.detach().exp().mean())

    @property
    def alphas(self) -> list[float]:
        """Every entropy coefficient (one, or one per action component)."""
        return [float(v) for v in self.log_alpha.detach().exp().reshape(-1)]

    # -- learning --------------------------------------------------------------------------------------
    def batch_tensors(self, batch) -> tuple[torch.Tensor, ...]:
        """(s, s', a, r, done) of a minibatch, float32: the network inputs at the state and the next state (for the
        same desired goal), the env's actions, the rewards and the terminal flags."""
        s = torch.from_numpy(self.state(batch.observation, batch.desired_goal))
        s2 = torch.from_numpy(self.state(batch.next_observation, batch.desired_goal))
        a = torch.from_numpy(np.ascontiguousarray(batch.action, np.float32))
        r = torch.from_numpy(np.ascontiguousarray(batch.reward, np.float32))
        done = torch.from_numpy(np.ascontiguousarray(batch.terminated, np.float32))
        return s, s2, a, r, done

    def update(self, batch) -> dict[str, float]:
        """One SAC gradient step on a :class:`~atomlib.agent.replay.Batch`: critics, actor, α, then targets.

        The losses are SAC's (Haarnoja et al. 2018, v2 with automatic entropy):

        * critics: Σ_h mean (Q_h(s, a) − y)², y = r + γ(1 − done)(min_h Q̄_h(s', a') − α log π(a'|s')), a' ~ π(s');
        * actor: mean(α log π(ã|s) − min_h Q_h(s, ã)), ã ~ π(s) reparameterised;
        * α: −mean(log α · (log π(ã|s) + H̄)).

        All three are computed from the same (pre-update) parameters and then applied together, as in SAC's
        reference implementation (softlearning); SB3 and CleanRL step the critic before the actor's loss.
        :func:`atomlib.agent.sac_reference.update` is this step through autograd, top to bottom; here the
        gradients of the plain ReLU MLPs are written out by hand: the same arithmetic with a fraction of the
        per-operation overhead, which dominates at these sizes on a CPU (the tests check the two agree).
        """
        c = self.config
        B = len(batch.reward)
        s, s2, a, r, done = self.batch_tensors(batch)
        with torch.no_grad():
            alpha = self.log_alpha.exp()
            # 1. the policy at s (rows :B, for the actor loss) and at s' (rows B:, for the target), one pass
            pol = self._policy_forward(torch.cat([s, s2]))
            a_pi, a2 = pol["action"][:B], pol["action"][B:]
            if self.frame is not None:
                # The critic sees actions in the frame: the stored env actions mapped back, and the policy's as the
                # env would execute them (clipped to the box), mapped back.
                off, rot = (torch.from_numpy(np.concatenate(z)) for z in zip(
                    self.frame_at(batch.observation, batch.desired_goal),
                    self.frame_at(batch.next_observation, batch.desired_goal)))
                a = self.frame.to_frame(a, off[:B], rot[:B])
                a_env, raw = self.frame.to_env(pol["action"], off, rot)
                a_crit = self.frame.to_frame(a_env, off, rot)
                a_pi, a2 = a_crit[:B], a_crit[B:]
            logp = pol["logp"][:B]
            # the entropy bonus α log π: one α for the sum, or one per component (target_entropy_per_dim)
            bonus = (pol["logp_dim"] * alpha).sum(-1) if self.per_dim_alpha else alpha * pol["logp"]
            bonus, bonus2 = bonus[:B], bonus[B:]
            # 2. the target
            q_t, _ = mlp_forward(self.critic_target.net.layers, torch.cat([s2, a2], 1).expand(2, -1, -1))
            y = r + c.gamma * (1.0 - done) * (q_t.squeeze(-1).min(0).values - bonus2)
            # 3. both critics at (s, a) for the critic loss, and at (s, ã) for the actor loss
            q_sa, acts = mlp_forward(self.critic.net.layers, torch.cat([s, a], 1).expand(2, -1, -1))
            q_pi, acts_pi = mlp_forward(self.critic.net.layers, torch.cat([s, a_pi], 1).expand(2, -1, -1))
            q, q_pi = q_sa.squeeze(-1), q_pi.squeeze(-1)
            critic_loss = (q - y).pow(2).mean(1).sum()
            min_q_pi, which = q_pi.min(0)
            actor_loss = (bonus - min_q_pi).mean()
            critic_grads, _ = mlp_backward(self.critic.net.layers, acts, ((2.0 / B) * (q - y)).unsqueeze(-1))
            # the actor loss reaches ã through the smaller head only; only dL/dã is wanted here
            g_min = (-(1.0 / B) * (which == torch.arange(2).unsqueeze(1)).to(q.dtype)).unsqueeze(-1)
            _, g_x = mlp_backward(self.critic.net.layers, acts_pi, g_min, param_grads=False, input_grad=True)
            g_a_pi = g_x[:, :, self.state_dim:].sum(0)  # dL_actor/dã
            if self.frame is not None:  # back through the frame's map (zero where the box clipped)
                g_a_pi = self.frame.backward(g_a_pi, rot[:B], (raw[:B].abs() <= 1.0).to(raw.dtype))
            # 4. back through the squashed Gaussian (reparameterisation; see Actor.sample for the density)
            tanh_u, std, eps, in_bounds = pol["action"][:B], pol["std"][:B], pol["eps"][:B], pol["in_bounds"][:B]
            g_u = g_a_pi * (1.0 - tanh_u.pow(2)) + (alpha / B) * 2.0 * tanh_u  # d log|1 − tanh²u|⁻¹/du = 2 tanh u
            g_log_std = (g_u * std * eps - alpha / B) * in_bounds  # zero where the clamp is active
            g_out = torch.cat([g_u, g_log_std], 1).unsqueeze(0)
            # rows :B of the (1, 2B, ·) caches are contiguous: the actor loss is on s, not s'
            actor_acts = [t[:, :B] for t in pol["acts"]]
            actor_grads, _ = mlp_backward(self.actor.net.layers, actor_acts, g_out)
        self._set_grads(self.critic.net.layers, critic_grads)
        self._set_grads(self.actor.net.layers, actor_grads)
        # log α's gradient (None without automatic entropy: Adam then leaves it alone)
        if not c.auto_entropy:
            self.log_alpha.grad = None
        elif self.per_dim_alpha:
            self.log_alpha.grad = -(pol["logp_dim"][:B].mean(0) + self.target_entropy)
        else:
            self.log_alpha.grad = -(logp.mean() + self.target_entropy).reshape(())
        self.optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._critic_params, c.tau)
            if self.actor_avg is not None:
                torch._foreach_lerp_(list(self.actor_avg.parameters()), list(self.actor.parameters()),
                                     c.deterministic_polyak)
        self.n_updates += 1
        self._stale = True
        return {"critic_loss": float(critic_loss), "actor_loss": float(actor_loss), "alpha": self.alpha,
                "entropy": float(-logp.mean())}

    def _policy_forward(self, state: torch.Tensor) -> dict[str, torch.Tensor]:
        """Actor forward with what the hand-written backward needs: a reparameterised sample, its log π, caches."""
        out, acts = mlp_forward(self.actor.net.layers, state.unsqueeze(0))
        mean, raw_log_std = out[0].split(self.action_dim, dim=-1)
        lo, hi = self.config.log_std_bounds
        log_std = raw_log_std.clamp(lo, hi)
        std = log_std.exp()
        eps = torch.randn(mean.shape, generator=self.torch_gen, dtype=mean.dtype)
        u = mean + std * eps
        logp_dim = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
                    - 2.0 * (LOG2 - u - nn.functional.softplus(-2.0 * u)))
        return {"action": torch.tanh(u), "logp": logp_dim.sum(-1), "logp_dim": logp_dim, "std": std, "eps": eps,
                "acts": acts, "in_bounds": ((raw_log_std >= lo) & (raw_log_std <= hi)).to(mean.dtype)}

    @staticmethod
    def _set_grads(layers, grads: list[tuple[torch.Tensor, torch.Tensor]]) -> None:
        for layer, (g_w, g_b) in zip(layers, grads, strict=True):
            layer.weight.grad = g_w
            layer.bias.grad = g_b

    # -- persistence ------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """A snapshot of networks, optimisers, log α, update count and random generators (torch-loadable)."""
        return {
            "dims": [self.obs_dim, self.goal_dim, self.action_dim],
            "end_range_nm": self.end_range_nm,
            **({} if not self.config.landing_model else {"start_range_nm": self.start_range_nm,
                                                         "geometry": copy.deepcopy(self.geometry)}),
            "actor": copy.deepcopy(self.actor.state_dict()),
            "critic": copy.deepcopy(self.critic.state_dict()),
            "critic_target": copy.deepcopy(self.critic_target.state_dict()),
            **({} if self.actor_avg is None else {"actor_avg": copy.deepcopy(self.actor_avg.state_dict())}),
            "log_alpha": self.log_alpha.detach().clone(),
            # A deep copy: an optimiser's state_dict shares its moment tensors, and loading shares them again, so
            # without the copy two agents would update the same Adam state.
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "n_updates": self.n_updates,
            "torch_gen": self.torch_gen.get_state(),
            "np_rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`; raises ``ValueError`` when the saved networks do not fit this agent."""
        dims = [int(d) for d in state["dims"]]
        if dims != [self.obs_dim, self.goal_dim, self.action_dim]:
            raise ValueError(f"checkpoint is for (obs, goal, action) dims {dims}, this agent has "
                             f"{[self.obs_dim, self.goal_dim, self.action_dim]}")
        saved_range = state.get("end_range_nm")  # absent in checkpoints that kept it in the config
        if self.frame is not None and saved_range is not None and not math.isclose(saved_range, self.end_range_nm):
            raise ValueError(f"checkpoint is for an env with tip-end range {saved_range} nm, this agent's env has "
                             f"{self.end_range_nm} nm (end_range_nm)")
        try:
            self.actor.load_state_dict(state["actor"])
            self.critic.load_state_dict(state["critic"])
            self.critic_target.load_state_dict(state["critic_target"])
            if self.actor_avg is not None:  # a checkpoint without one starts the average at the actor
                self.actor_avg.load_state_dict(state.get("actor_avg", state["actor"]))
        except RuntimeError as exc:
            raise ValueError(f"checkpoint networks do not match this agent's configuration: {exc}") from None
        if tuple(state["log_alpha"].shape) != tuple(self.log_alpha.shape):
            raise ValueError(f"checkpoint has {state['log_alpha'].numel()} entropy coefficient(s), this agent "
                             f"{self.log_alpha.numel()} (target_entropy_per_dim differs)")
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        try:
            self.optimizer.load_state_dict(state["optimizer"])
        except (KeyError, ValueError) as exc:
            raise ValueError(f"checkpoint optimiser state does not match this agent: {exc}") from None
        if self.config.landing_model:
            if "geometry" not in state:
                raise ValueError("checkpoint has no landing model, this agent's config has landing_model=True")
            saved_start = state.get("start_range_nm")
            if saved_start is not None and self.start_range_nm is not None and not math.isclose(
                    saved_start, self.start_range_nm):
                raise ValueError(f"checkpoint is for an env with tip-start range {saved_start} nm, this agent's env "
                                 f"has {self.start_range_nm} nm (start_range_nm)")
            self.set_geometry(state["geometry"])
        self.n_updates = int(state["n_updates"])
        self.torch_gen.set_state(state["torch_gen"])
        self.rng.bit_generator.state = state["np_rng"]
        self.refresh_policy()
