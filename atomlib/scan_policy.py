"""When to scan after a manipulation: the paper's rule, and the protocol by which the env drives a scan policy.

STM scans are the slowest part of an experiment. The paper skips the scan after a manipulation when the
tunnelling current recorded during it says the adatom probably stayed put: :class:`ScanPolicy` scans when the
CNN (:class:`~atomlib.classifier.MovementClassifier`) says moved, when the empirical formula
(:class:`~atomlib.traces.EmpiricalFormula`) says moved, at random with probability p (20–40 % in the paper), and
when the episode ends; otherwise the state is taken as unchanged. With a landing predictor
(:mod:`atomlib.landing`, ``ScanPolicy(predictor=...)``) a detected move is not scanned either when the predicted
site is confident (a departure from the paper, which scanned after every detected move). A trace that cannot
be read (:class:`~atomlib.traces.TraceError`) is scanned (``reason="invalid_trace"``): when in doubt, look.

:class:`ContextScanPolicy` replaces the CNN and the formula by the context classifier
(:mod:`atomlib.classifier_context`: the trace read against the commanded tip path and the adatom position the
env works from, which the policy tracks) and scans whenever that classifier is unsure; with a landing predictor
it skips the scans of confident landings like :class:`ScanPolicy`. Its ``audit=`` (:class:`SkipAudit`) sets on each
tip, from the scans the policy takes, the P(success) from which it declares a success without a scan.

:class:`~atomlib.env.AtomManipulationEnv` takes any :class:`ScanPolicyProtocol` as ``scan_policy=`` and calls
every member of it unconditionally; :class:`ScanPolicyBase` gives no-op defaults for all but
:meth:`~ScanPolicyProtocol.decide`, so a policy that only decides needs to write only that. (Optional
capabilities as no-op methods rather than a second protocol: the env then has one code path for every policy
and no capability checks.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np
from scipy.special import betaincinv

from atomlib.landing import HopTrace, detect_hops
from atomlib.traces import MOVED_THRESHOLD_NM, EmpiricalFormula, TraceError, validate_trace

__all__ = ["ContextScanPolicy", "ScanDecision", "ScanPolicy", "ScanPolicyBase", "ScanPolicyProtocol", "SkipAudit"]

_PAPER_FORMULA = EmpiricalFormula()  # c = 2; frozen, so one shared default instance is safe


@dataclass(frozen=True)
class ScanDecision:
    """Whether to scan after one manipulation, and why."""

    scan: bool
    """Take a scan (else the state is taken as unchanged)."""
    reason: str
    """First rule that asked for the scan: ``episode_end``, ``invalid_trace``, ``cnn``, ``formula``, ``random``,
    and with a landing predictor ``uncertain``, ``confirm``, ``lost_track`` (and under a :class:`SkipAudit`
    ``audit``, ``calibrating``, ``stay_audit``); without a scan ``none`` (state
    unchanged), ``predicted`` or ``predicted_success`` (the predicted site is observed)."""
    probability: float | None
    """The CNN's P(moved), or None (no CNN, or the trace could not be read)."""
    cnn_moved: bool | None
    """The CNN's verdict (P ≥ threshold), or None."""
    formula_moved: bool | None
    """The empirical formula's verdict, or None (no formula, or unreadable trace)."""
    random_scan: bool
    """The random verification draw came up (whatever the other rules said)."""
    predicted_nm: np.ndarray | None = None
    """With a landing predictor and no scan: where the adatom is predicted to be (the env observes this), nm;
    None when the state is taken as unchanged or a scan is taken."""
    p_success: float | None = None
    """The predictor's P(success) for this manipulation, or None."""
    predicted_success: bool = False
    """No scan, and the prediction is confident the adatom is within the success threshold: the env ends the
    episode as a success (only with ``ScanPolicy(confirm_success=False)``)."""
    hops: HopTrace | None = None
    """The hop spikes found (:class:`~atomlib.landing.HopTrace`), or None (no predictor / unreadable trace)."""


@runtime_checkable
class ScanPolicyProtocol(Protocol):
    """What :class:`~atomlib.env.AtomManipulationEnv` calls on its ``scan_policy``, and when."""

    reuse_end_scan: bool
    """An unseeded reset right after an episode that ended with a scan takes the adatom from that scan."""

    def decide(self, current_A: Any, *, episode_end: bool = False, start_nm: Any = None, end_nm: Any = None,
               target_nm: Any = None, threshold_nm: float | None = None, bias_mV: float | None = None,
               conductance_uA_per_V: float | None = None) -> ScanDecision:
        """After every manipulation: scan or not. ``current_A``: its current trace, A; ``episode_end``: the
        episode's last step; the commanded tip path ``start_nm``/``end_nm``, the target and the success radius
        ``threshold_nm``, nm; the action's ``bias_mV`` and ``conductance_uA_per_V`` (None where unknown)."""
        ...

    def reseed(self, seed: np.random.SeedSequence) -> None:
        """On ``reset(seed=...)``: restart the policy's own random stream (derived from the env's seed)."""
        ...

    def observe_position(self, position_nm: np.ndarray) -> None:
        """After every scan that found the adatom (reset included): its position, nm."""
        ...

    def record_outcome(self, decision: ScanDecision, current_A: Any, start_nm: np.ndarray, end_nm: np.ndarray,
                       before_nm: np.ndarray, after_nm: np.ndarray) -> None:
        """After a scan that follows a scanned state: the manipulation (its decision, trace and commanded tip
        path) and the adatom's scanned positions before and after it, nm."""
        ...


class ScanPolicyBase:
    """No-op defaults for every :class:`ScanPolicyProtocol` member but :meth:`decide` (subclass, write that)."""

    reuse_end_scan: bool = False

    def decide(self, current_A: Any, *, episode_end: bool = False, start_nm: Any = None, end_nm: Any = None,
               target_nm: Any = None, threshold_nm: float | None = None, bias_mV: float | None = None,
               conductance_uA_per_V: float | None = None) -> ScanDecision:
        raise NotImplementedError(f"{type(self).__name__} must implement decide()")

    def reseed(self, seed: np.random.SeedSequence) -> None:
        """No random stream to restart."""

    def observe_position(self, position_nm: np.ndarray) -> None:
        """Nothing to learn from a scanned position."""

    def record_outcome(self, decision: ScanDecision, current_A: Any, start_nm: np.ndarray, end_nm: np.ndarray,
                       before_nm: np.ndarray, after_nm: np.ndarray) -> None:
        """Nothing to learn from an outcome."""


class ScanPolicy(ScanPolicyBase):
    """The paper's rule for when to scan after a manipulation.

    Scan when the CNN says moved, when the empirical formula says moved, at random with probability
    ``random_scan_prob``, and when the episode ends (the env passes ``episode_end=True`` on its last step, so
    success is only ever declared from a scan). Otherwise no scan: the adatom is taken to be where it was.

    Parameters
    ----------
    classifier : a :class:`~atomlib.classifier.MovementClassifier` (anything with
        ``predict_proba(trace) -> float`` works), or None for no CNN.
    formula : an :class:`~atomlib.traces.EmpiricalFormula`, or None for no formula.
    random_scan_prob : p of the random verification scans; the paper used 0.2–0.4. They catch the moves both
        detectors miss and give the continued training unbiased "stayed" labels.
    cnn_threshold : P(moved) at or above which the CNN says moved.
    seed : seed of the policy's own generator for the random scans (one draw per decision, whatever the
        outcome, so the stream does not depend on the classifier). A seeded env reset re-seeds it from the
        env's seed (:meth:`reseed`), so the same env seed gives the same scans.
    learn : continue training the classifier on the traces whose scans gave a label (:meth:`record_outcome`
        labels them, :meth:`record` keeps them).
    update_every : labelled traces collected before each classifier update
        (:meth:`~atomlib.classifier.MovementClassifier.update`).
    reuse_end_scan : let the env take the episode-end scan as the next reset's scan when nothing happened in
        between (saves one scan per episode; only safe when nothing but the env touches the sample).
    moved_threshold_nm : displacement between two scans above which a trace is labelled moved, nm.
    predictor : a :class:`~atomlib.landing.LandingPredictor`, or None (the paper's rule). With one, a move
        (CNN, formula or hop spikes) is not scanned when the predictor is ``ready`` and confident: P(success)
        ≥ ``confidence`` (a predicted success: the env ends the episode; with ``confirm_success`` a scan
        confirms it instead, reason ``confirm``) or ≤ 1 − ``confidence`` (the env observes the predicted site).
        Otherwise it scans (reason ``uncertain``). The random scans and the episode-end scan stay, except that
        a confident predicted success on the last step needs no scan. The env feeds every scanned position and
        every scan-to-scan outcome back (:meth:`observe_position`, :meth:`record_outcome`), so the predictor
        learns the tip's lag, scale and landing spread and the lattice registry online.
    confidence : see ``predictor``; the default was chosen with ``benchmarks/measure_scans_predicted.py``.
    confirm_success : scan to confirm a predicted success instead of declaring it.
    min_site_prob : a prediction that does not end the episode is used only when its most probable site has at
        least this probability (the next manipulation starts from it), else a scan (``uncertain``).

    With a predictor, a manipulation that shows no move while the adatom's position is a prediction (not a
    scan) is scanned (reason ``lost_track``): the tip was aimed at the predicted site and did not catch it.
    """

    def __init__(
        self,
        classifier: Any | None = None,
        *,
        formula: EmpiricalFormula | None = _PAPER_FORMULA,
        random_scan_prob: float = 0.2,
        cnn_threshold: float = 0.5,
        seed: int | None = None,
        learn: bool = False,
        update_every: int = 64,
        reuse_end_scan: bool = False,
        moved_threshold_nm: float = MOVED_THRESHOLD_NM,
        predictor: Any | None = None,
        confidence: float = 0.97,
        confirm_success: bool = False,
        min_site_prob: float = 0.7,
    ) -> None:
        if classifier is not None and not callable(getattr(classifier, "predict_proba", None)):
            raise TypeError(f"classifier needs a predict_proba(trace) method, got {type(classifier).__name__}")
        if formula is not None and not callable(getattr(formula, "predict", None)):
            raise TypeError(f"formula needs a predict(trace) method, got {type(formula).__name__}")
        if not (isinstance(random_scan_prob, (int, float)) and 0.0 <= random_scan_prob <= 1.0):
            raise ValueError(f"random_scan_prob must be in [0, 1] (the paper: 0.2–0.4), got {random_scan_prob!r}")
        if not 0.0 < cnn_threshold < 1.0:
            raise ValueError(f"cnn_threshold must be in (0, 1), got {cnn_threshold!r}")
        if int(update_every) != update_every or update_every < 1:
            raise ValueError(f"update_every must be a positive integer, got {update_every!r}")
        if learn and not callable(getattr(classifier, "update", None)):
            raise ValueError("learn=True needs a classifier with an update(traces, labels) method")
        if not (math.isfinite(moved_threshold_nm) and moved_threshold_nm > 0):
            raise ValueError(f"moved_threshold_nm must be > 0, got {moved_threshold_nm!r}")
        self.classifier = classifier
        self.formula = formula
        self.random_scan_prob = float(random_scan_prob)
        self.cnn_threshold = float(cnn_threshold)
        self.rng = np.random.default_rng(seed)
        self.learn = bool(learn)
        self.update_every = int(update_every)
        self.reuse_end_scan = bool(reuse_end_scan)
        self.moved_threshold_nm = float(moved_threshold_nm)
        if predictor is not None and not callable(getattr(predictor, "predict", None)):
            raise TypeError(f"predictor needs a predict(hops, start, end, target, threshold) method, got {type(predictor).__name__}")
        if not 0.5 < confidence < 1.0:
            raise ValueError(f"confidence must be in (0.5, 1), got {confidence!r}")
        self.predictor = predictor
        self.confidence = float(confidence)
        self.confirm_success = bool(confirm_success)
        if not 0.0 <= min_site_prob <= 1.0:
            raise ValueError(f"min_site_prob must be in [0, 1], got {min_site_prob!r}")
        self.min_site_prob = float(min_site_prob)
        self._on_prediction = False  # the env's adatom position comes from a prediction, not a scan
        self.counts: dict[str, int] = {"decisions": 0, "scans": 0, "episode_end": 0, "invalid_trace": 0, "cnn": 0,
                                       "formula": 0, "random": 0, "updates": 0, "labelled": 0, "uncertain": 0,
                                       "confirm": 0, "predicted": 0, "predicted_success": 0, "lost_track": 0}
        self._buf_x: list[np.ndarray] = []
        self._buf_y: list[bool] = []

    def reseed(self, seed: Any) -> None:
        """Restart the random-scan generator (the env calls this on ``reset(seed=...)``)."""
        self.rng = np.random.default_rng(seed)

    def decide(self, current_A: Any, *, episode_end: bool = False, start_nm: Any = None, end_nm: Any = None,
               target_nm: Any = None, threshold_nm: float | None = None, bias_mV: float | None = None,
               conductance_uA_per_V: float | None = None) -> ScanDecision:
        """Decide whether to scan after a manipulation that recorded ``current_A`` (A).

        ``start_nm``/``end_nm`` (the commanded tip path), ``target_nm`` and ``threshold_nm`` (the success radius)
        are used only with a ``predictor``; without them it cannot predict and scans after every move.
        """
        random_scan = bool(self.rng.random() < self.random_scan_prob)
        prob = cnn = form = hops = None
        invalid = False
        try:
            if self.classifier is not None:
                prob = float(self.classifier.predict_proba(current_A))
                cnn = prob >= self.cnn_threshold
            if self.formula is not None:
                form = bool(self.formula.predict(current_A))
            if self.predictor is not None:
                hops = detect_hops(current_A)
        except TraceError:
            invalid, prob, cnn, form, hops = True, None, None, None, None
        moved = bool(cnn or form)
        pred = None
        if hops is not None and hops.indices.size:
            moved = True  # a hop spike is a move even where CNN and formula missed it
            if start_nm is not None and end_nm is not None and getattr(self.predictor, "ready", True):
                pred = self.predictor.predict(hops, start_nm, end_nm, target_nm, threshold_nm)
        p_succ, success, confident = self._confidence(pred)
        if episode_end and not (success and not self.confirm_success):
            reason = "episode_end"
        elif invalid:
            reason = "invalid_trace"  # cannot read the trace: look instead of guessing "unchanged"
        elif self.predictor is not None and moved:
            if random_scan:
                reason = "random"  # first: the verification scans must not depend on the prediction
            else:
                reason = self._landing_reason(confident, success)
        elif cnn:
            reason = "cnn"
        elif form:
            reason = "formula"
        elif random_scan:
            reason = "random"
        elif self.predictor is not None and self._on_prediction:
            reason = "lost_track"  # aimed at a predicted site and nothing moved: the prediction may be wrong
        else:
            reason = "none"
        return self._conclude(reason, prob, cnn, form, random_scan, pred, p_succ, hops)

    def _confidence(self, pred: Any, success_level: float | None = None) -> tuple[float | None, bool, bool]:
        """(P(success), a confident success, confident either way) of a landing prediction (None: no prediction).

        A success needs P(success) ≥ ``success_level`` (default ``confidence``). A prediction that does not end
        the episode must be as sure of a failure and of the site the next move starts from."""
        p_succ = None if pred is None else pred.p_success
        success = p_succ is not None and p_succ >= (self.confidence if success_level is None else success_level)
        confident = success or (p_succ is not None and p_succ <= 1.0 - self.confidence
                                and (pred.p_site or 0.0) >= self.min_site_prob)
        return p_succ, success, confident

    def _landing_reason(self, confident: bool, success: bool) -> str:
        """The decision after a detected move with a landing predictor: scan unless the landing is confident."""
        if not confident:
            return "uncertain"
        if success:
            return "confirm" if self.confirm_success else "predicted_success"
        return "predicted"

    def _conclude(self, reason: str, prob: float | None, moved: bool | None, form: bool | None, random_scan: bool,
                  pred: Any, p_succ: float | None, hops: HopTrace | None) -> ScanDecision:
        """Count the decision, track whether the env's position is now a prediction, and build it."""
        scan = reason not in ("none", "predicted", "predicted_success")
        self.counts["decisions"] += 1
        if scan:
            self.counts["scans"] += 1
            self.counts[reason] += 1
        elif reason != "none":
            self.counts[reason] += 1
        use = pred is not None and not scan and reason != "none"
        if scan:
            self._on_prediction = False
        elif use:
            self._on_prediction = True
        return ScanDecision(scan, reason, prob, moved, form, random_scan,
                            predicted_nm=pred.position_nm.copy() if use else None, p_success=p_succ,
                            predicted_success=bool(use and reason == "predicted_success"), hops=hops)

    def observe_position(self, position_nm: Any) -> None:
        """An adatom position found in a scan (the env calls this after every scan); feeds the predictor."""
        self._on_prediction = False
        if self.predictor is not None:
            self.predictor.observe_position(position_nm)

    def record_outcome(self, decision: ScanDecision, current_A: Any, start_nm: Any, end_nm: Any,
                       before_nm: Any, after_nm: Any) -> None:
        """A scanned outcome of a manipulation that started from a scanned position: teaches the predictor, and
        labels the trace (moved: the scans differ by more than ``moved_threshold_nm``) for :meth:`record`."""
        if self.predictor is not None and decision.hops is not None:
            self.predictor.record(decision.hops, start_nm, end_nm, before_nm, after_nm)
        moved = np.linalg.norm(np.asarray(after_nm, dtype=float) - np.asarray(before_nm, dtype=float))
        self.record(current_A, bool(moved > self.moved_threshold_nm))

    def record(self, current_A: Any, moved: bool) -> dict[str, Any] | None:
        """Keep a trace whose scans gave a label; with ``learn``, update the classifier every ``update_every``.

        Returns the update's report when one ran, else None. Unreadable traces are skipped.
        """
        if not self.learn:
            return None
        try:
            x = validate_trace(current_A)
        except TraceError:
            return None
        self._buf_x.append(x.copy())
        self._buf_y.append(bool(moved))
        self.counts["labelled"] += 1
        if len(self._buf_x) < self.update_every:
            return None
        xs, ys = self._buf_x, np.array(self._buf_y)
        self._buf_x, self._buf_y = [], []
        self.counts["updates"] += 1
        return self.classifier.update(xs, ys)

    def __repr__(self) -> str:
        return (f"ScanPolicy(classifier={self.classifier!r}, formula={self.formula!r}, "
                f"random_scan_prob={self.random_scan_prob}, learn={self.learn})")


_FOLLOWED_NM = 0.15
"""A scanned landing this close to the path's end less the lag counts as followed in the tip history, nm (the
landing predictor's outlier distance: farther, the chain broke or jumped aside)."""


def _push(labels: list[bool], value: bool, length: int) -> None:
    """Append to a history kept as a plain list (a checkpoint's restricted unpickler refuses a deque), the last
    ``length`` entries."""
    labels.append(bool(value))
    del labels[:-length]


def _share(labels: list[bool]) -> tuple[float, int] | None:
    """(share of True, count) of a history, None when empty."""
    return (float(np.mean(labels)), len(labels)) if labels else None


def _followed_to_end(current_A: Any) -> HopTrace:
    """A :class:`~atomlib.landing.HopTrace` that says: one hop, at the path's end (no baseline step)."""
    n = len(validate_trace(current_A))
    return HopTrace(np.array([n - 1]), n, 0.0, 0.0)


class SkipAudit:
    """The skip threshold of declared successes, calibrated on the tip from the scans the policy takes.

    A success declared without a scan is lost when the adatom did not in fact land within the success radius,
    and how often that happens at a given P(success) differs from tip to tip (the classifiers are calibrated on
    the pool of simulated tips, not on this one). Every scanned manipulation whose landing was predicted labels
    its score: the predicted P(success), and whether the scan found the adatom outside the radius (a miss, had
    the success been declared). Scores below the skip threshold are scanned anyway; above it, a share
    ``audit_prob`` of the would-be declarations is scanned (reason ``audit``), so the region that is skipped
    keeps being labelled.

    :meth:`threshold` is the lowest of ``levels`` whose labelled scores at or above it have a miss rate whose
    upper ``credibility`` bound (Jeffreys prior, Beta(k + ½, n − k + ½) for k misses in n) is at most
    ``max_miss_rate``, with at least ``min_labels`` of them; None (declare nothing, scan) when none qualifies,
    as at the start on every tip. Scores below a level count in its estimate, so while a higher score means a
    likelier success the estimate errs towards scanning. ``window``: only the latest labels count (a tip
    change makes older ones stale).

    ``length_edges_nm``: the same calibration also runs apart in classes of the commanded path's length (edges
    in nm; () for none), and a declaration is allowed where either the pooled labels or those of its class
    allow it. A long drag is a long chain of hops, each a chance for the adatom to stay behind, and the
    classifiers' P(success) does not grow wary enough with it: on tip1 (``benchmarks/bench_scan_policy.py``'s
    classifiers) the landings scored ≥ 0.9 missed under 2 % of the time on paths under 1.2 nm and 12 % on
    longer ones, so the pooled labels allowed no declaration while the short paths' alone did.

    What a declared miss costs: the episode ends while the adatom is off target. With declarations on a share d
    of the episodes, a miss rate m loses about m·d of success: at the default bound, 0.02, one point where half
    the episodes end in a declaration, and the tip's true rate lies below the bound with probability 0.75.

    Plain data only (lists and floats), so a checkpoint's env pickles and restores it with the policy.
    """

    def __init__(self, *, max_miss_rate: float = 0.02, credibility: float = 0.75, audit_prob: float = 0.05,
                 levels: tuple[float, ...] = (0.9, 0.93, 0.95, 0.97, 0.98, 0.99, 0.995), min_labels: int = 20,
                 window: int = 400, length_edges_nm: tuple[float, ...] = (1.2,)) -> None:
        if not 0.0 < max_miss_rate < 0.5:
            raise ValueError(f"max_miss_rate must be in (0, 0.5), got {max_miss_rate!r}")
        if not 0.5 <= credibility < 1.0:
            raise ValueError(f"credibility must be in [0.5, 1), got {credibility!r}")
        if not 0.0 <= audit_prob <= 1.0:
            raise ValueError(f"audit_prob must be in [0, 1], got {audit_prob!r}")
        lv = sorted(float(x) for x in levels)
        if not lv or not all(0.5 < x < 1.0 for x in lv):
            raise ValueError(f"levels must be P(success) values in (0.5, 1), got {levels!r}")
        if int(min_labels) != min_labels or min_labels < 1 or int(window) != window or window < min_labels:
            raise ValueError(f"need integers 1 <= min_labels <= window, got {min_labels!r}, {window!r}")
        edges = [float(x) for x in length_edges_nm]
        if edges != sorted(set(edges)) or not all(math.isfinite(x) and x > 0 for x in edges):
            raise ValueError(f"length_edges_nm must be increasing positive lengths, got {length_edges_nm!r}")
        self.max_miss_rate = float(max_miss_rate)
        self.credibility = float(credibility)
        self.audit_prob = float(audit_prob)
        self.levels = tuple(lv)
        self.min_labels = int(min_labels)
        self.window = int(window)
        self.length_edges_nm = tuple(edges)
        self.scores: list[float] = []
        """P(success) of each labelled manipulation, oldest first."""
        self.missed: list[bool] = []
        """Whether its scan found the adatom outside the success radius."""
        self.classes: list[int] = []
        """Its path-length class (index into ``length_edges_nm``'s intervals)."""
        self.pooled_threshold: float | None = None
        """The lowest level the pooled labels allow, or None."""
        self.class_thresholds: list[float | None] = [None] * (len(edges) + 1)
        """The lowest level each path-length class's labels allow, or None."""

    def length_class(self, length_nm: float | None) -> int | None:
        """The class of a commanded path length (nm), None when unknown."""
        return None if length_nm is None else int(np.searchsorted(self.length_edges_nm, float(length_nm)))

    def add(self, score: float, missed: bool, length_nm: float | None = None) -> None:
        """One scanned manipulation whose landing was predicted: its P(success), whether it missed, and the
        commanded path's length, nm (None: it counts in the pooled labels only)."""
        self.scores.append(float(score))
        self.missed.append(bool(missed))
        c = self.length_class(length_nm)
        self.classes.append(-1 if c is None else c)
        if len(self.scores) > self.window:
            del self.scores[0], self.missed[0], self.classes[0]
        self.pooled_threshold = self._fit(None)
        self.class_thresholds = [self._fit(c) for c in range(len(self.length_edges_nm) + 1)]

    def miss_bound(self, level: float, length_class: int | None = None) -> tuple[int, int, float]:
        """(labels, misses, upper ``credibility`` bound of the miss rate) of the scores at or above ``level``,
        of one path-length class or (None) pooled."""
        s, m = np.asarray(self.scores, dtype=float), np.asarray(self.missed, dtype=bool)
        sel = s >= level
        if length_class is not None:
            sel &= np.asarray(self.classes, dtype=int) == length_class
        n, k = int(sel.sum()), int(m[sel].sum())
        return n, k, float(betaincinv(k + 0.5, n - k + 0.5, self.credibility)) if n else 1.0

    def _fit(self, length_class: int | None) -> float | None:
        for level in self.levels:
            n, _k, bound = self.miss_bound(level, length_class)
            if n >= self.min_labels and bound <= self.max_miss_rate:
                return level
        return None

    def threshold(self, length_nm: float | None = None) -> float | None:
        """The P(success) from which a success on a path of ``length_nm`` (nm; None: unknown, the pooled labels
        only) is declared without a scan now, or None (declare none)."""
        c = self.length_class(length_nm)
        allowed = [t for t in (self.pooled_threshold, None if c is None else self.class_thresholds[c]) if t is not None]
        return min(allowed) if allowed else None

    def __repr__(self) -> str:
        return (f"SkipAudit(max_miss_rate={self.max_miss_rate}, credibility={self.credibility}, "
                f"audit_prob={self.audit_prob}, labels={len(self.scores)}, pooled threshold={self.pooled_threshold}, "
                f"by path length={self.class_thresholds})")


class ContextScanPolicy(ScanPolicy):
    """Scan when the context classifier says moved and the landing is uncertain, or when it is unsure.

    The classifier (:class:`~atomlib.classifier_context.ContextClassifier`, or anything with
    ``predict_uncertainty(trace, start_nm, end_nm, adatom_nm, *, bias_mV, conductance_uA_per_V) -> (P(moved),
    spread)``) reads the trace, with the action's bias and conductance, against
    the commanded tip path and the adatom position the env works from, which this policy tracks: the last
    scanned position (:meth:`observe_position`) or the site it predicted itself. After each manipulation:

    * P(moved) ≥ ``moved_threshold`` and spread ≤ ``max_spread``: moved. Without a ``predictor`` a scan
      (reason ``cnn``); with one, as :class:`ScanPolicy`'s predictor rule: no scan when the predicted landing
      is confident (``predicted``/``predicted_success``), else a scan (``uncertain``).
    * P(moved) ≤ ``stayed_threshold`` and spread ≤ ``max_spread``: stayed, no scan (``none``), unless the
      position is a prediction (``lost_track``, as in :class:`ScanPolicy`).
    * anything else (between the thresholds, members disagreeing, no known position or tip path): a scan
      (``uncertain``): when unsure, look.

    ``landing``: what the predictor is told about a move: ``hops`` (the hop spikes
    :func:`~atomlib.landing.detect_hops` finds, whose last one marks where the chain stopped) or ``end`` (the
    adatom followed the tip to the path's end: for traces whose hops do not show as clean spikes — a sawtooth,
    noise through the preamplifier — the predictor then learns one landing spread around the end from the
    scanned outcomes, broken chains included, and is confident only when that spread is small).

    ``landing="follow"`` needs a second classifier, ``follow`` (the same interface, trained on whether the tip
    took the adatom along to the end of its path: :attr:`~atomlib.context_data.ContextDataset.followed`), and
    reads the realistic traces, whose hops are teeth of a sawtooth rather than spikes: P(followed) ≥
    ``follow_threshold`` (spread ≤ ``max_spread``) tells the predictor the adatom followed the tip to the end
    (it settled near the end less the lag, on a hollow site), and the predictor's P(success) and site
    probability are multiplied by P(followed) (a chain that broke early leaves the adatom elsewhere). Only
    those outcomes teach the predictor (its landing spread is the followed adatoms' own). A move that did not
    follow (P(moved) ≥ ``moved_threshold``, P(followed) below its threshold) is scanned (``uncertain``): the
    chain stopped somewhere along the path.

    ``tip_history``: hand the classifiers the tip's history (the moved share of its last scanned outcomes, and
    for ``follow`` the share that settled near the path's end less the lag). Off by default: the classifiers
    learn it from simulated manipulations of every kind, where the shares are 0.2–0.6, while a tuned policy or a
    trained agent moves (and takes along) the adatom nearly every time; so far out of what they were trained on,
    the follow classifier grew sure of landings that were not (measured with ``benchmarks/bench_scan_policy.py``:
    tip3 lost 16 points of success with it).

    ``audit``: a :class:`SkipAudit`, or None. With one, a success is declared without a scan only at the
    P(success) its audit currently allows (:meth:`SkipAudit.threshold`; none at all until the tip's own scans
    have shown that such declarations hold; reason ``calibrating`` for a scan that ``confidence`` alone would
    have skipped), a share of those declarations is scanned instead (``audit``), and every scanned manipulation with
    a predicted landing labels the audit (the scan says whether the adatom landed within the success radius of
    the target). Without one, ``confidence`` is the fixed threshold. ``stay_audit`` (a second
    :class:`SkipAudit`, or None) does the same for "did not move": its scores are P(stayed) = 1 − P(moved),
    labelled by every scan that follows a scanned state (a miss: the adatom had moved), and a manipulation the
    classifier is not sure enough of for ``stayed_threshold`` (or whose members disagree) still passes as stayed
    without a scan (reason ``none``, counted as ``stayed_calibrated``) at the P(stayed) the tip's labels allow;
    its audit share is scanned (``stay_audit``). Off by default. The audit uses only what the instrument
    knows: the predictions, the target and the scans taken.

    The episode-end scan, unreadable traces and the random verification scans (``random_scan_prob``, default
    0: the uncertain scans and episode ends already teach the predictor) work as in :class:`ScanPolicy`.
    Other keyword arguments (``predictor``, ``confidence``, ``confirm_success``, ``min_site_prob``, ``seed``,
    ``reuse_end_scan``) are :class:`ScanPolicy`'s.
    """

    def __init__(self, classifier: Any, *, moved_threshold: float = 0.5, stayed_threshold: float = 0.1,
                 max_spread: float = 0.2, random_scan_prob: float = 0.0, landing: str = "hops",
                 follow: Any | None = None, follow_threshold: float = 0.9, tip_history: bool = False,
                 audit: SkipAudit | None = None, stay_audit: SkipAudit | None = None, **kwargs: Any) -> None:
        if not callable(getattr(classifier, "predict_uncertainty", None)):
            raise TypeError("classifier needs a predict_uncertainty(trace, start_nm, end_nm, adatom_nm) method "
                            f"(a ContextClassifier), got {type(classifier).__name__}")
        if not 0.0 < stayed_threshold <= moved_threshold < 1.0:
            raise ValueError(f"need 0 < stayed_threshold <= moved_threshold < 1, got {stayed_threshold!r}, "
                             f"{moved_threshold!r}")
        if not (isinstance(max_spread, (int, float)) and 0.0 < max_spread <= 0.5):
            raise ValueError(f"max_spread must be in (0, 0.5] (a spread of probabilities), got {max_spread!r}")
        if landing not in ("hops", "end", "follow"):
            raise ValueError(f"landing must be 'hops', 'end' or 'follow', got {landing!r}")
        if (landing == "follow") != (follow is not None):
            raise ValueError("landing='follow' needs a follow classifier (follow=), and follow= needs landing='follow'")
        if follow is not None and not callable(getattr(follow, "predict_uncertainty", None)):
            raise TypeError(f"follow needs a predict_uncertainty(trace, start_nm, end_nm, adatom_nm) method, got "
                            f"{type(follow).__name__}")
        if not 0.5 <= follow_threshold < 1.0:
            raise ValueError(f"follow_threshold must be in [0.5, 1), got {follow_threshold!r}")
        if audit is not None and not isinstance(audit, SkipAudit):
            raise TypeError(f"audit must be a SkipAudit or None, got {type(audit).__name__}")
        if stay_audit is not None and (not isinstance(stay_audit, SkipAudit) or stay_audit is audit):
            raise TypeError(f"stay_audit must be a SkipAudit of its own or None, got {type(stay_audit).__name__}")
        for bad in ("formula", "learn", "cnn_threshold"):
            if bad in kwargs:
                raise TypeError(f"ContextScanPolicy takes no {bad!r} (the context classifier decides alone)")
        super().__init__(None, formula=None, random_scan_prob=random_scan_prob, **kwargs)
        self.context = classifier
        self.moved_threshold = float(moved_threshold)
        self.stayed_threshold = float(stayed_threshold)
        self.max_spread = float(max_spread)
        self.landing = landing
        self.follow = follow
        self.follow_threshold = float(follow_threshold)
        self.tip_history = bool(tip_history)
        self.adatom_nm: np.ndarray | None = None
        """Where the env takes the adatom to be (last scan or this policy's prediction), nm; None before any."""
        self.history_length = int(getattr(classifier, "history_length", 50))
        self.follow_history_length = int(getattr(follow, "history_length", 50))
        self.history: list[bool] = []
        """Whether each of the tip's last scanned outcomes moved the adatom (the context classifier's tip
        history)."""
        self.follow_history: list[bool] = []
        """Whether each of them left the adatom near the path's end less the lag, where an adatom the tip took
        along settles (the follow classifier's tip history, read with the predictor's k and lag)."""
        self.counts.update({"not_followed": 0, "landing_unsure": 0, "audit": 0, "calibrating": 0,
                            "stay_audit": 0, "stayed_calibrated": 0})
        self.audit = audit
        self.stay_audit = stay_audit
        self._pending: tuple[float, np.ndarray, float, float] | None = None
        """(P(success), target, radius, path length) of a scanned manipulation with a predicted landing: its scan
        labels the audit."""

    def reseed(self, seed: Any) -> None:
        """Restart the random stream; a label still pending (its scan lost the adatom) is dropped."""
        super().reseed(seed)
        self._pending = None

    def observe_position(self, position_nm: Any) -> None:
        """A scanned adatom position: the next manipulation's reference (and the predictor's registry)."""
        super().observe_position(position_nm)
        self.adatom_nm = np.asarray(position_nm, dtype=float).reshape(2).copy()
        if self._pending is not None and self.audit is not None:
            score, target, radius, length = self._pending
            self.audit.add(score, float(np.linalg.norm(self.adatom_nm - target)) >= radius, length)
        self._pending = None

    def _history(self, labels: list[bool]) -> tuple[float, int] | None:
        """What the classifiers are told of the tip's history: with ``tip_history``, (share, count), else None."""
        return _share(labels) if self.tip_history else None

    def record_outcome(self, decision: ScanDecision, current_A: Any, start_nm: Any, end_nm: Any,
                       before_nm: Any, after_nm: Any) -> None:
        """A scanned outcome: teaches the predictor (as :class:`ScanPolicy`) and joins the tip history."""
        super().record_outcome(decision, current_A, start_nm, end_nm, before_nm, after_nm)
        after = np.asarray(after_nm, dtype=float).reshape(2)
        moved = bool(np.linalg.norm(after - np.asarray(before_nm, dtype=float).reshape(2)) > self.moved_threshold_nm)
        _push(self.history, moved, self.history_length)
        s, e = (np.asarray(v, dtype=float).reshape(2) for v in (start_nm, end_nm))
        length = float(np.linalg.norm(e - s))
        if self.stay_audit is not None and decision.probability is not None:
            # P(stayed) against the scan's verdict: a miss is a move that a "stayed" call would have hidden
            self.stay_audit.add(1.0 - float(decision.probability), moved, length)
        if length > 1e-3:
            inv_k, lag = getattr(self.predictor, "inv_k", 1 / 1.02), getattr(self.predictor, "lag_nm", 0.08)
            aim = s + (e - s) * inv_k - lag * (e - s) / length
            _push(self.follow_history, moved and float(np.linalg.norm(after - aim)) <= _FOLLOWED_NM,
                  self.follow_history_length)

    def decide(self, current_A: Any, *, episode_end: bool = False, start_nm: Any = None, end_nm: Any = None,
               target_nm: Any = None, threshold_nm: float | None = None, bias_mV: float | None = None,
               conductance_uA_per_V: float | None = None) -> ScanDecision:
        """Scan or not after a manipulation that recorded ``current_A`` along ``start_nm`` → ``end_nm``."""
        random_scan = bool(self.rng.random() < self.random_scan_prob)
        audit_draw = self.audit is not None and bool(self.rng.random() < self.audit.audit_prob)
        stay_draw = self.stay_audit is not None and bool(self.rng.random() < self.stay_audit.audit_prob)
        self._pending = None
        prob = spread = hops = p_follow = None
        invalid = False
        known = self.adatom_nm is not None and start_nm is not None and end_nm is not None
        try:
            if known:
                trace = np.asarray(current_A)
                act = {"bias_mV": bias_mV, "conductance_uA_per_V": conductance_uA_per_V}
                prob, spread = self.context.predict_uncertainty(trace, start_nm, end_nm, self.adatom_nm,
                                                                history=self._history(self.history), **act)
                if self.follow is not None:
                    p_follow, f_spread = self.follow.predict_uncertainty(trace, start_nm, end_nm, self.adatom_nm,
                                                                         history=self._history(self.follow_history),
                                                                         **act)
                    if f_spread > self.max_spread:
                        p_follow = 0.0  # the members disagree: not sure it followed
            if self.predictor is not None:
                if self.landing == "hops":
                    hops = detect_hops(current_A)
                elif self.landing == "end" or (p_follow or 0.0) >= self.follow_threshold:
                    hops = _followed_to_end(current_A)  # only then the predictor is asked and taught
        except (TraceError, ValueError):
            invalid, prob, spread, hops, p_follow = True, None, None, None, None
        sure = spread is not None and spread <= self.max_spread
        moved = bool(prob is not None and sure and prob >= self.moved_threshold)
        stayed = bool(prob is not None and sure and prob <= self.stayed_threshold)
        followed = p_follow is not None and p_follow >= self.follow_threshold
        pred = None
        if ((moved or followed) and hops is not None and hops.indices.size and start_nm is not None
                and getattr(self.predictor, "ready", True)):
            pred = self.predictor.predict(hops, start_nm, end_nm, target_nm, threshold_nm)
            if pred is not None and p_follow is not None:
                # the landing law holds only for an adatom that followed to the end
                pred = replace(pred, p_success=None if pred.p_success is None else pred.p_success * p_follow,
                               p_site=None if pred.p_site is None else pred.p_site * p_follow)
        p_succ, success, confident = self._confidence(pred)
        calibrating = False
        if self.audit is not None and p_succ is not None:
            length = float(np.linalg.norm(np.asarray(end_nm, dtype=float) - np.asarray(start_nm, dtype=float)))
            level = self.audit.threshold(length)
            _, audited, confident = self._confidence(pred, math.inf if level is None else level)
            calibrating, success = success and not audited, audited  # calibrating: the fixed confidence declared it
        if episode_end and not (success and not self.confirm_success):
            reason = "episode_end"
        elif invalid:
            reason = "invalid_trace"
        elif random_scan:
            reason = "random"
        elif followed and self.predictor is not None:
            reason = self._audited(self._landing_reason(confident, success), calibrating, audit_draw)
            self.counts["landing_unsure"] += reason == "uncertain"
        elif moved:
            if self.predictor is None:
                reason = "cnn"
            elif self.follow is not None:  # landing="follow": a move that did not follow stopped somewhere unknown
                reason = "uncertain"
                self.counts["not_followed"] += 1
            else:
                reason = self._audited(self._landing_reason(confident, success), calibrating, audit_draw)
        elif stayed:
            reason = "lost_track" if self.predictor is not None and self._on_prediction else "none"
        elif self._stay_allowed(prob, start_nm, end_nm):
            # the tip's own scans show that calls this sure of "stayed" hold: no scan, the adatom is where it was
            if self.predictor is not None and self._on_prediction:
                reason = "lost_track"
            elif stay_draw:
                reason = "stay_audit"
            else:
                reason = "none"
                self.counts["stayed_calibrated"] += 1
        else:
            reason = "uncertain"
        decision = self._conclude(reason, prob, None if prob is None else prob >= self.moved_threshold, None,
                                  random_scan, pred, p_succ, hops)
        if decision.predicted_nm is not None:
            self.adatom_nm = decision.predicted_nm.copy()  # the env now works from the predicted site
        if (self.audit is not None and decision.scan and p_succ is not None and target_nm is not None
                and threshold_nm is not None):
            length = float(np.linalg.norm(np.asarray(end_nm, dtype=float) - np.asarray(start_nm, dtype=float)))
            self._pending = (float(p_succ), np.asarray(target_nm, dtype=float).reshape(2).copy(), float(threshold_nm),
                             length)
        return decision

    def _stay_allowed(self, prob: float | None, start_nm: Any, end_nm: Any) -> bool:
        """Whether the stay audit lets a manipulation of P(moved) ``prob`` pass as "stayed" without a scan."""
        if self.stay_audit is None or prob is None:
            return False
        length = float(np.linalg.norm(np.asarray(end_nm, dtype=float) - np.asarray(start_nm, dtype=float)))
        level = self.stay_audit.threshold(length)
        return level is not None and 1.0 - prob >= level

    @staticmethod
    def _audited(reason: str, calibrating: bool, audit_draw: bool) -> str:
        """A landing decision under the audit: a declaration drawn for audit is scanned (``audit``); a scan that
        only the audit asked for, since it allows no declaration yet, is ``calibrating``."""
        if reason == "predicted_success" and audit_draw:
            return "audit"
        if reason == "uncertain" and calibrating:
            return "calibrating"
        return reason

    def __repr__(self) -> str:
        return (f"ContextScanPolicy(classifier={self.context!r}, moved_threshold={self.moved_threshold}, "
                f"stayed_threshold={self.stayed_threshold}, predictor={self.predictor!r})")
