"""The context classifier (atomlib.classifier_context), its data (atomlib.context_data) and its scan policy
(atomlib.scan_policy.ContextScanPolicy)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from atomlib.classifier import MovementClassifier
from atomlib.classifier_context import (
    CONTEXT_CHANNELS,
    N_ACTION_GLOBALS,
    N_GLOBALS,
    N_HISTORY_GLOBALS,
    ContextClassifier,
    ContextConfig,
    action_inputs,
    balanced_metrics,
    class_weights,
    context_inputs,
    history_inputs,
    tip_history,
)
from atomlib.context_data import ContextDataset, prior_tips, simulate_context_traces
from atomlib.env import AtomManipulationEnv
from atomlib.landing import LandingPrediction
from atomlib.policies import baseline_policy
from atomlib.scan_policy import ContextScanPolicy, ScanPolicyProtocol
from atomlib.sim.trace import synth_current_trace
from atomlib.traces import TraceError, validate_trace

torch.set_num_threads(1)


def _bump_trace(n: int, at: float, rng: np.random.Generator) -> np.ndarray:
    """1 nA-scale current with 2 % noise and one smooth bump (+30 %) centred at path fraction ``at``."""
    x = np.arange(n)
    bump = 0.3 * np.exp(-0.5 * ((x - at * (n - 1)) / (0.04 * n)) ** 2)
    return 5e-8 * (1 + bump + rng.normal(0, 0.02, n))


def _synthetic(n: int, seed: int) -> ContextDataset:
    """A rule only the context decides: each trace has one bump; the adatom sat where the bump is (the tip
    crossed a still adatom: stayed) or somewhere else on the path (the bump is a hop: moved). The traces of
    both classes look alike."""
    rng = np.random.default_rng(seed)
    traces, starts, ends, atoms, labels = [], [], [], [], []
    for _ in range(n):
        at = rng.uniform(0.15, 0.85)
        moved = bool(rng.random() < 0.5)
        cross = rng.uniform(0.05, 0.95) if moved else at
        if moved and abs(cross - at) < 0.25:
            cross = (at + 0.5) % 1.0
        length = 1.5
        traces.append(_bump_trace(600, at, rng))
        starts.append([0.0, 0.0])
        ends.append([length, 0.0])
        atoms.append([cross * length, rng.normal(0, 0.02)])
        labels.append(moved)
    return ContextDataset(traces, np.array(starts), np.array(ends), np.array(atoms), np.array(labels))


def test_context_inputs_shapes_and_what_they_encode():
    rng = np.random.default_rng(0)
    x, g = context_inputs(_bump_trace(800, 0.5, rng), [0, 0], [1, 0], [0.5, 0.0], bins=64)
    assert x.shape == (CONTEXT_CHANNELS, 64) and g.shape == (N_GLOBALS,) and x.dtype == np.float32
    # the proximity channel peaks where the tip passes the adatom, the along channel crosses zero there
    assert abs(int(np.argmax(x[6])) - 32) <= 1 and x[5, 0] < 0 < x[5, -1]
    # the trace's bump sits in the same bins
    assert abs(int(np.argmax(x[0])) - 32) <= 2
    # the bump's peak and centroid are read relative to the adatom: 0.17 nm past it when it sat 0.17 nm earlier
    _, g2 = context_inputs(_bump_trace(800, 0.5, rng), [0, 0], [1, 0], [0.33, 0.0], bins=64)
    assert abs(g2[19] - 0.17) < 0.02 and abs(g2[20] - 0.17) < 0.05 and abs(g[20]) < 0.05
    # a trace shorter than the bins still fills every bin
    x2, _ = context_inputs(_bump_trace(40, 0.5, rng), [0, 0], [1, 0], [0.5, 0], bins=128)
    assert np.all(np.isfinite(x2))


def _sawtooth(n: int, length_nm: float, stop_nm: float, rng: np.random.Generator) -> np.ndarray:
    """A pulling sawtooth: the current falls by 25 % over each hop length (0.167 nm) and jumps back at each hop,
    hops until ``stop_nm`` along the path, flat after; 3 % white noise."""
    pos = np.arange(n) / (n - 1) * length_nm
    phase = np.minimum(pos, stop_nm) % 0.167 / 0.167
    rel = 1 + 0.25 * (1 - phase) * (pos < stop_nm)
    return 5e-8 * (rel + rng.normal(0, 0.03, n))


def test_the_teeth_say_how_far_the_sawtooth_went():
    """The last tooth of a sawtooth that went on to near the end is close to the end; of one that stopped
    half-way far from it, with fewer teeth."""
    rng = np.random.default_rng(4)
    _, g_end = context_inputs(_sawtooth(1500, 1.5, 1.45, rng), [0, 0], [1.5, 0], [0, 0])
    _, g_half = context_inputs(_sawtooth(1500, 1.5, 0.75, rng), [0, 0], [1.5, 0], [0, 0])
    last, in_tail, count = 22, 23, 25
    assert g_end[last] < 0.2 and g_half[last] > 0.7
    assert g_end[in_tail] >= 1 and g_half[in_tail] == 0
    assert g_end[count] > g_half[count]


def test_the_action_enters_as_log_bias_log_conductance_and_a_known_flag():
    np.testing.assert_allclose(action_inputs(-10.0, 5.0), [1.0, np.log10(5.0), 1.0], rtol=1e-6)
    for unknown in ((None, 5.0), (10.0, None), (10.0, np.nan), (0.0, 5.0), ("x", 5.0)):
        assert np.all(action_inputs(*unknown) == 0.0)
    rng = np.random.default_rng(3)
    trace = _bump_trace(400, 0.5, rng)
    _, g = context_inputs(trace, [0, 0], [1, 0], [0.5, 0], bias_mV=10.0, conductance_uA_per_V=5.0)
    _, g0 = context_inputs(trace, [0, 0], [1, 0], [0.5, 0])
    a = slice(N_GLOBALS - N_HISTORY_GLOBALS - N_ACTION_GLOBALS, N_GLOBALS - N_HISTORY_GLOBALS)
    np.testing.assert_array_equal(g[:a.start], g0[:a.start])
    assert g[a][-1] == 1.0 and np.all(g0[a] == 0.0)


def test_class_weights_balance_the_classes_over_the_set_or_within_each_tip():
    y = np.array([1, 0, 0, 0, 1, 1, 0, 1])
    tips = np.array(["a", "a", "a", "a", "b", "b", "b", "c"])
    w = class_weights(y, None)  # 4 of 8 moved: both classes weigh 1
    np.testing.assert_allclose(w, 1.0)
    w = class_weights(y, tips)
    # a: 1 of 4 moved -> 2 for it, 2/3 for the others; b: 2 of 3 -> 0.75 and 1.5; c: one class -> 1
    np.testing.assert_allclose(w, [2.0, 2 / 3, 2 / 3, 2 / 3, 0.75, 0.75, 1.5, 1.0], rtol=1e-6)
    for t in "ab":
        m = tips == t
        assert w[m & (y == 1)].sum() == pytest.approx(w[m & (y == 0)].sum())
    np.testing.assert_allclose(class_weights([1] + [0] * 99)[0], 10.0)  # capped


def test_per_tip_balancing_reaches_the_loss(monkeypatch):
    """The weights the loss gets are the per-tip ones exactly when balance_per_tip is set."""
    import atomlib.classifier_context as cc

    got = []
    real = torch.nn.functional.binary_cross_entropy_with_logits

    def spy(input, target, weight=None, **k):
        got.append(weight.detach().clone())
        return real(input, target, weight=weight, **k)

    monkeypatch.setattr(cc.nn.functional, "binary_cross_entropy_with_logits", spy)
    data = _synthetic(40, 7)
    y = data.labels.copy()
    tips = np.where(np.arange(40) < 10, "a", "b")
    data = ContextDataset(data.traces, data.start_nm, data.end_nm, data.adatom_nm, y, tips=tips)
    for per_tip in (False, True):
        got.clear()
        ContextClassifier(ContextConfig(members=1, epochs=1, bins=16, batch_size=40, balance_per_tip=per_tip),
                          seed=0).fit(data)
        w = got[0].numpy()
        expect = class_weights(y, tips if per_tip else None)
        np.testing.assert_allclose(np.sort(w), np.sort(expect), rtol=1e-6)
    assert not np.allclose(class_weights(y, tips), class_weights(y, None))


def test_learns_a_rule_only_the_action_decides():
    """The same traces; moved where the conductance is high: only the action tells them apart, and a classifier
    with use_action off cannot."""
    rng = np.random.default_rng(4)
    n = 400
    traces = [_bump_trace(300, rng.uniform(0.2, 0.8), rng) for _ in range(n)]
    g = rng.uniform(3.0, 6.0, n)
    data = ContextDataset(traces, np.zeros((n, 2)), np.tile([1.0, 0.0], (n, 1)), np.tile([0.5, 0.0], (n, 1)),
                          g > 4.5, bias_mV=rng.uniform(5, 15, n), conductance_uA_per_V=g)
    train, test = data.subset(np.arange(300)), data.subset(np.arange(300, n))
    cfg = {"members": 1, "epochs": 40, "bins": 32, "learning_rate": 1e-2, "action_dropout": 0.0}
    with_action = ContextClassifier(ContextConfig(**cfg), seed=0).fit(train).evaluate(test)
    without = ContextClassifier(ContextConfig(**cfg, use_action=False), seed=0).fit(train).evaluate(test)
    assert with_action["balanced_accuracy"] >= 0.85, with_action
    assert without["balanced_accuracy"] <= 0.7, without


def test_context_inputs_refuse_bad_input():
    rng = np.random.default_rng(1)
    with pytest.raises(TraceError, match="samples"):
        context_inputs(np.ones(5), [0, 0], [1, 0], [0, 0])
    with pytest.raises(ValueError, match="finite"):
        context_inputs(_bump_trace(100, 0.5, rng), [0, np.nan], [1, 0], [0, 0])
    clf = ContextClassifier(ContextConfig(members=1))
    with pytest.raises(TraceError, match="manipulation 1"):
        clf.predict_proba([_bump_trace(100, 0.5, rng), np.zeros(3)], [[0, 0]] * 2, [[1, 0]] * 2, [[0, 0]] * 2)
    with pytest.raises(ValueError, match="as many"):
        clf.predict_proba([_bump_trace(100, 0.5, rng)] * 2, [[0, 0]], [[1, 0]] * 2, [[0, 0]] * 2)
    for bad in ({"members": 0}, {"bins": 4}, {"threshold": 1.0}, {"learning_rate": -1.0}, {"action_dropout": 1.0}):
        with pytest.raises(ValueError, match="ContextConfig"):
            ContextConfig(**bad)


def test_balanced_accuracy_is_the_mean_of_tpr_and_tnr():
    m = balanced_metrics([1, 1, 0, 0, 1], [1, 0, 0, 0, 0])
    assert m["tpr"] == 1.0 and m["tnr"] == 0.5 and m["balanced_accuracy"] == 0.75
    assert balanced_metrics([1, 1], [1, 1])["balanced_accuracy"] is None


@pytest.fixture(scope="module")
def synthetic_clf():
    cfg = ContextConfig(members=2, epochs=25, bins=64)
    return ContextClassifier(cfg, seed=0).fit(_synthetic(500, 0))


def test_learns_a_rule_only_the_context_decides(synthetic_clf):
    test = _synthetic(300, 1)
    m = synthetic_clf.evaluate(test)
    assert m["balanced_accuracy"] >= 0.9, m
    # the same traces with the adatom moved to the bump flip to "stayed": the context, not the trace, decides
    p = synthetic_clf.predict_dataset(test)
    moved = test.labels
    at_bump = test.subset(moved)
    bump_at = np.array([np.argmax(np.convolve(t, np.ones(25) / 25, "same")) / (len(t) - 1) for t in at_bump.traces])
    at_bump.adatom_nm[:, 0] = bump_at * 1.5
    assert np.mean(synthetic_clf.predict_dataset(at_bump) < 0.5) >= 0.8
    assert np.mean(p[moved] >= 0.5) >= 0.85


def test_save_load_gives_the_same_predictions_and_refuses_other_files(synthetic_clf, tmp_path):
    test = _synthetic(20, 2)
    path = synthetic_clf.save(tmp_path / "sub" / "ctx.pt")
    back = ContextClassifier.load(path)
    np.testing.assert_allclose(back.predict_dataset(test), synthetic_clf.predict_dataset(test), rtol=1e-6)
    paper = MovementClassifier().save(tmp_path / "paper.pt")
    with pytest.raises(ValueError, match="paper's CNN"):
        ContextClassifier.load(paper)
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a readable"):
        ContextClassifier.load(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError):
        ContextClassifier.load(tmp_path / "missing.pt")


def test_simulated_manipulations_carry_their_context_and_both_labels():
    tips = prior_tips([3], seed=5)
    assert tips[0] == prior_tips([3], seed=5)[0] and tips[0].name == "prior3"
    assert prior_tips([4], seed=5)[0] != tips[0]
    d = simulate_context_traces(60, tips=["tip1", tips[0]], seed=0)
    assert len(d) == 60 and d.start_nm.shape == (60, 2) and set(d.tips) == {"tip1", "prior3"}
    assert 0 < d.labels.mean() < 1 and set(d.kinds) <= {"aimed", "random", "passing"}
    # every tip start lies in the env's box around the adatom position the agent had
    assert np.all(np.abs(d.start_nm - d.adatom_nm) <= 0.4 + 1e-9)
    again = simulate_context_traces(60, tips=["tip1", tips[0]], seed=0)
    np.testing.assert_array_equal(again.labels, d.labels)
    assert len(ContextDataset.concat([d, d.subset(d.labels)])) == 60 + int(d.labels.sum())
    with pytest.raises(ValueError, match="kind_weights"):
        simulate_context_traces(5, kind_weights=(1, 0))


class StubContext:
    """P(moved) and spread fixed; records the adatom position each call was given."""

    def __init__(self, p: float, spread: float = 0.0) -> None:
        self.p, self.spread, self.adatoms, self.actions, self.histories = p, spread, [], [], []

    def predict_uncertainty(self, trace, start_nm, end_nm, adatom_nm, *, bias_mV=None, conductance_uA_per_V=None,
                            history=None):
        validate_trace(trace)
        self.adatoms.append(np.asarray(adatom_nm, float).copy())
        self.actions.append((bias_mV, conductance_uA_per_V))
        self.histories.append(history)
        return self.p, self.spread


def _trace():
    return _bump_trace(300, 0.5, np.random.default_rng(0))


@pytest.mark.parametrize("p, spread, reason, scan", [
    (0.9, 0.0, "cnn", True), (0.02, 0.0, "none", False), (0.3, 0.0, "uncertain", True),
    (0.02, 0.3, "uncertain", True), (0.9, 0.3, "uncertain", True)])
def test_context_policy_decisions(p, spread, reason, scan):
    sp = ContextScanPolicy(StubContext(p, spread), max_spread=0.2)
    assert isinstance(sp, ScanPolicyProtocol)
    d = sp.decide(_trace(), start_nm=[0, 0], end_nm=[1, 0])
    assert (d.reason, d.scan) == ("uncertain", True)  # no adatom position yet: look
    sp.observe_position(np.array([0.1, 0.0]))
    d = sp.decide(_trace(), start_nm=[0, 0], end_nm=[1, 0])
    assert (d.reason, d.scan, d.probability) == (reason, scan, p)
    assert sp.decide(_trace(), start_nm=[0, 0], end_nm=[1, 0], episode_end=True).reason == "episode_end"
    assert sp.decide(np.zeros(3), start_nm=[0, 0], end_nm=[1, 0]).reason == "invalid_trace"
    assert sp.counts["decisions"] == 4


def test_the_policy_hands_the_classifier_its_tip_history():
    """Each scanned outcome joins the history (moved: the scans differ by more than 0.1 nm), the last 50 kept."""
    stub = StubContext(0.02)
    sp = ContextScanPolicy(stub, tip_history=True)
    sp.observe_position(np.array([0.0, 0.0]))
    sp.decide(_trace(), start_nm=[0, 0], end_nm=[1, 0])
    assert stub.histories[-1] is None
    d = sp.decide(_trace(), start_nm=[0, 0], end_nm=[1, 0])
    for after in ([0.3, 0.0], [0.05, 0.0], [0.5, 0.0]):
        sp.record_outcome(d, _trace(), np.zeros(2), np.ones(2), np.zeros(2), np.array(after))
    sp.decide(_trace(), start_nm=[0, 0], end_nm=[1, 0])
    assert stub.histories[-1] == (pytest.approx(2 / 3), 3)
    # followed: it settled near the path's end less the lag (k = 1.02, lag 0.08 nm without a predictor)
    assert list(sp.follow_history) == [False] * 3
    sp.record_outcome(d, _trace(), np.zeros(2), np.ones(2), np.zeros(2), np.array([0.92, 0.92]))
    assert sp.follow_history[-1] and sp.history[-1]
    for _ in range(60):
        sp.record_outcome(d, _trace(), np.zeros(2), np.ones(2), np.zeros(2), np.zeros(2))
    sp.decide(_trace(), start_nm=[0, 0], end_nm=[1, 0])
    assert stub.histories[-1] == (0.0, 50)
    # off by default: the history is kept, the classifiers are not told
    off = StubContext(0.02)
    sp = ContextScanPolicy(off)
    sp.observe_position(np.array([0.0, 0.0]))
    sp.record_outcome(d, _trace(), np.zeros(2), np.ones(2), np.zeros(2), np.array([0.3, 0.0]))
    sp.decide(_trace(), start_nm=[0, 0], end_nm=[1, 0])
    assert list(sp.history) == [True] and off.histories[-1] is None


def test_a_tip_history_counts_only_the_same_tips_earlier_manipulations():
    h = tip_history([1, 0, 1, 1, 0], ["a", "b", "a", "a", "b"], length=1)
    np.testing.assert_allclose(h, [[0, 0], [0, 0], [1, 1], [1, 1], [0, 1]])
    h = tip_history([1, 0, 1, 1, 0], ["a", "b", "a", "a", "b"])
    np.testing.assert_allclose(h[:, 0], [0, 0, 1, 1, 0])
    np.testing.assert_allclose(h[:, 1], [0, 0, 1, 2, 1])
    np.testing.assert_array_equal(history_inputs(0.5, 0), np.zeros(2))
    assert history_inputs(0.5, 50)[1] == pytest.approx(1.0)


def test_context_policy_arguments_are_checked():
    with pytest.raises(TypeError, match="predict_uncertainty"):
        ContextScanPolicy(MovementClassifier())
    with pytest.raises(ValueError, match="stayed_threshold"):
        ContextScanPolicy(StubContext(0.5), stayed_threshold=0.6, moved_threshold=0.5)
    with pytest.raises(ValueError, match="max_spread"):
        ContextScanPolicy(StubContext(0.5), max_spread=0.0)
    with pytest.raises(TypeError, match="formula"):
        ContextScanPolicy(StubContext(0.5), formula=None)


def test_the_env_hands_the_policy_the_position_it_works_from():
    """The policy's adatom position is the env's: the reset scan, then unchanged after an unscanned step."""
    stub = StubContext(0.01)
    env = AtomManipulationEnv(tip="tip1", sim_seed=0, fast=True, scan_policy=ContextScanPolicy(stub))
    obs, info = env.reset(seed=0)
    seen = info["adatom_nm"].copy()
    pol = baseline_policy()
    for _ in range(3):
        action = pol.action(env, obs)
        phys = env.action_to_physical(action)
        obs, _r, _term, _trunc, info = env.step(action)
        assert info["scan_reason"] == "none" and not info["scanned"]
        # and the action's bias and conductance, which set the chance of each hop
        assert stub.actions[-1] == (phys["bias_mV"], phys["conductance_uA_per_V"])
    assert all(np.allclose(a, seen) for a in stub.adatoms)
    obs, _r, _term, _trunc, info = env.step(pol.action(env, obs))
    obs, _r, _term, _trunc, info = env.step(pol.action(env, obs))
    assert info["scan_reason"] == "episode_end" and info["scanned"]
    np.testing.assert_allclose(env.scan_policy.adatom_nm, info["adatom_nm"])


class StubPredictor:
    """A landing predictor that is always ready and predicts a fixed site with a fixed P(success)."""

    ready = True

    def __init__(self, p_success: float) -> None:
        self.p_success = p_success

    def predict(self, hops, start_nm, end_nm, target_nm, threshold_nm):
        site = np.array([1.0, 0.0])
        return LandingPrediction(site, self.p_success, "end", site, int(hops.indices.size), 0.95)

    def observe_position(self, position_nm):
        pass

    def record(self, *args):
        pass


def test_context_policy_with_a_predictor_skips_confident_landings_and_tracks_the_site():
    hop = synth_current_trace(1000, [0.3, 0.5, 0.7], 10.0, 5.0, np.random.default_rng(0))
    sp = ContextScanPolicy(StubContext(0.95), predictor=StubPredictor(0.99))
    sp.observe_position(np.zeros(2))
    d = sp.decide(hop, start_nm=[0, 0], end_nm=[1.1, 0], target_nm=[1, 0], threshold_nm=0.166)
    assert (d.reason, d.scan, d.predicted_success) == ("predicted_success", False, True)
    sp = ContextScanPolicy(StubContext(0.95), predictor=StubPredictor(0.0))
    sp.observe_position(np.zeros(2))
    d = sp.decide(hop, start_nm=[0, 0], end_nm=[1.1, 0], target_nm=[-1, 0], threshold_nm=0.166)
    assert (d.reason, d.scan) == ("predicted", False)
    np.testing.assert_allclose(sp.adatom_nm, [1.0, 0.0])  # the next manipulation is read against the site
    sp.context.p = 0.01
    d = sp.decide(hop, start_nm=[1, 0], end_nm=[0, 0], target_nm=[-1, 0], threshold_nm=0.166)
    assert (d.reason, d.scan) == ("lost_track", True)  # aimed at a predicted site, nothing moved: look
    sp = ContextScanPolicy(StubContext(0.95), predictor=StubPredictor(0.6))
    sp.observe_position(np.zeros(2))
    assert sp.decide(hop, start_nm=[0, 0], end_nm=[1.1, 0], target_nm=[1, 0], threshold_nm=0.166).reason == "uncertain"


def test_end_landing_tells_the_predictor_the_adatom_followed_to_the_end():
    hop = synth_current_trace(800, [0.3], 10.0, 5.0, np.random.default_rng(1))
    sp = ContextScanPolicy(StubContext(0.95), predictor=StubPredictor(0.99), landing="end")
    sp.observe_position(np.zeros(2))
    d = sp.decide(hop, start_nm=[0, 0], end_nm=[1.1, 0], target_nm=[1, 0], threshold_nm=0.166)
    assert d.hops.last_fraction == 1.0 and d.hops.indices.tolist() == [799] and d.reason == "predicted_success"
    with pytest.raises(ValueError, match="landing"):
        ContextScanPolicy(StubContext(0.5), landing="spikes")


def test_follow_landing_predicts_only_what_followed_to_the_end():
    """landing='follow': the follow classifier says whether the adatom followed the tip to the end; only then is
    the predictor asked (and taught), and its P(success) is discounted by P(followed)."""
    hop = synth_current_trace(800, [0.3, 0.6], 10.0, 5.0, np.random.default_rng(2))
    kw = {"start_nm": [0, 0], "end_nm": [1.1, 0], "target_nm": [1, 0], "threshold_nm": 0.166}

    def policy(p_follow, p_success=0.99, p_moved=0.95):
        sp = ContextScanPolicy(StubContext(p_moved), predictor=StubPredictor(p_success), landing="follow",
                               follow=StubContext(p_follow))
        sp.observe_position(np.zeros(2))
        return sp

    d = policy(0.995).decide(hop, **kw)
    assert (d.reason, d.scan, d.predicted_success) == ("predicted_success", False, True)
    assert d.hops.last_fraction == 1.0 and d.p_success == pytest.approx(0.99 * 0.995)
    d = policy(0.95).decide(hop, **kw)  # 0.99 · 0.95 < 0.97: not sure enough of the success
    assert (d.reason, d.scan) == ("uncertain", True) and d.p_success == pytest.approx(0.99 * 0.95)
    d = policy(0.3).decide(hop, **kw)  # moved, but the chain stopped somewhere along the path
    assert (d.reason, d.scan, d.hops, d.p_success) == ("uncertain", True, None, None)
    d = policy(0.3, p_moved=0.02).decide(hop, **kw)
    assert (d.reason, d.scan) == ("none", False)
    d = policy(0.999, p_success=0.0).decide(hop, **kw)  # followed, far from the target: the site is observed
    assert (d.reason, d.scan) == ("predicted", False)


def test_follow_landing_arguments_are_checked():
    with pytest.raises(ValueError, match="follow"):
        ContextScanPolicy(StubContext(0.5), landing="follow")
    with pytest.raises(ValueError, match="follow"):
        ContextScanPolicy(StubContext(0.5), follow=StubContext(0.5))
    with pytest.raises(TypeError, match="predict_uncertainty"):
        ContextScanPolicy(StubContext(0.5), landing="follow", follow=object())
    with pytest.raises(ValueError, match="follow_threshold"):
        ContextScanPolicy(StubContext(0.5), landing="follow", follow=StubContext(0.5), follow_threshold=1.0)


def test_a_pickled_context_classifier_predicts_as_the_original_and_holds_no_torch_class():
    import pickle

    from atomlib.data.safeload import restricted_loads

    rng = np.random.default_rng(2)
    clf = ContextClassifier(ContextConfig(members=2), seed=4)
    traces = [_bump_trace(120, 0.5, rng) for _ in range(3)]
    args = (traces, [[0, 0]] * 3, [[1, 0]] * 3, [[0.5, 0]] * 3)
    before = torch.get_rng_state()
    back = restricted_loads(pickle.dumps(clf), "context classifier", ("atomlib.classifier_context",))
    assert torch.equal(torch.get_rng_state(), before)
    np.testing.assert_array_equal(back.predict_proba(*args), clf.predict_proba(*args))
    again = pickle.loads(pickle.dumps(back))
    np.testing.assert_array_equal(again.predict_proba(*args), clf.predict_proba(*args))
