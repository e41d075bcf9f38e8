"""Scans during SAC training (the paper's setting for its "~90 % of manipulations scanned"), printed as JSON.

Two training runs from scratch with the same seed: the env's default (scan after every manipulation) and the
paper's scan policy (pretrained CNN + formula c = 4 + random scans with p + episode end), the CNN trained on
further during RL (``learn=True``: every scan-to-scan pair labels a trace, an update every 64). Per block of
episodes: post-manipulation scans per manipulation, the fraction of manipulations that truly moved the adatom,
moves left unscanned, success; and, at the end, both agents evaluated deterministically on the same seeds with
a scan after every manipulation.

    python benchmarks/measure_scan_policy_training.py [--episodes 2000] [--tip tip1] [--weights PATH] [--fast]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import time

import numpy as np


def _r(x, nd=4):
    return None if x is None else round(float(x), nd)


class _Recorder:
    """Wraps the env to keep, per manipulation, whether it was scanned and whether the adatom truly moved."""

    def __init__(self, env) -> None:
        self.env = env
        self.rows: list[tuple[int, bool, bool, bool]] = []
        self.episode = -1
        self._prev = None

    def __getattr__(self, name):
        return getattr(self.env, name)

    @property
    def unwrapped(self):
        return self.env

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        self.episode += 1
        self._prev = info.get("true_adatom_nm")
        return obs, info

    def step(self, a):
        obs, r, term, trunc, info = self.env.step(a)
        now = info.get("true_adatom_nm")
        moved = self._prev is not None and now is not None and float(np.linalg.norm(now - self._prev)) > 0.1
        self.rows.append((self.episode, bool(info["scanned"]), moved, bool(info["is_success"])))
        self._prev = now
        return obs, r, term, trunc, info


def blocks(rows, successes, block: int) -> list[dict]:
    ep = np.array([r[0] for r in rows])
    sc = np.array([r[1] for r in rows])
    mv = np.array([r[2] for r in rows])
    out = []
    for s in range(0, len(successes), block):
        m = (ep >= s) & (ep < s + block)
        out.append({"episodes": f"{s}-{s + block - 1}", "manipulations": int(m.sum()),
                    "scans_per_manipulation": _r(sc[m].mean()), "moved_fraction": _r(mv[m].mean()),
                    "missed_moves": int((mv & ~sc & m).sum()), "success_rate": _r(np.mean(successes[s:s + block]))})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=2000)
    ap.add_argument("--tip", default="tip1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--p", type=float, default=0.2)
    ap.add_argument("--block", type=int, default=250)
    ap.add_argument("--eval-episodes", type=int, default=500)
    ap.add_argument("--weights", default=None, help="pretrained classifier (made and saved here when missing)")
    ap.add_argument("--fast", action="store_true", help="observe true positions + noise instead of rendering scans")
    ap.add_argument("--arms", default="every_step,scan_policy", help="which runs (each is deterministic on its own)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from atomlib.agent.sac import SACConfig
    from atomlib.agent.train import Trainer
    from atomlib.classifier import load_or_pretrain
    from atomlib.env import AtomManipulationEnv
    from atomlib.scan_policy import ScanPolicy
    from atomlib.traces import EmpiricalFormula

    t0 = time.perf_counter()
    clf, _ = load_or_pretrain(args.weights)
    from atomlib.classifier_data import simulate_labelled_traces

    # the classifier on fresh traces of this tip before and after its continued training during RL
    held_out = simulate_labelled_traces(1000, tips=(args.tip,), seed=4242)
    clf_before = clf.evaluate(held_out.traces, held_out.labels)
    arms = {}
    agents = {}
    for name in args.arms.split(","):
        t1 = time.perf_counter()
        pol = None
        if name == "scan_policy":
            pol = ScanPolicy(clf, formula=EmpiricalFormula(4.0), random_scan_prob=args.p, seed=args.seed, learn=True)
        env = _Recorder(AtomManipulationEnv(tip=args.tip, sim_seed=args.seed, fast=args.fast, scan_policy=pol))
        tr = Trainer(env, SACConfig(), seed=args.seed, out_dir=None)
        tr.run(args.episodes, progress=False)
        succ = np.array(tr.history["success"], dtype=float)
        arms[name] = {"blocks": blocks(env.rows, succ, args.block),
                      "scans_per_manipulation": _r(np.mean([r[1] for r in env.rows])),
                      "manipulations": len(env.rows),
                      "success_last_block": _r(succ[-args.block:].mean()),
                      "seconds": round(time.perf_counter() - t1, 1)}
        if pol is not None:
            arms[name]["scan_policy_counts"] = dict(pol.counts)
            arms[name]["classifier_held_out"] = {
                "before_rl": {k: _r(v) for k, v in clf_before.items()},
                "after_rl": {k: _r(v) for k, v in clf.evaluate(held_out.traces, held_out.labels).items()},
                "updates": clf.n_updates}
        agents[name] = tr.agent
    # both final agents, deterministic, scanned after every manipulation, same seeds
    from atomlib.policies import evaluate_policy

    final = {}
    for name, agent in agents.items():
        res = evaluate_policy(agent.policy(deterministic=True), AtomManipulationEnv(tip=args.tip, sim_seed=900),
                              args.eval_episodes, 900, progress=False)
        final[name] = {k: _r(v) if isinstance(v, float) else v for k, v in res.items()}
    print(json.dumps({"benchmark": "scan_policy_training",
                      "config": {"episodes": args.episodes, "tip": args.tip, "seed": args.seed, "p": args.p,
                                 "fast": args.fast},
                      "training": arms, "final_evaluation": final,
                      "seconds": round(time.perf_counter() - t0, 1)}, indent=1))


if __name__ == "__main__":
    main()
