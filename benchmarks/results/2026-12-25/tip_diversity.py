"""The context classifier and the paper's CNN trained on more diverse tips at the same training size: the
bench_scan_policy classifier sets (6000 training manipulations, test 3000 of prior100-105, PRIOR_SEED 7) with
tip1-3 plus prior0..N-1 in training (``--train-prior N``; the benchmark's default is 6). Both classifiers train
on the same set; ours with the committed ContextConfig (or ``--config`` JSON overrides). One seed per run:
training set seed s, test seed s+1, CNN and ours seed s (as the benchmark). No follow classifier (part 1's
ours-vs-paper numbers only), so it is faster than ``bench_scan_policy.py --part classifiers --train-prior N``,
which trains the same two on the same sets. docs/investigations/classifier_tip_diversity.md has the results.

    PYTHONPATH=. python benchmarks/results/2026-12-25/tip_diversity.py --seed 0 --train-prior 30 [--no-cnn]
"""
import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
import argparse
import json
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", ".."))


def build_sets(seed: int, train_prior: int, n_train: int = 6000, n_test: int = 3000):
    """The benchmark's classifier sets: (train on tip1-3 + prior0..train_prior-1, test on prior100-105)."""
    from atomlib.context_data import prior_tips, simulate_context_traces
    from benchmarks.bench_scan_policy import PRIOR_SEED, TEST_PRIOR_START

    tips = ["tip1", "tip2", "tip3"] + prior_tips(range(train_prior), PRIOR_SEED)
    train = simulate_context_traces(n_train, tips=tips, seed=seed)
    test = simulate_context_traces(n_test, tips=prior_tips(range(TEST_PRIOR_START, TEST_PRIOR_START + 6),
                                                           PRIOR_SEED), seed=seed + 1)
    return train, test


def fit_and_score(clf, train, test, out: dict, key: str, t0: float) -> None:
    """Fit ``clf`` on ``train``, put its metrics on ``test`` under ``out[key]`` (with the fit time), its margin
    over the paper's CNN when ``out`` has one, the total time; print ``out`` as JSON."""
    t = time.perf_counter()
    clf.fit(train)
    fit_s = round(time.perf_counter() - t, 1)
    out[key] = {**block(clf.predict_dataset(test) >= clf.config.threshold, test), "fit_s": fit_s}
    if "paper_cnn" in out:
        out["ours_minus_paper_points"] = round(100 * (out[key]["ba"] - out["paper_cnn"]["ba"]), 2)
    out["total_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))


def block(pred, test) -> dict:
    """Pooled balanced accuracy, TPR, TNR and per-tip balanced accuracy of ``pred`` on ``test``."""
    from benchmarks.bench_scan_policy import _metrics_block

    m = _metrics_block(pred, test)
    return {"ba": m["balanced_accuracy"], "tpr": m["tpr"], "tnr": m["tnr"],
            "per_tip": {k: v["balanced_accuracy"] for k, v in m["per_tip"].items()}}


def paper_cnn(train, test, seed: int) -> dict:
    """The paper's CNN (its Methods' architecture, 8 epochs, as the benchmark) trained on ``train``."""
    from atomlib.classifier import ClassifierConfig, MovementClassifier

    t = time.perf_counter()
    cnn = MovementClassifier(ClassifierConfig(epochs=8), seed=seed)
    cnn.fit(train.traces, train.labels)
    return {**block(cnn.predict(test.traces), test), "fit_s": round(time.perf_counter() - t, 1)}


def arguments(doc: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-prior", type=int, default=6, help="prior tips in training besides tip1-3")
    ap.add_argument("--n-train", type=int, default=6000)
    ap.add_argument("--n-test", type=int, default=3000)
    ap.add_argument("--config", default="{}", help="JSON of ContextConfig overrides")
    ap.add_argument("--no-cnn", action="store_true", help="skip the paper's CNN (the same seed's run has it)")
    return ap


def main() -> None:
    import torch

    torch.set_num_threads(1)
    from atomlib.classifier_context import ContextClassifier, ContextConfig

    args = arguments(__doc__).parse_args()
    t0 = time.perf_counter()
    train, test = build_sets(args.seed, args.train_prior, args.n_train, args.n_test)
    out = {"seed": args.seed, "train_prior": args.train_prior, "n_train": len(train),
           "config": json.loads(args.config), "simulate_s": round(time.perf_counter() - t0, 1)}
    if not args.no_cnn:
        out["paper_cnn"] = paper_cnn(train, test, args.seed)
        print(json.dumps({"paper_cnn": out["paper_cnn"]}), flush=True)
    fit_and_score(ContextClassifier(ContextConfig(**json.loads(args.config)), seed=args.seed), train, test, out,
                  "ours", t0)


if __name__ == "__main__":
    main()
