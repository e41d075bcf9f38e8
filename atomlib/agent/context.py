"""A context of the last manipulations in the agent's observation, so that one agent can adapt to the tip.

A tip condition (G₅₀, lag, piezo scale, direction dependence, …) is not in the paper's state: an agent trained
on one tip learns that tip's corrections into its weights, and one trained across many tips can only learn their
average. :class:`ContextWrapper` appends what the last ``k`` manipulations did (their tip path, bias and
conductance, the displacement they caused, whether they reached their target) to ``observation``, so that the
policy can read the current tip's behaviour from recent experience without a gradient step (the simplest of
the "adapt from recent experience" designs: no recurrent state, no separate encoder; the actor and critic MLPs
see the context directly).

Each context item (:data:`ITEM_FEATURES`, all in the frame of that manipulation's commanded tip-end vector e, so
that the same tip gives the same numbers in every direction):

| index | meaning | scale |
| --- | --- | --- |
| 0 | filled (1) or empty (0) slot | — |
| 1 | \\|e\\|, commanded tip-end distance from the adatom | / end_range_nm |
| 2, 3 | tip start along, across ê | / start_range_nm |
| 4, 5 | observed displacement along, across ê | / end_range_nm |
| 6, 7 | bias and conductance, the action's normalised values | [−1, 1] |
| 8 | the manipulation reached its target (1) or not (0) | — |

Items are newest first. The context carries over episode boundaries (the tip does not change with a new
target); it is kept on the unwrapped env (:attr:`MEMORY_ATTR`) so that a trainer checkpoint, which pickles the
env, holds it and a resumed run continues with the same context.

:class:`PositionFrame` lets the agent's aligned action frame read the adatom position from the first
``goal_dim`` components of such an observation (see :func:`adapt_agent`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = [
    "ITEM_FEATURES",
    "MEMORY_ATTR",
    "ContextWrapper",
    "PositionFrame",
    "adapt_agent",
    "check_context_length",
    "context_length_of",
    "context_width",
    "push_item",
    "with_context",
]

ITEM_FEATURES = 9
"""Numbers per manipulation in the context (see the module's table)."""
MEMORY_ATTR = "_context_memory"
"""Attribute of the unwrapped env that holds the context (so the env's pickle carries it)."""
MAX_CONTEXT = 64
"""Longest context accepted (manipulations)."""


def context_width(k: int, position_dim: int = 2) -> int:
    """Width of the wrapped ``observation``: the position and ``k`` context items."""
    return position_dim + ITEM_FEATURES * int(k)


def check_context_length(k: Any) -> int:
    """``k`` as an int in [1, MAX_CONTEXT]; ValueError naming it otherwise."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= MAX_CONTEXT:
        raise ValueError(f"context length must be an integer in [1, {MAX_CONTEXT}] (manipulations), got {k!r}")
    return int(k)


def context_item(info: dict[str, Any], action: np.ndarray, before_nm: np.ndarray, start_range_nm: float,
                 end_range_nm: float) -> np.ndarray:
    """The :data:`ITEM_FEATURES` numbers of one manipulation from its step ``info``, action and the adatom
    position seen before it (nm)."""
    start = np.asarray(info["tip_start_nm"], float) - before_nm
    end = np.asarray(info["tip_end_nm"], float) - before_nm
    moved = np.asarray(info["adatom_nm"], float) - before_nm
    if info.get("adatom_lost", False) or not np.all(np.isfinite(moved)):
        moved = np.zeros(2)
    dist = float(np.hypot(*end))
    u = end / dist if dist > 1e-9 else np.array([1.0, 0.0])
    v = np.array([-u[1], u[0]])
    a = np.asarray(action, float)
    return np.array([1.0, dist / end_range_nm, start @ u / start_range_nm, start @ v / start_range_nm,
                     moved @ u / end_range_nm, moved @ v / end_range_nm, a[4], a[5],
                     float(bool(info.get("is_success", False)))], np.float32)


def push_item(memory: np.ndarray, item: np.ndarray) -> None:
    """Put ``item`` first in ``memory`` (k, ITEM_FEATURES), in place; the oldest item drops out."""
    memory[1:] = memory[:-1].copy()
    memory[0] = item


def with_context(obs: dict[str, np.ndarray], memory: np.ndarray) -> dict[str, np.ndarray]:
    """``obs`` with ``memory`` (newest first) appended to its ``observation``; the goals unchanged."""
    o = np.concatenate([np.asarray(obs["observation"], np.float32).ravel(), memory.ravel()])
    return {**obs, "observation": o}


class ContextWrapper(gym.Wrapper):
    """Append the last ``k`` manipulations (:data:`ITEM_FEATURES` each, newest first) to ``observation``.

    ``achieved_goal`` and ``desired_goal`` are unchanged (HER relabels only those; the context is a fact of the
    past, the same whatever the goal), and so is ``compute_reward`` of the unwrapped env.

    Parameters
    ----------
    env : an :class:`~atomlib.env.AtomManipulationEnv` (or one of its contract: ``tip_start_nm``,
        ``tip_end_nm`` and ``adatom_nm`` in the step info, ``start_range_nm``/``end_range_nm``).
    k : manipulations in the context.
    blind : an ablation: the context slots stay empty (what the agent does without its recent experience).
    """

    def __init__(self, env: gym.Env, k: int = 8, *, blind: bool = False) -> None:
        super().__init__(env)
        self.k = check_context_length(k)
        self.blind = bool(blind)
        base = env.unwrapped
        self.start_range_nm = float(base.start_range_nm)
        self.end_range_nm = float(base.end_range_nm)
        pos = env.observation_space["observation"]
        self.position_dim = int(np.prod(pos.shape))
        n = ITEM_FEATURES * self.k
        low = np.concatenate([np.broadcast_to(pos.low, pos.shape), np.full(n, -4.0)]).astype(np.float32)
        high = np.concatenate([np.broadcast_to(pos.high, pos.shape), np.full(n, 4.0)]).astype(np.float32)
        self.observation_space = spaces.Dict({**env.observation_space.spaces,
                                              "observation": spaces.Box(low, high, dtype=np.float32)})
        if getattr(base, MEMORY_ATTR, None) is None or getattr(base, MEMORY_ATTR).shape != (self.k, ITEM_FEATURES):
            setattr(base, MEMORY_ATTR, np.zeros((self.k, ITEM_FEATURES), np.float32))
        self._before_nm: np.ndarray | None = None

    def __getattr__(self, name: str) -> Any:
        # the env's public attributes (max_steps, fast, scan_policy, ...), as evaluation loops read them
        if name.startswith("_") or name == "env" or "env" not in self.__dict__:
            raise AttributeError(name)
        return getattr(self.env.unwrapped, name)

    @property
    def memory(self) -> np.ndarray:
        """The context, (k, ITEM_FEATURES), newest first (kept on the unwrapped env, see the module)."""
        return getattr(self.env.unwrapped, MEMORY_ATTR)

    def clear(self) -> None:
        """Forget the context (e.g. at a known tip change)."""
        self.memory[:] = 0.0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._before_nm = np.asarray(info["adatom_nm"], float).copy()
        return with_context(obs, self.memory), info

    def step(self, action):
        if self._before_nm is None:
            raise RuntimeError("call reset() before step()")
        obs, reward, terminated, truncated, info = self.env.step(action)
        item = context_item(info, action, self._before_nm, self.start_range_nm, self.end_range_nm)
        if not self.blind:
            push_item(self.memory, item)
        self._before_nm = np.asarray(info["adatom_nm"], float).copy()
        return with_context(obs, self.memory), reward, terminated, truncated, info


class PositionFrame:
    """An agent's action frame that reads the adatom position from the first ``position_dim`` components of the
    observation (the rest is context); every other method is the wrapped frame's."""

    def __init__(self, frame: Any, position_dim: int = 2) -> None:
        self.inner = frame
        self.position_dim = int(position_dim)

    def at(self, observation, desired_goal):
        return self.inner.at(np.asarray(observation)[..., : self.position_dim], desired_goal)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def adapt_agent(agent: Any) -> Any:
    """Make a :class:`~atomlib.agent.sac.SACAgent` whose observation is (position, context) use the position for
    its aligned action frame; returns the agent. Idempotent; an agent without a frame is returned as it is.

    The agent must have ``state_features="paper"``: its network input is then (position, context, goal), while
    ``relative`` (goal − position) has no room for a context.
    """
    if agent.config.state_features != "paper":
        raise ValueError(f"an agent with a context needs state_features='paper' (its input is position, context "
                         f"and goal), got {agent.config.state_features!r}")
    if agent.frame is not None and not isinstance(agent.frame, PositionFrame):
        agent.frame = PositionFrame(agent.frame, agent.goal_dim)
    return agent


def context_length_of(obs_dim: int, position_dim: int = 2) -> int:
    """k of an observation width made by :class:`ContextWrapper`; ValueError if the width is not of that form."""
    extra = int(obs_dim) - position_dim
    if extra <= 0 or extra % ITEM_FEATURES:
        raise ValueError(f"an observation of width {obs_dim} holds no context of {ITEM_FEATURES}-number items "
                         f"after a {position_dim}-D position")
    return extra // ITEM_FEATURES

