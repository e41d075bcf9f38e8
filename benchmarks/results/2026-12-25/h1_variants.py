"""Context-classifier variants (ContextConfig fields; "history" sets the history length) against the paper's CNN
on the bench_scan_policy classifier sets (held-out prior tips), one seed per run; features are computed once per
data set (the variants differ in training only). The tip_folds variants of docs/investigations/context_classifier.md
ran at commit 46f0c4a (the option was removed after).

    PYTHONPATH=. python benchmarks/results/2026-12-25/h1_variants.py --seed 0 --variants base,m5,e30 [--cnn]
"""
import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
import argparse
import json
import sys
import time

import numpy as np
import torch

torch.set_num_threads(1)
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
from atomlib import classifier_context as cc
from atomlib.classifier import ClassifierConfig, MovementClassifier
from atomlib.context_data import prior_tips, simulate_context_traces
from benchmarks.bench_scan_policy import PRIOR_SEED, TEST_PRIOR_START, _metrics_block

_cache = {}
_orig = cc.ContextClassifier.prepare


def _prepare(self, traces, *a, **k):
    args = a[5] if len(a) > 5 else k.get("history")
    key = (id(traces), self.config.bins, None if args is None else np.asarray(args).tobytes())
    if key not in _cache:
        _cache[key] = _orig(self, traces, *a, **k)
    x, g = _cache[key]
    return x.copy(), g.copy()


cc.ContextClassifier.prepare = _prepare



def _history_at_action(bandwidth: float):
    """The tip history with its moved share taken at the manipulation's action: each of the same tip's 50
    manipulations before it weighs exp(-d^2 / 2 bw^2), d the difference of log10 conductance (a measurement of
    what an action-aware history would give; the scan policy hands (share, count) only)."""
    def history(data):
        if data.tips is None:
            return None
        base = cc.tip_history(data.labels, data.tips)
        lg = np.log10(data.conductance_uA_per_V)
        y = data.labels.astype(float)
        for t in np.unique(data.tips):
            idx = np.flatnonzero(data.tips == t)
            for k in range(1, len(idx)):
                prev = idx[max(0, k - cc.HISTORY_LENGTH):k]
                w = np.exp(-((lg[prev] - lg[idx[k]]) ** 2) / (2 * bandwidth**2))
                base[idx[k], 0] = float((w * y[prev]).sum() / w.sum()) if w.sum() > 1e-3 else base[idx[k], 0]
        return base
    return staticmethod(history)


VARIANTS = {
    "e30hg": {"epochs": 30, "history_at_action": 0.15},
    "hg": {"history_at_action": 0.15},
    "b256e30": {"bins": 256, "epochs": 30},
    "baset": {"balance_per_tip": True},
    "e30t": {"epochs": 30, "balance_per_tip": True},
    "we30t": {"channels": 32, "hidden": 64, "epochs": 30, "balance_per_tip": True},
    "base": {},
    "m5": {"members": 5},
    "e30": {"epochs": 30},
    "wide": {"channels": 32, "hidden": 64},
    "m5e30": {"members": 5, "epochs": 30},
    "wd0": {"weight_decay": 0.0},
    "lr1": {"learning_rate": 1e-3, "epochs": 30},
    "drop0": {"action_dropout": 0.0},
    "e50": {"epochs": 50},
    "we30": {"channels": 32, "hidden": 64, "epochs": 30},
    "e30h200": {"epochs": 30, "history": 200},
    "we50": {"channels": 32, "hidden": 64, "epochs": 50},
}

ap = argparse.ArgumentParser()
ap.add_argument("--seed", type=int, default=0)
ap.add_argument("--variants", default="base")
ap.add_argument("--cnn", action="store_true")
ap.add_argument("--n-train", type=int, default=6000)
args = ap.parse_args()
t0 = time.perf_counter()
presets = ["tip1", "tip2", "tip3"]
train = simulate_context_traces(args.n_train, tips=presets + prior_tips(range(6), PRIOR_SEED), seed=args.seed)
test = simulate_context_traces(3000, tips=prior_tips(range(TEST_PRIOR_START, TEST_PRIOR_START + 6), PRIOR_SEED),
                               seed=args.seed + 1)
out = {"seed": args.seed, "n_train": len(train)}
if args.cnn:
    t = time.perf_counter()
    cnn = MovementClassifier(ClassifierConfig(epochs=8), seed=args.seed)
    cnn.fit(train.traces, train.labels)
    np.save(f"/tmp/h1_cnn_pred_s{args.seed}.npy", cnn.predict(test.traces))
    out["paper_cnn"] = _metrics_block(cnn.predict(test.traces), test)["balanced_accuracy"]
    out["paper_cnn_s"] = round(time.perf_counter() - t, 1)
    print(json.dumps(out), flush=True)
for name in args.variants.split(","):
    spec = dict(VARIANTS[name])
    hl = spec.pop("history", 50)
    cc.HISTORY_LENGTH = hl
    cc.tip_history.__defaults__ = (hl,)
    bw = spec.pop("history_at_action", None)
    cc.ContextClassifier.dataset_history = (staticmethod(lambda d: None if d.tips is None else cc.tip_history(
        d.labels, d.tips)) if bw is None else _history_at_action(bw))
    cfg = cc.ContextConfig(**spec)
    t = time.perf_counter()
    clf = cc.ContextClassifier(cfg, seed=args.seed).fit(train)
    fit_s = time.perf_counter() - t
    p = clf.predict_dataset(test)
    m = _metrics_block(p >= 0.5, test)
    out[name] = {"ba": m["balanced_accuracy"], "tpr": m["tpr"], "tnr": m["tnr"], "fit_s": round(fit_s, 1),
                 "per_tip": {k: v["balanced_accuracy"] for k, v in m["per_tip"].items()}}
    np.save(f"/tmp/h1_p_{name}_s{args.seed}.npy", p)
    print(json.dumps({name: out[name]}), flush=True)
print(json.dumps(out))
