"""The reproduction report: every headline claim of the paper beside the value the pipeline reproduced.

:data:`CLAIMS` is the claims table as data: the paper's value, the tolerance within which a reproduction agrees,
where the reproduced value sits in ``metrics/*.json`` (``"stem.dotted.key"``: ``"train.best100_success"`` is
``metrics/train.json``'s ``best100_success``), where its per-seed values sit (when a stage ran several seeds), the
figure it comes from, and the known reason when it differs (:data:`REASONS`). :func:`evaluate` turns a dict of
metrics into rows; :func:`render_markdown` and :func:`render_html` write them. A metric that is absent gives a row
"not measured", never an error: the report fills in as stages start to write what it reads.

:func:`compare_metrics` lists what moved between the fresh run's metrics and those committed to git
(:func:`committed_metrics` reads them with ``git show REF:metrics/NAME.json``), per number with
:data:`MOVE_REL_TOL` / :data:`MOVE_ABS_TOL`.
"""

from __future__ import annotations

import html
import json
import math
import re
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from atomlib.analysis import learning_episodes
from atomlib.data.store import atomic_write_bytes

__all__ = ["CLAIMS", "REASONS", "Claim", "Row", "committed_metrics", "compare_metrics", "derived_metrics", "evaluate",
           "learning_episodes", "load_metrics", "lookup", "render_html", "render_markdown", "summary_line", "verdict_counts",
           "write_report"]

KINDS = ("within", "at_most", "at_least", "no_paper_value")
"""How a claim is judged: ``within`` |value - paper| <= tolerance; ``at_most`` value <= paper + tolerance;
``at_least`` value >= paper - tolerance; ``no_paper_value`` the paper gives no number (the row reports)."""

VERDICTS = ("agrees", "differs", "not measured", "no paper value")
"""The verdicts a row can get."""

MOVE_REL_TOL = 1e-6
"""Relative change of a number between the committed and the fresh metrics below which it has not moved."""
MOVE_ABS_TOL = 1e-9
"""Absolute change below which a number has not moved (for values at or near zero)."""

_GIT_REF = re.compile(r"[A-Za-z0-9_.~^/][A-Za-z0-9_.~^/-]*")


@dataclass(frozen=True)
class Claim:
    """One headline claim of the paper (or one thing atomlib adds, ``beyond_paper``)."""

    name: str
    """What is claimed, in words."""
    paper: float | None
    """The paper's value (fractions for percentages); None where the paper gives no number."""
    unit: str
    """``%`` (value is a fraction, printed x100, its interval kept in [0, 100 %]), ``pp`` (a difference of two
    fractions, printed x100 in percentage points, signed), ``nm``, ``deg``, ``min``, ``episodes``, ``manipulations``,
    ``atoms`` or ``""``."""
    metric: str
    """``stem.dotted.key`` of the reproduced value in ``metrics/stem.json``."""
    tolerance: float
    """How far the reproduced value may lie from the paper's and still agree (same unit as ``paper``)."""
    figure: str
    """The figure it comes from (a stem under ``figures/``), or ``""``."""
    kind: str = "within"
    """One of :data:`KINDS`."""
    seeds: str | None = None
    """``stem.dotted.key`` of the per-seed values (a list), when the stage ran several seeds."""
    minus: str | None = None
    """``stem.dotted.key`` of a value subtracted from ``metric`` (a claim about a difference)."""
    minus_seeds: str | None = None
    """``stem.dotted.key`` of the per-seed values subtracted seed by seed from ``seeds`` (with ``minus``)."""
    reason: str = ""
    """Key of :data:`REASONS`: why the reproduction is expected to differ, shown when it does."""
    source: str = "simulator"
    """``ingest`` when the value comes from the published dataset if the ingest stage found it (metrics/ingest.json
    ``source``; ``train.figure_source`` and the like say the same), else ``simulator``."""
    beyond_paper: bool = False
    """A row for what atomlib adds; the paper has no such claim."""
    episodes: str | None = None
    """``stem.dotted.key`` of the run's episode count, for a claim the paper measured after ``paper_episodes``."""
    paper_episodes: int = 0
    """Episodes the paper trained before measuring this claim (with ``episodes``)."""
    full_budget_reason: str = ""
    """Key of :data:`REASONS` for a difference when the run was as long as the paper's (with ``episodes``)."""
    paper_text: str = ""
    """How the paper states it, where that reads better than the number (``"overshoots (> 0)"``)."""
    detail: str | None = None
    """``stem.dotted.key`` of a text shown after the reproduced value (e.g. which tip was the worst)."""


REASONS: dict[str, str] = {
    "trace_kinds": "the CNN's accuracy is calibrated to the paper's 80 ± 5 % (docs/TRACES.md), but its errors fall "
                   "differently: a one- or two-hop move of weak contrast barely shows in the simulated trace, so it "
                   "misses more moves (TPR), and calls a still adatom moved less often (TNR), than on the paper's "
                   "traces",
    "scan_fraction": "the CNN misses most of tip3's moves (one or two hops of weak contrast under strong noise), "
                     "so the rule scans after fewer of tip3's manipulations than of tip1's and tip2's, and the "
                     "run's fraction follows how much of the training is on tip3 (docs/TRACES.md)",
    "sim_learns_fast": "the simulated manipulation has fewer failure modes than the real tip (no drift between "
                       "scans, no tip crash), so the agent learns in fewer episodes than the paper's",
    "ci_budget": "a CI-budget run (base.budget: ci): every episode and trace count is scaled down and the build is "
                 "the 8-atom unit, so no number is expected to match the paper's",
    "calibration": "the simulated tips are calibrated to these baseline rates (tests/sim/test_calibration.py holds "
                   "them), so a difference means the simulator or the baseline changed since that calibration",
    "tip_presets": "the simulated tips' piezo scale and lag were chosen to reproduce the baseline's success rates, "
                   "not the paper's Fig. S5 fit, so the tip end the agent learns (fitted on the schedule's last "
                   "tip) follows the simulator's geometry rather than the paper's tip",
    "partial_build": "a build that ends partial places fewer atoms (each build's status and events: "
                     "data/kagome/build_N/build_result.json); in the simulator adatoms that meet can merge into a "
                     "dimer, which vision counts as one fewer adatom, and a build can then find no plannable move "
                     "left for its last sites",
    "one_build": "simulated builds; the number of manipulations depends on where the adatoms were deposited "
                 "and on the path planner, which differ from the paper's",
    "short_budget": "this run trained {episodes} episodes where the paper trained {paper_episodes} (params.yaml "
                    "supplement), so it is measured earlier in training",
    "co_close_plateau": "the simulated close-proximity regime caps straight drags at ~94 % (benchmarks/"
                        "measure_ceiling.py: 0.943 at the strongest drive; along <11-2> each hop succeeds 0.73 of "
                        "the time) and the agent holds that cap (93-94 % after learning; its worst 100 episodes are "
                        "what chance gives a policy that no longer changes, supplement chance p-values); a route in "
                        "two legs along the close-packed rows reaches 100 % in the same physics, which the agent "
                        "does not find, where the paper's agent held 100 %",
    "smaller_error": "the reproduced placement errors are smaller than the paper's (see the mean error row) and "
                     "the probability of the nearest site grows as the error shrinks",
}
"""Known reasons a reproduced value differs from the paper's, by key (the verdict cites one)."""

# Tolerances of success rates: ~1.5x the binomial spread of the paper's 100 episodes (at least 2 points).
_BASELINE_PAPER = {"tip1": (0.92, 0.06), "tip2": (1.00, 0.02), "tip3": (0.68, 0.07)}
_FIG2DE, _FIG2AB, _FIGS5, _FIGS3 = "fig2de_baseline_vs_rl", "fig2ab_training", "figS5_agent_actions", "figS3_current_traces"
_FIG_PRETRAIN = "fig_pretrain_unseen_tips"
_END_FIT_PAPER = {"x": (1.02, 0.08), "y": (1.04, 0.03)}  # Fig. S5: x_end = 1.02 x + 0.08 nm, y_end = 1.04 y + 0.03 nm

CLAIMS: tuple[Claim, ...] = (
    *(Claim(f"baseline success, {tip}", paper, "%", f"baseline.baseline_success.{tip}", tol, _FIG2DE,
            seeds=f"baseline.per_seed.baseline_success.{tip}", reason="calibration")
      for tip, (paper, tol) in _BASELINE_PAPER.items()),
    *(Claim(f"continued RL success after the tip change, {tip}", 0.95, "%", f"baseline.rl_success.{tip}", 0.0,
            _FIG2DE, kind="at_least", seeds=f"baseline.per_seed.rl_success.{tip}") for tip in ("tip2", "tip3")),
    Claim("best 100 episodes: success", 1.00, "%", "train.best100_success", 0.02, _FIG2AB, source="ingest",
          seeds="train.per_seed.best100_success"),
    Claim("best 100 episodes: mean error", 0.089, "nm", "train.best100_mean_error_nm", 0.015, "fig2c_errors",
          source="ingest", seeds="train.per_seed.best100_mean_error_nm"),
    *(Claim(f"nearest-site probability, {label}", paper, "%", f"train.nearest_site_probability.{key}", tol,
            "fig2c_errors", reason="smaller_error", source="ingest", seeds=f"train.per_seed.nearest_site_{key}")
      for label, key, paper, tol in (("fcc only", "fcc", 0.93, 0.03), ("fcc + hcp", "fcc_hcp", 0.61, 0.05))),
    *(c for axis, (slope, intercept) in _END_FIT_PAPER.items() for c in (
        Claim(f"tip-end fit {axis}_end = a·{axis} + b: slope a", slope, "", f"train.end_fit.{axis}.slope", 0.05,
              _FIGS5, reason="tip_presets", seeds=f"train.per_seed.end_fit_{axis}_slope"),
        Claim(f"tip-end fit {axis}_end = a·{axis} + b: intercept b", intercept, "nm",
              f"train.end_fit.{axis}.intercept", 0.04, _FIGS5, reason="tip_presets",
              seeds=f"train.per_seed.end_fit_{axis}_intercept"))),
    Claim("episodes to learn (100 % success over 100 episodes)", 2000, "episodes", "report.episodes_to_learn", 500,
          _FIG2AB, reason="sim_learns_fast", source="ingest", seeds="train.per_seed.episodes_to_learn"),
    *(Claim(f"episodes to adapt after the change to {tip} (≥ 95 % over 100 episodes on the new tip, so ≥ 100)",
            300, "episodes", f"report.episodes_to_adapt.{tip}", 200, _FIG2AB, kind="at_most", source="ingest",
            paper_text="a few hundred", seeds=f"train.per_seed.episodes_to_adapt_{tip}") for tip in ("tip2", "tip3")),
    Claim("kagome lattice: atoms placed", 42, "atoms", "kagome.atoms", 0, "fig3c_kagome",
          seeds="kagome.per_seed.atoms_placed", reason="partial_build"),
    Claim("kagome lattice: manipulations", 66, "manipulations", "kagome.manipulations", 20, "fig3c_kagome",
          seeds="kagome.per_seed.manipulations", reason="one_build"),
    *(Claim(f"CNN {label}", 0.80, "%", f"classifier.held_out.{key}", 0.05, _FIGS3, reason="trace_kinds",
            source="ingest", seeds=f"classifier.per_seed.{key}")
      for label, key in (("accuracy (held-out traces)", "accuracy"), ("true positive rate", "tpr"),
                         ("true negative rate", "tnr"))),
    Claim("scans after a fraction of manipulations (the paper's scan rule)", 0.90, "%",
          "train.scans_per_manipulation", 0.05, _FIG2AB, reason="scan_fraction",
          seeds="train.per_seed.scans_per_manipulation"),
    Claim("Co, close-proximity regime: success over the last 100 episodes", 1.00, "%",
          "supplement.co.co_close.rolling100_success", 0.05, "figS1_co_close", reason="short_budget",
          seeds="supplement.co.co_close.per_seed.rolling100_success",
          episodes="supplement.co.co_close.episodes", paper_episodes=2000, full_budget_reason="co_close_plateau"),
    Claim("Co, high-bias regime: success over the last 100 episodes", None, "%",
          "supplement.co.co_highbias.rolling100_success", 0.0, "figS2_co_highbias", kind="no_paper_value",
          seeds="supplement.co.co_highbias.per_seed.rolling100_success"),
    Claim("Co, close-proximity regime: worst 100 episodes after the success first reached 95 %", None, "%",
          "supplement.co.co_close.worst100_after_learning", 0.0, "figS1_co_close", kind="no_paper_value",
          seeds="supplement.co.co_close.per_seed.worst100_after_learning", beyond_paper=True),
    Claim("Co, high-bias regime: worst 100 episodes after the success first reached 95 %", None, "%",
          "supplement.co.co_highbias.worst100_after_learning", 0.0, "figS2_co_highbias", kind="no_paper_value",
          seeds="supplement.co.co_highbias.per_seed.worst100_after_learning", beyond_paper=True),
    Claim("alternative reward overshoots: median overshoot minus Eq. 1's", 0.0, "nm",
          "supplement.overshoot_nm.alternative.median", 0.0, "figS10_alternative_reward", kind="at_least",
          minus="supplement.overshoot_nm.eq1.median", seeds="supplement.overshoot_nm.alternative.per_seed_median",
          minus_seeds="supplement.overshoot_nm.eq1.per_seed_median", reason="short_budget", paper_text="overshoots (> 0)",
          episodes="supplement.alternative.episodes", paper_episodes=2000),
    Claim("lattice orientation from the movements: error", 0.0, "deg", "sites.orientation_error_deg", 2.0,
          "fig3a_displacements", kind="at_most", seeds="sites.per_seed.orientation_error_deg", paper_text="agrees with the point-contact scan"),
    Claim("scans saved by the scan rule (1 - scans per manipulation)", None, "%", "report.scans_saved", 0.0,
          _FIG2AB, kind="no_paper_value", beyond_paper=True, seeds="report.per_seed.scans_saved"),
    Claim("builds: adatoms on their exact design site", None, "%", "kagome.on_design_site_fraction", 0.0,
          "figS9_units", kind="no_paper_value", beyond_paper=True, seeds="kagome.per_seed.on_design_site_fraction"),
    Claim("kagome build: manipulations over the lower bound (one straight move per adatom that must move; "
          "goal ≤ 1.1)", None, "", "kagome.manipulations_over_lower_bound", 0.0, "fig3c_kagome",
          kind="no_paper_value", beyond_paper=True, seeds="kagome.per_seed.manipulations_over_lower_bound"),
    Claim("kagome build: manipulations over the straight-line count at the agent's reach (≤ 2 nm a move)", None,
          "", "kagome.manipulations_over_straight_line", 0.0, "fig3c_kagome", kind="no_paper_value",
          beyond_paper=True, seeds="kagome.per_seed.manipulations_over_straight_line"),
    Claim("kagome build: instrument time per correctly placed atom (kagome.manipulation_min, scan_min)", None,
          "min", "kagome.minutes_per_placed_atom", 0.0, "fig3c_kagome", kind="no_paper_value", beyond_paper=True,
          seeds="kagome.per_seed.minutes_per_placed_atom",
          paper_text="~1 h for 42 atoms (~1 min per manipulation with its scan)"),
    Claim("kagome build: stray adatoms within 1 nm of the footprint after the build (clean: 0)", None, "",
          "kagome.stray_adatoms_near_footprint", 0.0, "fig3c_kagome", kind="no_paper_value", beyond_paper=True,
          seeds="kagome.per_seed.stray_adatoms_near_footprint"),
    Claim("pretrained agent zero-shot: success minus the tuned policy's, mean over unseen prior tips", None, "pp",
          "pretrain.summary.unseen.zero_shot_gap.success", 0.0, _FIG_PRETRAIN, kind="no_paper_value",
          beyond_paper=True, seeds="pretrain.per_seed.zero_shot_gap", detail="pretrain.over_seeds.zero_shot_text"),
    Claim("pretrained agent fine-tuned online: success minus the tuned policy's, mean over unseen prior tips", None,
          "pp", "pretrain.summary.unseen.finetuned_gap.success", 0.0,
          _FIG_PRETRAIN, kind="no_paper_value", beyond_paper=True, seeds="pretrain.per_seed.finetuned_gap",
          detail="pretrain.over_seeds.finetuned_text"),
)
"""The claims table (one row of the report each)."""


def lookup(metrics: Mapping[str, Any], path: str | None) -> Any:
    """The value at ``stem.dotted.key`` in ``metrics`` (``{stem: parsed json}``), or None where any part is absent."""
    if path is None:
        return None
    node: Any = metrics
    for part in path.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


@dataclass(frozen=True)
class Row:
    """One evaluated claim."""

    claim: Claim
    value: float | None
    """The reproduced value (the mean over seeds where there are several); None: not measured."""
    interval: tuple[float, float] | None
    """95 % interval of the mean over seeds (Student t), where there are at least 2 seeds."""
    n_seeds: int
    verdict: str
    """``agrees``, ``differs``, ``not measured`` or ``no paper value``."""
    why: str
    data: str
    """``published dataset`` or ``simulator``."""
    seeds_without: int = 0
    """Seeds that ran but gave no value (an agent that never reached the level of "episodes to learn"): the
    mean is over the others, and the row says so."""
    detail: str = ""
    """The claim's :attr:`Claim.detail` text from the metrics ("" where there is none)."""


def _seed_values(metrics: Mapping[str, Any], claim: Claim) -> tuple[list[float], int]:
    """The claim's per-seed values and how many seeds gave none; no values where the claim's value came from
    the published dataset (the seeds are simulated runs, the published log is one)."""
    raw = lookup(metrics, claim.seeds)
    if _data_source(metrics, claim) == "published dataset" or not isinstance(raw, Sequence) or isinstance(raw, str):
        return [], 0
    if claim.minus_seeds is not None:  # a difference per seed: both lists, paired by seed
        other = lookup(metrics, claim.minus_seeds)
        if not isinstance(other, Sequence) or isinstance(other, str) or len(other) != len(raw):
            return [], 0
        raw = [None if _number(a) is None or _number(b) is None else _number(a) - _number(b)
               for a, b in zip(raw, other)]
    values = [v for v in map(_number, raw) if v is not None]
    return values, (len(raw) - len(values)) if values else 0


def _interval(values: Sequence[float], unit: str = "") -> tuple[float, float] | None:
    """The 95 % Student-t interval of the mean; a fraction's (unit ``%``) kept within [0, 1]."""
    if len(values) < 2:
        return None
    from scipy import stats

    a = np.asarray(values, float)
    half = float(stats.t.ppf(0.975, len(a) - 1) * a.std(ddof=1) / math.sqrt(len(a)))
    lo, hi = float(a.mean()) - half, float(a.mean()) + half
    return (max(lo, 0.0), min(hi, 1.0)) if unit == "%" else (lo, hi)


def _agrees(claim: Claim, value: float) -> bool:
    if claim.kind == "within":
        return abs(value - claim.paper) <= claim.tolerance + 1e-12
    if claim.kind == "at_most":
        return value <= claim.paper + claim.tolerance + 1e-12
    return value >= claim.paper - claim.tolerance - 1e-12


def _data_source(metrics: Mapping[str, Any], claim: Claim) -> str:
    if claim.source == "ingest" and lookup(metrics, "ingest.source") == "published":
        return "published dataset"
    return "simulator"


def _why(metrics: Mapping[str, Any], c: Claim) -> str:
    budget = lookup(metrics, c.metric.split(".", 1)[0] + ".budget") or lookup(metrics, "train.budget")
    if budget == "ci":
        return REASONS["ci_budget"]
    unknown = "no known reason: worth a look"
    if c.episodes is None:
        return REASONS.get(c.reason, unknown)
    episodes = _number(lookup(metrics, c.episodes))
    if episodes is None or episodes >= c.paper_episodes:  # the run was as long as the paper's
        return REASONS.get(c.full_budget_reason, unknown)
    return REASONS[c.reason].format(episodes=int(episodes), paper_episodes=c.paper_episodes)


def evaluate(metrics: Mapping[str, Any], claims: Sequence[Claim] = CLAIMS) -> list[Row]:
    """One :class:`Row` per claim, from ``metrics`` (``{stem: parsed metrics/stem.json}``); absent → not measured."""
    rows = []
    for c in claims:
        if c.kind not in KINDS:
            raise ValueError(f"claim {c.name!r}: kind {c.kind!r} is not one of {KINDS}")
        seeds, without = _seed_values(metrics, c)
        value = float(np.mean(seeds)) if seeds else _number(lookup(metrics, c.metric))
        if value is not None and c.minus is not None and not (seeds and c.minus_seeds):
            other = _number(lookup(metrics, c.minus))
            value = None if other is None else value - other
        why = ""
        if value is None:
            verdict, why = "not measured", f"no {c.metric}" + (f" / {c.minus}" if c.minus else "") + " in metrics"
        elif c.kind == "no_paper_value":
            verdict = "no paper value"
        elif _agrees(c, value):
            verdict = "agrees"
        else:
            verdict, why = "differs", _why(metrics, c)
        detail = lookup(metrics, c.detail) if value is not None else None
        rows.append(Row(c, value, _interval(seeds, c.unit), len(seeds) if seeds else (0 if value is None else 1),
                        verdict, why, _data_source(metrics, c), without,
                        detail if isinstance(detail, str) else ""))
    return rows


def verdict_counts(rows: Sequence[Row]) -> dict[str, int]:
    """How many of the paper's claims (rows beyond the paper left out) got each verdict, and ``claims``/``beyond``."""
    paper = [r for r in rows if not r.claim.beyond_paper]
    counts = {v.replace(" ", "_"): sum(r.verdict == v for r in paper) for v in VERDICTS}
    return {"claims": len(paper), **counts, "beyond_paper": len(rows) - len(paper)}


def summary_line(rows: Sequence[Row]) -> str:
    """``"Claims: 26 of the paper — 13 agree, 11 differ, 1 not measured, 1 without a paper number; 3 rows beyond
    the paper."``"""
    n = verdict_counts(rows)
    extra = f", {n['no_paper_value']} without a paper number" if n["no_paper_value"] else ""
    return (f"Claims: {n['claims']} of the paper — {n['agrees']} agree, {n['differs']} differ, "
            f"{n['not_measured']} not measured{extra}; {n['beyond_paper']} rows beyond the paper.")


def _fmt(value: float | None, unit: str) -> str:
    if value is None:
        return "—"
    if unit == "%":
        return f"{100 * value:.1f} %"
    if unit == "pp":  # a difference of two fractions, in percentage points (may be negative)
        return f"{100 * value:+.1f} pp"
    if unit in ("episodes", "manipulations", "atoms"):
        return f"{value:.0f}"
    text = f"{value:.3f}"
    return f"{text} {unit}" if unit else text


def _tolerance(c: Claim) -> str:
    if c.kind == "no_paper_value":
        return "—"
    t = _fmt(c.tolerance, c.unit).replace(".0 %", " pp").replace(" %", " pp")
    if c.tolerance == 0 and c.kind != "within":
        return {"at_most": "≤ paper", "at_least": "≥ paper"}[c.kind]
    if c.paper == 0 and c.kind == "at_most":
        return f"≤ {t}"
    return {"within": f"± {t}", "at_most": f"≤ paper + {t}", "at_least": f"≥ paper − {t}"}[c.kind]


def _paper(c: Claim) -> str:
    if c.paper_text:
        return c.paper_text
    if c.paper is None:
        return "no number"
    prefix = {"at_least": "> ", "at_most": "≤ "}.get(c.kind, "~ " if c.unit == "episodes" else "")
    return prefix + _fmt(c.paper, c.unit)


def _reproduced(r: Row) -> str:
    text = _fmt(r.value, r.claim.unit)
    if r.value is None:
        return "not measured" if not r.claim.beyond_paper else "not yet measured"
    of = f" of {r.n_seeds + r.seeds_without}" if r.seeds_without else ""
    detail = f"; {r.detail[:300]}" if r.detail else ""
    if r.interval is not None:
        lo, hi = (_fmt(v, r.claim.unit) for v in r.interval)
        return f"{text} (95 % CI {lo} – {hi}, {r.n_seeds}{of} seeds){detail}"
    return f"{text} (1{of} seed{'s' if of else ''}){detail}"


def _verdict(r: Row) -> str:
    return r.verdict + (f": {r.why}" if r.why and r.verdict == "differs" else "")


_NOTE = ("A value over several seeds is their mean with the 95 % Student-t interval of the mean; \"1 seed\" is "
         "one run. \"data\" says whether the published dataset or the simulator stood behind the value.")
_STYLE = ("<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
          "td,th{border:1px solid #bbb;padding:4px 6px;vertical-align:top;font-size:90%}"
          ".agrees{background:#e6f4ea}.differs{background:#fdecea}.not{background:#f3f3f3}"
          "img{max-width:160px;max-height:90px}</style>")
_COLUMNS = ("claim", "paper", "reproduced", "tolerance", "verdict", "data", "figure")


def _cells(r: Row) -> list[str]:
    return [r.claim.name, _paper(r.claim), _reproduced(r), _tolerance(r.claim), _verdict(r), r.data,
            r.claim.figure]


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|")


def render_markdown(rows: Sequence[Row], moved: Sequence[str] | None = None, header: str = "",
                    figures_dir: str = "../figures") -> str:
    """The report as Markdown: the summary line, the claims table, the reasons, and what moved since the commit."""
    lines = ["# Reproduction report", "", summary_line(rows), ""]
    if header:
        lines += [header, ""]
    lines += ["| " + " | ".join(_COLUMNS) + " |", "|" + " --- |" * len(_COLUMNS)]
    for r in rows:
        cells = [_md_escape(c) for c in _cells(r)]
        if r.claim.figure:
            cells[-1] = f"[{r.claim.figure}]({figures_dir}/{r.claim.figure}.png)"
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", _NOTE, ""]
    lines += _moved_section(moved)
    return "\n".join(lines) + "\n"


def _moved_section(moved: Sequence[str] | None) -> list[str]:
    title = (f"## Metrics against the committed ones (git HEAD), numbers within {MOVE_REL_TOL:g} relative or "
             f"{MOVE_ABS_TOL:g} absolute count as unchanged")
    head = [title, ""]
    if moved is None:
        return head + ["no committed metrics to compare with", ""]
    if not moved:
        return head + ["nothing moved", ""]
    return head + [f"- {m}" for m in moved] + [""]


def render_html(rows: Sequence[Row], moved: Sequence[str] | None = None, header: str = "",
                figures_dir: str = "../figures") -> str:
    """The report as one HTML page: the same table, each figure as a thumbnail linking to the full image."""
    e = html.escape
    out = ["<!DOCTYPE html>", "<html><head><meta charset='utf-8'><title>Reproduction report</title>", _STYLE,
           "</head><body>", "<h1>Reproduction report</h1>", f"<p>{e(summary_line(rows))}</p>"]
    if header:
        out.append(f"<p>{e(header)}</p>")
    out.append("<table><tr>" + "".join(f"<th>{e(c)}</th>" for c in _COLUMNS) + "</tr>")
    for r in rows:
        cls = {"agrees": "agrees", "differs": "differs"}.get(r.verdict, "not")
        cells = [f"<td>{e(c)}</td>" for c in _cells(r)[:-1]]
        f = r.claim.figure
        src = f"{figures_dir}/{f}.png"
        cells.append(f"<td><a href='{e(src)}'><img src='{e(src)}' alt='{e(f)}'><br>{e(f)}</a></td>" if f
                     else "<td></td>")
        out.append(f"<tr class='{cls}'>" + "".join(cells) + "</tr>")
    out += ["</table>", f"<p>{e(_NOTE)}</p>"]
    moved_lines = _moved_section(moved)
    out.append(f"<h2>{e(moved_lines[0].lstrip('# '))}</h2><ul>"
               + "".join(f"<li>{e(m.lstrip('- '))}</li>" for m in moved_lines[2:] if m) + "</ul>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def derived_metrics(metrics: Mapping[str, Any], curve: Any | None, schedule: str | None) -> dict[str, Any]:
    """The values the report derives (``metrics/report.json``): episodes to learn / adapt, scans saved."""
    out: dict[str, Any] = {}
    if curve is not None and schedule:
        out.update(learning_episodes(curve, schedule))
    scans = _number(lookup(metrics, "train.scans_per_manipulation"))
    if scans is not None:
        out["scans_saved"] = 1.0 - scans
    per_seed = lookup(metrics, "train.per_seed.scans_per_manipulation")
    if isinstance(per_seed, Sequence) and not isinstance(per_seed, str):
        out["per_seed"] = {"scans_saved": [None if _number(v) is None else 1.0 - v for v in per_seed]}
    return out


def load_metrics(folder: str | Path) -> dict[str, Any]:
    """Every ``folder/*.json`` parsed, by stem."""
    return {p.stem: json.loads(p.read_text()) for p in sorted(Path(folder).glob("*.json"))}


def committed_metrics(names: Sequence[str], ref: str = "HEAD", root: str | Path = ".",
                      folder: str = "metrics") -> dict[str, Any] | None:
    """The metrics files ``names`` as committed at ``ref`` (``git show``); None where git has none of them."""
    if not _GIT_REF.fullmatch(ref):
        raise ValueError(f"committed_ref {ref!r} is not a git revision name (letters, digits, '_./~^-', "
                         "not starting with '-')")
    found = {}
    for name in names:
        try:
            text = subprocess.run(["git", "show", f"{ref}:{folder}/{name}.json"], cwd=root, capture_output=True,
                                  text=True, check=True, timeout=30).stdout
        except (OSError, subprocess.SubprocessError):
            continue
        try:
            found[name] = json.loads(text)
        except json.JSONDecodeError:
            continue
    return found or None


def _flatten(node: Any, prefix: str, out: dict[str, Any]) -> dict[str, Any]:
    if isinstance(node, Mapping):
        for k, v in node.items():
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
    else:
        out[prefix] = node
    return out


def _same(a: Any, b: Any) -> bool:
    na, nb = _number(a), _number(b)
    if na is not None and nb is not None:
        return abs(na - nb) <= MOVE_ABS_TOL + MOVE_REL_TOL * max(abs(na), abs(nb))
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def compare_metrics(fresh: Mapping[str, Any], committed: Mapping[str, Any] | None) -> list[str] | None:
    """What moved from ``committed`` to ``fresh`` (both ``{stem: metrics}``), one line each; None: nothing committed."""
    if committed is None:
        return None
    new, old = _flatten(fresh, "", {}), _flatten(committed, "", {})
    lines = []
    for key in sorted(set(new) | set(old)):
        if key not in old:
            lines.append(f"{key}: new ({new[key]!r})")
        elif key not in new:
            lines.append(f"{key}: gone (was {old[key]!r})")
        elif not _same(old[key], new[key]):
            lines.append(f"{key}: {old[key]!r} → {new[key]!r}")
    return lines


def write_report(rows: Sequence[Row], moved: Sequence[str] | None, folder: str | Path = "reports",
                 header: str = "", stem: str = "reproduction") -> tuple[Path, Path]:
    """Write ``folder/stem.md`` and ``folder/stem.html`` (figures linked as ``../figures/NAME.png``)."""
    folder = Path(folder)
    md, page = folder / f"{stem}.md", folder / f"{stem}.html"
    atomic_write_bytes(md, render_markdown(rows, moved, header).encode())
    atomic_write_bytes(page, render_html(rows, moved, header).encode())
    return md, page


def metrics_tables(shown: Mapping[str, Any], precision: int = 5) -> str:
    """``dvc metrics show --json`` as one short two-column table per metrics file (metric, value), where dvc
    prints one row per file with every key a column. Lists (the ``per_seed`` values) are left out, as dvc
    leaves them out; numbers are rounded to ``precision`` decimals, as dvc rounds them."""
    out = []
    for rev, by_rev in shown.items():
        for path, entry in (by_rev or {}).get("data", {}).items():
            if "error" in (entry or {}):
                out += [f"{path}{f' ({rev})' if rev else ''}: {entry['error']}", ""]
                continue
            flat = {k: v for k, v in _flatten(entry.get("data", {}), "", {}).items() if not isinstance(v, list)}
            cells = [(k, f"{round(v, precision):g}" if isinstance(v, float) else str(v)) for k, v in flat.items()]
            width = max([len("metric")] + [len(k) for k, _ in cells])
            out += [f"{path}{f' ({rev})' if rev else ''}", f"  {'metric':<{width}}  value"]
            out += [f"  {k:<{width}}  {v}" for k, v in cells] + [""]
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    """``dvc metrics show --json | python -m atomlib.report tables``: :func:`metrics_tables` of the JSON on stdin."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m atomlib.report", description=main.__doc__)
    ap.add_argument("command", choices=["tables"], help="tables: dvc metrics show --json on stdin as short tables")
    ap.add_argument("--precision", type=int, default=5, help="decimals of a number (default 5, as dvc)")
    args = ap.parse_args(argv)
    try:
        shown = json.loads(sys.stdin.read() or "{}")
    except json.JSONDecodeError as exc:
        print(f"stdin is not the JSON of dvc metrics show --json: {exc}", file=sys.stderr)
        return 2
    print(metrics_tables(shown, args.precision), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
