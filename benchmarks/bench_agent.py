"""Data efficiency of the SAC + HER + ERE agent, printed as JSON: episodes until the rolling-100 training success
is within ``--success-tol`` of the ``tuned`` fixed policy's and its mean error within ``--error-tol-nm``.

One training run at a time, one thread (the machine is shared). Each finished run is also appended as one JSON
line to ``--jsonl`` so that a long sweep can be watched and is not lost if interrupted. After training, the
deterministic policy (tanh of the mean, no exploration noise) is evaluated for ``--eval-episodes`` episodes on a
fresh simulator of the final tip (``deterministic_eval``): the training curve's error includes the exploration
noise, the tuned policy's does not.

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
        from atomlib.policies import HELD_OUT_SEED_OFFSET, evaluate_policy, held_out_env

        ev = evaluate_policy(tr.agent.policy(deterministic=True), held_out_env(h["tip"][-1], seed), eval_episodes,
                             seed=seed + HELD_OUT_SEED_OFFSET, progress=False)
        out["deterministic_eval"] = {"episodes": eval_episodes, "success_rate": ev["success_rate"],
                                     "mean_error_nm": ev["mean_error_nm"], "mean_steps": ev["mean_steps"]}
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
        for seed in seeds:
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
                   "reexplorations": r["reexplorations"], "deterministic_eval": r.get("deterministic_eval")}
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
        results[tip] = {"tuned": ref, "per_seed": per_seed,
                        "seeds_within_limit": int(sum(h is not None and h <= limit for h in hits)), "limit": limit}
    print(json.dumps({"benchmark": "agent data efficiency", "adapt": args.adapt, "overrides": overrides,
                      "episodes": args.episodes, "success_tol": args.success_tol, "error_tol_nm": args.error_tol_nm,
                      "seeds": seeds, "python": platform.python_version(), "results": results}))


if __name__ == "__main__":
    main()
