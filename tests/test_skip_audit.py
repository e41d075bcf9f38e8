"""The per-tip calibration of declared successes (atomlib.scan_policy.SkipAudit) and how ContextScanPolicy uses it."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from atomlib.agent.checkpoint import ENV_STATE_MODULES
from atomlib.data.safeload import restricted_loads
from atomlib.landing import LandingPrediction
from atomlib.scan_policy import ContextScanPolicy, SkipAudit

TARGET = np.array([0.5, 0.0])
THR = 0.166
PATH = {"start_nm": np.zeros(2), "end_nm": np.array([1.2, 0.0]), "target_nm": TARGET, "threshold_nm": THR}


class Stub:
    """A context or follow classifier: always the same P and no spread."""

    def __init__(self, p: float) -> None:
        self.p = p

    def predict_uncertainty(self, trace, start_nm, end_nm, adatom_nm, **_kw):
        return self.p, 0.0


class StubPredictor:
    """Predicts the target with a fixed P(success)."""

    ready = True

    def __init__(self, p_success: float) -> None:
        self.p = p_success

    def predict(self, hops, start, end, target=None, threshold=None):
        return LandingPrediction(TARGET.copy(), self.p, "end", TARGET.copy(), int(hops.indices.size), 1.0)

    def observe_position(self, p):
        pass

    def record(self, *a):
        pass


def _trace():
    return 5e-8 * (1 + np.random.default_rng(0).normal(0, 0.02, 300))


def _policy(p_success: float, **audit_kw) -> ContextScanPolicy:
    sp = ContextScanPolicy(Stub(0.99), predictor=StubPredictor(p_success), landing="follow", follow=Stub(0.99),
                           seed=0, audit=SkipAudit(**audit_kw))
    sp.observe_position(np.zeros(2))
    return sp


def test_threshold_is_the_lowest_level_whose_labels_bound_the_miss_rate():
    a = SkipAudit(max_miss_rate=0.02, credibility=0.8, min_labels=20)
    assert a.threshold() is None  # nothing is declared before the tip's own scans show it holds
    for _ in range(60):
        a.add(0.99, False)
    assert a.threshold() == 0.9  # 60 clean labels: 80 % bound 0.0135
    for i in range(30):
        a.add(0.92, i < 5)  # lower scores that miss pull the low levels' bound up
    n, k, bound = a.miss_bound(0.9)
    assert (n, k) == (90, 5) and bound > 0.02
    assert a.threshold() == 0.93
    for _ in range(3):
        a.add(0.995, True)  # misses among the highest scores: no level qualifies
    assert a.threshold() is None


def test_only_the_latest_window_of_labels_counts():
    a = SkipAudit(min_labels=20, window=60)
    for _ in range(10):
        a.add(0.99, True)
    for _ in range(59):
        a.add(0.99, False)
    assert a.threshold() is None  # nine misses still in the window
    for _ in range(10):
        a.add(0.99, False)
    assert len(a.scores) == 60 and not any(a.missed) and a.threshold() == 0.9


def test_short_paths_may_be_declared_where_the_pooled_labels_allow_nothing():
    """Misses on long drags keep the pooled bound high; the short paths' own labels still allow a level."""
    a = SkipAudit(min_labels=20, length_edges_nm=(1.2,))
    for _ in range(60):
        a.add(0.99, False, 0.8)
    for i in range(40):
        a.add(0.99, i % 4 == 0, 1.6)
    assert a.pooled_threshold is None and a.class_thresholds == [0.9, None]
    assert a.threshold(0.8) == 0.9 and a.threshold(1.6) is None and a.threshold(None) is None
    assert a.miss_bound(0.9, 1)[:2] == (40, 10) and a.miss_bound(0.9)[:2] == (100, 10)
    b = SkipAudit(min_labels=20, length_edges_nm=())  # no classes: only the pooled labels
    for _ in range(60):
        b.add(0.99, False, 0.8)
    assert b.threshold(0.8) == 0.9 and b.class_thresholds == [0.9]


@pytest.mark.parametrize("kw", [{"max_miss_rate": 0.0}, {"credibility": 1.0}, {"audit_prob": 1.5},
                                {"levels": (0.3,)}, {"levels": ()}, {"min_labels": 0}, {"min_labels": 50, "window": 10},
                                {"length_edges_nm": (1.2, 0.8)}, {"length_edges_nm": (-1.0,)}])
def test_bad_audit_arguments_raise(kw):
    with pytest.raises(ValueError):
        SkipAudit(**kw)


def test_audit_must_be_a_skip_audit():
    with pytest.raises(TypeError, match="SkipAudit"):
        ContextScanPolicy(Stub(0.5), audit=0.02)


def test_the_policy_declares_only_once_its_scans_show_declarations_hold_and_stops_when_they_miss():
    sp = _policy(0.99, min_labels=20, audit_prob=0.1)
    # the fixed confidence (0.97) would declare this success; the audit has no labels yet: scan
    d = sp.decide(_trace(), **PATH)
    assert (d.scan, d.reason) == (True, "calibrating")
    sp.observe_position(TARGET + [0.05, 0.0])  # the scan found it on target: a clean label
    reasons = [d.reason]
    for _ in range(300):
        d = sp.decide(_trace(), **PATH)
        reasons.append(d.reason)
        if d.scan:
            sp.observe_position(TARGET + [0.05, 0.0])
    # 33 clean labels before the 75 % bound is under 2 %, then the declarations start
    assert reasons[:33] == ["calibrating"] * 33 and reasons[33] in ("predicted_success", "audit")
    assert sp.audit.threshold() is not None
    assert set(sp.audit.classes) == {sp.audit.length_class(1.2)}  # each label knows its path's length
    late = reasons[100:]
    assert 0.03 < late.count("audit") / len(late) < 0.2  # 10 % of the declarations are scanned
    assert late.count("predicted_success") / len(late) > 0.8
    assert sp.counts["audit"] == reasons.count("audit") and sp.counts["calibrating"] == reasons.count("calibrating")
    # the audits now find the adatom off target: the declarations stop
    for _ in range(300):
        d = sp.decide(_trace(), **PATH)
        if d.scan:
            sp.observe_position(TARGET + [0.5, 0.0])
    assert sp.audit.threshold() is None
    assert sp.decide(_trace(), **PATH).reason == "calibrating"


def test_a_declaration_the_audit_would_allow_below_the_fixed_confidence():
    """Where the tip's scans show that lower P(success) holds too, the audit declares below 0.97."""
    sp = _policy(0.95, min_labels=20, audit_prob=0.0)
    assert sp.decide(_trace(), **PATH).reason == "uncertain"  # 0.95 < 0.97, no audit level yet
    for _ in range(60):
        sp.audit.add(0.95, False)
    assert sp.audit.threshold() == 0.9
    d = sp.decide(_trace(), **PATH)
    assert (d.scan, d.reason, d.predicted_success) == (False, "predicted_success", True)


def test_a_lost_scan_labels_nothing():
    sp = _policy(0.99)
    sp.decide(_trace(), **PATH)
    sp.reseed(np.random.SeedSequence(1))  # the next reset's scan is not this manipulation's outcome
    sp.observe_position(TARGET + [1.0, 0.0])
    assert sp.audit.scores == []


def test_the_audit_survives_a_checkpoints_restricted_unpickler():
    a = SkipAudit()
    for i in range(30):
        a.add(0.95 + i / 1000, i == 3, 0.5 + i / 20)
    b = restricted_loads(pickle.dumps(a), "test", ENV_STATE_MODULES)
    assert (b.scores, b.missed, b.classes, b.threshold(1.0)) == (a.scores, a.missed, a.classes, a.threshold(1.0))


def test_a_context_policy_with_its_histories_and_audit_survives_the_restricted_unpickler():
    """A checkpoint's env holds the policy: its tip histories and audit are plain data the unpickler admits."""
    sp = _policy(0.99)
    d = sp.decide(_trace(), **PATH)
    sp.observe_position(TARGET)
    for after in ([0.3, 0.0], [1.1, 0.0], [0.0, 0.0]):
        sp.record_outcome(d, _trace(), np.zeros(2), np.array([1.2, 0.0]), np.zeros(2), np.array(after))
    back = restricted_loads(pickle.dumps(sp), "test", (*ENV_STATE_MODULES, Stub.__module__))
    assert back.history == sp.history == [True, True, False] and back.follow_history == sp.follow_history
    assert back.audit.scores == sp.audit.scores == [pytest.approx(0.99 * 0.99)]  # P(success) · P(followed)
    for _ in range(60):
        sp.record_outcome(d, _trace(), np.zeros(2), np.array([1.2, 0.0]), np.zeros(2), np.array([0.5, 0.0]))
    assert len(sp.history) == sp.history_length == 50  # the last 50 kept, as before


def _stay_policy(p_moved: float, **stay_kw) -> ContextScanPolicy:
    sp = ContextScanPolicy(Stub(p_moved), predictor=StubPredictor(0.99), landing="follow", follow=Stub(0.01),
                           seed=0, stay_audit=SkipAudit(**stay_kw))
    sp.observe_position(np.zeros(2))
    return sp


def test_a_stay_audit_lets_unsure_stayed_calls_pass_once_the_tips_scans_show_they_hold():
    sp = _stay_policy(0.3, levels=(0.6, 0.7, 0.8), min_labels=20, audit_prob=0.1)
    d = sp.decide(_trace(), **PATH)
    # P(moved) 0.3: above the fixed stayed threshold (0.1) and below moved: unsure, scanned
    assert (d.scan, d.reason) == (True, "uncertain")
    reasons = []
    for _ in range(200):
        if d.scan:  # the env reports an outcome only after a scan
            sp.record_outcome(d, _trace(), np.zeros(2), np.array([1.2, 0.0]), np.zeros(2), np.zeros(2))  # stayed
        d = sp.decide(_trace(), **PATH)
        reasons.append(d.reason)
    assert sp.stay_audit.scores[0] == pytest.approx(0.7)  # P(stayed) = 1 - P(moved)
    assert sp.stay_audit.threshold(1.2) == 0.6  # the lowest level its clean labels allow
    assert reasons[:32] == ["uncertain"] * 32 and "none" in reasons
    late = reasons[50:]
    assert late.count("none") / len(late) > 0.8 and 0.03 < late.count("stay_audit") / len(late) < 0.2
    assert sp.counts["stayed_calibrated"] == reasons.count("none")
    # the scans now show moves: "stayed" calls stop
    for _ in range(100):
        sp.record_outcome(d, _trace(), np.zeros(2), np.array([1.2, 0.0]), np.zeros(2), np.array([0.5, 0.0]))
    assert sp.stay_audit.threshold(1.2) is None
    assert sp.decide(_trace(), **PATH).reason == "uncertain"


def test_a_stay_audit_never_passes_a_call_below_its_level_or_a_move():
    sp = _stay_policy(0.45, levels=(0.6,), min_labels=20, audit_prob=0.0)
    for _ in range(100):
        sp.stay_audit.add(0.9, False)
    assert sp.stay_audit.threshold() == 0.6
    assert sp.decide(_trace(), **PATH).reason == "uncertain"  # P(stayed) 0.55 < 0.6
    sp.context = Stub(0.35)
    assert sp.decide(_trace(), **PATH).reason == "none"


def test_stay_audit_must_be_a_skip_audit_of_its_own():
    a = SkipAudit()
    with pytest.raises(TypeError, match="stay_audit"):
        ContextScanPolicy(Stub(0.5), stay_audit=0.02)
    with pytest.raises(TypeError, match="stay_audit"):
        ContextScanPolicy(Stub(0.5), audit=a, stay_audit=a)

