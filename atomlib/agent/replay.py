"""The replay buffer of the agent, with Hindsight Experience Replay and Emphasizing Recent Experience.

HER and ERE are properties of the buffer, not of the algorithm (as in Stable-Baselines3's
``her/her_replay_buffer.py``): the SAC update asks for a minibatch and gets one. The two tricks are pure
functions, unit-tested on their own:

* :func:`ere_window_sizes` — the paper's Methods, "Emphasizing recent experience replay" (Wang & Ross 2019):
  for the update k = 0 … K−1 after an episode, sample uniformly from the most recent
  c_k = max(N·η^(k·1000/K), c_min) transitions.
* :func:`her_future_offsets` — the paper's Methods, "Hindsight experience replay" (Andrychowicz et al. 2017):
  the 'future' strategy, up to ``k`` goals per sampled transition, each the achieved goal of the same or a later
  step of the same episode; every relabelled transition is *added* to the minibatch.

Transitions are stored whole episodes at a time (the agent updates only at the end of an episode), in a ring of
``capacity`` slots. Each slot remembers its step ``t`` within the episode and the episode length ``T``; the
episode's future transitions are the next ``T − t − 1`` slots (mod capacity). When the ring overwrites the oldest
episode it overwrites its *first* steps first, so the surviving steps' futures are always intact.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Batch", "ReplayBuffer", "ere_window_sizes", "her_future_offsets", "recent_indices"]

RewardFn = Callable[[np.ndarray, np.ndarray, dict[str, Any]], np.ndarray]
TerminalFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def ere_window_sizes(n_stored: int, n_updates: int, eta: float, c_min: int) -> np.ndarray:
    """ERE windows c_k = max(N·η^(k·1000/K), c_min) for k = 0 … K−1, capped at the N stored transitions.

    Parameters
    ----------
    n_stored : N, transitions in the buffer now.
    n_updates : K, updates after this episode (≥ 1).
    eta : η in (0, 1]; 1 means uniform sampling over the whole buffer.
    c_min : the smallest window, transitions.

    Returns
    -------
    (K,) int64 array of window sizes, each in [min(c_min, N), N].
    """
    if n_updates < 1:
        raise ValueError(f"n_updates must be >= 1, got {n_updates}")
    if not (0.0 < eta <= 1.0):
        raise ValueError(f"eta must be in (0, 1], got {eta!r}")
    k = np.arange(int(n_updates), dtype=np.float64)
    c = np.maximum(n_stored * np.power(eta, k * 1000.0 / n_updates), c_min)
    # floor, not round: c_0 must be exactly N, and c_k never exceeds what is stored.
    return np.minimum(np.floor(c + 1e-9), n_stored).astype(np.int64)


def recent_indices(ptr: int, capacity: int, window: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` slot indices drawn uniformly from the ``window`` most recently written slots of a ring buffer.

    ``ptr`` is the next slot to be written; the most recent one is ``ptr − 1`` (mod ``capacity``).
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    back = rng.integers(0, window, size=n)
    return (ptr - 1 - back) % capacity


def her_future_offsets(t: np.ndarray, ep_len: np.ndarray, k: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """HER 'future' goal choice: for each transition (step ``t`` of an episode of length ``T``), up to ``k``
    distinct future steps.

    A transition at step t has T − t future achieved goals (its own next achieved goal and those of the later
    steps); it gets min(T − t, k) of them, drawn without replacement (the paper: "up to three goals … depending on
    the number of future steps in the episode").

    Parameters
    ----------
    t : (B,) step index of each sampled transition within its episode.
    ep_len : (B,) length T of that episode, T > t.
    k : the most goals per transition (0 disables relabelling).
    rng : the generator.

    Returns
    -------
    rows : (M,) index into the B transitions, one entry per relabelled transition.
    offsets : (M,) offset (≥ 0) from the transition to the step whose next achieved goal becomes the goal.
    """
    t = np.asarray(t, dtype=np.int64)
    ep_len = np.asarray(ep_len, dtype=np.int64)
    n_future = ep_len - t
    if np.any(n_future < 1):
        raise ValueError("every transition needs t < episode length")
    if k <= 0 or len(t) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    width = int(n_future.max())
    # A random permutation of each row's valid offsets: sort random keys, invalid slots pushed to the end.
    keys = rng.random((len(t), width))
    cols = np.arange(width)
    keys[cols[None, :] >= n_future[:, None]] = np.inf
    order = np.argsort(keys, axis=1, kind="stable")[:, : min(k, width)]
    take = np.arange(order.shape[1])[None, :] < np.minimum(n_future, k)[:, None]
    rows = np.broadcast_to(np.arange(len(t))[:, None], order.shape)[take]
    return rows.astype(np.int64), order[take].astype(np.int64)


@dataclass
class Batch:
    """A minibatch, all float32 arrays with the batch along axis 0 (original transitions first, then HER's)."""

    observation: np.ndarray
    """(B, obs_dim) observation at t (the env's ``observation``), nm."""
    desired_goal: np.ndarray
    """(B, goal_dim) goal the transition is judged against (relabelled for HER rows), nm."""
    action: np.ndarray
    """(B, action_dim) normalised action."""
    reward: np.ndarray
    """(B,) reward."""
    next_observation: np.ndarray
    """(B, obs_dim) observation at t + 1, nm."""
    terminated: np.ndarray
    """(B,) 1.0 where the episode ended in success (no bootstrap), else 0.0."""
    n_original: int
    """How many of the rows are stored transitions; the rest are HER relabellings."""


class ReplayBuffer:
    """A ring buffer of goal-conditioned transitions with HER 'future' relabelling and ERE windows.

    Parameters
    ----------
    capacity : slots (the paper: 10⁶ transitions). Memory is touched only as slots fill.
    obs_dim, goal_dim, action_dim : array widths.
    """

    _FIELDS = ("observation", "achieved_goal", "desired_goal", "action", "reward", "next_observation",
               "next_achieved_goal", "terminated")

    def __init__(self, capacity: int, obs_dim: int = 2, goal_dim: int = 2, action_dim: int = 6) -> None:
        if int(capacity) != capacity or capacity < 1:
            raise ValueError(f"capacity must be a positive integer, got {capacity!r}")
        self.capacity = int(capacity)
        self.obs_dim, self.goal_dim, self.action_dim = int(obs_dim), int(goal_dim), int(action_dim)
        c = self.capacity
        # np.empty: a 10⁶-slot buffer costs memory only for the pages that are written.
        self.observation = np.empty((c, obs_dim), np.float32)
        self.achieved_goal = np.empty((c, goal_dim), np.float32)
        self.desired_goal = np.empty((c, goal_dim), np.float32)
        self.action = np.empty((c, action_dim), np.float32)
        self.reward = np.empty(c, np.float32)
        self.next_observation = np.empty((c, obs_dim), np.float32)
        self.next_achieved_goal = np.empty((c, goal_dim), np.float32)
        self.terminated = np.empty(c, np.float32)
        self.step = np.empty(c, np.int32)
        self.episode_length = np.empty(c, np.int32)
        self.ptr = 0
        self.size = 0
        self.n_episodes = 0

    def __len__(self) -> int:
        return self.size

    def add_episode(
        self,
        observation,
        achieved_goal,
        desired_goal,
        action,
        reward,
        next_observation,
        next_achieved_goal,
        terminated,
    ) -> None:
        """Store one finished episode of T transitions (arrays with T rows, in step order)."""
        obs = np.asarray(observation, np.float32)
        T = len(obs)
        if T < 1:
            raise ValueError("an episode needs at least one transition")
        if T > self.capacity:
            raise ValueError(f"episode of {T} transitions does not fit a buffer of capacity {self.capacity}")
        values = {"observation": obs, "achieved_goal": achieved_goal, "desired_goal": desired_goal,
                  "action": action, "reward": reward, "next_observation": next_observation,
                  "next_achieved_goal": next_achieved_goal, "terminated": terminated}
        idx = (self.ptr + np.arange(T)) % self.capacity
        for name, v in values.items():
            arr = getattr(self, name)
            v = np.asarray(v, np.float32)
            if v.shape != (T, *arr.shape[1:]):
                raise ValueError(f"{name} has shape {v.shape}, expected {(T, *arr.shape[1:])}")
            arr[idx] = v
        self.step[idx] = np.arange(T)
        self.episode_length[idx] = T
        self.ptr = int((self.ptr + T) % self.capacity)
        self.size = min(self.size + T, self.capacity)
        self.n_episodes += 1

    # -- sampling ------------------------------------------------------------------------------------------
    def sample(
        self,
        batch_size: int,
        rng: np.random.Generator,
        *,
        window: int | None = None,
        recent: tuple[int, int] | None = None,
        her_goals: int = 0,
        reward_fn: RewardFn | None = None,
        terminal_fn: TerminalFn | None = None,
    ) -> Batch:
        """Sample ``batch_size`` stored transitions (from the ``window`` most recent, all by default), plus HER.

        With ``her_goals`` > 0, each sampled transition is relabelled with up to ``her_goals`` future achieved
        goals (:func:`her_future_offsets`) and the relabelled transitions are appended. Their rewards come from
        one batched call ``reward_fn(next_achieved, goal, {"prev_achieved_goal": achieved})`` (the env's
        ``compute_reward``), their termination from ``terminal_fn(next_achieved, goal)``. ``recent`` = (count,
        window): that many of the ``batch_size`` from the ``window`` most recent transitions instead.
        """
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        w = self.size if window is None else int(min(max(window, 1), self.size))
        n_recent = 0 if recent is None else int(min(max(recent[0], 0), batch_size))
        idx = recent_indices(self.ptr, self.capacity, w, int(batch_size) - n_recent, rng)
        if n_recent:
            w_recent = int(min(max(recent[1], 1), w))
            idx = np.concatenate([idx, recent_indices(self.ptr, self.capacity, w_recent, n_recent, rng)])
        obs, des, act = self.observation[idx], self.desired_goal[idx], self.action[idx]
        rew, nobs, term = self.reward[idx], self.next_observation[idx], self.terminated[idx]
        if her_goals > 0:
            if reward_fn is None or terminal_fn is None:
                raise ValueError("HER needs reward_fn and terminal_fn")
            rows, off = her_future_offsets(self.step[idx], self.episode_length[idx], her_goals, rng)
            src = idx[rows]
            fut = (src + off) % self.capacity
            goal = self.next_achieved_goal[fut]
            ach, nach = self.achieved_goal[src], self.next_achieved_goal[src]
            h_rew = np.asarray(reward_fn(nach.astype(np.float64), goal.astype(np.float64),
                                         {"prev_achieved_goal": ach.astype(np.float64)}), np.float32).reshape(-1)
            h_term = np.asarray(terminal_fn(nach, goal), np.float32).reshape(-1)
            obs = np.concatenate([obs, self.observation[src]])
            des = np.concatenate([des, goal])
            act = np.concatenate([act, self.action[src]])
            rew = np.concatenate([rew, h_rew])
            nobs = np.concatenate([nobs, self.next_observation[src]])
            term = np.concatenate([term, h_term])
        return Batch(obs, des, act, rew, nobs, term, n_original=len(idx))

    # -- persistence ------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """The stored slots (only the filled ones) and the ring position, as numpy arrays and ints."""
        n = self.size
        out: dict[str, Any] = {name: getattr(self, name)[:n].copy() for name in (*self._FIELDS, "step", "episode_length")}
        out.update(capacity=self.capacity, ptr=self.ptr, size=self.size, n_episodes=self.n_episodes,
                   dims=(self.obs_dim, self.goal_dim, self.action_dim))
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned; the capacity and widths must match."""
        dims = tuple(int(d) for d in state["dims"])
        if int(state["capacity"]) != self.capacity or dims != (self.obs_dim, self.goal_dim, self.action_dim):
            raise ValueError(
                f"replay buffer mismatch: saved capacity {state['capacity']} dims {dims}, "
                f"this buffer capacity {self.capacity} dims {(self.obs_dim, self.goal_dim, self.action_dim)}"
            )
        n = int(state["size"])
        for name in (*self._FIELDS, "step", "episode_length"):
            v = np.asarray(state[name])
            if len(v) != n:
                raise ValueError(f"replay buffer field {name} has {len(v)} rows, expected {n}")
            getattr(self, name)[:n] = v
        self.ptr, self.size, self.n_episodes = int(state["ptr"]), n, int(state["n_episodes"])

