"""Data efficiency of the SAC + HER + ERE agent, printed as JSON: episodes until the rolling-100 training success
is within ``--success-tol`` of the ``tuned`` fixed policy's and its mean error within ``--error-tol-nm``; and the
precision of the deterministic policy against the tuned policy's on the same held-out episodes.

One training run at a time, one thread (the machine is shared). Each finished run is also appended as one JSON
line to ``--jsonl`` so that a long sweep can be watched and is not lost if interrupted. After training, the
deterministic policy (tanh of the mean, no exploration noise) is evaluated for ``--eval-episodes`` episodes on a
fresh simulator of the final tip (``deterministic_eval``): the training curve's error includes the exploration
noise, the tuned policy's does not. The tuned policy (tuned on seed 0's held-out stream, as the pipeline's) runs the
same evaluation episodes; per tip the JSON gives both policies' success, mean error and nearest-site rate (the
fraction of successes on the lattice site nearest the target), mean, min and max over the seeds.

    python benchmarks/bench_agent.py --tips tip1,tip3 --seeds 0,1,2,3,4 --episodes 1000 [--no-her] [--no-ere]
    python benchmarks/bench_agent.py --adapt --tips tip3 --pre-tip tip2 --pre-episodes 500 --episodes 300
    python benchmarks/bench_agent.py --adapt ... --set reexplore_drop=0.3 --set reexplore_forget=true
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import platform
import sys
import time
from typing import Any

import numpy as np


def tuned_reference(tip: str, episodes: int = 1000, seed: int = 0) -> dict[str, Any]:
    """The tuned fixed policy's success and mean error: what `python -m atomlib evaluate --policy tuned --tip TIP
    --episodes 1000 --seed 0 --fast --quiet` prints (the same code path)."""
    from atomlib.cli import build_parser

    args = build_parser().parse_args(["evaluate", "--policy", "tuned", "--tip", tip, "--episodes", str(episodes),
                                      "--seed", str(seed), "--fast", "--quiet"])
    out = args.func(args)
    return {"success_rate": out["success_rate"], "mean_error_nm": out["mean_error_nm"], "params": out["tuned_params"]}


def _no_worse(a: float | None, b: float | None, higher_is_better: bool = False) -> bool:
    """``a`` at or below ``b`` (at or above with ``higher_is_better``); False where either is None (an
    evaluation without a single success has no error and no nearest-site rate: it does not meet a bar)."""
    if a is None or b is None:
        return False
    return a >= b if higher_is_better else a <= b


def _mean(summary: dict[str, float] | None) -> float | None:
    return None if summary is None else summary["mean"]


def spread(evals: list[dict[str, Any] | None]) -> dict[str, Any] | None:
    """Mean, min and max over seeds of each number of :func:`deterministic_eval` (None without evaluations)."""
    evals = [e for e in evals if e is not None]
    if not evals:
        return None
    out: dict[str, Any] = {}
    for k in ("success_rate", "mean_error_nm", "nearest_site_rate", "mean_steps"):
        v = [e[k] for e in evals if e[k] is not None]
        out[k] = {"mean": float(np.mean(v)), "min": float(np.min(v)), "max": float(np.max(v))} if v else None
    return out


def deterministic_eval(policy, tip: str, seed: int, episodes: int) -> dict[str, Any]:
    """A policy (``obs -> action``) on the held-out seed stream of ``seed`` (``atomlib.policies.held_out_env``):
    success, mean error and nearest-site rate of the successes, as the tuned policy's are measured."""
    from atomlib.policies import HELD_OUT_SEED_OFFSET, evaluate_policy, held_out_env

    ev = evaluate_policy(policy, held_out_env(tip, seed), episodes, seed=seed + HELD_OUT_SEED_OFFSET, progress=False)
    return {"episodes": episodes, **{k: ev[k] for k in ("success_rate", "mean_error_nm", "nearest_site_rate",
                                                       "mean_steps")}}


def tip_end_fit(tip_end_nm, n: int = 1000, seed: int = 0) -> dict[str, Any]:
    """The tip end (``tip_end_nm(target) -> (2,)`` nm, adatom at the origin) for ``n`` targets drawn as the env
    draws them: Fig. S5's fit x_end = slope·x_target + intercept (and y), and the radial one, the tip end along
    the target direction against the target distance (the tuned policy's is scale·d + overshoot)."""
    from atomlib.analysis import fit_linear
    from atomlib.env import AtomManipulationEnv

    env = AtomManipulationEnv(fast=True)
    rng = np.random.default_rng(seed)
    d = rng.uniform(env.min_target_nm, env.max_target_nm, n)
    th = rng.uniform(0, 2 * np.pi, n)
    t = np.stack([d * np.cos(th), d * np.sin(th)], 1)
    e = np.array([tip_end_nm(x) for x in t])
    along = np.einsum("ij,ij->i", e, t) / d
    keep = d < env.end_range_nm - 0.2  # away from the action box's clipping
    slope, intercept = np.polyfit(d[keep], along[keep], 1)
    return {"x": fit_linear(t[:, 0], e[:, 0]), "y": fit_linear(t[:, 1], e[:, 1]),
            "radial": {"slope": float(slope), "intercept_nm": float(intercept)}}


def agent_tip_end(agent, averaged: bool = True):
    """The agent's deterministic tip end for a target (nm, adatom at the origin)."""
    from atomlib.env import AtomManipulationEnv

    env = AtomManipulationEnv(fast=True)
    origin = np.zeros(2)
    return lambda t: env.action_to_physical(agent.act(origin, t, deterministic=True, averaged=averaged))["end_rel_nm"]


def agent_manipulation_parameters(agent, n: int = 200, seed: int = 0) -> dict[str, Any]:
    """Mean and spread of the deterministic policy's bias (mV), conductance (µA/V) and tip start (along and across
    the target direction, nm) over ``n`` targets drawn as the env draws them (adatom at the origin), and the agent's
    fitted landing model where it has one: what besides the tip end sets the landing."""
    from atomlib.env import AtomManipulationEnv

    env = AtomManipulationEnv(fast=True)
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(n):
        d, th = rng.uniform(env.min_target_nm, env.max_target_nm), rng.uniform(0, 2 * np.pi)
        u = np.array([np.cos(th), np.sin(th)])
        p = env.action_to_physical(agent.act(np.zeros(2), d * u, deterministic=True))
        s = p["start_rel_nm"]
        rows.append([p["bias_mV"], p["conductance_uA_per_V"], s @ u, s @ np.array([-u[1], u[0]])])
    rows = np.array(rows)
    names = ("bias_mV", "conductance_uA_per_V", "start_along_nm", "start_across_nm")
    return {**{k: {"mean": round(float(rows[:, i].mean()), 4), "std": round(float(rows[:, i].std()), 4)}
               for i, k in enumerate(names)}, "landing_model": getattr(agent, "geometry", None)}


def run_one(tip: str, seed: int, episodes: int, overrides: dict[str, Any], schedule: str | None = None,
            eval_episodes: int = 0) -> dict[str, Any]:
    import torch

    from atomlib.agent import SACConfig, Trainer
    from atomlib.env import AtomManipulationEnv

    torch.set_num_threads(1)
    env = AtomManipulationEnv(tip=tip, sim_seed=seed, fast=True)
    preset = overrides.pop("preset")
    cfg = SACConfig.paper(**overrides) if preset == "paper" else SACConfig.recommended(**overrides)
    tr = Trainer(env, cfg, seed=seed, tip_schedule=schedule)
    t0 = time.perf_counter()
    tr.run(episodes, progress=False)
    wall = time.perf_counter() - t0
    h = tr.history
    out = {"success": h["success"], "error_nm": h["error_nm"], "steps": h["steps"], "tip": h["tip"], "wall_s": wall,
           "updates": tr.agent.n_updates, "alpha": tr.agent.alpha, "config": cfg.to_dict(),
           "reexplorations": list(tr.reexploration.starts)}
    if eval_episodes:
        # The learnt policy without its exploration noise (tanh of the mean), on a fresh simulator of the final tip:
        # the training rolling error includes the stochastic policy's spread, the tuned policy's does not.
        out["deterministic_eval"] = deterministic_eval(tr.agent.policy(deterministic=True), h["tip"][-1], seed,
                                                       eval_episodes)
        out["deterministic_eval"]["tip_end_fit"] = tip_end_fit(agent_tip_end(tr.agent))
        out["deterministic_eval"]["parameters"] = agent_manipulation_parameters(tr.agent)
        if tr.agent.actor_avg is not None:  # the same run's actor itself: what the average changes
            out["deterministic_eval_actor"] = deterministic_eval(tr.agent.policy(deterministic=True, averaged=False),
                                                                 h["tip"][-1], seed, eval_episodes)
            out["deterministic_eval_actor"]["tip_end_fit"] = tip_end_fit(agent_tip_end(tr.agent, averaged=False))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tips", default="tip1,tip3")
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--episodes", type=int, default=1000, help="training episodes (after the change with --adapt)")
    ap.add_argument("--success-tol", type=float, default=None,
                    help="allowed shortfall of the success rate (default 0.02; 0.03 with --adapt, the issue's bars)")
    ap.add_argument("--error-tol-nm", type=float, default=0.005)
    ap.add_argument("--no-her", action="store_true")
    ap.add_argument("--no-ere", action="store_true")
    ap.add_argument("--preset", choices=["recommended", "paper"], default="recommended", help="base SACConfig")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=JSON", help="override a SACConfig field")
    ap.add_argument("--adapt", action="store_true", help="train on --pre-tip first, then switch to each tip")
    ap.add_argument("--pre-tip", default="tip2")
    ap.add_argument("--pre-episodes", type=int, default=600)
    ap.add_argument("--eval-episodes", type=int, default=200,
                    help="after training, evaluate the deterministic policy for this many episodes (0: skip)")
    ap.add_argument("--watch-drop", type=float, default=0.3, help="report where this reexplore_drop would fire")
    ap.add_argument("--watch-window", type=int, default=50, help="... with this reexplore_window")
    ap.add_argument("--jsonl", default=None, help="append one JSON line per finished run")
    ap.add_argument("--cpu", type=int, default=None, help="pin to this core (default: the lowest allowed one)")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0)) if args.cpu is None else args.cpu})

    from atomlib.agent import episodes_to_threshold
    from atomlib.agent.reexplore import performance_dropped
    from atomlib.agent.train import rolling_metrics

    overrides: dict[str, Any] = {}
    if args.no_her:
        overrides["her"] = False
    if args.no_ere:
        overrides["ere"] = False
    for item in args.set:
        k, _, v = item.partition("=")
        overrides[k] = json.loads(v)
    overrides["preset"] = args.preset
    if args.success_tol is None:
        args.success_tol = 0.03 if args.adapt else 0.02
    tips = args.tips.split(",")
    seeds = [int(s) for s in args.seeds.split(",")]
    refs = {t: tuned_reference(t) for t in tips}
    results: dict[str, Any] = {}
    for tip in tips:
        ref = refs[tip]
        per_seed = []
        tuned_det = []
        if args.eval_episodes:
            from atomlib.policies import FixedPolicy

            tuned = FixedPolicy(**ref["params"])  # the policy tuned_reference tuned and measured
            ref["tip_end_fit"] = tip_end_fit(tuned.tip_end_rel_nm)
        for seed in seeds:
            if args.eval_episodes:  # the tuned policy on the same held-out episodes as the agent's evaluation
                tuned_det.append(deterministic_eval(tuned, tip, seed, args.eval_episodes))
            if args.adapt:
                sched = f"0:{args.pre_tip},{args.pre_episodes}:{tip}"
                r = run_one(args.pre_tip, seed, args.pre_episodes + args.episodes, dict(overrides), sched,
                            args.eval_episodes)
                start = args.pre_episodes
            else:
                r = run_one(tip, seed, args.episodes, dict(overrides), eval_episodes=args.eval_episodes)
                start = 0
            ett = episodes_to_threshold(r["success"], r["error_nm"], ref["success_rate"], ref["mean_error_nm"],
                                        success_tol=args.success_tol, error_tol_nm=args.error_tol_nm, start=start)
            ett_s = episodes_to_threshold(r["success"], r["error_nm"], ref["success_rate"], 1e9,
                                          success_tol=args.success_tol, start=start)
            rate, err = rolling_metrics(r["success"][start:], r["error_nm"][start:])
            row = {"tip": tip, "seed": seed, "episodes_to_threshold": ett, "episodes_to_success_threshold": ett_s,
                   "final_rolling100_success": float(rate[-1]), "final_rolling100_mean_error_nm": float(err[-1]),
                   "best_rolling100_success": float(np.max(rate[99:])) if len(rate) >= 100 else None,
                   "rolling100_success_every_100": [round(float(x), 3) for x in rate[99::100]],
                   "rolling100_error_every_100": [round(float(x), 4) for x in err[99::100]],
                   "mean_steps_first_100": float(np.mean(r["steps"][start:start + 100])),
                   "mean_steps_last_100": float(np.mean(r["steps"][-100:])),
                   "wall_s": round(r["wall_s"], 1), "updates": r["updates"], "alpha": r["alpha"],
                   "reexplorations": r["reexplorations"], "deterministic_eval": r.get("deterministic_eval"),
                   "deterministic_eval_actor": r.get("deterministic_eval_actor")}
            if args.adapt:
                row["schedule"] = f"0:{args.pre_tip},{args.pre_episodes}:{tip}"
                pre_rate, _ = rolling_metrics(r["success"][:start], r["error_nm"][:start])
                row["pre_change_rolling100_success"] = float(pre_rate[-1])
                row["first_100_after_change_success"] = float(np.mean(r["success"][start:start + 100]))
            # Where a re-exploration with reexplore_drop = --watch-drop would first have started (runs are identical
            # up to that episode, so this tells from a run without it whether it would have fired)
            row["would_reexplore_at"] = next((e for e in range(1, len(r["success"]) + 1) if performance_dropped(
                r["success"][:e], args.watch_window, args.watch_drop)), None)
            ev = row["deterministic_eval"]
            if tuned_det:
                row["tuned_deterministic_eval"] = tuned_det[-1]
            if ev is not None and ev["mean_error_nm"] is not None:
                # the same bars as the training curve's, on the learnt policy without its exploration noise
                ev["meets_threshold"] = bool(ev["success_rate"] >= ref["success_rate"] - args.success_tol - 1e-12
                                             and ev["mean_error_nm"] <= ref["mean_error_nm"] + args.error_tol_nm)
            per_seed.append(row)
            if args.jsonl:
                with open(args.jsonl, "a") as f:
                    f.write(json.dumps({**row, "overrides": overrides}) + "\n")
            print(json.dumps(row), file=sys.stderr, flush=True)
        hits = [r["episodes_to_threshold"] for r in per_seed]
        limit = 300 if args.adapt else 1000
        agent_det = spread([r["deterministic_eval"] for r in per_seed])
        tuned_sum = spread(tuned_det)
        results[tip] = {"tuned": ref, "per_seed": per_seed,
                        "seeds_within_limit": int(sum(h is not None and h <= limit for h in hits)), "limit": limit,
                        # deterministic agent vs tuned policy on the same held-out episodes: mean, min, max over seeds
                        "agent_deterministic": agent_det, "tuned_deterministic": tuned_sum,
                        "agent_deterministic_actor": spread([r["deterministic_eval_actor"] for r in per_seed]),
                        "agent_vs_tuned": None if not (agent_det and tuned_sum) else {
                            # the means over seeds leave out a seed without successes; such a seed is counted
                            # here and meets neither per-seed bar
                            "seeds_without_successes": int(sum(
                                a["deterministic_eval"]["mean_error_nm"] is None for a in per_seed)),
                            "error_at_or_below_tuned": _no_worse(
                                _mean(agent_det["mean_error_nm"]), _mean(tuned_sum["mean_error_nm"])),
                            "nearest_site_at_or_above_tuned": _no_worse(
                                _mean(agent_det["nearest_site_rate"]), _mean(tuned_sum["nearest_site_rate"]), True),
                            "seeds_error_at_or_below_tuned": int(sum(
                                _no_worse(a["deterministic_eval"]["mean_error_nm"], t["mean_error_nm"])
                                for a, t in zip(per_seed, tuned_det, strict=True))),
                            "seeds_nearest_site_at_or_above_tuned": int(sum(
                                _no_worse(a["deterministic_eval"]["nearest_site_rate"], t["nearest_site_rate"], True)
                                for a, t in zip(per_seed, tuned_det, strict=True)))}}
    print(json.dumps({"benchmark": "agent data efficiency", "adapt": args.adapt, "overrides": overrides,
                      "episodes": args.episodes, "success_tol": args.success_tol, "error_tol_nm": args.error_tol_nm,
                      "seeds": seeds, "python": platform.python_version(), "results": results}))


if __name__ == "__main__":
    main()
