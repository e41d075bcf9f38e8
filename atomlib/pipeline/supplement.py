"""The supplement's training runs (Fig. S1, S2, S10): Co/Ag(111) in both regimes, and an agent trained with the
alternative reward beside one trained with Eq. 1, each over several seeds, and the metrics of those runs.

A run's success over its last 100 episodes is the paper's measure; beside it stands whether the run kept what it
learnt (:func:`atomlib.agent.learnt_stability`: the worst 100 episodes after the rolling success first reached
95 %), so a run whose success fell late is not reported by that fall alone, nor hidden behind it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from atomlib import analysis
from atomlib.agent import learnt_stability
from atomlib.lattice import success_threshold_nm

__all__ = ["LEARNT_REACH", "RUNS", "chance_worst", "moved_late", "over_seeds", "overshoot_metrics", "run_metrics", "run_seeds",
           "supplement_specs"]

RUNS = ("co_close", "co_highbias", "eq1", "alt")
"""The supplement's runs: Co in the close-proximity and the high-bias regime, Ag with the Eq. 1 reward and with
the alternative one."""

LEARNT_REACH = 0.95
"""Rolling-100 success from which a run counts as having learnt the task (for the worst window after it)."""


def run_seeds(seed: int, seeds: int, budget: str) -> list[int]:
    """The seeds of every supplement run: ``seed``, ``seed + 1``, … (``seeds`` of them) for the full budget,
    ``seed`` alone for the CI budget (a smoke run)."""
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds must be a positive integer, got {seeds!r}")
    return [int(seed) + k for k in range(seeds if budget == "full" else 1)]


def supplement_specs(co_episodes: int, alt_episodes: int, alt_tip: str, alt_weight: float, seeds: Sequence[int],
                     root: str = "data/supplement") -> dict[str, list[dict[str, Any]]]:
    """For every run of :data:`RUNS`, the :func:`atomlib.pipeline.training.train_many` spec of each seed (its
    run folder ``root/NAME/seedS``)."""
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct and at least one, got {seeds}")
    base = {"co_close": {"species": "co_close", "episodes": int(co_episodes)},
            "co_highbias": {"species": "co_highbias", "episodes": int(co_episodes)},
            "eq1": {"tip": alt_tip, "episodes": int(alt_episodes)},
            "alt": {"tip": alt_tip, "episodes": int(alt_episodes), "directional_weight": float(alt_weight)}}
    return {name: [{**base[name], "seed": s, "out": f"{root}/{name}/seed{s}"} for s in seeds] for name in RUNS}


def run_metrics(episodes: pd.DataFrame, window: int = 100) -> dict[str, Any]:
    """One run's metrics from its episode table (:func:`atomlib.analysis.episode_table`): ``episodes``,
    ``rolling100_success`` and ``rolling100_mean_error_nm`` (over the last ``window`` episodes; the error of
    the successful ones, None without any), ``learnt`` (:func:`atomlib.agent.learnt_stability` at 95 %) and
    ``chance`` (:func:`chance_worst`: how low that worst window goes for a policy that no longer changes, at the
    run's own rate; None if the run never learnt)."""
    e = episodes.sort_values("episode", kind="stable")
    success = e["success"].to_numpy(bool)
    last = e.iloc[-window:]
    err = last.loc[last["success"].to_numpy(bool), "error_nm"].to_numpy(float)
    return {"episodes": len(e), "rolling100_success": float(success[-window:].mean()),
            "rolling100_mean_error_nm": float(err.mean()) if len(err) else None,
            "learnt": learnt_stability(success, window, LEARNT_REACH),
            "chance": chance_worst(success, window, LEARNT_REACH)}


def chance_worst(success: Sequence[bool], window: int = 100, reach: float = LEARNT_REACH, draws: int = 2000,
                 seed: int = 0) -> dict[str, Any] | None:
    """How low the worst ``window`` episodes after learning go by chance alone: the same statistic as
    :func:`atomlib.agent.learnt_stability` for a policy that no longer changes, i.e. independent successes at the
    run's own rate after it first reached ``reach`` (``rate``, over the episodes after that window), over as many
    episodes as the windows from there on cover (``draws`` such runs).

    A run whose success holds at a rate below 1 shows dips of its worst window: at 94 % over 1500 episodes the
    worst 100 are between 0.86 and 0.90 in eight runs of ten. Returns ``rate``, ``episodes`` (counted from the first window
    at ``reach``), the chance worst window's ``median`` and ``p10`` / ``p90``, and ``p_value`` (the share of
    chance runs whose worst window is as low as the run's or lower); None if the run never reached ``reach``.
    """
    s = np.asarray(success, dtype=bool)
    learnt = learnt_stability(s, window, reach)
    if learnt["reached_episode"] is None:
        return None
    # the rate of the episodes after learning; as many episodes as the windows that learnt_stability looks at
    rate = float(s[learnt["reached_episode"]:].mean()) if learnt["reached_episode"] < len(s) else learnt["last"]
    n = len(s) - learnt["reached_episode"] + window
    sims = np.random.default_rng(seed).random((int(draws), n)) < rate
    c = np.concatenate([np.zeros((int(draws), 1)), np.cumsum(sims, axis=1)], axis=1)
    # the window that first reached ``reach`` is one of those learnt_stability looks at: kept as it was
    first = float(s[learnt["reached_episode"] - window:learnt["reached_episode"]].mean())
    worst = np.minimum(((c[:, window:] - c[:, :-window]) / window).min(axis=1), first)
    return {"rate": rate, "episodes": n, "median": float(np.median(worst)),
            "p10": float(np.percentile(worst, 10)), "p90": float(np.percentile(worst, 90)),
            "p_value": float(np.mean(worst <= learnt["worst_after"] + 1e-12))}


def over_seeds(per_seed: Sequence[dict[str, Any]], seeds: Sequence[int]) -> dict[str, Any]:
    """The metrics of one run over its seeds: each number of :func:`run_metrics` as the mean over the seeds
    (None where a seed has none; episodes and p-values are not averaged), and ``per_seed`` with every seed's value,
    listed in ``seeds`` order (``worst100_chance_p_value``: :func:`chance_worst`'s, None if never learnt)."""
    keys = {"rolling100_success": lambda m: m["rolling100_success"],
            "rolling100_mean_error_nm": lambda m: m["rolling100_mean_error_nm"],
            "worst100_after_learning": lambda m: m["learnt"]["worst_after"],
            "worst100_after_learning_episode": lambda m: m["learnt"]["worst_after_episode"],
            "learnt_episode": lambda m: m["learnt"]["reached_episode"],
            "worst100_chance_p_value": lambda m: (m.get("chance") or {}).get("p_value")}
    lists = {k: [f(m) for m in per_seed] for k, f in keys.items()}
    mean = {k: (None if any(v is None for v in vals) else float(np.mean(vals)))
            for k, vals in lists.items() if not k.endswith(("_episode", "_p_value"))}
    episodes = sorted({m["episodes"] for m in per_seed})
    return {"episodes": episodes[0] if len(episodes) == 1 else episodes, "seeds": [int(s) for s in seeds],
            **mean, "learnt_reach": LEARNT_REACH, "per_seed": lists}


def moved_late(log: pd.DataFrame, from_episode: int, min_move_nm: float = 0.1) -> pd.DataFrame:
    """The manipulations of an episode log from episode ``from_episode`` on that moved the adatom more than
    ``min_move_nm`` (the trained behaviour of Fig. S10)."""
    late = log[log["episode"] >= from_episode]
    d = np.hypot(late["atom_after_x_nm"] - late["atom_before_x_nm"], late["atom_after_y_nm"] - late["atom_before_y_nm"])
    return late[d > min_move_nm]


def overshoot_metrics(logs: Sequence[pd.DataFrame], from_episode: int) -> tuple[np.ndarray, dict[str, Any]]:
    """The overshoot along the target (:func:`atomlib.analysis.overshoot_along_target`) of the late moves of
    each seed's log, pooled; returns the pooled values and their ``mean``, ``median``, ``n``,
    ``past_a_over_sqrt3`` (share beyond the success threshold) and each seed's ``per_seed_median``."""
    per = [analysis.overshoot_along_target(moved_late(log, from_episode)) for log in logs]
    v = np.concatenate(per)
    return v, {"mean": float(np.nanmean(v)), "median": float(np.nanmedian(v)), "n": int(np.isfinite(v).sum()),
               "past_a_over_sqrt3": float(np.nanmean(v > success_threshold_nm())),
               "per_seed_median": [float(np.nanmedian(p)) for p in per]}
