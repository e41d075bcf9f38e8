"""The kagome stage's builds (Fig. 3c, S9): which agent builds, several seeds of the build, and their metrics.

Each seed deposits its own adatoms and builds the design with the same agent. Beside the manipulations stand the
least any build of that deposition can spend (``one_move_lower_bound``: one straight move per adatom that must
move, to a site or out of the structure's keep-clear zone, over every placement the planner searched) and the
straight-line count at the agent's reach (``straight_line_manipulations``: each such move in steps of the
longest segment), the scans, and the instrument time both imply (minutes per manipulation and per scan, as
parameters) per correctly placed atom. A build is clean when no adatom outside the design lies within
:data:`~atomlib.planning.footprint.CLEAN_RADIUS_NM` of its footprint (``stray_adatoms_near_footprint``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from atomlib.pipeline.seeds import per_seed

__all__ = ["AGENTS", "PER_SEED", "TIMES", "build_record", "instrument_minutes", "kagome_agent", "kagome_metrics",
           "split_times"]

AGENTS = {"train": "data/train/agent_{tip}.pt", "pretrain": "data/pretrain/agent"}
"""Where each choice of ``kagome.agent`` finds its agent: the train stage's agent saved at the end of a tip's
stretch, or the pretrained agent's run folder."""

PER_SEED = {"manipulations": "manipulations", "scans": "scans", "atoms_placed": "atoms_placed",
            "placed_fraction": "placed_fraction", "on_design_site_fraction": "on_design_site_fraction",
            "one_move_lower_bound": "one_move_lower_bound",
            "straight_line_manipulations": "straight_line_manipulations",
            "manipulations_over_lower_bound": "manipulations_over_lower_bound",
            "manipulations_over_straight_line": "manipulations_over_straight_line",
            "park_manipulations": "park_manipulations", "instrument_minutes": "instrument_minutes",
            "minutes_per_placed_atom": "minutes_per_placed_atom",
            "stray_adatoms_near_footprint": "stray_adatoms_near_footprint", "nearest_stray_nm": "nearest_stray_nm",
            "dimers_formed": "dimers_formed", "mean_site_error_nm": "mean_site_error_nm",
            "misses": "misses", "corrections_after_miss": "corrections_after_miss",
            "misses_excited": "misses_excited", "intermediate_legs": "intermediate_legs"}
"""The numbers of each build kept per seed in ``metrics/kagome.json`` (``per_seed``), by name: build record key."""


def kagome_agent(choice: str, agent_tip: str, root: str | Path = ".") -> str:
    """The agent the builds use: ``train`` (the train stage's agent saved at the end of ``agent_tip``'s stretch)
    or ``pretrain`` (the pretrained agent's run folder); its path, relative to ``root``.

    Raises ``ValueError`` naming the value for another choice, ``FileNotFoundError`` naming the path and the
    stage that writes it when the agent is not there.
    """
    if choice not in AGENTS:
        raise ValueError(f"kagome.agent must be one of {sorted(AGENTS)}, got {choice!r}")
    if not isinstance(agent_tip, str) or not agent_tip:
        raise ValueError(f"kagome.agent_tip must be a tip name such as 'tip2', got {agent_tip!r}")
    path = AGENTS[choice].format(tip=agent_tip)
    if not (Path(root) / path).exists():
        raise FileNotFoundError(f"kagome.agent {choice!r}: no agent at {path} (the {choice} stage writes it; "
                                "run that stage first)")
    return path


def _minutes_param(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        raise ValueError(f"kagome.{name} must be a finite number of minutes >= 0, got {v!r}")
    return float(v)


def instrument_minutes(manipulations: int, scans: int, manipulation_min: float, scan_min: float) -> float:
    """Instrument time of a build: ``manipulations`` × ``manipulation_min`` + ``scans`` × ``scan_min``, minutes."""
    return manipulations * _minutes_param("manipulation_min", manipulation_min) + scans * _minutes_param(
        "scan_min", scan_min)


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or not b else float(a) / float(b)


def build_record(summary: Mapping[str, Any], manipulation_min: float, scan_min: float) -> dict[str, Any]:
    """One build's numbers for the metrics, from its summary (:meth:`atomlib.planning.builder.Builder.summary`
    on the simulator): manipulations and scans, the lower bounds and the ratios to them, the parking moves, the
    instrument time and its minutes per correctly placed atom (within a/√3 of its site; None when none is), the
    stray adatoms near the footprint, dimers and placement precision, and the misses and corrections
    (:func:`_breakdown`)."""
    s = dict(summary)
    placed = round(float(s["placed_fraction"]) * int(s["atoms"])) if s.get("placed_fraction") is not None else None
    minutes = instrument_minutes(int(s["manipulations"]), int(s["scans"]), manipulation_min, scan_min)
    straight = int(s.get("moves_lower_bound", 0)) + int(s.get("parking_lower_bound", 0))
    return {
        "seed": s.get("seed"), "status": s.get("status"), "atoms": int(s["atoms"]),
        "manipulations": int(s["manipulations"]), "scans": int(s["scans"]), "atoms_placed": placed,
        "placed_fraction": s.get("placed_fraction"), "on_design_site_fraction": s.get("on_design_site_fraction"),
        "one_move_lower_bound": s.get("one_move_lower_bound"), "atoms_to_move": s.get("atoms_to_move"),
        "straight_line_manipulations": straight,
        "manipulations_over_lower_bound": _ratio(s["manipulations"], s.get("one_move_lower_bound")),
        "manipulations_over_straight_line": _ratio(s["manipulations"], straight),
        "park_manipulations": int(s.get("park_manipulations", 0)),
        "instrument_minutes": minutes, "minutes_per_placed_atom": _ratio(minutes, placed),
        "stray_adatoms_near_footprint": s.get("stray_adatoms_near_footprint"),
        "nearest_stray_nm": s.get("nearest_stray_nm"), "dimers_formed": s.get("dimers_formed"),
        "mean_site_error_nm": s.get("mean_site_error_nm"), **_breakdown(s.get("breakdown")),
        "planning_s": s.get("planning_s"),
        "wall_s": s.get("wall_s"),
    }


def _breakdown(b: Mapping[str, Any] | None) -> dict[str, Any]:
    """Where a build's manipulations beyond its first moves went (:mod:`atomlib.planning.accounting`): the
    manipulations that missed, the corrections after them, those of the misses that the tip's excitation made
    (simulator truth), the intermediate legs of long or detoured moves; None each without a breakdown."""
    if not b:
        return dict.fromkeys(("misses", "corrections_after_miss", "misses_excited", "intermediate_legs"))
    return {"misses": b.get("misses"), "corrections_after_miss": b.get("after_miss"),
            "misses_excited": (b.get("misses_by_cause") or {}).get("excited_hops", 0),
            "intermediate_legs": b.get("intermediate_legs")}


TIMES = ("planning_s", "wall_s")
"""The clock readings of a :func:`build_record`: they go to ``timings/kagome.json``, not to the stage's outputs."""


def split_times(records: Sequence[Mapping[str, Any]]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """``(records without their times, the seed and times of each)``: the stage's outputs are then the same files
    for the same builds, and the times (not results) are kept apart."""
    return ([{k: v for k, v in r.items() if k not in TIMES} for r in records],
            [{"seed": r.get("seed"), **{k: r.get(k) for k in TIMES}} for r in records])


def _mean(values: Sequence[Any]) -> float | None:
    v = [float(x) for x in values if x is not None]
    return float(np.mean(v)) if len(v) == len(values) and v else None


def kagome_metrics(records: Sequence[Mapping[str, Any]], *, budget: str, design: str, agent: str, agent_choice: str,
                   manipulation_min: float, scan_min: float) -> dict[str, Any]:
    """``metrics/kagome.json``: each number of :data:`PER_SEED` as the mean over the builds (None where a build
    lacks it) and its ``per_seed`` list (the report's spread), the first build's ``atoms``, the median of the
    manipulations and the worst placed fraction, the time parameters and the agent."""
    if not records:
        raise ValueError("kagome_metrics needs at least one build record")
    lists = per_seed(records, PER_SEED)
    return {"budget": budget, "design": design, "agent": agent, "agent_choice": agent_choice,
            "seeds": [r.get("seed") for r in records], "atoms": int(records[0]["atoms"]),
            **{k: _mean(v) for k, v in lists.items()},
            "manipulations_median": float(np.median(lists["manipulations"])),
            "placed_fraction_min": min((v for v in lists["placed_fraction"] if v is not None), default=None),
            "manipulation_min": float(manipulation_min), "scan_min": float(scan_min),
            "per_seed": lists}
