"""Sweep wall time, printed as JSON: the same small trials one by one and on a local Ray instance of 2 workers.

Each trial is a short fast-mode training run (atomlib.sweep.Trial) into its own run folder below a temporary
directory; the Ray time includes starting and stopping the local instance, as a user sees it. Both runs give
the same trials' results (checked). On a machine with fewer idle cores than workers the speed-up is smaller.

    python benchmarks/bench_sweep.py [--episodes 30] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=30, help="episodes per trial")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--tips", default="tip1,tip2")
    ap.add_argument("--seeds", default="0,1")
    args = ap.parse_args()
    from atomlib.sweep import grid, run_sweep

    trials = grid({"episodes": args.episodes, "overrides": {"hidden_sizes": [32, 32]}},
                  tip=args.tips.split(","), seed=[int(s) for s in args.seeds.split(",")])
    out: dict = {"trials": len(trials), "episodes_per_trial": args.episodes, "workers": args.workers}
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for backend in ("sequential", "ray"):
            t0 = time.perf_counter()
            res = run_sweep(trials, os.path.join(tmp, backend), backend=backend, workers=args.workers,
                            durable=False)
            out[f"{backend}_wall_s"] = round(time.perf_counter() - t0, 2)
            out[f"{backend}_trial_wall_s"] = [row["trial_wall_s"] for row in res["trials"]]
            results[backend] = [(row["rolling100_success"], row["alpha"]) for row in res["trials"]]
    out["speedup"] = round(out["sequential_wall_s"] / out["ray_wall_s"], 2)
    out["same_results"] = results["sequential"] == results["ray"]
    out["cpus"] = os.cpu_count()
    out["load_average_1min"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    out["python"] = platform.python_version()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
