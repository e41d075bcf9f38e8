"""Current-trace classifier speed on one CPU core, printed as JSON (aim: inference ≤ 1 ms per trace).

Times what the env does after each manipulation — ``MovementClassifier.predict_proba`` on one trace
(validation, standardisation, windowing, the CNN in eval mode) — and the full ``ScanPolicy.decide`` (CNN +
empirical formula + random draw), for typical 1 000- and 2 000-sample traces and a 2 600-sample one (two
windows); plus batched throughput and the time of one training epoch; and the context classifier of
``ContextScanPolicy`` on one manipulation (its features and its networks apart). Pinned to one core, torch
single-threaded.
Untrained weights: the arithmetic is the same as a trained network's.

    python benchmarks/bench_classifier.py [--repeats 2000] [--channels 8] [--no-context | --context-only]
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
    t, c = np.empty(repeats), np.empty(repeats)
    for i in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        t[i], c[i] = time.perf_counter() - t0, time.process_time() - c0
    # wall time counts what other processes on a shared core take from it; process time only this one's
    return {"median_ms": round(1e3 * float(np.median(t)), 4), "p95_ms": round(1e3 * float(np.percentile(t, 95)), 4),
            "mean_ms": round(1e3 * float(t.mean()), 4), "cpu_median_ms": round(1e3 * float(np.median(c)), 4),
            "cpu_mean_ms": round(1e3 * float(c.mean()), 4)}


def _context_speed(repeats: int) -> dict:
    """The context classifier (:class:`atomlib.classifier_context.ContextClassifier`, its committed defaults) on
    one manipulation — trace features along the tip path, the action, the tip history, the ensemble — after a
    short training on simulated manipulations (its normalisation and weights are then real ones); and its
    ``predict_uncertainty`` split into the features (``prepare``) and the networks."""
    from atomlib.classifier_context import ContextClassifier, ContextConfig
    from atomlib.context_data import simulate_context_traces

    t0 = time.perf_counter()
    data = simulate_context_traces(600, seed=0)
    clf = ContextClassifier(ContextConfig(epochs=2), seed=0).fit(data)
    setup_s = time.perf_counter() - t0
    rows: dict = {}
    lengths = np.array([len(t) for t in data.traces])
    for q in (50, 95):
        i = int(np.argmin(np.abs(lengths - np.percentile(lengths, q))))
        args = (data.traces[i], data.start_nm[i], data.end_nm[i], data.adatom_nm[i])
        kw = {"bias_mV": float(data.bias_mV[i]), "conductance_uA_per_V": float(data.conductance_uA_per_V[i]),
              "history": (0.5, 20)}
        x, g = clf.prepare([args[0]], [args[1]], [args[2]], [args[3]], [kw["bias_mV"]],
                           [kw["conductance_uA_per_V"]], [kw["history"]])
        rows[f"p{q}_length_{len(args[0])}_samples"] = {
            "predict_uncertainty": _per_call_ms(lambda a=args, k=kw: clf.predict_uncertainty(*a, **k), repeats),
            "features": _per_call_ms(lambda a=args, k=kw: clf.prepare(
                [a[0]], [a[1]], [a[2]], [a[3]], [k["bias_mV"]], [k["conductance_uA_per_V"]], [k["history"]]),
                repeats),
            "networks": _per_call_ms(lambda x=x, g=g: clf._member_probs(x, g), repeats)}
    worst = max(r["predict_uncertainty"]["median_ms"] for r in rows.values())
    return {"members": len(clf.members), "setup_s": round(setup_s, 1), "one_manipulation": rows,
            "meets_1ms_per_manipulation": bool(worst <= 1.0)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=2000)
    ap.add_argument("--channels", type=int, default=8)
    ap.add_argument("--no-context", dest="context", action="store_false",
                    help="skip the context classifier (ContextScanPolicy's, trained briefly here)")
    ap.add_argument("--context-only", action="store_true", help="time only the context classifier")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    import torch

    torch.set_num_threads(1)
    if args.context_only:
        print(json.dumps({"benchmark": "classifier_speed", "torch": torch.__version__,
                          "threads": torch.get_num_threads(), "machine": platform.processor() or platform.machine(),
                          "context_classifier": _context_speed(args.repeats)}, indent=1))
        return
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
    if args.context:
        out["context_classifier"] = _context_speed(args.repeats)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
