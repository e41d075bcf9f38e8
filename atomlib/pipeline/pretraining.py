"""The pretrain stage: one agent pretrained across the tip prior, met on tips it never saw.

:func:`pretrain_stage_agent` pretrains the agent (:func:`atomlib.agent.pretrain.pretrain`: one SAC + HER agent
across ``prior:0``, ``prior:1``, … with hazards on and a context of its last manipulations) into a normal run
folder that :func:`atomlib.agent.pretrain.load_pretrained` reads. :func:`compare_on_tip` meets one tip with every
policy of :data:`METHODS`, each evaluated deterministically on the same episodes (sim seed and episode seed
``seed``): the tuned four-parameter policy (:func:`atomlib.policies.tuned_policy`, tuned on the held-out stream),
the pretrained agent zero-shot (its context fills from its own manipulations and its landing model is refitted to
their drags, :mod:`atomlib.agent.online_landing`; no weight update), the pretrained
agent fine-tuned online (:func:`atomlib.agent.pretrain.finetune`, the pretraining's replay kept), atomlib's agent
from scratch (:meth:`SACConfig.recommended`, the per-tip configuration) and SB3's SAC + HER (the paper's Table 1,
:class:`~atomlib.pipeline.sb3_peer.SB3Peer`). The three that learn online do so on another stream of the same tip
(``seed + 1``) for the same episodes, and are evaluated after 0, a fifth, half and all of them
(:data:`CURVE_FRACTIONS`): the curves of the stage's figure. :func:`summarise` turns the rows into the metrics.
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from atomlib.agent.pretrain import (
    PRETRAIN,
    SCHEDULE_TIPS,
    finetune,
    load_pretrained,
    make_context_env,
    pretrain,
    pretrained_policy,
)
from atomlib.agent.sac import SACConfig
from atomlib.agent.train import Trainer
from atomlib.env import AtomManipulationEnv
from atomlib.params import scaled
from atomlib.pipeline.outputs import fresh_dir
from atomlib.policies import evaluate_policy, tuned_policy
from atomlib.sim.presets import PRIOR_PREFIX, check_tip_name

__all__ = [
    "BARS",
    "CURVE_FRACTIONS",
    "LEARNERS",
    "METHODS",
    "PER_SEED_KEYS",
    "compare_on_tip",
    "curve_points",
    "over_seeds",
    "pretrain_stage_agent",
    "run_seed",
    "stage_metrics",
    "stage_timings",
    "stage_tips",
    "summarise",
    "tables",
]

METHODS = ("tuned", "zero_shot", "finetuned", "scratch", "sb3")
"""The policies met on every tip (see the module)."""
LEARNERS = ("finetuned", "scratch", "sb3")
"""The methods that learn online on the tip, evaluated along the way."""
CURVE_FRACTIONS = (0.0, 0.2, 0.5, 1.0)
"""Where along the online episodes the learners are evaluated (fractions of ``finetune_episodes``)."""
METRICS = ("success_rate", "mean_error_nm", "nearest_site_rate")
"""What each evaluation reports (:func:`atomlib.policies.evaluate_policy`'s keys)."""


def stage_tips(unseen_from: int, unseen_tips: int, tips: str, *, pretrain_episodes: int, tip_every: int,
               budget: str = "full", ci_scale: float = 1.0, block: int = 0) -> list[str]:
    """The stage's evaluation tips: ``unseen_tips`` prior tips from ``prior:unseen_from`` and the presets of
    ``tips`` (comma-separated), each count scaled for the budget (at least one of each). ``ValueError`` naming
    the value when a prior tip is one the pretraining meets (``prior:0`` … ``prior:episodes / tip_every − 1``).

    ``block`` k takes the k-th run of as many prior tips after those (``prior:unseen_from + k·n`` …): each
    pretraining seed meets unseen tips of its own, so the spread over seeds holds the draw of the tips too (as at
    a microscope, where the next tip is whatever the prior gives) and the seeds together meet seeds × n tips."""
    if isinstance(block, bool) or not isinstance(block, int) or block < 0:
        raise ValueError(f"block must be a non-negative integer, got {block!r}")
    for name, v in (("unseen_from", unseen_from), ("unseen_tips", unseen_tips), ("pretrain_episodes",
                    pretrain_episodes), ("tip_every", tip_every)):
        if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "unseen_from" else 1):
            raise ValueError(f"pretrain.{name} must be a {'non-negative' if name == 'unseen_from' else 'positive'} "
                             f"integer, got {v!r}")
    seen = min(math.ceil(pretrain_episodes / tip_every), SCHEDULE_TIPS)
    if unseen_from < seen:
        raise ValueError(f"pretrain.unseen_from={unseen_from}: prior:{unseen_from} is among the tips pretraining "
                         f"meets (prior:0 … prior:{seen - 1} for {pretrain_episodes} episodes of {tip_every} per "
                         f"tip); start the unseen tips at {seen} or later (e.g. {SCHEDULE_TIPS})")
    presets = [check_tip_name(t.strip()) for t in tips.split(",") if t.strip()]
    if any(t.startswith(PRIOR_PREFIX) or t == "random" for t in presets):
        raise ValueError(f"pretrain.tips={tips!r} must name presets (tip1, …); the prior's tips are unseen_from/"
                         "unseen_tips")
    n_prior = scaled(unseen_tips, budget, ci_scale, minimum=1)
    n_preset = scaled(len(presets), budget, ci_scale, minimum=1) if presets else 0
    first = unseen_from + block * n_prior
    return [f"{PRIOR_PREFIX}{first + i}" for i in range(n_prior)] + presets[:n_preset]


def curve_points(episodes: int) -> list[int]:
    """The online episode counts at which the learners are evaluated: :data:`CURVE_FRACTIONS` of ``episodes``."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"pretrain.finetune_episodes must be a positive integer, got {episodes!r}")
    return sorted({round(f * episodes) for f in CURVE_FRACTIONS})


def pretrain_stage_agent(out_dir: str | Path, *, episodes: int, seed: int, tip_every: int = PRETRAIN["tip_every"],
                         context: int = PRETRAIN["context"], progress: bool = True) -> dict[str, Any]:
    """Pretrain the stage's agent into the run folder ``out_dir`` (emptied first); returns the pretraining's
    summary with ``wall_s`` and ``cpu_s`` (this process's CPU time: the wall time on an idle core)."""
    out = fresh_dir(out_dir)
    t0, c0 = time.perf_counter(), time.process_time()
    summary = pretrain(out, episodes=int(episodes), seed=int(seed), tip_every=int(tip_every), context=int(context),
                       progress=progress, durable=False)
    return {**summary, "wall_s": round(time.perf_counter() - t0, 2), "cpu_s": round(time.process_time() - c0, 2)}


def _measure(policy: Any, env, episodes: int, seed: int) -> dict[str, Any]:
    try:
        res = evaluate_policy(policy, env, int(episodes), int(seed), progress=False)
    finally:
        env.close()
    return {k: res[k] for k in METRICS}


class _Clock:
    """Wall and CPU seconds of each named piece of work."""

    def __init__(self) -> None:
        self.times: dict[str, dict[str, float]] = {}

    def add(self, name: str, t0: float, c0: float) -> None:
        entry = self.times.setdefault(name, {"wall_s": 0.0, "cpu_s": 0.0})
        entry["wall_s"] = round(entry["wall_s"] + time.perf_counter() - t0, 3)
        entry["cpu_s"] = round(entry["cpu_s"] + time.process_time() - c0, 3)


def compare_on_tip(agent_dir: str | Path, tip: str, *, seed: int, eval_episodes: int, tune_episodes: int,
                   finetune_episodes: int, sb3_config: SACConfig | None = None, peers: bool = True) -> dict[str, Any]:
    """Every policy of :data:`METHODS` on ``tip`` (see the module). Returns ``{"tip", "final": {method: metrics},
    "curve": [{"method", "episodes", metrics…}, …], "tuned_params", "timings"}``; the final metrics of a learner
    are those after all ``finetune_episodes``. With ``peers`` False the agents from scratch (atomlib's and SB3's,
    the slowest part) are left out, their metrics None: the stage's further seeds measure the pretrained agent
    only."""
    tip, seed = check_tip_name(tip), int(seed)
    points = curve_points(int(finetune_episodes))
    clock = _Clock()

    def timed(name, fn, *args):
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            return fn(*args)
        finally:
            clock.add(name, t0, c0)

    def plain_env():
        return AtomManipulationEnv(tip=tip, sim_seed=seed, fast=True)

    agent, run = load_pretrained(agent_dir)  # first: a per-tip agent is refused before any work
    k = run["context_k"]
    tuned, search = timed("tuned", lambda: tuned_policy(tip, seed, int(tune_episodes), progress=False))
    final = {"tuned": timed("tuned", _measure, tuned, plain_env(), eval_episodes, seed)}
    final["zero_shot"] = timed("zero_shot", _measure, pretrained_policy(agent), make_context_env(tip, seed, k),
                               eval_episodes, seed)
    curve = [{"method": "finetuned", "episodes": 0, **final["zero_shot"]}]
    with tempfile.TemporaryDirectory(prefix="atomlib-finetune-") as tmp:
        ft_dir = Path(tmp) / "run"
        for n in points[1:]:
            timed("finetuned", lambda n=n: finetune(agent_dir, ft_dir, tip=tip, episodes=n, seed=seed + 1,
                                                    resume=ft_dir.exists(), progress=False, durable=False))
            tuned_agent, _ = load_pretrained(ft_dir)
            curve.append({"method": "finetuned", "episodes": n, **timed(
                "finetuned", _measure, pretrained_policy(tuned_agent), make_context_env(tip, seed, k),
                eval_episodes, seed)})
    if peers:
        _from_scratch(tip, seed, points, curve, timed, plain_env, eval_episodes, sb3_config)
    for m in LEARNERS:
        final[m] = {key: c[key] for c in curve if c["method"] == m and c["episodes"] == points[-1] for key in METRICS}
        final[m] = final[m] or {key: None for key in METRICS}
    return {"tip": tip, "final": final, "curve": curve, "tuned_params": search["best"], "timings": clock.times}


def _from_scratch(tip, seed, points, curve, timed, plain_env, eval_episodes, sb3_config) -> None:
    """atomlib SAC and SB3 SAC + HER from scratch on another stream of ``tip``, evaluated at ``points`` into
    ``curve`` (see :func:`compare_on_tip`)."""
    scratch_env = AtomManipulationEnv(tip=tip, sim_seed=seed + 1, fast=True)
    scratch = Trainer(scratch_env, SACConfig.recommended(), seed=seed + 1, durable=False)
    peer = timed("sb3", lambda: _sb3_peer(tip, seed + 1, sb3_config))
    try:
        for n in points:
            if n:
                timed("scratch", lambda n=n: scratch.run(n, progress=False))
                timed("sb3", peer.train_to, n)
            curve.append({"method": "scratch", "episodes": n, **timed(
                "scratch", _measure, scratch.agent.policy(deterministic=True), plain_env(), eval_episodes, seed)})
            curve.append({"method": "sb3", "episodes": n, **timed("sb3", _measure, peer.policy(), plain_env(),
                                                                  eval_episodes, seed)})
    finally:
        scratch_env.close()
        peer.close()


def _sb3_peer(tip: str, seed: int, config: SACConfig | None):
    from atomlib.pipeline.sb3_peer import SB3Peer

    return SB3Peer(tip, seed, config if config is not None else SACConfig.paper())


def _gap(a: Mapping[str, Any], ref: Mapping[str, Any]) -> dict[str, float | None]:
    """``a`` minus the tuned policy's ``ref``: success and nearest-site rate (fractions), mean error (nm)."""
    def d(key: str) -> float | None:
        if a.get(key) is None or ref.get(key) is None:
            return None
        return round(float(a[key]) - float(ref[key]), 6)
    return {"success": d("success_rate"), "error_nm": d("mean_error_nm"), "nearest": d("nearest_site_rate")}


def _mean(values: Sequence[float | None]) -> float | None:
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return float(np.mean(v)) if v else None


BARS = {("zero_shot", "success"): -0.03, ("finetuned", "success"): -0.01, ("finetuned", "error_nm"): 0.002,
        ("finetuned", "nearest"): -0.02}
"""The bars a tip is held to against the tuned policy on it, (method, gap) → limit: zero-shot success within 3
points; after the online episodes success within 1 point, mean error at most 0.002 nm above and nearest-site rate
at most 2 points below."""


def _misses_bar(gap: Mapping[str, float | None], what: str, limit: float) -> bool:
    value = gap[what]
    return value is None or (value > limit if what == "error_nm" else value < limit)


def _fmt_gap(value: float | None, scale: float, unit: str, digits: int) -> str:
    return "n/a" if value is None else f"{scale * value:+.{digits}f} {unit}"


def _worst_text(tip: str, gap: Mapping[str, float | None], unseen: Mapping[str, Any] | None, method: str) -> str:
    """``worst tip prior:1004: -6.0 pts; over the unseen tips error +0.0040 nm, nearest site -3.0 pts``."""
    text = f"worst tip {tip}: {_fmt_gap(gap['success'], 100, 'pts', 1)}"
    if unseen is not None:
        g = unseen[f"{method}_gap"]
        text += (f"; mean over the unseen tips: error {_fmt_gap(g['error_nm'], 1, 'nm', 4)}, nearest site "
                 f"{_fmt_gap(g['nearest'], 100, 'pts', 1)}")
    return text


def summarise(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The metrics of one seed's rows of :func:`compare_on_tip`: per tip the success, mean error and nearest-site
    rate of every method and the zero-shot and fine-tuned gaps to the tuned policy; over the unseen prior tips
    (``unseen``) and over the presets (``presets``) each method's means and the mean gaps; the worst tip of the
    zero-shot and of the fine-tuned success gap over all tips (and a line naming it, for the report); the tips
    missing each of :data:`BARS`. Gaps: success and nearest-site rate as fractions, mean error in nm."""
    if not rows:
        raise ValueError("no tips to summarise")
    per_tip, gaps = {}, {}
    for r in rows:
        fin = r["final"]
        gaps[r["tip"]] = {m: _gap(fin[m], fin["tuned"]) for m in ("zero_shot", "finetuned")}
        per_tip[r["tip"]] = {m: {"success": fin[m]["success_rate"], "error_nm": fin[m]["mean_error_nm"],
                                 "nearest": fin[m]["nearest_site_rate"]} for m in METHODS}
        per_tip[r["tip"]].update({f"{m}_gap": gaps[r["tip"]][m] for m in ("zero_shot", "finetuned")})

    def group(tips: list[str]) -> dict[str, Any] | None:
        if not tips:
            return None
        out: dict[str, Any] = {"tips": len(tips)}
        for m in METHODS:
            out[m] = {k: _mean([per_tip[t][m][k] for t in tips]) for k in ("success", "error_nm", "nearest")}
        for m in ("zero_shot", "finetuned"):
            out[f"{m}_gap"] = {k: _mean([gaps[t][m][k] for t in tips]) for k in ("success", "error_nm", "nearest")}
        return out

    tips = [r["tip"] for r in rows]
    unseen = [t for t in tips if t.startswith(PRIOR_PREFIX)]
    summary: dict[str, Any] = {"unseen": group(unseen), "presets": group([t for t in tips if t not in unseen])}
    for m in ("zero_shot", "finetuned"):
        worst = min(tips, key=lambda t: gaps[t][m]["success"])
        summary[f"worst_{m}"] = {"tip": worst, **gaps[worst][m]}
        summary[f"worst_{m}_text"] = _worst_text(worst, gaps[worst][m], summary["unseen"], m)
    online = max(c["episodes"] for r in rows for c in r["curve"])
    summary["worst_finetuned_text"] = f"after {online} online episodes; " + summary["worst_finetuned_text"]
    summary["bars"] = {}
    for (m, what), limit in BARS.items():
        missed = [t for t in tips if _misses_bar(gaps[t][m], what, limit)]
        summary["bars"][f"{m}_{what}"] = {"limit": limit, "met": not missed, "missed_on": missed}
    return {"per_tip": per_tip, "summary": summary}


def run_seed(agent_dir: str | Path, *, seed: int, tips: Sequence[str], episodes: int, tip_every: int, context: int,
             eval_episodes: int, tune_episodes: int, finetune_episodes: int, progress: bool = True,
             peers: bool = True) -> dict[str, Any]:
    """One seed of the stage: pretrain into ``agent_dir``, then :func:`compare_on_tip` on each of ``tips`` (with
    the agents from scratch where ``peers``). Returns ``{"seed", "pretrain" (its summary), "rows", "per_tip",
    "summary"}`` (:func:`summarise`)."""
    pre = pretrain_stage_agent(agent_dir, episodes=episodes, seed=seed, tip_every=tip_every, context=context,
                               progress=progress)
    rows = [compare_on_tip(agent_dir, t, seed=seed, eval_episodes=eval_episodes, tune_episodes=tune_episodes,
                           finetune_episodes=finetune_episodes, peers=peers)
            for t in tqdm(list(tips), desc="tips", file=sys.stderr, disable=not progress)]
    return {"seed": int(seed), "pretrain": pre, "rows": rows, **summarise(rows)}


def tables(rows: Sequence[Mapping[str, Any]]):
    """``(curve, final)`` DataFrames of :func:`compare_on_tip` rows: the learners' evaluations along the online
    episodes (``tip, method, episodes, success_rate, mean_error_nm, nearest_site_rate``) and every method's final
    evaluation (``tip, method, …``), the inputs of :func:`atomlib.figures.pretrain.fig_pretrain_unseen_tips`."""
    import pandas as pd

    curve = pd.DataFrame([{"tip": r["tip"], **c} for r in rows for c in r["curve"]])
    final = pd.DataFrame([{"tip": r["tip"], "method": m, **r["final"][m]} for r in rows for m in METHODS])
    return curve, final


PER_SEED_KEYS = {"zero_shot_gap": ("zero_shot_gap", "success"), "finetuned_gap": ("finetuned_gap", "success"),
                 "finetuned_error_gap_nm": ("finetuned_gap", "error_nm"),
                 "finetuned_nearest_gap": ("finetuned_gap", "nearest")}
"""``per_seed`` list → (gap, key) of the unseen tips' summary: the report's spreads over pretraining seeds."""


def stage_metrics(results: Sequence[Mapping[str, Any]], settings: Mapping[str, Any]) -> dict[str, Any]:
    """metrics/pretrain.json of :func:`run_seed` results (the first seed's per tip and summary, every seed's
    unseen-tip gaps under ``per_seed``), with the stage's ``settings`` (budget, counts, tips); no timings."""
    first = results[0]
    per_tip = {t: {"tuned_success": v["tuned"]["success"], "zero_shot_gap": v["zero_shot_gap"]["success"],
                   "finetuned_gap": v["finetuned_gap"]["success"], "finetuned_error_gap_nm": v["finetuned_gap"]["error_nm"]}
               for t, v in first["per_tip"].items()}

    def unseen_gap(res, gap, key):
        group = res["summary"]["unseen"] or res["summary"]["presets"]
        return group[gap][key]

    return {**dict(settings), "seeds": [r["seed"] for r in results], "over_seeds": over_seeds(results),
            "tips_seen_in_pretraining": len(first["pretrain"]["tips_seen"]),
            "pretrain_rolling100_success": first["pretrain"]["rolling100_success"],
            "per_tip": per_tip, "summary": first["summary"],
            "per_seed": {name: [unseen_gap(r, gap, key) for r in results] for name, (gap, key) in PER_SEED_KEYS.items()}}


def over_seeds(results: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Every seed's unseen prior tips together (each seed meets tips of its own, :func:`stage_tips`'s ``block``):
    how many, the mean zero-shot and fine-tuned success gaps, on how many each of :data:`BARS` holds, and the
    worst tip of the zero-shot gap with its seed."""
    rows = [(r["seed"], t, v) for r in results for t, v in r["per_tip"].items() if t.startswith(PRIOR_PREFIX)]
    if not rows:
        return {"unseen_tips": 0}
    worst = min(rows, key=lambda x: x[2]["zero_shot_gap"]["success"])
    met = {f"{m}_{what}": sum(not _misses_bar(v[f"{m}_gap"], what, limit) for _, _, v in rows)
           for (m, what), limit in BARS.items()}
    online = max(c["episodes"] for r in results for row in r["rows"] for c in row["curve"])
    n, seeds, gap = len(rows), len(results), worst[2]["zero_shot_gap"]["success"]
    return {"unseen_tips": n,
            **{f"{m}_gap_success": _mean([v[f"{m}_gap"]["success"] for _, _, v in rows]) for m in ("zero_shot", "finetuned")},
            "bars_met_on": met,
            "worst_zero_shot": {"tip": worst[1], "seed": worst[0], "success_gap": gap},
            "zero_shot_text": f"{n} unseen tips over {seeds} seed(s): within 3 pts of tuned on "
                              f"{met['zero_shot_success']}; worst {worst[1]} (seed {worst[0]}): "
                              f"{_fmt_gap(gap, 100, 'pts', 1)}",
            "finetuned_text": f"after {online} online episodes, of {n} unseen tips: success within 1 pt on "
                              f"{met['finetuned_success']}, error within 0.002 nm on {met['finetuned_error_nm']}, "
                              f"nearest site within 2 pts on {met['finetuned_nearest']}"}


def stage_timings(results: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """timings/pretrain.json (not a stage output: clock readings): per seed the pretraining's wall and CPU seconds and each method's per tip."""
    out = {}
    for r in results:
        methods: dict[str, dict[str, float]] = {}
        for row in r["rows"]:
            for m, t in row["timings"].items():
                acc = methods.setdefault(m, {"wall_s": 0.0, "cpu_s": 0.0})
                acc["wall_s"] = round(acc["wall_s"] + t["wall_s"], 2)
                acc["cpu_s"] = round(acc["cpu_s"] + t["cpu_s"], 2)
        out[str(r["seed"])] = {"pretrain": {k: r["pretrain"][k] for k in ("wall_s", "cpu_s")}, "tips": methods,
                               "per_tip": {row["tip"]: row["timings"] for row in r["rows"]}}
    return out
