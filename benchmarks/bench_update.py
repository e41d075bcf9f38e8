"""Milliseconds per SAC update: the hand-written backward pass (``SACAgent.update``) against the same update
through autograd (``atomlib.agent.sac_reference.update``), printed as JSON.

Same networks (two agents of the same seed), the same minibatch every update (the size the trainer samples:
``batch_size`` transitions plus up to ``her_goals`` relabelled ones each), one thread, for the recommended and the
paper's configuration. Each variant runs ``--updates`` updates after a warm-up, ``--repeats`` times alternating;
the best repeat counts (the machine is shared).

    python benchmarks/bench_update.py [--updates 300] [--repeats 3]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import platform
import time

import numpy as np
import torch

from atomlib.agent import sac_reference
from atomlib.agent.replay import Batch
from atomlib.agent.sac import SACAgent, SACConfig


def minibatch(n: int, seed: int = 0) -> Batch:
    """A minibatch of ``n`` transitions with states in the env's ±2 nm range and actions in the box."""
    rng = np.random.default_rng(seed)
    xy = lambda: rng.uniform(-2, 2, (n, 2)).astype(np.float32)
    return Batch(xy(), xy(), rng.uniform(-1, 1, (n, 6)).astype(np.float32), rng.uniform(-1, 0, n).astype(np.float32),
                 xy(), (rng.random(n) < 0.3).astype(np.float32), n)


def ms_per_update(step, agent: SACAgent, batch: Batch, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        step(agent, batch)
    return 1e3 * (time.perf_counter() - t0) / n


def bench(name: str, cfg: SACConfig, updates: int, repeats: int) -> dict:
    rows = cfg.batch_size * (1 + (cfg.her_goals if cfg.her else 0))
    batch = minibatch(rows)
    fast, ref = (SACAgent(cfg, seed=0, end_range_nm=2.0) for _ in range(2))
    variants = {"hand_written": (SACAgent.update, fast), "autograd": (sac_reference.update, ref)}
    for step, agent in variants.values():  # warm-up: allocator, Adam state
        ms_per_update(step, agent, batch, 20)
    best = {k: float("inf") for k in variants}
    for _ in range(repeats):
        for k, (step, agent) in variants.items():
            best[k] = min(best[k], ms_per_update(step, agent, batch, updates))
    return {"config": name, "hidden_sizes": list(cfg.hidden_sizes), "batch_rows": rows,
            "action_frame": cfg.action_frame, "ms_per_update": {k: round(v, 4) for k, v in best.items()},
            "autograd_over_hand_written": round(best["autograd"] / best["hand_written"], 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--updates", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    results = [bench("recommended", SACConfig.recommended(), args.updates, args.repeats),
               bench("paper", SACConfig.paper(), args.updates, args.repeats)]
    print(json.dumps({"benchmark": "SAC update, hand-written vs autograd", "updates": args.updates,
                      "repeats": args.repeats, "torch": torch.__version__, "python": platform.python_version(),
                      "results": results}))


if __name__ == "__main__":
    main()
