"""Online identification of a tip's excitation threshold from its own manipulations, and a bias ceiling below it.

Some apexes excite the adatom held under the tip end into random hops above a bias threshold V_exc (inelastic
tunnelling, Stroscio & Celotta 2004; docs/TIPS.md): tip2 at 11 mV, 30 % of the prior's tips between 8 and 20 mV.
A pretrained agent reads its last manipulations in its context and does react to a miss at high bias — measured
on tip2 zero-shot: after a manipulation that excited hops it drives 11.1 mV on average, after one that did not
14.3 mV — but only to the newest item: one success at the lower bias and it is back at 15 mV, so on a
threshold tip every second manipulation misses (tip2: 2.3 manipulations per episode instead of 1.1, success 4 pts
below the tuned policy, which drives 5 mV). A longer context (24 manipulations) did not make it remember; it
reacted less.

:class:`ExcitationGuard` is the memory: it keeps the bias and the outcome (target reached or not) of the tip's
last ``window`` manipulations and, for each candidate ceiling t, compares the miss rate of the manipulations
driven above t with that of those at or below t. Where the ones above miss clearly more often — by at least
``min_jump`` in the Jeffreys posterior means and by ``z_min`` of their spread, with ``min_each`` manipulations on
each side — the bias is capped at the t with the strongest evidence. What it needs is what an instrument knows
(the bias sent, whether the scan found the adatom at its target); the tip's V_exc is never read. The cap
releases itself: once the manipulations below t miss as often as those above (a tip whose chain needs the
drive; or the old evidence ages out of the window after a tip change), the test fails and the agent drives as
it proposes again. Misses of any cause count, so a tip on which a lower bias breaks more chains than a higher
one excites is not capped: the trade-off is measured, not assumed.

:class:`GuardedPolicy` puts the guard between a context agent's deterministic policy and the env: it reads each
manipulation's bias and outcome from the newest item of the context the observation carries
(:mod:`atomlib.agent.context`), so it needs nothing from the evaluation loop beyond the observation.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from atomlib.agent.context import ITEM_FEATURES, context_length_of

__all__ = ["BIAS_INDEX", "ExcitationGuard", "GuardedPolicy"]

BIAS_INDEX = 4
"""Index of the bias in the action (normalised to [−1, 1] over the species' bias range)."""
_ITEM_FILLED, _ITEM_BIAS, _ITEM_SUCCESS = 0, 6, 8  # context item fields (atomlib.agent.context's table)


class ExcitationGuard:
    """A bias ceiling from the miss rate above and below it over the tip's last manipulations.

    Parameters
    ----------
    window : manipulations remembered (a tip change ages the old tip's evidence out).
    ceilings : candidate ceilings, in the action's normalised bias units (default: every 1 mV of a 5–15 mV
        range, 5.5 … 14.5 mV).
    min_each : manipulations needed above and at-or-below a ceiling before it can be set.
    min_jump : how much more often (posterior means) the manipulations above must miss.
    z_min : the same difference in units of its posterior standard deviation.
    """

    def __init__(self, *, window: int = 60, ceilings: Any = None, min_each: int = 4, min_jump: float = 0.25,
                 z_min: float = 2.0) -> None:
        if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 2:
            raise ValueError(f"window must be an integer >= 2 (manipulations), got {window!r}")
        if isinstance(min_each, bool) or not isinstance(min_each, (int, np.integer)) or min_each < 1:
            raise ValueError(f"min_each must be an integer >= 1 (manipulations), got {min_each!r}")
        if not (isinstance(min_jump, (int, float)) and 0.0 <= min_jump < 1.0):
            raise ValueError(f"min_jump must be a number in [0, 1), got {min_jump!r}")
        if not (isinstance(z_min, (int, float)) and math.isfinite(z_min) and z_min >= 0):
            raise ValueError(f"z_min must be a finite number >= 0, got {z_min!r}")
        grid = np.linspace(-0.9, 0.9, 10) if ceilings is None else np.asarray(ceilings, float).ravel()
        if grid.size == 0 or not np.all(np.isfinite(grid)) or np.any(np.abs(grid) > 1.0):
            raise ValueError(f"ceilings must be normalised biases in [-1, 1], got {ceilings!r}")
        self.window, self.min_each = int(window), int(min_each)
        self.min_jump, self.z_min = float(min_jump), float(z_min)
        self.ceilings = np.sort(grid)
        self.history: deque = deque(maxlen=self.window)

    def record(self, bias: float, missed: bool) -> None:
        """Add one manipulation: its normalised bias and whether it missed its target."""
        self.history.append((float(bias), bool(missed)))

    def clear(self) -> None:
        """Forget the tip (a known tip change)."""
        self.history.clear()

    def evidence(self) -> list[dict[str, float]]:
        """Per candidate ceiling: manipulations and misses above and at-or-below it, the difference of the two
        miss rates' Jeffreys posterior means and its z (posterior sd units)."""
        if not self.history:
            return []
        b = np.array([h[0] for h in self.history])
        m = np.array([h[1] for h in self.history])
        rows = []
        for t in self.ceilings:
            hi = b > t + 1e-6
            n_hi, n_lo = int(hi.sum()), int((~hi).sum())
            k_hi, k_lo = int(m[hi].sum()), int(m[~hi].sum())
            mean_hi, var_hi = _jeffreys(k_hi, n_hi)
            mean_lo, var_lo = _jeffreys(k_lo, n_lo)
            jump = mean_hi - mean_lo
            rows.append({"ceiling": float(t), "n_above": n_hi, "misses_above": k_hi, "n_below": n_lo,
                         "misses_below": k_lo, "jump": jump, "z": jump / math.sqrt(var_hi + var_lo)})
        return rows

    def ceiling(self) -> float | None:
        """The bias ceiling (normalised), or None where the tip's manipulations show no threshold."""
        best, best_z = None, -math.inf
        for r in self.evidence():
            if (r["n_above"] >= self.min_each and r["n_below"] >= self.min_each and r["jump"] >= self.min_jump
                    and r["z"] >= self.z_min and r["z"] > best_z):
                best, best_z = r["ceiling"], r["z"]
        return best

    def __getstate__(self) -> dict[str, Any]:
        # plain types only: a checkpointed env or builder pickles through a restricted unpickler
        return {**self.__dict__, "ceilings": self.ceilings.tolist(), "history": list(self.history)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.ceilings = np.asarray(state["ceilings"], float)
        self.history = deque(state["history"], maxlen=self.window)


def _jeffreys(k: int, n: int) -> tuple[float, float]:
    """Mean and variance of the Beta(k + ½, n − k + ½) posterior of a rate."""
    a, b = k + 0.5, n - k + 0.5
    return a / (a + b), a * b / ((a + b) ** 2 * (a + b + 1))


class GuardedPolicy:
    """``policy`` (a context agent's ``obs -> action``) with its bias capped by an :class:`ExcitationGuard`.

    Each call first reads the outcome of the manipulation its previous action made — the newest item of the
    context in ``obs["observation"]`` (position, then ``k`` items) — then asks ``policy`` and caps the bias.
    So every action it returns must be sent (as every evaluation loop and the builder do); the first call
    reads nothing. ``guard.ceiling()`` is what it applies.
    """

    def __init__(self, policy: Callable[[dict[str, np.ndarray]], np.ndarray], k: int, *, position_dim: int = 2,
                 guard: ExcitationGuard | None = None) -> None:
        self.policy = policy
        self.k, self.position_dim = int(k), int(position_dim)
        self.guard = ExcitationGuard() if guard is None else guard
        self._sent = False
        self.capped = 0  # actions whose bias the ceiling lowered

    def reset(self) -> None:
        """Forget the tip (a known tip change)."""
        self.guard.clear()
        self._sent = False

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        o = np.asarray(obs["observation"], np.float32).ravel()
        if context_length_of(o.size, self.position_dim) != self.k:
            raise ValueError(f"the observation holds a context of {context_length_of(o.size, self.position_dim)} "
                             f"manipulations, the guard was made for {self.k}")
        newest = o[self.position_dim: self.position_dim + ITEM_FEATURES]
        if self._sent and newest[_ITEM_FILLED] > 0:
            self.guard.record(newest[_ITEM_BIAS], newest[_ITEM_SUCCESS] < 0.5)
        a = np.array(self.policy(obs), np.float32)
        cap = self.guard.ceiling()
        if cap is not None and a[BIAS_INDEX] > cap:
            a[BIAS_INDEX] = cap
            self.capped += 1
        self._sent = True
        return a
