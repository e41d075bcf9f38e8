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
last ``window`` manipulations and fits them a step: one miss rate at or below a ceiling t, another above it,
t the maximum-likelihood change point over the candidate ceilings (ties: the lowest, just above the highest
bias that worked: between it and the lowest bias that missed there is no evidence, and a miss costs more than
a weaker drive that still pulls). Where the step is real — the rate above at least ``min_jump`` higher (Jeffreys posterior means), a
log-likelihood ratio against one rate for all of at least ``llr_min``, ``min_each`` manipulations on each side —
the bias is capped at t. What it needs is what an instrument knows (the bias sent, whether the scan found the
adatom at its target); the tip's V_exc is never read. Misses of any cause count, so a tip on which a lower bias
breaks more chains than a higher one excites is not capped: the trade-off is measured, not assumed. The cap
lifts itself when the manipulations below it miss as often as those above (a tip change to a tip whose chain
needs the drive), or when the misses above it age out of the window (then a few manipulations above find the
threshold again). Choosing the ceiling of the largest z of the two rates' difference instead (tried first) was
unstable in a build: each side's evidence moved the best ceiling up and down by several mV.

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
    """A bias ceiling at the change point of the miss rate over the tip's last manipulations (see the module).

    Parameters
    ----------
    window : manipulations remembered (a tip change ages the old tip's evidence out).
    ceilings : candidate ceilings, in the action's normalised bias units (default: every 1 mV of a 5–15 mV
        range, 5.5 … 14.5 mV).
    min_each : manipulations needed above and at-or-below a ceiling before it can be set.
    min_jump : how much more often (posterior means) the manipulations above must miss.
    llr_min : log-likelihood ratio of the step against one miss rate for all.
    probe : the ceiling tried while there is no evidence below the agent's bias and it misses often (see
        :meth:`ceiling`); None: never.
    probe_miss_rate : how often (posterior mean) the manipulations above the probe must miss for it.
    probe_within : the probe is tried only among the first this many manipulations the guard records (after
        :meth:`clear`: of the tip).
    recent : when the last this many manipulations miss clearly more often than those before them (the same
        ``min_jump`` and ``llr_min``), the earlier ones are forgotten: the tip changed (see :meth:`record`).
    """

    def __init__(self, *, window: int = 120, ceilings: Any = None, min_each: int = 4, min_jump: float = 0.25,
                 llr_min: float = 3.0, probe: float | None = 0.0, probe_miss_rate: float = 0.5,
                 probe_within: int = 30, recent: int = 10) -> None:
        if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 2:
            raise ValueError(f"window must be an integer >= 2 (manipulations), got {window!r}")
        if isinstance(min_each, bool) or not isinstance(min_each, (int, np.integer)) or min_each < 1:
            raise ValueError(f"min_each must be an integer >= 1 (manipulations), got {min_each!r}")
        if not (isinstance(min_jump, (int, float)) and 0.0 <= min_jump < 1.0):
            raise ValueError(f"min_jump must be a number in [0, 1), got {min_jump!r}")
        if not (isinstance(llr_min, (int, float)) and math.isfinite(llr_min) and llr_min >= 0):
            raise ValueError(f"llr_min must be a finite number >= 0, got {llr_min!r}")
        if probe is not None and not (isinstance(probe, (int, float)) and -1.0 <= probe <= 1.0):
            raise ValueError(f"probe must be a normalised bias in [-1, 1] or None, got {probe!r}")
        if isinstance(probe_within, bool) or not isinstance(probe_within, (int, np.integer)) or probe_within < 0:
            raise ValueError(f"probe_within must be an integer >= 0 (manipulations), got {probe_within!r}")
        if isinstance(recent, bool) or not isinstance(recent, (int, np.integer)) or not 2 <= recent < window:
            raise ValueError(f"recent must be an integer in [2, window) (manipulations), got {recent!r}")
        if not (isinstance(probe_miss_rate, (int, float)) and 0.0 < probe_miss_rate <= 1.0):
            raise ValueError(f"probe_miss_rate must be a number in (0, 1], got {probe_miss_rate!r}")
        grid = np.linspace(-0.9, 0.9, 10) if ceilings is None else np.asarray(ceilings, float).ravel()
        if grid.size == 0 or not np.all(np.isfinite(grid)) or np.any(np.abs(grid) > 1.0):
            raise ValueError(f"ceilings must be normalised biases in [-1, 1], got {ceilings!r}")
        self.window, self.min_each = int(window), int(min_each)
        self.min_jump, self.llr_min = float(min_jump), float(llr_min)
        self.probe = None if probe is None else float(probe)
        self.probe_miss_rate, self.probe_within = float(probe_miss_rate), int(probe_within)
        self.recent = int(recent)
        self.ceilings = np.sort(grid)
        self.history: deque = deque(maxlen=self.window)
        self.recorded = 0  # manipulations recorded since the guard was made or cleared (the probe's clock)

    def record(self, bias: float, missed: bool) -> None:
        """Add one manipulation: its normalised bias and whether it missed its target.

        A change in time is looked for here: if the last ``recent`` manipulations miss clearly more often than
        the ones before them, what came before is forgotten. Measured why: after tip2 → tip3 the cap tip2's
        evidence set stayed for ~30 episodes on tip3, whose chains need the drive (the first 30 episodes 10 pts
        below the tuned policy), because tip2's many successes at low bias outweighed tip3's misses there.
        """
        self.history.append((float(bias), bool(missed)))
        self.recorded += 1
        n = len(self.history)
        if n <= self.recent + self.min_each:
            return
        m = np.array([h[1] for h in self.history], bool)
        new, old = m[-self.recent:], m[:-self.recent]
        k_new, k_old = int(new.sum()), int(old.sum())
        jump = _jeffreys(k_new, len(new)) - _jeffreys(k_old, len(old))
        llr = _loglik(k_new, len(new)) + _loglik(k_old, len(old)) - _loglik(k_new + k_old, n)
        if jump >= self.min_jump and llr >= self.llr_min:
            for _ in range(n - self.recent):
                self.history.popleft()

    def clear(self) -> None:
        """Forget the tip (a known tip change)."""
        self.history.clear()
        self.recorded = 0

    def evidence(self, below: float | None = None) -> list[dict[str, float]]:
        """Per candidate ceiling: manipulations and misses above and at-or-below it, the difference of the two
        miss rates' Jeffreys posterior means (``jump``) and the step's log-likelihood ratio against one rate
        (``llr``); with ``below``, of the manipulations at or below that bias only."""
        b = np.array([h[0] for h in self.history], float)
        m = np.array([h[1] for h in self.history], bool)
        if below is not None:
            keep = b <= below + 1e-6
            b, m = b[keep], m[keep]
        if not len(b):
            return []
        one = _loglik(int(m.sum()), len(m))
        rows = []
        for t in self.ceilings:
            if below is not None and t >= below - 1e-6:
                continue
            hi = b > t + 1e-6
            n_hi, n_lo = int(hi.sum()), int((~hi).sum())
            k_hi, k_lo = int(m[hi].sum()), int(m[~hi].sum())
            jump = _jeffreys(k_hi, n_hi) - _jeffreys(k_lo, n_lo)
            rows.append({"ceiling": float(t), "n_above": n_hi, "misses_above": k_hi, "n_below": n_lo,
                         "misses_below": k_lo, "jump": jump, "llr": _loglik(k_hi, n_hi) + _loglik(k_lo, n_lo) - one})
        return rows

    def _step(self, below: float | None) -> float | None:
        rows = [r for r in self.evidence(below) if r["n_above"] >= self.min_each and r["n_below"] >= self.min_each
                and r["jump"] >= self.min_jump]
        if not rows:
            return None
        best = max(r["llr"] for r in rows)
        if best < self.llr_min:
            return None
        return min(r["ceiling"] for r in rows if r["llr"] >= best - 1e-9)

    def ceiling(self) -> float | None:
        """The bias ceiling (normalised), or None where the tip's manipulations show no threshold.

        Binary segmentation: the step of the miss rate over all manipulations, then again among those at or
        below it, as long as one is found (a bias just above the threshold misses less often than one far above
        it; a single step puts the ceiling above it). Before there is evidence below the agent's bias, a tip on
        which the manipulations above the probe bias miss at least ``probe_miss_rate`` of the time is capped at
        the probe (default the paper's baseline, 10 mV, at which every tip the paper's experimenters kept could
        move adatoms) until ``min_each`` manipulations at or below it say more — among the tip's first
        ``probe_within`` manipulations only (since the guard was made or cleared; forgetting after a change in
        time does not restart it): on hard tips that miss at every bias, probes repeated each time the evidence
        below was forgotten cost 2–9 points of success (prior:1005, 1007, 1008, 1014, 1017; 300 episodes).
        """
        cap, t = None, self._step(None)
        while t is not None:
            cap, t = t, self._step(t)
        if cap is None and self.probe is not None and len(self.history) >= self.min_each \
                and self.recorded <= self.probe_within:
            b = np.array([h[0] for h in self.history], float)
            m = np.array([h[1] for h in self.history], bool)
            above = b > self.probe + 1e-6
            if (int((~above).sum()) < self.min_each and int(above.sum()) >= self.min_each
                    and _jeffreys(int(m[above].sum()), int(above.sum())) >= self.probe_miss_rate):
                cap = self.probe
        return cap

    def __getstate__(self) -> dict[str, Any]:
        # plain types only: a checkpointed env or builder pickles through a restricted unpickler
        return {**self.__dict__, "ceilings": self.ceilings.tolist(), "history": list(self.history)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.ceilings = np.asarray(state["ceilings"], float)
        self.history = deque(state["history"], maxlen=self.window)


def _loglik(k: int, n: int) -> float:
    """Bernoulli log-likelihood of k misses in n at the maximum-likelihood rate (0 for n = 0)."""
    if n == 0 or k in (0, n):
        return 0.0
    p = k / n
    return k * math.log(p) + (n - k) * math.log(1.0 - p)


def _jeffreys(k: int, n: int) -> float:
    """Mean of the Beta(k + ½, n − k + ½) posterior of a rate."""
    return (k + 0.5) / (n + 1.0)


class GuardedPolicy:
    """``policy`` (a context agent's ``obs -> action``) with its bias capped by an :class:`ExcitationGuard`.

    Each call reads the outcome of a manipulation made since the previous call from the context that
    ``obs["observation"]`` carries (position, then ``k`` items, newest first): when the context differs from the
    one the previous call saw, a manipulation was pushed and its bias and outcome are the newest item's. So a
    caller may ask several times without acting (a builder probing the policy's reach, an episode's reset: the
    context is unchanged and nothing is recorded); the first call only remembers the context. Then it asks
    ``policy`` and caps the bias at ``guard.ceiling()``. With ``landing`` (an
    :class:`~atomlib.agent.online_landing.OnlineLandingModel` of the agent behind ``policy``), each new item also
    goes to it, so the agent aims with a landing model refitted to the tip's drags; ``cap=False`` leaves the
    bias uncapped (the guard still records: the ablation, or the landing model alone).
    """

    def __init__(self, policy: Callable[[dict[str, np.ndarray]], np.ndarray], k: int, *, position_dim: int = 2,
                 guard: ExcitationGuard | None = None, landing: Any = None, cap: bool = True) -> None:
        self.policy = policy
        self.k, self.position_dim = int(k), int(position_dim)
        self.guard = ExcitationGuard() if guard is None else guard
        self.landing = landing
        self.cap = bool(cap)
        self._seen: np.ndarray | None = None
        self.capped = 0  # actions whose bias the ceiling lowered

    def reset(self) -> None:
        """Forget the tip (a known tip change)."""
        self.guard.clear()
        if self.landing is not None:
            self.landing.clear()
        self._seen = None

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        o = np.asarray(obs["observation"], np.float32).ravel()
        if context_length_of(o.size, self.position_dim) != self.k:
            raise ValueError(f"the observation holds a context of {context_length_of(o.size, self.position_dim)} "
                             f"manipulations, the guard was made for {self.k}")
        ctx = o[self.position_dim:]
        if self._seen is not None and not np.array_equal(ctx, self._seen) and ctx[_ITEM_FILLED] > 0:
            self.guard.record(ctx[_ITEM_BIAS], ctx[_ITEM_SUCCESS] < 0.5)
            if self.landing is not None:
                self.landing.record(ctx[:ITEM_FEATURES])
        self._seen = ctx.copy()
        a = np.array(self.policy(obs), np.float32)
        cap = self.guard.ceiling() if self.cap else None
        if cap is not None and a[BIAS_INDEX] > cap:
            a[BIAS_INDEX] = cap
            self.capped += 1
        return a
