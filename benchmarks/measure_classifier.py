"""Held-out accuracy of the current-trace classifier per tip condition, printed as JSON.

Pretrains the CNN on ``--n-train`` simulated traces of tip1, tip2 and tip3 (the "earlier experiment"), then
scores fresh traces (other seeds) of each preset and of random tips from the prior that pretraining never saw:
accuracy, TPR (moved, caught) and TNR (stayed, let pass). Also the empirical formula for c = 2…5 (with its
hit rate by hop count), the paper's OR of both, and truncation versus windows for traces over 2048 samples.
One CPU thread.

    python benchmarks/measure_classifier.py [--n-train 10000] [--n-test 1000] [--channels 8] [--save PATH]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import time
from dataclasses import replace

import numpy as np


def _r(x):
    return None if x is None else round(float(x), 4)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n-train", type=int, default=10_000)
    ap.add_argument("--n-test", type=int, default=1000, help="traces per tip condition")
    ap.add_argument("--channels", type=int, default=8)
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--random-tips", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save", default=None, help="write the pretrained weights here")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from atomlib.classifier import ClassifierConfig, MovementClassifier, classification_metrics
    from atomlib.classifier_data import simulate_labelled_traces
    from atomlib.sim.presets import random_tip
    from atomlib.traces import EmpiricalFormula

    t0 = time.perf_counter()
    train = simulate_labelled_traces(args.n_train, tips=("tip1", "tip2", "tip3"), seed=args.seed)
    t_gen = time.perf_counter() - t0
    clf = MovementClassifier(ClassifierConfig(channels=args.channels, epochs=args.epochs), seed=args.seed)
    t0 = time.perf_counter()
    hist = clf.fit(train)
    t_fit = time.perf_counter() - t0
    if args.save:
        clf.save(args.save)
    trunc = MovementClassifier(replace(clf.config, long_traces="truncate"), seed=0)
    trunc.model.load_state_dict(clf.model.state_dict())

    conditions = [("tip1", "tip1"), ("tip2", "tip2"), ("tip3", "tip3")]
    for k in range(args.random_tips):
        conditions.append((f"random{k}", random_tip(np.random.default_rng(10_000 + k), name=f"random{k}")))
    per_tip, formula_rows = {}, {}
    all_f = {c: [] for c in (2, 3, 4, 5)}
    all_y, all_hops, all_traces = [], [], []
    for i, (label, tip) in enumerate(conditions):
        test = simulate_labelled_traces(args.n_test, tips=(tip,), seed=args.seed + 1000 + i)
        y = test.labels
        p = clf.predict_proba(test.traces)
        cnn = p >= clf.config.threshold
        f4 = np.array([EmpiricalFormula(4.0).predict(t) for t in test.traces])
        row = {**{k: _r(v) if isinstance(v, float) else v for k, v in classification_metrics(cnn, y).items()},
               "cnn_or_formula_c4": {k: _r(v) for k, v in classification_metrics(cnn | f4, y).items()
                                     if k in ("accuracy", "tpr", "tnr")}}
        long = np.array([len(t) > clf.config.input_samples for t in test.traces])
        if long.any():
            pt = trunc.predict(list(np.array(test.traces, dtype=object)[long]))
            row["long_traces"] = {
                "n": int(long.sum()),
                "windows_accuracy": _r(np.mean(cnn[long] == y[long])),
                "truncate_accuracy": _r(np.mean(pt == y[long])),
            }
        if not isinstance(tip, str):
            row["tip_params"] = {"g50_uA_per_V": _r(tip.g50_uA_per_V), "a_dir": _r(tip.a_dir), "lag_nm": _r(tip.lag_nm)}
        per_tip[label] = row
        for c, parts in all_f.items():
            parts.append(np.array([EmpiricalFormula(float(c)).predict(t) for t in test.traces]))
        all_y.append(y)
        all_hops.append(test.n_hops)
        all_traces.append(test.traces)
    y = np.concatenate(all_y)
    hops = np.concatenate(all_hops)
    for c, parts in all_f.items():
        f = np.concatenate(parts)
        m = classification_metrics(f, y)
        by_hops = {}
        for lo, hi, name in ((1, 1, "1"), (2, 3, "2-3"), (4, 8, "4-8"), (9, 99, "9+")):
            sel = y & (hops >= lo) & (hops <= hi)
            by_hops[name] = {"n": int(sel.sum()), "tpr": _r(f[sel].mean()) if sel.any() else None}
        formula_rows[f"c={c}"] = {"accuracy": _r(m["accuracy"]), "tpr": _r(m["tpr"]), "tnr": _r(m["tnr"]),
                                  "tpr_by_hops": by_hops}
    # the same rule with the one-sided difference (np.diff): why the formula uses the central difference
    onesided = np.concatenate([[np.diff(t).max() >= 4.0 * t.std() for t in traces] for traces in all_traces])
    formula_rows["c=4, one-sided np.diff"] = {k: _r(v) for k, v in classification_metrics(onesided, y).items()
                                              if k in ("accuracy", "tpr", "tnr")}
    out = {
        "benchmark": "classifier_accuracy",
        "config": {"n_train": args.n_train, "n_test_per_tip": args.n_test, "channels": args.channels,
                   "epochs": args.epochs, "seed": args.seed, "train_tips": ["tip1", "tip2", "tip3"],
                   "train_moved_fraction": _r(train.labels.mean())},
        "pretrain": {"generate_s": round(t_gen, 1), "fit_s": round(t_fit, 1),
                     "loss_per_epoch": [round(v, 4) for v in hist["loss_per_epoch"]]},
        "per_tip": per_tip,
        "min_over_tips": {k: _r(min(r[k] for r in per_tip.values() if r[k] is not None))
                          for k in ("accuracy", "tpr", "tnr")},
        "formula": formula_rows,
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
