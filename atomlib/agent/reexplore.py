"""Re-exploration after a drop in success: the trainer's one reaction to changed conditions (a tip change).

With ``SACConfig.reexplore_drop`` > 0 the trainer watches the rolling success of the last ``reexplore_window``
episodes. When it falls more than ``reexplore_drop`` below the best such rate since the last re-exploration
(:func:`performance_dropped`), a re-exploration starts:

* α is raised to at least ``init_alpha`` (:meth:`~atomlib.agent.sac.SACAgent.reexplore`): an entropy bonus tuned
  down to a near-deterministic policy leaves the action components that did not matter under the old tip
  wherever they drifted, and little moves them again;
* with ``reexplore_forget``, the updates from then on sample only the transitions stored since the watched
  window began (:meth:`Reexploration.sample_window`): the old tip's transitions contradict the new ones, and the
  state does not say which tip made them.

No new re-exploration starts within ``reexplore_episodes`` episodes of the last one.

The other side of it, with ``SACConfig.settled_lr_scale`` < 1: once the rolling success reaches
``settled_success`` (outside a re-exploration), the run is settled and the updates take smaller steps
(:attr:`Reexploration.lr_scale`) until the next re-exploration starts. A learnt policy is nearly deterministic and
follows each step of its critic; at the learning rate that learnt it, those steps go on moving it away from what
it learnt (measured on the Co high-bias regime: from the same agent after 900 episodes, 100 more episodes at the
full rate reached 78-84 % success in three draws, at a third of it 97-99 %, without updates 97 %).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Reexploration", "performance_dropped"]


def performance_dropped(success: Sequence[bool], window: int, drop: float, since: int = 0) -> bool:
    """Whether the success rate of the last ``window`` episodes is more than ``drop`` below the best rate of any
    ``window`` consecutive episodes from episode ``since`` on (False until two such windows exist).

    It reads the success alone, so it reacts to anything that makes a learnt policy fail (a tip change is the
    case it is meant for).
    """
    s = np.asarray(success, dtype=float)[since:]
    if drop <= 0 or len(s) < window + 1:
        return False
    c = np.concatenate([[0.0], np.cumsum(s)])
    rates = (c[window:] - c[:-window]) / window
    return bool(rates[-1] < rates.max() - drop - 1e-12)


@dataclass
class Reexploration:
    """The re-exploration state of a training run: when each one started and whether one is on.

    Parameters
    ----------
    drop, window, episodes, forget : ``SACConfig.reexplore_drop``, ``_window``, ``_episodes``, ``_forget``.
    settled_scale, settled_success : ``SACConfig.settled_lr_scale``, ``SACConfig.settled_success``.
    """

    drop: float
    window: int
    episodes: int
    forget: bool
    settled_scale: float = 1.0
    settled_success: float = 1.0
    starts: list[int] = field(default_factory=list)
    """Episodes at which a re-exploration started."""
    active: bool = False
    """Whether one is on (within ``episodes`` of the last start)."""
    settles: list[int] = field(default_factory=list)
    """Episodes at which the run settled (the learning rate scaled down)."""
    settled: bool = False
    """Whether the run is settled now."""

    @classmethod
    def from_config(cls, config: Any) -> Reexploration:
        """The (empty) state for a :class:`~atomlib.agent.sac.SACConfig`."""
        return cls(config.reexplore_drop, config.reexplore_window, config.reexplore_episodes,
                   config.reexplore_forget, config.settled_lr_scale, config.settled_success)

    @property
    def lr_scale(self) -> float:
        """The factor on the agent's learning rate now: ``settled_scale`` when settled, else 1."""
        return self.settled_scale if self.settled else 1.0

    def after_episode(self, success: Sequence[bool], episodes_done: int) -> bool:
        """Update after ``episodes_done`` episodes with these successes; True when a re-exploration starts now
        (the caller then raises the agent's α). Applies from the next episode's updates on, as does
        :attr:`lr_scale` (a start unsettles the run; a success rate of ``settled_success`` over the last
        ``window`` episodes outside a re-exploration settles it)."""
        started = self._reexplore(success, episodes_done)
        if started:
            self.settled = False
        elif (self.settled_scale < 1.0 and not (self.settled or self.active) and len(success) >= self.window
              and float(np.mean(np.asarray(success[-self.window:], dtype=float))) >= self.settled_success - 1e-12):
            self.settled = True
            self.settles.append(episodes_done)
        return started

    def _reexplore(self, success: Sequence[bool], episodes_done: int) -> bool:
        if self.drop <= 0:
            return False
        if self.active:
            if episodes_done - self.starts[-1] >= self.episodes:
                self.active = False
            return False
        since = self.starts[-1] if self.starts else 0
        if performance_dropped(success, self.window, self.drop, since):
            self.starts.append(episodes_done)
            self.active = True
            return True
        return False

    def sample_window(self, n_stored: int, steps: Sequence[int], episode_length: int) -> int:
        """How many of the most recent of ``n_stored`` transitions the updates may sample: all of them, or with
        ``forget``, after a re-exploration, those stored since its watched window began (``steps``: the lengths of
        the episodes before the current one, whose ``episode_length`` transitions are stored too)."""
        if not (self.forget and self.starts):
            return n_stored
        first = max(self.starts[-1] - self.window, 0)
        return min(n_stored, int(sum(steps[first:])) + episode_length)

    def state_dict(self) -> dict[str, Any]:
        """The checkpointed part: the start episodes, whether one is on, and the same of the settled phase."""
        return {"starts": list(self.starts), "active": self.active, "settles": list(self.settles),
                "settled": self.settled}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (one written before the settled phase existed: never settled)."""
        self.starts, self.active = [int(e) for e in state["starts"]], bool(state["active"])
        self.settles, self.settled = [int(e) for e in state.get("settles", [])], bool(state.get("settled", False))
