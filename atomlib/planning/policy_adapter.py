"""Policies as the builder uses them: from a spec, their reach per direction, and one call in the env's convention.

A build hands each move's first segment to a policy as a one-step goal. The policy may be the paper's
``baseline``, the ``tuned`` fixed parameters (:func:`atomlib.policies.tuned_policy`), a trained agent's
checkpoint, or any object with ``.action(env, obs)`` or a callable ``obs -> action`` (:func:`make_policy`);
:class:`PolicyDriver` calls it as the env would and returns the physical manipulation parameters.

A pretrained agent (:mod:`atomlib.agent.pretrain`) reads, beside the target, a context of its last
manipulations (:mod:`atomlib.agent.context`): :func:`make_policy` wraps it in a :class:`ContextPolicy`, which
appends the build's own last manipulations to the observation as the env's
:class:`~atomlib.agent.context.ContextWrapper` does in training, and the builder tells the driver what each
manipulation did (:meth:`PolicyDriver.record`).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from atomlib.env import AtomManipulationEnv
from atomlib.instrument import Microscope
from atomlib.planning.designs import BuildError
from atomlib.policies import baseline_policy, tuned_policy

__all__ = ["ContextPolicy", "PolicyDriver", "make_policy", "policy_reach"]


class ContextPolicy:
    """A policy whose observation is (position, context of the last ``k`` manipulations), for a build.

    ``action(env, obs)`` calls ``policy`` with the context appended to ``obs["observation"]`` (newest first,
    :data:`~atomlib.agent.context.ITEM_FEATURES` numbers each, as :class:`~atomlib.agent.context.ContextWrapper`
    makes it); :meth:`observe` adds a manipulation. The context starts empty, as a pretrained agent meets a new tip.
    """

    def __init__(self, policy: Callable[[dict[str, np.ndarray]], np.ndarray], k: int) -> None:
        from atomlib.agent.context import ITEM_FEATURES, check_context_length

        self.policy = policy
        self.k = check_context_length(k)
        self.memory = np.zeros((self.k, ITEM_FEATURES), np.float32)

    def action(self, env: AtomManipulationEnv, obs: dict[str, np.ndarray]) -> np.ndarray:
        from atomlib.agent.context import with_context

        return self.policy(with_context(obs, self.memory))

    def observe(self, env: AtomManipulationEnv, action: np.ndarray, atom_nm: np.ndarray, tip_start_nm: np.ndarray,
                tip_end_nm: np.ndarray, atom_after_nm: np.ndarray, success: bool, lost: bool) -> None:
        """Add one manipulation (positions in one frame, nm): the adatom before, the tip path, the adatom after
        (NaN or ``lost``: not found), whether it reached its target."""
        from atomlib.agent.context import context_item, push_item

        info = {"tip_start_nm": tip_start_nm, "tip_end_nm": tip_end_nm, "adatom_nm": atom_after_nm,
                "is_success": bool(success), "adatom_lost": bool(lost)}
        item = context_item(info, action, np.asarray(atom_nm, float), env.start_range_nm, env.end_range_nm)
        push_item(self.memory, item)


def make_policy(spec: Any, tip: str | None = None, seed: int = 0) -> Any:
    """A policy from a spec: ``baseline``, ``tuned`` (tuned fixed parameters for ``tip`` on the simulator), a
    trained agent's checkpoint folder or file, or an object with ``.action(env, obs)`` / a callable ``obs → action``.
    """
    if not isinstance(spec, (str, os.PathLike)):
        if hasattr(spec, "action") or callable(spec):
            return spec
        raise TypeError(f"policy must be 'baseline', 'tuned', a checkpoint path, or have .action(env, obs); got {spec!r}")
    if spec == "baseline":
        return baseline_policy()
    if spec == "tuned":
        pol, _ = tuned_policy(tip or "tip1", seed, 200, progress=False)
        return pol
    path = Path(spec)
    if not path.exists():
        raise BuildError(f"policy {spec!r} is neither 'baseline', 'tuned' nor an existing checkpoint path")
    from atomlib.agent import load_agent  # torch is loaded only when a checkpoint is asked for

    agent, run = load_agent(path)
    ctx = run.get("context")
    if isinstance(ctx, dict) and "k" in ctx or agent.obs_dim != agent.goal_dim:
        # a pretrained agent: its observation holds a context of the last manipulations after the position
        from atomlib.agent.context import adapt_agent, context_length_of
        from atomlib.agent.pretrain import pretrained_policy

        k = ctx.get("k") if isinstance(ctx, dict) else None
        try:
            width = context_length_of(agent.obs_dim, agent.goal_dim)
        except ValueError as exc:
            raise BuildError(f"policy {spec!r}: {exc}") from None
        if k is not None and k != width:
            raise BuildError(f"policy {spec!r}: its run holds a context of {k!r} manipulations but its agent's "
                             f"observation has room for {width}")
        # the landing model as pretraining left it, not refitted online: with the online refit the same agent
        # built 1 of 3 kagome seeds complete on tip2 (one stuck moving an edge atom onto its site and parking it
        # again until the budget ran out), against 3 of 3 with the fixed model; the builder's own AimModel
        # corrects the aim from the build's landings instead
        return ContextPolicy(pretrained_policy(adapt_agent(agent), online_landing=False), width)
    return agent.policy(deterministic=True)


def policy_reach(policy: Any, end_range_nm: float = 2.0) -> Callable[[np.ndarray], np.ndarray]:
    """Longest target the policy can reach per direction before its tip end hits the action box, nm.

    The env's tip end is limited per axis (± ``end_range_nm``); a fixed policy needs scale·d + overshoot there.
    Other policies (an agent) are assumed to need up to 1.04·d + 0.1 nm (the simulator's tip prior).
    """
    scale = float(getattr(policy, "scale", 1.04))
    over = float(getattr(policy, "overshoot_nm", 0.1))

    def reach(u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=float).reshape(-1, 2)
        box = end_range_nm / np.maximum(np.abs(u).max(axis=1), 1e-12)
        return (box - over) / scale

    return reach


class PolicyDriver:
    """Calls a policy in the env's convention: Dict observation relative to the adatom, normalised 6-D action."""

    def __init__(self, policy: Any, microscope: Microscope) -> None:
        species = getattr(microscope, "species", "ag")
        self.env = AtomManipulationEnv(microscope, species=species)
        self.policy = policy

    def physical(self, target_rel_nm: np.ndarray) -> tuple[dict[str, Any], np.ndarray]:
        """The policy's physical parameters (``start_rel_nm``, ``end_rel_nm``, bias, conductance) and its normalised
        action for a target ``target_rel_nm`` relative to the adatom (instrument frame), nm."""
        zero = np.zeros(2)
        obs = {"observation": zero.copy(), "achieved_goal": zero.copy(), "desired_goal": np.asarray(target_rel_nm, float)}
        if hasattr(self.policy, "action"):
            a = self.policy.action(self.env, obs)
        else:
            a = self.policy(obs)
        a = np.asarray(a, dtype=float)
        return self.env.action_to_physical(a), a

    def record(self, action: np.ndarray, atom_nm: np.ndarray, tip_start_nm: np.ndarray, tip_end_nm: np.ndarray,
               atom_after_nm: np.ndarray, success: bool, lost: bool) -> None:
        """Tell a policy with a context (:class:`ContextPolicy`) what a manipulation did; others ignore it."""
        if hasattr(self.policy, "observe"):
            self.policy.observe(self.env, action, atom_nm, tip_start_nm, tip_end_nm, atom_after_nm, success, lost)
