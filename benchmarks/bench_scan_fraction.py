"""Why the paper's scan rule scans after the fraction of the train stage's manipulations it does, printed as JSON.

The train stage (:func:`atomlib.pipeline.training.train_continued`, params.yaml ``train:``: the tip schedule, the
episodes, the pretrained CNN trained on during RL, the empirical formula, random scans with p, the episode end)
run as the pipeline runs it, with every manipulation recorded: did the adatom truly move (the simulator's
positions before and after differ by more than 0.1 nm), which rules flagged it (CNN, formula, random draw,
episode end) and whether it was scanned. Printed overall, per tip of the schedule and per quarter of each
tip's stretch: the fractions flagged by each rule, among the manipulations that moved and those that did not,
their overlaps, and what would have been scanned with the formula at other c of the paper's 2–5 (read on the
same traces; the trajectory would change a little with the scans).

The classifier is the pipeline's (``pretrain_classifier`` on 10 000 simulated traces of tip1–3, seed 0),
pretrained here unless ``--classifier PATH`` names a saved one (a missing PATH is written after pretraining).

    python benchmarks/bench_scan_fraction.py [--episodes 2400] [--classifier /tmp/clf.pt] [--seed 0]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import itertools
import json
import tempfile
import time
from pathlib import Path

import numpy as np

C_VALUES = (2.0, 2.5, 3.0, 3.5, 4.0, 5.0)
"""Formula thresholds read on the recorded traces (the paper's range is 2–5)."""


def _r(x, nd=4):
    return None if x is None else round(float(x), nd)


def _frac(mask, within=None):
    m = np.asarray(mask, bool)
    if within is not None:
        m = m[np.asarray(within, bool)]
    return _r(m.mean()) if m.size else None


def summarise(rec: dict[str, np.ndarray]) -> dict:
    """Fractions of one group of recorded manipulations (arrays of equal length, see :func:`record_training`)."""
    moved, cnn, form, rnd, end = (rec[k] for k in ("moved", "cnn", "formula", "random", "episode_end"))
    scanned = rec["scanned"]
    detect = cnn | form
    out = {"manipulations": int(moved.size), "moved": _frac(moved), "scanned": _frac(scanned),
           "flagged": {"cnn": _frac(cnn), "formula": _frac(form), "random": _frac(rnd), "episode_end": _frac(end)},
           "overlaps": {"cnn_and_formula": _frac(cnn & form), "formula_only": _frac(form & ~cnn),
                        "random_only": _frac(rnd & ~detect & ~end), "episode_end_only": _frac(end & ~detect & ~rnd),
                        "no_rule": _frac(~detect & ~rnd & ~end)}}
    for name, m in (("of_moved", moved), ("of_not_moved", ~moved)):
        out[name] = {"n": int(m.sum()), "scanned": _frac(scanned, m), "cnn": _frac(cnn, m), "formula": _frac(form, m),
                     "cnn_or_formula": _frac(detect, m), "random": _frac(rnd, m), "episode_end": _frac(end, m)}
    out["unscanned_moves_per_manipulation"] = _frac(moved & ~scanned)
    out["formula_at_c"] = {}
    for c in C_VALUES:
        f = rec["score"] >= c
        out["formula_at_c"][f"{c:g}"] = {"fires": _frac(f), "of_moved": _frac(f, moved),
                                         "of_not_moved": _frac(f, ~moved),
                                         "scanned_with_it": _frac(cnn | f | rnd | end | rec["invalid"])}
    return out


def record_training(clf_path: str, *, episodes: int, tip_schedule: str, random_scan_prob: float, seed: int,
                    out_dir: str, formula_c: float | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """Run the train stage as the pipeline does, recording every manipulation; returns (records, summary)."""
    from atomlib.env import AtomManipulationEnv
    from atomlib.pipeline import training
    from atomlib.scan_policy import ScanPolicy
    from atomlib.traces import EmpiricalFormula

    rows: list[dict] = []
    traces: list[np.ndarray] = []

    class RecordingScanPolicy(ScanPolicy):
        """The paper's rule unchanged; keeps each decision and the formula's score for the env to record."""

        last = None

        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            if formula_c is not None:
                self.formula = EmpiricalFormula(formula_c)

        def decide(self, current_A, *, episode_end=False, **kw):
            d = super().decide(current_A, episode_end=episode_end, **kw)
            try:
                score = self.formula.score(current_A)
            except ValueError:
                score = float("nan")
            self.last = (d, bool(episode_end), score)
            return d

    class RecordingEnv(AtomManipulationEnv):
        """The env unchanged; records each manipulation's truth and the scan decision."""

        episode = -1

        def reset(self, **kw):
            self.episode += 1
            return super().reset(**kw)

        def _true(self):
            truth = self.backend.true_adatom_positions_nm()
            ref = self._atom if self._atom is not None else np.zeros(2)
            return truth[int(np.argmin(np.linalg.norm(truth - ref, axis=1)))].copy() if len(truth) else None

        def step(self, action):
            before = self._true()
            self.scan_policy.last = None
            out = super().step(action)
            info = out[4]
            after = self._true()
            last = self.scan_policy.last
            d, end, score = last if last is not None else (None, self._steps >= self.max_steps, float("nan"))
            moved = before is not None and after is not None and float(np.linalg.norm(after - before)) > 0.1
            meta = info.get("manipulation_metadata") or {}
            rows.append({"episode": self.episode, "tip": str(meta.get("tip", "")), "moved": moved, "n_hops": int(meta.get("n_hops", -1)),
                         "cnn": bool(d is not None and d.cnn_moved), "formula": bool(d is not None and d.formula_moved),
                         "random": bool(d is not None and d.random_scan), "episode_end": bool(end),
                         "invalid": bool(d is not None and d.reason == "invalid_trace"),
                         "scanned": bool(info["scanned"]), "score": score, "success": bool(info["is_success"]),
                         "conductance": float(info["conductance_uA_per_V"]), "bias": float(info["bias_mV"])})
            traces.append(np.asarray(info["current_A"], dtype=np.float64))
            return out

    # the train stage itself, with the recording twins of its policy and env (same arguments, same draws)
    saved = training.ScanPolicy, training.AtomManipulationEnv
    training.ScanPolicy, training.AtomManipulationEnv = RecordingScanPolicy, RecordingEnv
    try:
        summary = training.train_continued(out_dir, tip_schedule=tip_schedule, episodes=episodes, seed=seed,
                                           classifier_path=clf_path, random_scan_prob=random_scan_prob,
                                           progress=False)
    finally:
        training.ScanPolicy, training.AtomManipulationEnv = saved
    rec = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    rec["trace_offsets"] = np.cumsum([0] + [len(t) for t in traces])
    rec["traces"] = np.concatenate(traces) if traces else np.zeros(0)
    return rec, summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=None, help="default: params.yaml train.episodes")
    ap.add_argument("--tip-schedule", default=None, help="default: params.yaml train.tip_schedule")
    ap.add_argument("--random-scan-prob", type=float, default=None, help="default: params.yaml train")
    ap.add_argument("--classifier", default=None, help="saved classifier (.pt); pretrained and written if missing")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--formula-c", type=float, default=None,
                    help="the formula's c in the train stage's rule (default: the ScanPolicy default's)")
    ap.add_argument("--save", default=None, help="write the per-manipulation records and traces here (.npz)")
    args = ap.parse_args()
    import torch
    import yaml

    torch.set_num_threads(1)
    from atomlib.classifier import load_or_pretrain
    from atomlib.scan_policy import ScanPolicy

    train_params = yaml.safe_load(Path("params.yaml").read_text())["train"]
    episodes = args.episodes or int(train_params["episodes"])
    schedule = args.tip_schedule or train_params["tip_schedule"]
    p = train_params["random_scan_prob"] if args.random_scan_prob is None else args.random_scan_prob
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        clf_path = args.classifier or str(Path(tmp) / "classifier.pt")
        _, note = load_or_pretrain(clf_path, n_traces=10_000, seed=args.seed)
        t_clf = time.perf_counter() - t0
        rec, summary = record_training(clf_path, episodes=episodes, tip_schedule=schedule, random_scan_prob=p,
                                       seed=args.seed, out_dir=str(Path(tmp) / "train"), formula_c=args.formula_c)
    if args.save:
        np.savez_compressed(args.save, **rec)
    rec = {k: v for k, v in rec.items() if k not in ("traces", "trace_offsets")}
    ep = rec["episode"]
    out = {"benchmark": "scan_fraction_train_stage",
           "config": {"episodes": episodes, "tip_schedule": schedule, "random_scan_prob": p, "seed": args.seed,
                      "formula_c": args.formula_c or ScanPolicy().formula.c, "classifier": note},
           "target": {"scanned": "0.85-0.95 (paper: ~90 % of the manipulations in training)"},
           "all": summarise(rec), "per_tip": {}, "per_quarter": {}}
    for s in summary["stretches"]:
        m = (ep >= s["start"]) & (ep < s["end"])
        tip = s["tip"]
        out["per_tip"][tip] = summarise({k: v[m] for k, v in rec.items()})
        out["per_tip"][tip]["rolling100_success_at_end"] = _r(s["rolling100_success"])
        edges = np.linspace(s["start"], s["end"], 5).round().astype(int)
        out["per_quarter"][tip] = []
        for a, b in itertools.pairwise(edges):
            q = (ep >= a) & (ep < b)
            sub = {k: v[q] for k, v in rec.items()}
            out["per_quarter"][tip].append({"episodes": [int(a), int(b)], "manipulations": int(q.sum()),
                                            "moved": _frac(sub["moved"]), "scanned": _frac(sub["scanned"]),
                                            "scanned_of_moved": _frac(sub["scanned"], sub["moved"]),
                                            "scanned_of_not_moved": _frac(sub["scanned"], ~sub["moved"]),
                                            "manipulations_per_episode": _r(q.sum() / max(b - a, 1), 3)})
    out["train_stage_scans_per_manipulation"] = _frac(rec["scanned"])
    out["timing_s"] = {"classifier": round(t_clf, 1), "total": round(time.perf_counter() - t0, 1)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
