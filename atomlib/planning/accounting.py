"""Where a build's manipulations go: each manipulation of a build put in one class, and the misses by cause.

A build spends at least one straight move per adatom that must move (``one_move_lower_bound``); at the agent's
reach a long move takes several legs, and every move that misses costs a correction. :func:`manipulation_breakdown`
reads a build's move records (:meth:`atomlib.planning.builder.Builder.execute`) and puts every manipulation in
exactly one class (:data:`CLASSES`), so that the classes add up to the build's manipulations:

* ``first`` — the first manipulation towards a goal (a design site, or parking one spare adatom) that no
  manipulation went to before;
* ``leg`` — a further leg towards the same goal after a leg that landed where it was sent (the agent's reach, or
  a detour around other adatoms);
* ``after_miss`` — a further manipulation towards the same goal after one that missed it (a correction);
* ``again`` — a goal met before and left: a site filled before and knocked off, a site whose adatom changed
  (re-assigned after a failure), a spare moved again.

A manipulation *missed* when its adatom ended farther than ``tolerance_nm`` from the site of a final move, or
farther than ``leg_slack_nm`` from an intermediate waypoint or a parking spot. Where the records carry the simulator's truth (``events_true``,
for evaluation only) each miss gets its physical cause (:data:`CAUSES`, the first that applies), else
``unknown``; ``landing`` is a miss without any event (the adatom settled on a neighbouring site).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["CAUSES", "CLASSES", "manipulation_breakdown", "reach_legs"]

CLASSES = ("first", "leg", "after_miss", "again")
"""The classes of :func:`manipulation_breakdown`, which add up to the build's manipulations."""
CAUSES = ("dimer", "picked_up", "tip_crash", "tip_change", "chain_broken", "excited_hops", "side_jump")
"""The simulator's events that explain a miss, in the order they are attributed; else ``landing``."""
SAME_ATOM_NM = 0.5
"""A move record starting within this of the last record's end is the same adatom, nm."""


def _cause(rec: Mapping[str, Any]) -> str:
    ev = rec.get("events_true")
    if ev is None:
        return "unknown"
    for c in CAUSES:
        if c in ev:
            return c
    return "landing"


def _missed(rec: Mapping[str, Any], tolerance_nm: float, leg_slack_nm: float) -> bool:
    err = float(rec.get("error_nm", math.nan))
    if not math.isfinite(err) or rec.get("lost"):
        return True
    # a spare only has to end outside the structure's zone: its parking spot has the legs' slack
    return err > (tolerance_nm if rec.get("final") and rec.get("kind") != "park" else leg_slack_nm)


def manipulation_breakdown(moves: Sequence[Mapping[str, Any]], tolerance_nm: float, *,
                           leg_slack_nm: float = 0.3, excitation_bias_mV: float | None = None) -> dict[str, Any]:
    """Each manipulation of a build in one of :data:`CLASSES` (the counts add up to ``manipulations``), the misses
    by cause, the final moves onto sites (first tries and retries), the parking moves and the bias used.

    ``excitation_bias_mV`` (a tip's threshold, known to the simulator only) adds how many manipulations drove
    above it. Every count is of manipulations unless its name says otherwise.
    """
    counts = dict.fromkeys(CLASSES, 0)
    after_miss_by_cause: dict[str, int] = {}
    misses_by_cause: dict[str, int] = {}
    events: dict[str, int] = {}
    # per goal: (kind, site) for sites; ("park", chain id) for spares, whose parking spot is chosen anew each time
    last_on_goal: dict[tuple, Mapping[str, Any]] = {}
    atom_of_goal: dict[tuple, int] = {}
    done_goals: set[tuple] = set()
    site_finals: dict[int, list[bool]] = {}
    chain_end: list[np.ndarray] = []  # last known position of each adatom the build moved
    chain_goal: dict[int, tuple] = {}
    prev_goal: tuple | None = None
    biases = []
    for rec in moves:
        before = np.asarray(rec["atom_before_nm"], float)
        after = np.asarray(rec.get("atom_after_nm", [math.nan, math.nan]), float)
        # which adatom (by the chain of positions the build saw)
        atom = next((k for k in range(len(chain_end) - 1, -1, -1)
                     if np.all(np.isfinite(chain_end[k])) and np.linalg.norm(chain_end[k] - before) < SAME_ATOM_NM),
                    None)
        if atom is None:
            atom = len(chain_end)
            chain_end.append(before)
        chain_end[atom] = after if np.all(np.isfinite(after)) else before
        goal = ("site", int(rec["site"])) if rec.get("kind") == "site" else ("park", atom)
        missed = _missed(rec, tolerance_nm, leg_slack_nm)
        prev = last_on_goal.get(goal)
        if prev is None and goal not in done_goals:
            cls = "first"
        elif prev is not None and prev_goal == goal and atom_of_goal.get(goal) == atom:
            if _missed(prev, tolerance_nm, leg_slack_nm):
                cls = "after_miss"
                c = _cause(prev)
                after_miss_by_cause[c] = after_miss_by_cause.get(c, 0) + 1
            else:
                cls = "leg"
        else:
            cls = "again"
        counts[cls] += 1
        if missed:
            c = _cause(rec)
            misses_by_cause[c] = misses_by_cause.get(c, 0) + 1
        for e in rec.get("events_true") or ():
            events[e] = events.get(e, 0) + 1
        last_on_goal[goal] = rec
        atom_of_goal[goal] = atom
        if chain_goal.get(atom) not in (None, goal):
            # the adatom left its earlier goal: that goal starts afresh when it is met again
            last_on_goal.pop(chain_goal[atom], None)
            done_goals.add(chain_goal[atom])
        chain_goal[atom] = goal
        if rec.get("final"):
            if goal[0] == "site":
                site_finals.setdefault(goal[1], []).append(not missed)
            if not missed:
                last_on_goal.pop(goal, None)
                done_goals.add(goal)
        prev_goal = goal
        biases.append(abs(float(rec.get("bias_mV", math.nan))))
    n = len(moves)
    first_final = [v[0] for v in site_finals.values()]
    out: dict[str, Any] = {
        "manipulations": n, **counts,
        "misses": int(sum(misses_by_cause.values())),
        "misses_by_cause": dict(sorted(misses_by_cause.items())),
        "after_miss_by_cause": dict(sorted(after_miss_by_cause.items())),
        "events": dict(sorted(events.items())),
        "park_manipulations": int(sum(1 for m in moves if m.get("kind") == "park")),
        "site_final_moves": int(sum(len(v) for v in site_finals.values())),
        "sites_hit_first_final_move": int(sum(first_final)),
        "sites_missed_first_final_move": int(len(first_final) - sum(first_final)),
        "site_final_retries": int(sum(len(v) - 1 for v in site_finals.values())),
        "intermediate_legs": int(sum(1 for m in moves if not m.get("final"))),
        "mean_bias_mV": float(np.nanmean(biases)) if biases else None,
    }
    if excitation_bias_mV is not None:
        out["above_excitation_bias"] = int(sum(b > excitation_bias_mV for b in biases))
    return out


def reach_legs(distances_nm: np.ndarray, directions: np.ndarray,
               reach: Callable[[np.ndarray], np.ndarray] | float) -> np.ndarray:
    """Straight legs of each move of ``distances_nm`` along unit ``directions`` at a policy's reach (a number or
    a per-direction function, :func:`~atomlib.planning.policy_adapter.policy_reach`): ⌈d / reach⌉, 0 for d = 0."""
    d = np.asarray(distances_nm, float).reshape(-1)
    r = np.full(len(d), float(reach)) if not callable(reach) else np.asarray(reach(directions), float).reshape(-1)
    return np.where(d > 1e-9, np.ceil(d / r - 1e-9), 0).astype(int)
