"""Current-trace classifier speed on one CPU core, printed as JSON (aim: inference ≤ 1 ms per trace).

Times what the env does after each manipulation — ``MovementClassifier.predict_proba`` on one trace
(validation, standardisation, windowing, the CNN in eval mode) — and the full ``ScanPolicy.decide`` (CNN +
empirical formula + random draw), for typical 1 000- and 2 000-sample traces and a 2 600-sample one (two
windows); plus batched throughput and the time of one training epoch. Pinned to one core, torch single-threaded.
Untrained weights: the arithmetic is the same as a trained network's.

    python benchmarks/bench_classifier.py [--repeats 2000] [--channels 8]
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


def _per_call_ms(fn, repeats: int) -> dict[str, float]:
    for _ in range(min(50, repeats)):  # warm-up: allocator and oneDNN primitive caches
        fn()
    t = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        t[i] = time.perf_counter() - t0
    return {"median_ms": round(1e3 * float(np.median(t)), 4), "p95_ms": round(1e3 * float(np.percentile(t, 95)), 4),
            "mean_ms": round(1e3 * float(t.mean()), 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=2000)
    ap.add_argument("--channels", type=int, default=8)
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    import torch

    torch.set_num_threads(1)
    from atomlib.classifier import ClassifierConfig, MovementClassifier
    from atomlib.scan_policy import ScanPolicy
    from atomlib.sim.trace import synth_current_trace
    from atomlib.traces import EmpiricalFormula

    clf = MovementClassifier(ClassifierConfig(channels=args.channels), seed=0)
    rng = np.random.default_rng(0)
    traces = {n: synth_current_trace(n, [0.3, 0.6], 10.0, 6.0, rng) for n in (1000, 2000, 2600)}
    policy = ScanPolicy(clf, formula=EmpiricalFormula(4.0), random_scan_prob=0.2, seed=0)
    out: dict = {"benchmark": "classifier_speed", "channels": args.channels, "torch": torch.__version__,
                 "threads": torch.get_num_threads(), "machine": platform.processor() or platform.machine(),
                 "predict_proba_one_trace": {}, "scan_policy_decide": {}}
    for n, tr in traces.items():
        out["predict_proba_one_trace"][f"{n}_samples"] = _per_call_ms(lambda tr=tr: clf.predict_proba(tr), args.repeats)
        out["scan_policy_decide"][f"{n}_samples"] = _per_call_ms(lambda tr=tr: policy.decide(tr), args.repeats)
    batch = [synth_current_trace(int(rng.integers(500, 2100)), [0.5], 10.0, 6.0, rng) for _ in range(512)]
    clf.predict_proba(batch)
    t0 = time.perf_counter()
    clf.predict_proba(batch)
    out["batched_ms_per_trace"] = round(1e3 * (time.perf_counter() - t0) / len(batch), 4)
    labels = rng.random(len(batch)) < 0.5
    t0 = time.perf_counter()
    clf.fit(batch, labels, epochs=1)
    out["train_ms_per_trace"] = round(1e3 * (time.perf_counter() - t0) / len(batch), 4)
    worst = max(v["median_ms"] for v in out["predict_proba_one_trace"].values())
    out["meets_1ms_per_trace"] = bool(worst <= 1.0)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
