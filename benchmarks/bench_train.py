"""atomlib's SAC + HER (+ ERE) against Stable-Baselines3's SAC with its HerReplayBuffer, printed as JSON.

Same env (AtomManipulationEnv, fast mode), same episode budget, same seeds (at least three), gradient updates
done at the end of each episode. atomlib runs as a user gets it (``--preset``, default the recommended
configuration); SB3 gets the paper's Table 1 (``SACConfig.paper()``: lr 3e-4, 2 × 256, batch 64, buffer 10⁶,
γ 0.9, τ 0.005, automatic entropy from α = 1 with target −6, HER 'future' with three goals, one update per
manipulation; ``--sb3-preset same`` gives it atomlib's hyper-parameters instead). SB3 has no ERE. Reported per
agent: wall time per 1000 episodes, episodes until the rolling-100 training success is within 2 points of the
``tuned`` policy's with mean error within 0.005 nm, and the precision of its deterministic policy after training
(success, mean error, nearest-site rate on ``--eval-episodes`` held-out episodes; the tuned policy on the same
episodes beside them), each with mean, min and max over the seeds. Runs are interleaved (atomlib seed 0, SB3
seed 0, atomlib seed 1, ...) and pinned to one core with one thread, so both see the same machine load.

SB3's agent is the pipeline's peer, :class:`atomlib.pipeline.sb3_peer.SB3Peer` (the pretrain stage's), so the
benchmark and the figure measure the same thing; its step infos are cut to the keys SB3 reads, so SB3 does not
deep-copy the current traces of every sampled transition — in SB3's favour.

What SB3's SAC does not have, and so does not get: atomlib's action frame (``action_frame``, the actor's tip end
as an offset from the target along/across its direction), one α per action component (with ``--sb3-preset same``
SB3 gets one α with the sum of the components' targets), the averaged actor of the deterministic policy and the
re-exploration after a drop in success (never fires on a fixed tip).

    python benchmarks/bench_train.py [--episodes 1000] [--seeds 0,1,2] [--tip tip1] [--set FIELD=JSON ...]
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


def run_sb3(tip: str, seed: int, episodes: int, cfg, eval_episodes: int = 0) -> dict[str, Any]:
    """SB3's SAC + HER as the pipeline builds it (:class:`atomlib.pipeline.sb3_peer.SB3Peer`), trained for
    ``episodes`` episodes."""
    from atomlib.pipeline.sb3_peer import SB3Peer

    peer = SB3Peer(tip, seed, cfg)
    t0 = time.perf_counter()
    peer.train_to(episodes)
    wall = time.perf_counter() - t0
    out = {**{k: list(v) for k, v in peer.history.items()}, "wall_s": wall, "updates": peer.updates}
    if eval_episodes:
        from bench_agent import deterministic_eval

        out["deterministic_eval"] = deterministic_eval(peer.policy(), tip, seed, eval_episodes)
    peer.close()
    return out


def run_atomlib(tip: str, seed: int, episodes: int, cfg, out_dir: str | None = None,
                eval_episodes: int = 0) -> dict[str, Any]:
    import torch

    from atomlib.agent import Trainer
    from atomlib.env import AtomManipulationEnv

    torch.set_num_threads(1)
    env = AtomManipulationEnv(tip=tip, sim_seed=seed, fast=True)
    tr = Trainer(env, cfg, seed=seed, out_dir=out_dir)
    t0 = time.perf_counter()
    tr.run(episodes, progress=False)
    wall = time.perf_counter() - t0
    h = tr.history
    out = {"success": h["success"], "error_nm": h["error_nm"], "steps": h["steps"], "wall_s": wall,
           "updates": tr.agent.n_updates}
    if eval_episodes:
        from bench_agent import deterministic_eval

        out["deterministic_eval"] = deterministic_eval(tr.agent.policy(deterministic=True), tip, seed, eval_episodes)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tip", default="tip1")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--preset", choices=["recommended", "paper"], default="recommended", help="base SACConfig")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=JSON", help="override a SACConfig field")
    ap.add_argument("--sb3-preset", choices=["paper", "same"], default="paper",
                    help="SB3's hyper-parameters: the paper's Table 1 (SACConfig.paper()) or atomlib's (--preset, --set)")
    ap.add_argument("--eval-episodes", type=int, default=500,
                    help="after training, evaluate each deterministic policy this many episodes (0: skip)")
    ap.add_argument("--with-log", action="store_true", help="also time atomlib with its episode log and checkpoints")
    ap.add_argument("--jsonl", default=None, help="append one JSON line per finished run")
    ap.add_argument("--cpu", type=int, default=None, help="pin to this core (default: the lowest allowed one)")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0)) if args.cpu is None else args.cpu})

    sys.path.insert(0, os.path.dirname(__file__))
    from bench_agent import spread, tuned_reference

    from atomlib.agent import SACConfig, episodes_to_threshold
    from atomlib.agent.train import rolling_metrics

    overrides = {k: json.loads(v) for k, _, v in (s.partition("=") for s in args.set)}
    cfg = SACConfig.paper(**overrides) if args.preset == "paper" else SACConfig.recommended(**overrides)
    sb3_cfg = SACConfig.paper() if args.sb3_preset == "paper" else cfg
    ref = tuned_reference(args.tip)
    tuned_det = {}
    if args.eval_episodes:
        from bench_agent import deterministic_eval

        from atomlib.policies import FixedPolicy

        tuned = FixedPolicy(**ref["params"])  # the policy tuned_reference tuned and measured
    seeds = [int(s) for s in args.seeds.split(",")]
    if len(seeds) < 3:
        print(f"warning: {len(seeds)} seed(s); the comparison is meant over at least 3", file=sys.stderr)
    rows: dict[str, list[dict[str, Any]]] = {"atomlib": [], "sb3": []}
    for seed in seeds:
        if args.eval_episodes:
            tuned_det[seed] = deterministic_eval(tuned, args.tip, seed, args.eval_episodes)
        for name, fn, c in (("atomlib", run_atomlib, cfg), ("sb3", run_sb3, sb3_cfg)):
            r = fn(args.tip, seed, args.episodes, c, eval_episodes=args.eval_episodes)
            n = len(r["success"])
            ett = episodes_to_threshold(r["success"], r["error_nm"], ref["success_rate"], ref["mean_error_nm"])
            rate, err = rolling_metrics(r["success"], r["error_nm"])
            row = {"agent": name, "seed": seed, "episodes": n, "wall_s": round(r["wall_s"], 2),
                   "wall_s_per_1000_episodes": round(r["wall_s"] / n * 1000, 2), "updates": r["updates"],
                   "ms_per_update": round(r["wall_s"] / max(r["updates"], 1) * 1000, 3),
                   "manipulations": int(np.sum(r["steps"])), "episodes_to_threshold": ett,
                   "final_rolling100_success": float(rate[-1]), "final_rolling100_mean_error_nm": float(err[-1]),
                   "rolling100_success_every_100": [round(float(x), 3) for x in rate[99::100]],
                   "deterministic_eval": r.get("deterministic_eval")}
            rows[name].append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
            if args.jsonl:
                with open(args.jsonl, "a") as f:
                    f.write(json.dumps({**row, "overrides": overrides, "tip": args.tip}) + "\n")
    with_log = None
    if args.with_log:
        import tempfile

        with tempfile.TemporaryDirectory() as d:
            r = run_atomlib(args.tip, seeds[0], args.episodes, cfg, out_dir=os.path.join(d, "run"))
        with_log = {"seed": seeds[0], "wall_s_per_1000_episodes": round(r["wall_s"] / len(r["success"]) * 1000, 2)}

    def agg(name: str) -> dict[str, Any]:
        w = [r["wall_s_per_1000_episodes"] for r in rows[name]]
        e = [r["episodes_to_threshold"] for r in rows[name]]
        reached = [x for x in e if x is not None]
        return {"wall_s_per_1000_episodes_mean": round(float(np.mean(w)), 2), "wall_s_per_1000_episodes": w,
                "ms_per_update_mean": round(float(np.mean([r["ms_per_update"] for r in rows[name]])), 3),
                "episodes_to_threshold": e, "seeds_reached": len(reached),
                # a seed that never reached the threshold counts as the whole budget (a lower bound on its cost)
                "episodes_to_threshold_mean_censored": float(np.mean([x if x is not None else args.episodes for x in e])),
                "deterministic_eval": spread([r["deterministic_eval"] for r in rows[name]])}

    a, s = agg("atomlib"), agg("sb3")
    tuned_summary = spread(list(tuned_det.values()))
    print(json.dumps({
        "benchmark": "atomlib SAC+HER+ERE vs SB3 SAC+HerReplayBuffer", "tip": args.tip, "episodes": args.episodes,
        "seeds": seeds, "preset": args.preset, "config": cfg.to_dict(), "sb3_preset": args.sb3_preset,
        "sb3_config": sb3_cfg.to_dict(), "tuned": ref, "tuned_deterministic_eval": tuned_summary,
        "tuned_deterministic_eval_per_seed": tuned_det, "atomlib": a, "sb3": s,
        "speedup_wall_time": round(s["wall_s_per_1000_episodes_mean"] / a["wall_s_per_1000_episodes_mean"], 3),
        "speedup_per_update": round(s["ms_per_update_mean"] / a["ms_per_update_mean"], 3),
        "data_efficiency_ratio_sb3_over_atomlib": round(
            s["episodes_to_threshold_mean_censored"] / a["episodes_to_threshold_mean_censored"], 3),
        "atomlib_with_log_and_checkpoints": with_log,
        "runs": rows, "python": platform.python_version(), "machine": platform.machine(),
    }))


if __name__ == "__main__":
    main()
