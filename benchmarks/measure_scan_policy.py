"""Scans saved by the scan policy, and what they cost in success, printed as JSON.

For each policy and tip condition, two arms on the same seeds: the env's default (scan after every
manipulation) and the paper's scan policy (CNN pretrained on simulated tip1–3 traces, empirical formula c = 4,
random verification scans with p, a scan whenever the episode ends). Each episode is reset with its own seed
(``seed + episode``), so both arms see the same targets and the same first manipulation; they part only after a
skipped scan.

Reported per arm: success rate, mean error (observed and true), manipulations per episode and

* ``scans_per_manipulation`` — post-manipulation scans / manipulations (the paper's ~0.9);
* ``scan_rate_moved`` — of manipulations that truly moved the adatom (> 0.1 nm), the fraction scanned at once;
* ``scan_rate_avoidable`` — of manipulations that did not move it and did not end the episode (the only
  scans the classifier can save), the fraction scanned anyway (ideally p);
* ``scans_per_episode_with_reset`` — every rendered frame including the reset scan and re-centring scans.

The second part (``continuous``) runs unseeded episodes back to back like ``evaluate_policy`` with
``reuse_end_scan=True``: the episode-end scan then serves as the next reset's, which is where a policy that
succeeds in one manipulation can still save scans.

The paper's rule cannot go much below one scan per manipulation for a good policy (nearly every manipulation
moves the adatom); ``benchmarks/measure_scans_predicted.py`` measures the landing predictor that skips those
scans too.

    python benchmarks/measure_scan_policy.py [--episodes 500] [--p 0.2] [--weights PATH] [--policies tuned,random]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import math
import time

import numpy as np


def _r(x, nd=4):
    return None if x is None else round(float(x), nd)


def run_arm(policy, tip: str, episodes: int, seed: int, scan_policy=None, *, per_episode_seed: bool = True):
    """Episodes of ``policy`` on ``tip``; per-episode outcomes and per-manipulation scan bookkeeping."""
    from atomlib.env import AtomManipulationEnv

    env = AtomManipulationEnv(tip=tip, sim_seed=seed, scan_policy=scan_policy)
    act = policy.action if hasattr(policy, "action") else (lambda _e, o: policy(o))
    ep_rows, steps = [], []
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep if (per_episode_seed or ep == 0) else None)
        frames = info["scans"]
        prev_true = info["true_adatom_nm"]
        for t in range(env.max_steps):
            obs, r, term, trunc, info = env.step(act(env, obs))
            frames += info["scans"]
            true_now = info["true_adatom_nm"]
            moved = prev_true is not None and true_now is not None and float(np.linalg.norm(true_now - prev_true)) > 0.1
            end = bool(term or trunc)
            steps.append({"scanned": bool(info["scanned"]), "moved": moved, "end": end,
                          "reason": info.get("scan_reason", "every_step")})
            prev_true = true_now
            if end:
                break
        ep_rows.append({"success": bool(info["is_success"]), "error_nm": info["error_nm"],
                        "true_error_nm": info.get("true_error_nm"), "steps": t + 1, "frames": frames})
    env.close()
    return ep_rows, steps


def summarise(ep_rows, steps) -> dict:
    succ = np.array([e["success"] for e in ep_rows])
    ok = [e for e in ep_rows if e["success"]]
    sc = np.array([s["scanned"] for s in steps])
    mv = np.array([s["moved"] for s in steps])
    end = np.array([s["end"] for s in steps])
    avoid = ~mv & ~end
    reasons: dict[str, int] = {}
    for s in steps:
        if s["scanned"]:
            reasons[s["reason"]] = reasons.get(s["reason"], 0) + 1
    n = len(ep_rows)
    return {
        "episodes": n,
        "success_rate": _r(succ.mean()),
        "success_stderr": _r(math.sqrt(succ.mean() * (1 - succ.mean()) / n)),
        "mean_error_nm": _r(np.mean([e["error_nm"] for e in ok])) if ok else None,
        "true_mean_error_nm": _r(np.mean([e["true_error_nm"] for e in ok])) if ok else None,
        "manipulations": len(steps),
        "manipulations_per_episode": _r(len(steps) / n),
        "moved_fraction": _r(mv.mean()),
        "scans_per_manipulation": _r(sc.mean()),
        "scan_rate_moved": _r(sc[mv].mean()) if mv.any() else None,
        "missed_moves": int((mv & ~sc).sum()),
        "avoidable_manipulations": int(avoid.sum()),
        "scan_rate_avoidable": _r(sc[avoid].mean()) if avoid.any() else None,
        "scans_per_episode_with_reset": _r(np.mean([e["frames"] for e in ep_rows])),
        "scan_reasons": reasons,
    }


def paired(a_rows, b_rows) -> dict:
    a = np.array([e["success"] for e in a_rows], dtype=float)
    b = np.array([e["success"] for e in b_rows], dtype=float)
    d = b - a
    return {"success_diff_points": _r(100 * d.mean(), 2),
            "paired_stderr_points": _r(100 * d.std(ddof=1) / math.sqrt(len(d)), 2) if len(d) > 1 else None,
            "episodes_differing": int((d != 0).sum()),
            "within_1_point": bool(abs(d.mean()) <= 0.01 + 1e-12)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--tips", default="tip1,tip3")
    ap.add_argument("--policies", default="tuned,baseline,random", help="tuned, baseline, random, agent:PATH")
    ap.add_argument("--p", type=float, default=0.2, help="random verification scan probability")
    ap.add_argument("--c", type=float, default=4.0, help="empirical formula threshold")
    ap.add_argument("--seed", type=int, default=300)
    ap.add_argument("--weights", default=None, help="pretrained classifier (made and saved here when missing)")
    ap.add_argument("--n-train", type=int, default=10_000)
    ap.add_argument("--continuous", type=int, default=500, help="episodes of the back-to-back part (0: skip)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from atomlib.classifier import load_or_pretrain
    from atomlib.env import AtomManipulationEnv
    from atomlib.policies import RandomPolicy, baseline_policy, tune_fixed_policy
    from atomlib.scan_policy import ScanPolicy
    from atomlib.traces import EmpiricalFormula

    t0 = time.perf_counter()
    clf, pre = load_or_pretrain(args.weights, n_traces=args.n_train)
    pre["seconds"] = round(time.perf_counter() - t0, 1)

    def make_scan_policy(seed: int, **kw) -> ScanPolicy:
        return ScanPolicy(clf, formula=EmpiricalFormula(args.c), random_scan_prob=args.p, seed=seed, **kw)

    results, continuous = {}, {}
    for tip in args.tips.split(","):
        for name in args.policies.split(","):
            if name == "tuned":
                make = lambda tip=tip: AtomManipulationEnv(tip=tip, sim_seed=200, fast=True)
                pol, search = tune_fixed_policy(make, episodes=150, seed=200, progress=False)
                extra = {"policy_params": search["best"]}
            elif name == "baseline":
                pol, extra = baseline_policy(), {}
            elif name == "random":
                pol, extra = None, {"note": "uniform random actions: an untrained agent's manipulations"}
            elif name.startswith("agent:"):
                from atomlib.agent import load_agent  # a trained SAC agent: its deterministic policy

                agent, run = load_agent(name.split(":", 1)[1])
                pol = agent.policy(deterministic=True)
                extra = {"agent_episodes_trained": run.get("episodes_done"), "agent_trained_on": run.get("tip")}
            else:
                raise SystemExit(f"unknown policy {name!r}")
            t1 = time.perf_counter()
            mk = (lambda: RandomPolicy(seed=args.seed)) if name == "random" else (lambda pol=pol: pol)
            a_rows, a_steps = run_arm(mk(), tip, args.episodes, args.seed)
            b_rows, b_steps = run_arm(mk(), tip, args.episodes, args.seed, make_scan_policy(args.seed))
            key = "agent" if name.startswith("agent:") else name
            results[f"{key}/{tip}"] = {**extra, "every_step": summarise(a_rows, a_steps),
                                        "scan_policy": summarise(b_rows, b_steps), "paired": paired(a_rows, b_rows),
                                        "seconds": round(time.perf_counter() - t1, 1)}
            if args.continuous and (name == "tuned" or name.startswith("agent:")):
                a_rows, a_steps = run_arm(pol, tip, args.continuous, args.seed, per_episode_seed=False)
                b_rows, b_steps = run_arm(pol, tip, args.continuous, args.seed,
                                          make_scan_policy(args.seed, reuse_end_scan=True), per_episode_seed=False)
                continuous[f"{key}/{tip}"] = {"every_step": summarise(a_rows, a_steps),
                                               "scan_policy_reuse_end_scan": summarise(b_rows, b_steps)}
    out = {"benchmark": "scan_policy", "config": {"episodes": args.episodes, "p": args.p, "c": args.c,
                                                    "seed": args.seed, "classifier": pre},
           "per_episode_seeds": results, "continuous": continuous,
           "seconds": round(time.perf_counter() - t0, 1)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
