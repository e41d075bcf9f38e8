"""The baseline policy through each real driver on its emulator vs the simulator itself, printed as JSON.

For each tip and backend (``sim`` directly, ``createc-emulator``, ``nanonis-emulator``) it runs
``evaluate_policy(baseline_policy(), AtomManipulationEnv(backend=...), episodes, seed)`` on the same simulated
sample (same seed) and reports the success rate, its standard error, the difference to the simulator with
its z-score (independent-binomial standard error, conservative since the runs share the seed) and the speed.
Pinned to one CPU core with single-threaded numerical libraries.

    python benchmarks/e2e_drivers.py [--episodes 500] [--tips tip1,tip3] [--seed 0]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

BACKENDS = ("sim", "createc-emulator", "nanonis-emulator")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--tips", default="tip1,tip3")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.episodes < 1:
        raise SystemExit(f"--episodes must be >= 1, got {args.episodes}")
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    import cv2

    cv2.setNumThreads(1)
    from atomlib.backends import open_backend
    from atomlib.env import AtomManipulationEnv
    from atomlib.policies import baseline_policy, evaluate_policy

    results = []
    for tip in [t.strip() for t in args.tips.split(",") if t.strip()]:
        rows = {}
        for backend in BACKENDS:
            scope = open_backend(backend, tip=tip, seed=args.seed)
            env = AtomManipulationEnv(backend=scope)
            t0 = time.perf_counter()
            res = evaluate_policy(baseline_policy(), env, args.episodes, args.seed, progress=False)
            wall = time.perf_counter() - t0
            scope.close()
            steps = res["mean_steps"] * args.episodes
            rows[backend] = {
                "success_rate": res["success_rate"],
                "success_stderr": res["success_stderr"],
                "mean_steps": res["mean_steps"],
                "mean_error_nm": res["mean_error_nm"],
                "wall_s": round(wall, 3),
                "env_steps_per_s": round(steps / wall, 1),
            }
        base = rows["sim"]
        for backend in BACKENDS[1:]:
            r = rows[backend]
            diff = r["success_rate"] - base["success_rate"]
            se = math.hypot(r["success_stderr"], base["success_stderr"])
            r["difference_to_sim"] = round(diff, 4)
            r["z"] = round(diff / se, 2) if se > 0 else (0.0 if diff == 0 else math.inf)
        results.append({"tip": tip, "episodes": args.episodes, "seed": args.seed, "backends": rows})
    print(
        json.dumps(
            {
                "benchmark": "e2e_drivers",
                "python": platform.python_version(),
                "machine": platform.machine(),
                "results": results,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
