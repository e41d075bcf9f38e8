"""Wall time of the train stage's further seeds, printed as JSON: the same seeds one after another in this
process and side by side on a local Ray instance (one task of one CPU each).

Each seed is what the train stage runs for a seed after its first (:func:`atomlib.pipeline.training_seeds.
train_seed`: continued training through the stage's tip schedule, scanning by the paper's rule when a classifier is
given, then the tip-end fit of 1000 random targets). The Ray time includes starting and stopping the local
instance, as the stage sees it. Both backends give the same seeds' results (checked). ``--scale`` multiplies the
stage's episodes and schedule as ``base.ci_scale`` does (default 0.05, the CI budget); ``--scale 1`` is the full
run. On a machine with fewer idle cores than workers the speed-up is smaller.

    python benchmarks/bench_train_seeds.py [--scale 0.05] [--seeds 1,2] [--workers 2] [--classifier FILE]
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
    ap.add_argument("--scale", type=float, default=0.05, help="fraction of params.yaml's train episodes")
    ap.add_argument("--seeds", default="1,2", help="the further seeds to run")
    ap.add_argument("--workers", type=int, default=2, help="CPUs of the local Ray instance")
    ap.add_argument("--classifier", default=None, help="a pretrained classifier (the paper's scan rule); else "
                                                       "a scan after every manipulation")
    args = ap.parse_args()
    from atomlib.params import load, scaled
    from atomlib.pipeline.training import scaled_schedule
    from atomlib.pipeline.training_seeds import train_seeds

    train = load("params.yaml")["train"]
    budget = "full" if args.scale == 1 else "ci"
    kw = {"tip_schedule": scaled_schedule(train["tip_schedule"], budget, args.scale),
          "episodes": scaled(train["episodes"], budget, args.scale, minimum=30),
          "random_scan_prob": train["random_scan_prob"], "classifier_path": args.classifier}
    seeds = [int(s) for s in args.seeds.split(",")]
    out: dict = {"seeds": seeds, **{k: kw[k] for k in ("tip_schedule", "episodes")},
                 "classifier": args.classifier is not None, "cpus": os.cpu_count(),
                 "load_1min_before": os.getloadavg()[0], "machine": platform.processor() or platform.machine()}
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for backend in ("sequential", "ray"):
            t0 = time.perf_counter()
            rows = train_seeds(seeds, f"{tmp}/{backend}", backend=backend, **kw)
            out[f"{backend}_wall_s"] = round(time.perf_counter() - t0, 2)
            out[f"{backend}_seed_wall_s"] = [r["wall_s"] for r in rows]
            results[backend] = [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]
    out["same_results"] = results["sequential"] == results["ray"]
    out["ray_speedup"] = round(out["sequential_wall_s"] / out["ray_wall_s"], 2)
    out["load_1min_after"] = os.getloadavg()[0]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
