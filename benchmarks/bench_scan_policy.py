"""The context classifier and its scan policy against the paper's, on tips never trained on; JSON on stdout.

Part 1, ``classifiers``: the paper's CNN (:class:`~atomlib.classifier.MovementClassifier`, the Methods'
architecture), ours (:class:`~atomlib.classifier_context.ContextClassifier`: the trace read against the tip path
and the adatom position, with the action's bias and conductance and the tip's recent history, an ensemble) and
the empirical formula alone (its default c = 2). The CNN and ours train on the same
simulated manipulations (:func:`~atomlib.context_data.simulate_context_traces`) of tip1–3 and ``--train-prior``
tips drawn from the simulator's prior; all three are tested on manipulations of ``--test-prior`` other prior
tips (never trained on), and on fresh tip1–3 manipulations. Reported: balanced accuracy (TPR + TNR)/2, TPR,
TNR, overall and per tip, and ours − paper in points (the goal: ≥ 8). ``ours`` reads each manipulation with
the tip's history (the moved share of the same tip's 50 manipulations before it, from their labels, as an agent
that scanned them knows it); ``ours_no_history`` is the same classifier without it.

Part 2, ``scan_policies``: per tip (tip1–3 and ``--policy-prior`` of the held-out prior tips) and reference
policy (the tuned fixed policy of that tip; an agent trained here on that tip for ``--agent-episodes``), the arms on the same per-episode
seeds (a seeded reset restarts the simulator, so every arm sees the same targets and first manipulation):

* ``always`` — a scan after every manipulation;
* ``paper`` — :class:`~atomlib.scan_policy.ScanPolicy`: the CNN, the formula, 20 % random scans;
* ``formula`` — the formula alone with 20 % random scans;
* ``paper_predicted`` — ``paper`` with the landing predictor (:class:`~atomlib.landing.LandingPredictor`);
* ``ours`` — :class:`~atomlib.scan_policy.ContextScanPolicy`: the context classifier, scans when unsure, the
  landing predictor skips confident landings;
* ``ours_no_predictor`` — the same without the predictor (a scan after every detected move);
* ``ours_end_landing`` — ``ours`` with the predictor told that a move followed the tip to the path's end (for
  traces whose hops are no clean spikes);
* ``ours_follow`` — ``ours`` with ``landing="follow"``: a second context classifier, trained on the same
  manipulations with the label "the tip took the adatom along to the end of its path", tells the predictor
  when the landing law (end less the lag, on a hollow site) holds, and P(success) is discounted by it; a move
  that did not follow is scanned. Its own numbers (``follow_classifier``: balanced accuracy, and recall and
  precision at ``--follow-threshold``) come on the same test sets. The classifiers are given the action's bias
  and conductance, not the tip history;
* ``ours_follow_history`` — ``ours_follow`` with the tip history too (``tip_history=True``);
* ``ours_follow_strict`` — ``ours_follow`` that skips a scan only at P(success) ≥ 0.99 (instead of 0.97);
* ``ours_follow_audit`` — ``ours_follow`` whose skip threshold is calibrated on each tip from its own scans
  (:class:`~atomlib.scan_policy.SkipAudit`: a success is declared without a scan only at a P(success) whose
  scanned manipulations missed the target at most 2 % of the time, 75 % credible bound, pooled or among
  paths of the same length class, under or over 1.2 nm; 5 % of the declarations are scanned as audits). Its
  ``audit`` block gives the thresholds at the end and the labels per level;
* ``ours_follow_audit_wide`` — ``ours_follow_audit`` whose audit may declare from P(success) 0.6 up
  (``WIDE_LEVELS``; the default's lowest level is 0.9): on tips where the classifiers rank the landings well
  the labels allow far lower levels than 0.9 at the same 2 % bound;
* ``ours_follow_audit_wide_stay`` — the same with a stay audit (``ContextScanPolicy(stay_audit=...)``): a
  manipulation the classifier is not sure enough of for its fixed "stayed" threshold passes as stayed without
  a scan at the P(stayed) the tip's labels allow (``STAY_LEVELS``, the same 2 % bound);
* ``ours_follow_audit_wide_c60`` — ``ours_follow_audit_wide`` with the bound at credibility 0.6 instead of
  0.75 (about 18 clean labels instead of 33 before the first declaration; a weaker guard);
  ``ours_follow_audit_wide_c70`` at 0.7 (27 labels), ``ours_follow_audit_wide_c60_m15`` at 0.6 with a 1.5 % bound
  (24 labels);
* ``oracle``, ``oracle_end`` — no policy an instrument can run, a lower bound (:class:`OracleScanPolicy`: reads
  the simulator's truth): a scan only after a move that did not land on the target (the one case where knowing
  whether the adatom moved and whether it reached the target does not say where it is); ``oracle_end`` also
  scans a failed episode's last step, as every policy here does.

Success is the TRUE one (the simulator's adatom within a/√3 of the target at the episode's end, whatever the env
believed). Per arm: ``scans_per_manipulation`` (post-manipulation scans / manipulations), ``scans_per_episode``
(the same per episode: a rule that misses moves needs more manipulations, which lowers scans per manipulation
without saving any scan), ``manipulations_per_episode``, ``wrong_predictions`` (an unscanned predicted site
> 0.1 nm from the truth), ``by_truth`` (manipulations and scans by what they did in truth: stayed, landed
on the target, off the target near the path's end or elsewhere: what an arm scans beyond the oracle), ``skipped`` (unscanned manipulations, and what they cost: ``false_predicted_success``,
a success declared without a scan that is none; ``unscanned_move``, a move taken for none), ``true_success``,
the paired difference to ``always`` in points with its standard error, and ``within_1_point``. The goal for
``ours`` arms: ≤ 0.5 scans per manipulation and within 1 point of ``always`` on every tip.

The env runs in fast mode (true position + 10 pm noise instead of rendered scans and vision): what is measured
is which manipulations get looked at, not vision. Timings under a shared CPU are indicative only (a 2-core
machine shared with five other jobs): ``--part classifiers --save-dir DIR`` about 12 min (the three
trainings: 4.7, 3.0 and 3.5 min); ``--load-dir DIR --arms paper,ours,ours_follow --policy-prior 3 --episodes
300 --agent-episodes 0`` 7.5 min; the default run (every arm, agents) over 30 min; ``--quick`` a few minutes.

    python benchmarks/bench_scan_policy.py [--quick] [--n-train 6000] [--n-test 3000] [--episodes 500]
        [--agent-episodes 300] [--arms ...] [--save-dir DIR | --load-dir DIR]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import dataclasses
import json
import math
import time

import numpy as np

PRIOR_SEED = 7
"""Seed of the prior tips (``prior_tips(indices, PRIOR_SEED)``); training uses indices 0…, testing 100…."""
TEST_PRIOR_START = 100
THR_NM = 0.288 / math.sqrt(3)
ARMS = ("paper", "formula", "paper_predicted", "ours", "ours_no_predictor", "ours_end_landing", "ours_follow",
        "ours_follow_history", "ours_follow_strict", "ours_follow_audit", "ours_follow_audit_wide", "ours_follow_audit_wide_stay", "ours_follow_audit_wide_c60",
        "ours_follow_audit_wide_c70", "ours_follow_audit_wide_c60_m15", "oracle", "oracle_end")
"""The scan-policy arms (``always`` runs as the reference of every one)."""
OURS_ARMS = ("ours", "ours_end_landing", "ours_follow", "ours_follow_history", "ours_follow_strict",
             "ours_follow_audit", "ours_follow_audit_wide", "ours_follow_audit_wide_stay", "ours_follow_audit_wide_c60",
             "ours_follow_audit_wide_c70", "ours_follow_audit_wide_c60_m15")
WIDE_LEVELS = (0.6, 0.7, 0.8, 0.85, 0.9, 0.93, 0.95, 0.97, 0.98, 0.99, 0.995)
"""The skip audit's levels of ``ours_follow_audit_wide``: down to P(success) 0.6 (the default stops at 0.9)."""
STAY_LEVELS = (0.6, 0.7, 0.8, 0.9, 0.95)
"""The stay audit's levels (P(stayed) = 1 − P(moved)) of ``ours_follow_audit_wide_stay``."""
"""The arms measured against the goal (≤ 0.5 scans per manipulation, success within 1 point of ``always``)."""


def _r(x, nd=4):
    return None if x is None else round(float(x), nd)


def _metrics_block(pred, data) -> dict:
    from atomlib.classifier_context import balanced_metrics

    pred = np.asarray(pred, dtype=bool)
    out = {k: _r(v) if isinstance(v, float) else v for k, v in balanced_metrics(pred, data.labels).items()}
    out["per_tip"] = {}
    for t in np.unique(data.tips):
        m = data.tips == t
        out["per_tip"][str(t)] = {k: _r(v) if isinstance(v, float) else v
                                  for k, v in balanced_metrics(pred[m], data.labels[m]).items()}
    return out


def compare_classifiers(cnn, ctx, formula, test_sets: dict) -> dict:
    """Balanced accuracy, TPR, TNR of the three detectors on each test set."""
    out = {}
    for name, data in test_sets.items():
        blocks = {"paper_cnn": _metrics_block(cnn.predict(data.traces), data),
                  "ours": _metrics_block(ctx.predict_dataset(data) >= ctx.config.threshold, data),
                  "ours_no_history": _metrics_block(ctx.predict_dataset(data, history=None) >= ctx.config.threshold,
                                                    data),
                  "formula": _metrics_block([formula.predict(x) for x in data.traces], data)}
        ba = {k: v["balanced_accuracy"] for k, v in blocks.items()}
        gain = None if None in (ba["ours"], ba["paper_cnn"]) else _r(100 * (ba["ours"] - ba["paper_cnn"]), 2)
        nh = ba["ours_no_history"]
        out[name] = {**blocks, "ours_minus_paper_points": gain,
                     "ours_no_history_minus_paper_points": None if None in (nh, ba["paper_cnn"])
                     else _r(100 * (nh - ba["paper_cnn"]), 2),
                     "goal_8_points_met": bool(gain is not None and gain >= 8.0)}
    return out


def follow_metrics(follow, threshold: float, test_sets: dict) -> dict:
    """The follow classifier (did the tip take the adatom along to the end of its path?) on each test set:
    balanced accuracy at 0.5, and at ``threshold`` (where the landing predictor is told so) the share of the
    followed manipulations it catches and its precision (a miss there is a landing predicted wrongly)."""
    out = {}
    for name, data in test_sets.items():
        p = np.asarray(follow.predict_proba(data.traces, data.start_nm, data.end_nm, data.adatom_nm,
                                            bias_mV=data.bias_mV, conductance_uA_per_V=data.conductance_uA_per_V))
        y = np.asarray(data.followed, dtype=bool)
        block = _metrics_block(p >= 0.5, type(data)(data.traces, data.start_nm, data.end_nm, data.adatom_nm, y,
                                                      tips=data.tips))
        sel = p >= threshold
        block["at_threshold"] = {"threshold": threshold, "recall": _r(sel[y].mean()) if y.any() else None,
                                 "precision": _r(y[sel].mean()) if sel.any() else None,
                                 "aimed_precision": _r(y[sel & (data.kinds == "aimed")].mean())
                                 if (sel & (data.kinds == "aimed")).any() else None}
        out[name] = block
    return out


class OracleScanPolicy:
    """A lower bound on the scans, not a policy an instrument can run: it reads the simulator's truth after each
    manipulation. It scans only where an instrument that knew whether the adatom moved and whether it landed
    within the success radius would still not know where the adatom is: a move that did not land on the target.
    A move onto the target is declared a success without a scan (the episode ends there, as a declared success
    does), a manipulation that left the adatom in place needs none. ``end_scan``: scan too on an episode's last
    step when it did not succeed (the env's episode structure: the outcome of a failed episode is measured); off,
    the strict bound, which only counts the moves whose landing is unknown.

    The env is handed over by :func:`run_arm` (:meth:`bind`) after it is made."""

    reuse_end_scan = False

    def __init__(self, *, end_scan: bool = False) -> None:
        from atomlib.traces import MOVED_THRESHOLD_NM

        self.end_scan = bool(end_scan)
        self.moved_nm = MOVED_THRESHOLD_NM
        self.env = None
        self._true = None
        self.counts = {"decisions": 0, "scans": 0, "moved_off_target": 0, "episode_end": 0, "landed_on_target": 0,
                       "stayed": 0}

    def bind(self, env) -> None:
        self.env = env

    def _truth_near(self, ref) -> np.ndarray:
        truth = self.env.backend.true_adatom_positions_nm()
        return truth[int(np.argmin(np.linalg.norm(truth - np.asarray(ref, dtype=float), axis=1)))].copy()

    def reseed(self, seed) -> None:
        """No random stream."""

    def observe_position(self, position_nm) -> None:
        self._true = self._truth_near(position_nm)

    def record_outcome(self, *args, **kwargs) -> None:
        """Nothing to learn."""

    def decide(self, current_A, *, episode_end=False, start_nm=None, end_nm=None, target_nm=None,
               threshold_nm=None, bias_mV=None, conductance_uA_per_V=None):
        from atomlib.scan_policy import ScanDecision

        after = self._truth_near(self._true)
        moved = bool(np.linalg.norm(after - self._true) > self.moved_nm)
        self._true = after
        on_target = bool(np.linalg.norm(after - np.asarray(target_nm, dtype=float)) < threshold_nm)
        self.counts["decisions"] += 1
        if moved and on_target:
            self.counts["landed_on_target"] += 1
            return ScanDecision(False, "predicted_success", None, True, None, False, predicted_nm=after,
                                p_success=1.0, predicted_success=True)
        if moved:
            reason = "moved_off_target"
        elif episode_end and self.end_scan:
            reason = "episode_end"
        else:
            self.counts["stayed"] += 1
            return ScanDecision(False, "none", None, False, None, False)
        self.counts["scans"] += 1
        self.counts[reason] += 1
        return ScanDecision(True, reason, None, moved, None, False)


def truth_kind(before, after, target, end, thr: float, followed_nm: float = 0.3) -> str:
    """What a manipulation did in truth: ``stayed``, ``landed_on_target``, or a move off the target that ended
    near the commanded path's end (``off_target_at_end``, within ``followed_nm``: the adatom followed the tip
    but the end was off) or elsewhere (``off_target_chain_broke``: it stopped along the way or stepped aside)."""
    from atomlib.traces import MOVED_THRESHOLD_NM

    if np.linalg.norm(after - before) <= MOVED_THRESHOLD_NM:
        return "stayed"
    if np.linalg.norm(after - target) < thr:
        return "landed_on_target"
    return "off_target_at_end" if np.linalg.norm(after - end) <= followed_nm else "off_target_chain_broke"


def run_arm(act, tip, episodes: int, seed: int, scan_policy=None) -> dict:
    """Episodes with per-episode seeds (fast env): true successes per episode and the scan bookkeeping."""
    from atomlib.env import AtomManipulationEnv

    env = AtomManipulationEnv(tip=tip, sim_seed=seed, scan_policy=scan_policy, fast=True)
    if callable(getattr(scan_policy, "bind", None)):
        scan_policy.bind(env)  # the oracle reads the simulator's truth
    ok, n_manip, n_scan, reasons, wrong = [], 0, 0, {}, 0
    kinds = {k: {"manipulations": 0, "scanned": 0} for k in ("stayed", "landed_on_target", "off_target_at_end",
                                                             "off_target_chain_broke")}
    skipped = {"unscanned": 0, "false_predicted_success": 0, "unscanned_move": 0}
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        for _ in range(env.max_steps):
            before = info["true_adatom_nm"]
            obs, _reward, term, trunc, info = env.step(act(env, obs))
            n_manip += 1
            scanned = bool(info["scanned"]) if scan_policy is not None else True  # fast: "scanned" is the decision
            n_scan += scanned
            kind = truth_kind(before, info["true_adatom_nm"], info["target_nm"], info["tip_end_nm"], THR_NM)
            kinds[kind]["manipulations"] += 1
            kinds[kind]["scanned"] += scanned
            rs = info.get("scan_reason", "always")
            reasons[rs] = reasons.get(rs, 0) + 1
            if info.get("predicted") and np.linalg.norm(info["predicted_nm"] - info["true_adatom_nm"]) > 0.1:
                wrong += 1
            if scan_policy is not None and not info["scanned"]:
                # what a skipped scan costs: a declared success that is none, a move taken for none
                skipped["unscanned"] += 1
                skipped["false_predicted_success"] += bool(rs == "predicted_success"
                                                           and info["true_error_nm"] >= THR_NM)
                skipped["unscanned_move"] += bool(rs == "none"
                                                  and np.linalg.norm(info["true_adatom_nm"] - before) > 0.1)
            if term or trunc:
                break
        ok.append(info.get("true_error_nm") is not None and info["true_error_nm"] < THR_NM)
    env.close()
    return {"true_success": _r(np.mean(ok)), "scans_per_manipulation": _r(n_scan / n_manip),
            "manipulations_per_episode": _r(n_manip / episodes), "scans_per_episode": _r(n_scan / episodes),
            "wrong_predictions": int(wrong), "skipped": skipped,
            "decisions": reasons, "by_truth": kinds, "_ok": np.asarray(ok, dtype=float)}


def train_agent(tip, episodes: int, seed: int):
    """A short SAC run (recommended config, fast env on the held-out seed stream) on ``tip``: its deterministic
    policy as ``act(env, obs)`` and a note of its training."""
    from atomlib.agent.train import Trainer
    from atomlib.env import AtomManipulationEnv
    from atomlib.policies import HELD_OUT_SEED_OFFSET

    t = time.perf_counter()
    env = AtomManipulationEnv(tip=tip, sim_seed=seed + HELD_OUT_SEED_OFFSET, fast=True)
    trainer = Trainer(env, seed=seed, out_dir=None, durable=False)
    summary = trainer.run(episodes, progress=False)
    env.close()
    fn = trainer.agent.policy(deterministic=True)
    return (lambda _e, o: fn(o)), {"episodes_trained": episodes,
                                   "rolling100_success": _r(summary.get("rolling100_success")),
                                   "train_s": round(time.perf_counter() - t, 1)}


def paired(base: np.ndarray, arm: np.ndarray) -> dict:
    d = arm - base
    se = float(d.std(ddof=1) / math.sqrt(len(d))) if len(d) > 1 else float("nan")
    return {"success_diff_points": _r(100 * d.mean(), 2), "paired_stderr_points": _r(100 * se, 2),
            "episodes_differing": int((d != 0).sum()), "within_1_point": bool(abs(d.mean()) <= 0.01 + 1e-12)}


def audit_block(audit) -> dict:
    """A :class:`~atomlib.scan_policy.SkipAudit` at the end of a run: its threshold, labels, and the labels,
    misses and credible bound of the miss rate at each level."""
    levels = {}
    for lv in audit.levels:
        levels[str(lv)] = {}
        for c in (None, *range(len(audit.length_edges_nm) + 1)):
            n, k, bound = audit.miss_bound(lv, c)
            levels[str(lv)]["pooled" if c is None else f"length_class_{c}"] = {"labels": n, "misses": k,
                                                                               "miss_bound": _r(bound)}
    return {"pooled_threshold": audit.pooled_threshold, "length_edges_nm": list(audit.length_edges_nm),
            "class_thresholds": list(audit.class_thresholds), "labels": len(audit.scores),
            "misses": int(sum(audit.missed)), "levels": levels}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny sizes (a smoke test, numbers meaningless)")
    ap.add_argument("--n-train", type=int, default=6000)
    ap.add_argument("--n-test", type=int, default=3000)
    ap.add_argument("--train-prior", type=int, default=6, help="prior tips in the training set (besides tip1-3)")
    ap.add_argument("--test-prior", type=int, default=6, help="held-out prior tips of the classifier test")
    ap.add_argument("--policy-prior", type=int, default=2, help="held-out prior tips of the scan-policy part")
    ap.add_argument("--policy-tips", default=None,
                    help="comma-separated names of the scan-policy part's tips to run (of tip1-3 and the "
                         "--policy-prior held-out tips, e.g. tip1,prior100); default all of them")
    ap.add_argument("--episodes", type=int, default=500, help="episodes per tip and arm")
    ap.add_argument("--tune-episodes", type=int, default=150, help="episodes per candidate of the tuned policy")
    ap.add_argument("--paper-epochs", type=int, default=8, help="epochs of the paper's CNN (its Methods: 8 here)")
    ap.add_argument("--agent-episodes", type=int, default=300,
                    help="train an agent (recommended SAC config, fast env) on each tip for this many episodes and "
                         "run its deterministic policy too (0: tuned policy only)")
    ap.add_argument("--save-dir", default=None, help="save the three trained classifiers in this folder")
    ap.add_argument("--load-dir", default=None,
                    help="load the classifiers a run with --save-dir (same sizes and seed) saved, instead of training")
    ap.add_argument("--part", default="all", choices=("all", "classifiers"),
                    help="classifiers: part 1 only (the scan policies take most of the time)")
    ap.add_argument("--arms", default=",".join(ARMS), help=f"comma-separated scan-policy arms of {ARMS}")
    ap.add_argument("--follow-threshold", type=float, default=0.9,
                    help="P(followed) from which ours_follow tells the landing predictor the adatom followed")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    arm_names = [a for a in args.arms.split(",") if a]
    if not arm_names or set(arm_names) - set(ARMS):
        ap.error(f"--arms must name some of {ARMS}, got {args.arms!r}")
    if args.quick:
        args.n_train, args.n_test, args.train_prior, args.test_prior = 300, 150, 1, 2
        args.policy_prior, args.episodes, args.tune_episodes, args.paper_epochs = 1, 12, 10, 1
        args.agent_episodes = min(args.agent_episodes, 5)
    import torch

    torch.set_num_threads(1)
    from atomlib.classifier import ClassifierConfig, MovementClassifier
    from atomlib.classifier_context import ContextClassifier, ContextConfig
    from atomlib.context_data import prior_tips, simulate_context_traces
    from atomlib.landing import LandingPredictor
    from atomlib.policies import tuned_policy
    from atomlib.scan_policy import ContextScanPolicy, ScanPolicy, SkipAudit
    from atomlib.traces import EmpiricalFormula

    t0 = time.perf_counter()
    timings = {}
    presets = ["tip1", "tip2", "tip3"]
    train_tips = presets + prior_tips(range(args.train_prior), PRIOR_SEED)
    test_tips = prior_tips(range(TEST_PRIOR_START, TEST_PRIOR_START + args.test_prior), PRIOR_SEED)
    train = simulate_context_traces(args.n_train, tips=train_tips, seed=args.seed)
    tests = {"held_out_prior_tips": simulate_context_traces(args.n_test, tips=test_tips, seed=args.seed + 1),
             "tip1_3_fresh": simulate_context_traces(max(args.n_test // 2, 3), tips=presets, seed=args.seed + 2)}
    timings["simulate_s"] = round(time.perf_counter() - t0, 1)
    saved = {"paper_cnn": "paper_cnn.pt", "ours": "context.pt", "follow": "follow.pt"}
    if args.load_dir:
        # the same classifiers as a run with --save-dir and the same sizes and seed, without training them again
        cnn = MovementClassifier.load(os.path.join(args.load_dir, saved["paper_cnn"]), seed=args.seed)
        ctx = ContextClassifier.load(os.path.join(args.load_dir, saved["ours"]))
        follow = ContextClassifier.load(os.path.join(args.load_dir, saved["follow"]))
        timings["loaded_from"] = args.load_dir
    else:
        epochs = 3 if args.quick else ContextConfig().epochs
        t1 = time.perf_counter()
        cnn = MovementClassifier(ClassifierConfig(epochs=args.paper_epochs), seed=args.seed)
        cnn.fit(train.traces, train.labels)
        timings["paper_cnn_fit_s"] = round(time.perf_counter() - t1, 1)
        t1 = time.perf_counter()
        ctx = ContextClassifier(ContextConfig(epochs=epochs), seed=args.seed).fit(train)
        timings["ours_fit_s"] = round(time.perf_counter() - t1, 1)
        t1 = time.perf_counter()
        follow = ContextClassifier(ContextConfig(epochs=epochs), seed=args.seed)
        follow.fit(dataclasses.replace(train, labels=train.followed))
        timings["follow_fit_s"] = round(time.perf_counter() - t1, 1)
    if args.save_dir:
        os.makedirs(args.save_dir, exist_ok=True)
        cnn.save(os.path.join(args.save_dir, saved["paper_cnn"]))
        ctx.save(os.path.join(args.save_dir, saved["ours"]))
        follow.save(os.path.join(args.save_dir, saved["follow"]))
    formula = EmpiricalFormula()
    classifiers = compare_classifiers(cnn, ctx, formula, tests)
    follow_block = follow_metrics(follow, args.follow_threshold, tests)

    def audited(audit, stay_audit=None):
        """``ours_follow`` whose declared successes (and with ``stay_audit`` its "stayed" calls) are calibrated
        on the tip."""
        return ContextScanPolicy(ctx, predictor=LandingPredictor(), seed=args.seed, landing="follow", follow=follow,
                                 follow_threshold=args.follow_threshold, audit=audit, stay_audit=stay_audit)

    def arms() -> dict:
        every = {
            "paper": ScanPolicy(cnn, formula=formula, random_scan_prob=0.2, seed=args.seed),
            "formula": ScanPolicy(None, formula=formula, random_scan_prob=0.2, seed=args.seed),
            "paper_predicted": ScanPolicy(cnn, formula=formula, random_scan_prob=0.2, seed=args.seed,
                                          predictor=LandingPredictor()),
            "ours": ContextScanPolicy(ctx, predictor=LandingPredictor(), seed=args.seed),
            "ours_no_predictor": ContextScanPolicy(ctx, seed=args.seed),
            "ours_end_landing": ContextScanPolicy(ctx, predictor=LandingPredictor(), seed=args.seed, landing="end"),
            "ours_follow": ContextScanPolicy(ctx, predictor=LandingPredictor(), seed=args.seed, landing="follow",
                                             follow=follow, follow_threshold=args.follow_threshold),
            "ours_follow_history": ContextScanPolicy(ctx, predictor=LandingPredictor(), seed=args.seed,
                                                     landing="follow", follow=follow,
                                                     follow_threshold=args.follow_threshold, tip_history=True),
            "ours_follow_strict": ContextScanPolicy(ctx, predictor=LandingPredictor(), seed=args.seed,
                                                    landing="follow", follow=follow,
                                                    follow_threshold=args.follow_threshold, confidence=0.99),
            "ours_follow_audit": audited(SkipAudit()),
            "ours_follow_audit_wide": audited(SkipAudit(levels=WIDE_LEVELS)),
            "ours_follow_audit_wide_stay": audited(SkipAudit(levels=WIDE_LEVELS), SkipAudit(levels=STAY_LEVELS)),
            "ours_follow_audit_wide_c60": audited(SkipAudit(levels=WIDE_LEVELS, credibility=0.6)),
            "ours_follow_audit_wide_c70": audited(SkipAudit(levels=WIDE_LEVELS, credibility=0.7)),
            "ours_follow_audit_wide_c60_m15": audited(SkipAudit(levels=WIDE_LEVELS, credibility=0.6,
                                                                max_miss_rate=0.015)),
            "oracle": OracleScanPolicy(),
            "oracle_end": OracleScanPolicy(end_scan=True),
        }
        return {k: v for k, v in every.items() if k in arm_names}

    t1 = time.perf_counter()
    scan = {}
    for tip in (presets + test_tips[: args.policy_prior]) if args.part == "all" else []:
        name = tip if isinstance(tip, str) else tip.name
        if args.policy_tips and name not in args.policy_tips.split(","):
            continue
        pol, search = tuned_policy(tip, args.seed, args.tune_episodes, progress=False)
        policies = {"tuned": (pol.action, {"params": search["best"]})}
        if args.agent_episodes > 0:
            policies["agent"] = train_agent(tip, args.agent_episodes, args.seed)
        for pname, (act, extra) in policies.items():
            base = run_arm(act, tip, args.episodes, args.seed)
            base_ok = base.pop("_ok")
            row = {**extra, "always": base}
            for arm_name, sp in arms().items():
                res = run_arm(act, tip, args.episodes, args.seed, sp)
                res.update(paired(base_ok, res.pop("_ok")))
                res["scan_counts"] = dict(sp.counts)
                if getattr(sp, "audit", None) is not None:
                    res["audit"] = audit_block(sp.audit)
                if getattr(sp, "stay_audit", None) is not None:
                    res["stay_audit"] = audit_block(sp.stay_audit)
                row[arm_name] = res
            for a in OURS_ARMS:
                if a in row:
                    row[f"{a}_goal_met"] = bool(row[a]["scans_per_manipulation"] <= 0.5 and row[a]["within_1_point"])
            scan[f"{pname}/{name}"] = row
    timings["scan_policies_s"] = round(time.perf_counter() - t1, 1)
    summary = {
        "classifier_goal_met": classifiers["held_out_prior_tips"]["goal_8_points_met"],
        "ours_minus_paper_points_held_out": classifiers["held_out_prior_tips"]["ours_minus_paper_points"],
        "scan_goal_met_every_tip": {a: bool(scan) and all(r[f"{a}_goal_met"] for r in scan.values())
                                    for a in OURS_ARMS if a in arm_names},
        "scans_per_manipulation": {a: {k: r[a]["scans_per_manipulation"] for k, r in scan.items()}
                                   for a in OURS_ARMS if a in arm_names},
        "success_diff_points": {a: {k: r[a]["success_diff_points"] for k, r in scan.items()}
                                for a in OURS_ARMS if a in arm_names},
    }
    out = {"benchmark": "scan_policy_context", "quick": args.quick,
           "config": {k: v for k, v in vars(args).items() if k != "quick"},
           "train": {"n": len(train), "moved_fraction": _r(train.labels.mean()),
                     "tips": [t if isinstance(t, str) else t.name for t in train_tips]},
           "test_tips": [t.name for t in test_tips],
           "summary": summary, "classifiers": classifiers, "follow_classifier": follow_block,
           "scan_policies": scan,
           "timings": {**timings, "total_s": round(time.perf_counter() - t0, 1)}}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
