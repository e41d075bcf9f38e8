"""``python -m atomlib classifier-train``: the paper's CNN on a labelled traces file, or the context classifier on
simulated manipulations (``--model context``: did the adatom move; ``--model follow``: did the tip take it along to
the end of its path); a seeded held-out split, the model file written atomically, the held-out numbers. And the
scan policy of ``evaluate`` (``--scan-policy``, ``--classifier``, ``--landing``, ``--follow-classifier``): its
options and the policy they make."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from atomlib.cli_args import fraction, positive_int
from atomlib.sim.presets import TIP_PRESETS

__all__ = ["LANDING_MODES", "SCAN_POLICIES", "add_scan_policy_arguments", "cmd_classifier_train",
           "scan_policy_from_args"]

SCAN_POLICIES = ("always", "paper", "classifier", "context")
"""``evaluate --scan-policy``: scan after every manipulation; the paper's rule (CNN, empirical formula, random
scans, episode end); the CNN alone (no formula, no random scans; the episode end is still scanned); the context
classifier with the landing predictor (:class:`~atomlib.scan_policy.ContextScanPolicy`: scans when unsure or
when a detected move's landing is uncertain)."""

LANDING_MODES = ("hops", "end", "follow")
"""``evaluate --scan-policy context --landing``: what the landing predictor is told of a move
(:class:`~atomlib.scan_policy.ContextScanPolicy` ``landing=``): the hop spikes of the trace, that it followed the
tip to the end, or what a follow classifier (``--follow-classifier``) says of it."""


def add_scan_policy_arguments(ev: argparse.ArgumentParser) -> None:
    """The scan-policy options of ``evaluate``."""
    ev.add_argument("--scan-policy", default="always", choices=SCAN_POLICIES,
                    help="when to scan after a manipulation: always (default); paper (the paper's rule: CNN, "
                         "empirical formula, 20%% random scans); classifier (the CNN alone); context (the context "
                         "classifier and the landing predictor; needs --classifier)")
    ev.add_argument("--classifier", default=None, metavar="FILE",
                    help="the CNN of --scan-policy paper/classifier (from classifier-train); paper without it "
                         "pretrains one on --classifier-traces simulated traces; the context classifier of "
                         "--scan-policy context (from classifier-train --model context)")
    ev.add_argument("--classifier-traces", type=positive_int, default=10_000,
                    help="simulated traces the CNN is pretrained on when --classifier is not given")
    ev.add_argument("--landing", default="hops", choices=LANDING_MODES,
                    help="--scan-policy context: how a move's landing is predicted (a confident one is not "
                         "scanned): hops (default: the hop spikes of the trace), end (the adatom followed the tip "
                         "to its end), follow (for the realistic traces, whose hops are sawtooth teeth rather "
                         "than spikes: --follow-classifier says whether the tip took the adatom along to the end "
                         "of its path; only then the landing is predicted there, else a move is scanned)")
    ev.add_argument("--follow-classifier", default=None, metavar="FILE",
                    help="the follow classifier of --landing follow (from classifier-train --model follow)")
    ev.add_argument("--follow-threshold", type=fraction, default=0.9,
                    help="--landing follow: P(followed) from which a move's landing is predicted (default 0.9)")
    ev.add_argument("--skip-audit", type=fraction, default=None, metavar="RATE",
                    help="--scan-policy context: calibrate on the tip, from its own scans, the P(success) from which "
                         "a success is declared without a scan: declared successes may miss the target at most "
                         "RATE of the time (75%% credible bound; 5%% of the declarations are scanned as audits; "
                         "none is declared until the scans show it, e.g. 0.02). Default: the fixed P(success) 0.97")


def _check_scan_policy_args(args: argparse.Namespace) -> None:
    """Usage errors of ``--scan-policy`` / ``--classifier`` / ``--landing``, before anything runs."""
    from pathlib import Path

    if args.classifier is not None:
        if args.scan_policy == "always":
            raise ValueError(f"--classifier {args.classifier!r} is only used with --scan-policy paper, classifier or "
                             "context (--scan-policy always scans after every manipulation)")
        if not Path(args.classifier).is_file():
            raise ValueError(f"--classifier {args.classifier!r}: no such file (a classifier saved by "
                             "`python -m atomlib classifier-train`)")
    elif args.scan_policy == "context":
        raise ValueError("--scan-policy context needs --classifier FILE (a context classifier saved by "
                         "`python -m atomlib classifier-train --model context`)")
    elif args.scan_policy == "classifier":
        raise ValueError("--scan-policy classifier needs --classifier FILE (a classifier saved by "
                         "`python -m atomlib classifier-train`); --scan-policy paper pretrains one when none is given")
    landing = getattr(args, "landing", "hops")
    follow = getattr(args, "follow_classifier", None)
    if landing != "hops" and args.scan_policy != "context":
        raise ValueError(f"--landing {landing} is only used with --scan-policy context")
    if landing == "follow" and follow is None:
        raise ValueError("--landing follow needs --follow-classifier FILE (a follow classifier saved by "
                         "`python -m atomlib classifier-train --model follow`)")
    if getattr(args, "skip_audit", None) is not None and args.scan_policy != "context":
        raise ValueError("--skip-audit is only used with --scan-policy context")
    if follow is not None:
        if landing != "follow":
            raise ValueError(f"--follow-classifier {follow!r} is only used with --landing follow")
        if not Path(follow).is_file():
            raise ValueError(f"--follow-classifier {follow!r}: no such file (a follow classifier saved by "
                             "`python -m atomlib classifier-train --model follow`)")


def _load_context(path: str, option: str):
    from atomlib.classifier_context import ContextClassifier

    try:
        return ContextClassifier.load(path)
    except (ValueError, OSError) as exc:
        raise ValueError(f"{option} {path!r}: {exc}") from None


def scan_policy_from_args(args: argparse.Namespace) -> tuple[Any, dict[str, Any] | None]:
    """The env's scan policy for ``--scan-policy`` (None: scan always) and a note of where its classifiers came
    from."""
    _check_scan_policy_args(args)
    if args.scan_policy == "always":
        return None, None
    if args.scan_policy == "context":
        from atomlib.landing import LandingPredictor
        from atomlib.scan_policy import ContextScanPolicy

        ctx = _load_context(args.classifier, "--classifier")
        note: dict[str, Any] = {"loaded": args.classifier}
        landing = getattr(args, "landing", "hops")
        kw: dict[str, Any] = {}
        if landing == "follow":
            kw = {"follow": _load_context(args.follow_classifier, "--follow-classifier"),
                  "follow_threshold": args.follow_threshold}
            note.update({"landing": landing, "follow_loaded": args.follow_classifier,
                         "follow_threshold": args.follow_threshold})
        elif landing != "hops":
            note["landing"] = landing
        rate = getattr(args, "skip_audit", None)
        if rate is not None:
            from atomlib.scan_policy import SkipAudit

            try:
                kw["audit"] = SkipAudit(max_miss_rate=rate)
            except ValueError as exc:
                raise ValueError(f"--skip-audit {rate!r}: {exc}") from None
            note["skip_audit"] = rate
        return ContextScanPolicy(ctx, predictor=LandingPredictor(), seed=args.seed, landing=landing, **kw), note
    from atomlib.classifier import MovementClassifier, load_or_pretrain
    from atomlib.scan_policy import ScanPolicy

    if args.classifier is not None:
        try:
            clf, note = MovementClassifier.load(args.classifier), {"loaded": args.classifier}
        except (ValueError, OSError) as exc:
            raise ValueError(f"--classifier {args.classifier!r}: {exc}") from None
    else:
        if not args.quiet:
            print(f"pretraining the movement classifier on {args.classifier_traces} simulated traces ...",
                  file=sys.stderr)
        clf, note = load_or_pretrain(None, n_traces=args.classifier_traces, seed=args.seed)
    if args.scan_policy == "paper":
        return ScanPolicy(clf, seed=args.seed), note
    return ScanPolicy(clf, formula=None, random_scan_prob=0.0, seed=args.seed), note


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
    """``classifier-train --model context|follow``: simulated manipulations, a seeded held-out split, the file.
    ``follow`` labels each manipulation by whether the tip took the adatom along to the end of its path
    (:attr:`~atomlib.context_data.ContextDataset.followed`), the second classifier of ``--landing follow``."""
    import dataclasses

    import numpy as np

    from atomlib.classifier_context import ContextClassifier, ContextConfig
    from atomlib.context_data import prior_tips, simulate_context_traces

    if args.traces is not None:
        raise ValueError(f"--traces {args.traces!r}: --model {args.model} trains on simulated manipulations (a traces.npz "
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
    if args.model == "follow":
        data = dataclasses.replace(data, labels=data.followed)
    order = np.random.default_rng(args.seed).permutation(len(data))
    test, train = data.subset(np.sort(order[:n_test])), data.subset(np.sort(order[n_test:]))
    clf = ContextClassifier(config, seed=args.seed).fit(train)
    clf.save(args.out)
    return {**clf.evaluate(test), "model": args.model, "n_traces": len(data), "n_train": len(train),
            "n_test": len(test), "tips": [t if isinstance(t, str) else t.name for t in tips], "out": args.out,
            "seed": args.seed, "epochs": config.epochs, "test_fraction": args.test_fraction,
            "wall_s": round(time.perf_counter() - t0, 3)}


def cmd_classifier_train(args: argparse.Namespace) -> dict[str, Any]:
    from pathlib import Path

    from atomlib.classifier import ClassifierConfig, pretrain_classifier

    t0 = time.perf_counter()
    if Path(args.out).is_dir():
        raise ValueError(f"--out {args.out!r} is a folder; give the classifier file to write")
    if args.model in ("context", "follow"):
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
