"""Long training runs on every simulated species/tip preset: does a run that learnt the task keep it?

One run per preset (fast mode, ``SACConfig.recommended()`` unless ``--config`` overrides fields; the
supplement's setup, :func:`atomlib.pipeline.training.train_many`), ``--episodes`` episodes each. Printed as JSON
per preset: the success over consecutive ``--window``-episode windows, where the rolling success first reached
``--reach``, the worst rolling window after that and its episode (:func:`atomlib.agent.learnt_stability`), the
re-exploration starts, the final α per action component, the wall time and the CPU time of the run. Runs go side by side, one core each
(``--workers``).

    PYTHONPATH=$PWD python benchmarks/bench_stability.py [--episodes 3000] [--presets ag:tip1,co_highbias:tip1]
        [--seeds 0] [--config '{"reexplore_drop": 0.3}'] [--out results.json]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import time
from typing import Any

PRESETS = "ag:tip1,ag:tip2,ag:tip3,co_close:tip1,co_highbias:tip1"


def one_run(species: str, tip: str, seed: int, episodes: int, window: int, reach: float,
            overrides: dict[str, Any]) -> dict[str, Any]:
    """Train one agent on one preset and summarise its success curve."""
    import numpy as np

    from atomlib.agent import SACConfig, Trainer, learnt_stability
    from atomlib.env import AtomManipulationEnv

    t0, c0 = time.perf_counter(), time.process_time()
    env = AtomManipulationEnv(species=species, tip=tip, sim_seed=seed, fast=True)
    tr = Trainer(env, SACConfig.recommended(**overrides), seed=seed, durable=False)
    tr.run(episodes, progress=False)
    env.close()
    s = np.asarray(tr.history["success"], dtype=float)
    blocks = [round(float(s[i:i + window].mean()), 3) for i in range(0, len(s) - window + 1, window)]
    return {"preset": f"{species}:{tip}", "seed": seed, "episodes": episodes,
            **learnt_stability(tr.history["success"], window, reach), "windows": blocks,
            "reexplorations": list(tr.reexploration.starts), "alphas": [float(f"{a:.3g}") for a in tr.agent.alphas],
            "wall_s": round(time.perf_counter() - t0, 1), "cpu_s": round(time.process_time() - c0, 1)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=3000)
    p.add_argument("--presets", default=PRESETS, help="comma-separated SPECIES:TIP")
    p.add_argument("--seeds", default="0", help="comma-separated seeds")
    p.add_argument("--window", type=int, default=100)
    p.add_argument("--reach", type=float, default=0.95)
    p.add_argument("--config", default="{}", help="SACConfig.recommended overrides, a JSON object")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--out", default=None, help="also write the JSON here, rewritten as each run ends")
    a = p.parse_args(argv)
    overrides = json.loads(a.config)
    if not isinstance(overrides, dict):
        p.error(f"--config must be a JSON object, got {a.config!r}")
    jobs = []
    for item in a.presets.split(","):
        species, sep, tip = item.strip().partition(":")
        if not sep or not species or not tip:
            p.error(f"preset {item!r} is not SPECIES:TIP (e.g. co_highbias:tip1)")
        jobs += [(species, tip, int(seed)) for seed in a.seeds.split(",")]

    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    out: dict[str, Any] = {"episodes": a.episodes, "window": a.window, "reach": a.reach, "config": overrides,
                           "runs": []}
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=a.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(one_run, sp, tip, seed, a.episodes, a.window, a.reach, overrides)
                   for sp, tip, seed in jobs]
        for f in as_completed(futures):
            out["runs"].append(f.result())
            out["runs"].sort(key=lambda r: (r["preset"], r["seed"]))
            out["wall_s"] = round(time.perf_counter() - t0, 1)
            if a.out:
                with open(a.out, "w") as fh:
                    json.dump(out, fh, indent=1)
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
