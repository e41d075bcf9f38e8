"""The simulator's current-trace calibration (docs/TRACES.md), printed as JSON.

1. The paper's CNN (:mod:`atomlib.classifier`, Methods: two convolutions k = 64 s = 2, max-pool 4/2, dropout
   0.1, sigmoid; Adam 1e-3, batch 64) pretrained as the paper says on the simulated "earlier experiment"
   (:func:`~atomlib.classifier_data.simulate_labelled_traces` over tip1–3, what the ingest stage writes), its
   accuracy / TPR / TNR on a held-out 10 %, overall, per tip and per kind of trace. Target: 80 ± 5 %, TPR and
   TNR ≥ 70 % (paper: ~80 % each).
2. The paper's scan rule (CNN or empirical formula at its default c or random scans with p or episode end)
   in the env on tip1, with the actions of an untrained agent (uniformly random) and of a trained one (the
   baseline policy): the fraction of manipulations followed by a scan. The paper's ~90 % is of its training;
   ``benchmarks/bench_scan_fraction.py`` measures the train stage itself.

    python benchmarks/bench_paper_cnn.py [--n 10000] [--episodes 200] [--seed 0]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import time

import numpy as np


def _r(x, nd=4):
    return None if x is None else round(float(x), nd)


def _metrics(pred, y) -> dict:
    pred, y = np.asarray(pred, bool), np.asarray(y, bool)
    return {"n": len(y), "accuracy": _r(np.mean(pred == y)) if len(y) else None,
            "tpr": _r(pred[y].mean()) if y.any() else None, "tnr": _r((~pred[~y]).mean()) if (~y).any() else None}


def _kinds(ds) -> dict[str, np.ndarray]:
    """Masks of the kinds of trace docs/TRACES.md names (from the simulator's hop counts and distances)."""
    h, d = np.asarray(ds.n_hops), np.asarray(ds.distances_nm)
    return {"moved, 1 hop (small)": ds.labels & (h <= 1), "moved, 2-3 hops": ds.labels & (h >= 2) & (h <= 3),
            "moved, 4+ hops": ds.labels & (h >= 4),
            "stayed, hops but back within 0.1 nm": ~ds.labels & (h >= 1), "stayed, no hop": ~ds.labels & (h == 0),
            "moved under 0.2 nm": ds.labels & (d < 0.2)}


def scan_fraction(clf, policy_name: str, episodes: int, seed: int, tip: str = "tip1", p: float = 0.2) -> dict:
    """Scans per manipulation of the paper's scan rule in the env (fast observations) under one policy."""
    from atomlib.env import AtomManipulationEnv
    from atomlib.policies import baseline_policy
    from atomlib.scan_policy import ScanPolicy
    pol = ScanPolicy(clf, random_scan_prob=p, seed=seed)
    env = AtomManipulationEnv(tip=tip, sim_seed=seed, fast=True, scan_policy=pol)
    act = baseline_policy() if policy_name == "baseline" else None
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    scanned = steps = 0
    for _ in range(episodes):
        done = False
        while not done:
            a = act.action(env, obs) if act is not None else rng.uniform(-1, 1, env.action_space.shape)
            obs, _, term, trunc, info = env.step(a)
            scanned += bool(info["scanned"])
            steps += 1
            done = term or trunc
        obs, _ = env.reset()
    return {"policy": policy_name, "episodes": episodes, "formula_c": pol.formula.c, "random_scan_prob": p, "manipulations": steps,
            "scan_fraction": _r(scanned / max(steps, 1)), "reasons": dict(pol.counts)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=10_000, help="simulated earlier-experiment traces")
    ap.add_argument("--episodes", type=int, default=200, help="env episodes per policy for the scan fraction")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--random-scan-prob", type=float, default=None, help="default: params.yaml train")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from atomlib.classifier import MovementClassifier
    from atomlib.classifier_data import simulate_labelled_traces
    from atomlib.traces import EmpiricalFormula

    t0 = time.perf_counter()
    ds = simulate_labelled_traces(args.n, tips=("tip1", "tip2", "tip3"), seed=args.seed)
    t_gen = time.perf_counter() - t0
    train, test = ds.split(0.1, seed=args.seed)  # as pretrain_classifier
    clf = MovementClassifier(seed=args.seed)
    t1 = time.perf_counter()
    hist = clf.fit(train)
    t_fit = time.perf_counter() - t1
    pred = np.asarray(clf.predict(test.traces), bool)
    f4 = np.array([EmpiricalFormula(4.0).predict(t) for t in test.traces])
    fdef = np.array([EmpiricalFormula().predict(t) for t in test.traces])
    out = {
        "benchmark": "paper_cnn_calibration",
        "config": {"n_traces": args.n, "seed": args.seed, "tips": ["tip1", "tip2", "tip3"], "test_fraction": 0.1,
                   "moved_fraction": _r(ds.labels.mean()), "epochs": clf.config.epochs},
        "targets": {"accuracy": "0.80 ± 0.05", "tpr": ">= 0.70", "tnr": ">= 0.70", "scan_fraction": "0.85-0.95 in training (bench_scan_fraction.py)"},
        "timing_s": {"generate": round(t_gen, 1), "fit": round(t_fit, 1)},
        "loss_per_epoch": [round(v, 4) for v in hist["loss_per_epoch"]],
        "cnn_held_out": _metrics(pred, test.labels),
        "cnn_per_tip": {str(t): _metrics(pred[test.tips == t], test.labels[test.tips == t])
                        for t in np.unique(test.tips)},
        "cnn_per_kind": {k: {"n": int(m.sum()), "correct": _r(np.mean(pred[m] == test.labels[m])) if m.any() else None}
                         for k, m in _kinds(test).items()},
        "formula_c4_held_out": _metrics(f4, test.labels),
        f"formula_c{EmpiricalFormula().c:g}_held_out": _metrics(fdef, test.labels),
        "cnn_or_formula_held_out": _metrics(pred | fdef, test.labels),
    }
    if args.episodes > 0:
        import yaml

        p = args.random_scan_prob
        if p is None:
            from pathlib import Path

            p = float(yaml.safe_load(Path("params.yaml").read_text(encoding="utf-8"))["train"]["random_scan_prob"])
        out["scan_rule"] = [scan_fraction(clf, name, args.episodes, args.seed, p=p) for name in ("random", "baseline")]
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
