"""``python -m atomlib classifier-train``: the paper's CNN on a labelled traces file, or the context classifier on
simulated manipulations; a seeded held-out split, the model file written atomically, the held-out numbers."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from atomlib.sim.presets import TIP_PRESETS

__all__ = ["cmd_classifier_train"]


def _read_labelled_traces(path: str):
    """The traces file of ``classifier-train``, every record checked; ValueError naming the file and record."""
    from pathlib import Path

    from atomlib.pipeline.ingest import load_trace_dataset
    from atomlib.traces import TraceError, validate_trace

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"--traces {path!r}: no such file (a traces.npz as `python -m atomlib ingest` writes)")
    try:
        ds = load_trace_dataset(p)
    except ValueError as exc:  # a count mismatch is raised by TraceDataset, which does not know the file
        raise ValueError(f"--traces {path!r}: {exc}" if str(p) not in str(exc) else f"--traces: {exc}") from None
    for i, t in enumerate(ds.traces):
        try:
            validate_trace(t)
        except TraceError as exc:
            raise ValueError(f"--traces {path!r}: record {i}: {exc}") from None
    if len(ds) < 2:
        raise ValueError(f"--traces {path!r} holds {len(ds)} record(s); at least 2 are needed (training and held-out)")
    return ds


def _held_out_count(fraction: float, n: int, what: str, min_train: int) -> int:
    """Entries ``--test-fraction`` holds out of ``n``; ValueError unless ≥ 1 is held out and ``min_train`` remain."""
    n_test = round(fraction * n)
    if not 1 <= n_test <= n - min_train:
        raise ValueError(f"--test-fraction {fraction} of {n} {what} holds out {n_test}; at least one must be held out "
                         f"and {'one' if min_train == 1 else min_train} trained on")
    return n_test


def _train_context(args: argparse.Namespace, t0: float) -> dict[str, Any]:
    """``classifier-train --model context``: simulated manipulations, a seeded held-out split, the file."""
    import numpy as np

    from atomlib.classifier_context import ContextClassifier, ContextConfig
    from atomlib.context_data import prior_tips, simulate_context_traces

    if args.traces is not None:
        raise ValueError(f"--traces {args.traces!r}: --model context trains on simulated manipulations (a traces.npz "
                         "holds no tip paths or adatom positions); leave --traces out")
    tips: list[Any] = [t.strip() for t in args.tips.split(",") if t.strip()]
    bad = [t for t in tips if t not in TIP_PRESETS]
    if not tips or bad:
        raise ValueError(f"--tips {args.tips!r}: each must be one of {sorted(TIP_PRESETS)}")
    tips += prior_tips(range(args.prior_tips), args.seed)
    n_test = _held_out_count(args.test_fraction, args.n_traces, "manipulations", 2)
    config = ContextConfig() if args.epochs is None else ContextConfig(epochs=args.epochs)
    if not args.quiet:
        print(f"simulating {args.n_traces} manipulations, training the context classifier ({config.epochs} epochs)",
              file=sys.stderr)
    data = simulate_context_traces(args.n_traces, tips=tips, seed=args.seed)
    order = np.random.default_rng(args.seed).permutation(len(data))
    test, train = data.subset(np.sort(order[:n_test])), data.subset(np.sort(order[n_test:]))
    clf = ContextClassifier(config, seed=args.seed).fit(train)
    clf.save(args.out)
    return {**clf.evaluate(test), "model": "context", "n_traces": len(data), "n_train": len(train),
            "n_test": len(test), "tips": [t if isinstance(t, str) else t.name for t in tips], "out": args.out,
            "seed": args.seed, "epochs": config.epochs, "test_fraction": args.test_fraction,
            "wall_s": round(time.perf_counter() - t0, 3)}


def cmd_classifier_train(args: argparse.Namespace) -> dict[str, Any]:
    from pathlib import Path

    from atomlib.classifier import ClassifierConfig, pretrain_classifier

    t0 = time.perf_counter()
    if Path(args.out).is_dir():
        raise ValueError(f"--out {args.out!r} is a folder; give the classifier file to write")
    if args.model == "context":
        return _train_context(args, t0)
    if args.traces is None:
        raise ValueError("--model paper needs --traces NPZ (labelled traces, e.g. data/ingest/traces.npz)")
    ds = _read_labelled_traces(args.traces)
    n_test = _held_out_count(args.test_fraction, len(ds), "records", 1)
    config = ClassifierConfig() if args.epochs is None else ClassifierConfig(epochs=args.epochs)
    if not args.quiet:
        print(f"training the movement classifier on {len(ds) - n_test} of {len(ds)} traces ({config.epochs} epochs)",
              file=sys.stderr)
    clf, rep = pretrain_classifier(ds, config=config, seed=args.seed, test_fraction=args.test_fraction)
    clf.save(args.out)
    return {**rep["test"], "per_tip": rep["per_tip"], "n_traces": len(ds), "n_train": len(ds) - n_test,
            "n_test": n_test, "source": rep["source"], "traces": args.traces, "out": args.out, "seed": args.seed,
            "epochs": config.epochs, "test_fraction": args.test_fraction,
            "loss_per_epoch": rep["train"]["loss_per_epoch"], "wall_s": round(time.perf_counter() - t0, 3)}
