"""A per-tip calibration of the context classifier's trace features from the tip's own UNLABELLED earlier
traces (a measurement, not an atomlib option): each manipulation gets extra numbers, the medians over the same
tip's ``--window`` manipulations before it of a few of its trace features (what the instrument recorded, no
label): the bump height near the adatom (the largest path-bin mean of I/I0 - 1 where the tip is within ~0.15 nm
of it: the contrast C the feedback leaves), the bump's rms width (sigma), the noise (log10, relative), the
hop-step size, the high-pass residual's max and the roughness past the crossing; and how many manipulations the
medians are over (log1p(n)/log1p(window)). Ours with them against the same seed's run of tip_diversity.py (same
sets, same CNN). docs/investigations/classifier_tip_diversity.md has the results.

    PYTHONPATH=. python benchmarks/results/2026-12-25/tip_calibration.py --seed 0 --train-prior 30 [--cnn]
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import json
import time

import numpy as np

from tip_diversity import arguments, build_sets, fit_and_score, paper_cnn

COLS = (21, 14, 13, 11, 17)
"""Trace globals of :func:`~atomlib.classifier_context.context_inputs` calibrated: bump width, log noise, hop
step, high-pass max, roughness past the crossing."""
N_CAL = 1 + len(COLS) + 1


def calibration(x: np.ndarray, g: np.ndarray, tips, window: int = 50) -> np.ndarray:
    """(n, N_CAL) float32: per manipulation, the medians of the bump height and the ``COLS`` over the same
    tip's ``window`` manipulations before it (in the order given), and their count; zeros for a tip's first.
    ``x``, ``g``: the unnormalised channels and numbers of ``ContextClassifier.prepare``."""
    prox = x[:, 6, :] > 0.75  # proximity channel: the tip within ~0.15 nm of the adatom
    height = np.where(prox.any(axis=1), np.where(prox, x[:, 0, :], -np.inf).max(axis=1), np.nan)
    feats = np.column_stack([height, g[:, list(COLS)]]).astype(float)
    out = np.zeros((len(x), N_CAL), np.float32)
    t = np.asarray(tips)
    for name in np.unique(t):
        idx = np.flatnonzero(t == name)
        for k in range(1, len(idx)):
            prev = feats[idx[max(0, k - window):k]]
            med = (np.nanmedian(prev, axis=0) if np.isfinite(prev[:, 0]).any()
                   else np.r_[0.0, np.median(prev[:, 1:], axis=0)])
            out[idx[k], :-1] = np.nan_to_num(med)
            out[idx[k], -1] = np.log1p(len(prev)) / np.log1p(window)
    return out


def main() -> None:
    import torch

    torch.set_num_threads(1)
    from atomlib import classifier_context as cc

    ap = arguments(__doc__)
    ap.add_argument("--window", type=int, default=50, help="earlier manipulations of the tip the medians are over")
    ap.add_argument("--cnn", action="store_true", help="train the paper's CNN too")
    args = ap.parse_args()
    t0 = time.perf_counter()
    train, test = build_sets(args.seed, args.train_prior, args.n_train, args.n_test)
    out = {"seed": args.seed, "train_prior": args.train_prior, "window": args.window,
           "config": json.loads(args.config)}
    if args.cnn:
        out["paper_cnn"] = paper_cnn(train, test, args.seed)
        print(json.dumps({"paper_cnn": out["paper_cnn"]}), flush=True)
    orig, tips = cc.ContextClassifier.prepare, {id(train.traces): train.tips, id(test.traces): test.tips}

    def prepare(self, traces, *a, **k):
        x, g = orig(self, traces, *a, **k)
        return x, np.concatenate([g, calibration(x, g, tips[id(traces)], args.window)], axis=1)

    cc.ContextClassifier.prepare = prepare
    cc.N_GLOBALS += N_CAL  # the nets' input width (ContextNet reads it when built); the features' own restored
    clf = cc.ContextClassifier(cc.ContextConfig(**json.loads(args.config)), seed=args.seed)
    cc.N_GLOBALS -= N_CAL
    fit_and_score(clf, train, test, out, "ours_calibrated", t0)


if __name__ == "__main__":
    main()
