"""Tests of the landing predictor (atomlib.landing) and of the scan policy / env using it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from atomlib.env import AtomManipulationEnv
from atomlib.landing import HopTrace, LandingPrediction, LandingPredictor, LatticeRegistry, detect_hops
from atomlib.lattice import A_AG111_NM, Lattice
from atomlib.scan_policy import ScanDecision, ScanPolicy
from atomlib.sim.trace import synth_current_trace
from atomlib.traces import TraceError

THR = A_AG111_NM / math.sqrt(3)


# -- hop spikes -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(5))
def test_detect_hops_finds_the_synthetic_spikes_where_they_are(seed):
    rng = np.random.default_rng(seed)
    fr = np.array([0.1, 0.27, 0.45, 0.62, 0.8, 1.0])  # the landing hop sits on the very last sample
    tr = synth_current_trace(1800, fr, 10.0, 6.0, rng)
    h = detect_hops(tr)
    assert h.indices.size == fr.size
    assert np.all(np.abs(h.indices - np.round(fr * 1799)) <= 2)
    assert h.last_fraction == pytest.approx(1.0, abs=2e-3)
    assert abs(h.step_rel) < 0.05


def test_detect_hops_quiet_trace_negative_bias_and_tip_change():
    rng = np.random.default_rng(3)
    assert detect_hops(synth_current_trace(1500, [], 10.0, 6.0, rng)).indices.size == 0
    assert detect_hops(synth_current_trace(1500, [], 10.0, 6.0, rng)).last_fraction is None
    neg = -synth_current_trace(1500, [0.5], 10.0, 6.0, rng)
    assert detect_hops(neg).indices.size == 1
    step = synth_current_trace(1500, [], 10.0, 6.0, rng)
    step[750:] *= 1.2
    assert detect_hops(step).step_rel > 0.1


@pytest.mark.parametrize("bad", [np.array([]), np.full(500, np.nan), np.ones(500), np.arange(500)])
def test_detect_hops_refuses_bad_traces(bad):
    with pytest.raises(TraceError):
        detect_hops(bad)


# -- lattice registry -----------------------------------------------------------------------------------------
def _walk(lat, n, rng, drift=(0.0, 0.0)):
    sites, _ = lat.sites_near((0, 0), 1.5)
    return [sites[rng.integers(len(sites))] + rng.normal(0, 0.008, 2) + np.asarray(drift) * t for t in range(n)]


@pytest.mark.parametrize("seed", range(4))
def test_registry_recovers_the_hollow_sites_despite_drift(seed):
    rng = np.random.default_rng(seed)
    lat = Lattice(orientation_rad=float(rng.uniform(0, 1)), offset_nm=tuple(rng.uniform(-0.2, 0.2, 2)))
    drift = np.array([0.004, -0.003])  # nm per scan: 0.06 nm over the walk, far above the fit's tolerance
    reg = LatticeRegistry()
    for p in _walk(lat, 15, rng, drift):
        reg.add(p)
    assert reg.fitted and reg.rms_nm < 0.03
    got = reg.sites_near((0.3, -0.1), 0.5)
    true, _ = lat.sites_near((0, 0), 2.5, kinds="fcc+hcp")
    true = true + drift * 14  # the sites where the sample is now
    d = np.min(np.linalg.norm(got[:, None] - true[None], axis=2), axis=1)
    assert np.all(d < 0.02)  # every registry site is a hollow site (none is a top site, 0.166 nm away)
    n_true = int(np.sum(np.linalg.norm(true - (0.3, -0.1), axis=1) <= 0.5))
    assert abs(len(got) - n_true) <= 2  # the same sites, up to the ones on the circle's edge


def test_registry_not_fitted_with_few_or_collinear_points():
    rng = np.random.default_rng(0)
    reg = LatticeRegistry()
    for p in _walk(Lattice(), 5, rng):
        reg.add(p)
    assert not reg.fitted
    with pytest.raises(RuntimeError, match="not fitted"):
        reg.sites_near((0, 0), 0.3)
    line = LatticeRegistry()
    for k in range(12):  # back and forth along one row: the orientation is not determined
        line.add(np.array([A_AG111_NM * (k % 3), 0.0]))
    assert not line.fitted
    with pytest.raises(ValueError, match="finite"):
        reg.add([np.nan, 0.0])


# -- predictor ------------------------------------------------------------------------------------------------
def test_prediction_is_the_tip_at_the_last_hop_less_the_lag():
    pr = LandingPredictor(piezo_scale=1.02, lag_nm=0.08)
    s, e = np.array([0.0, 0.0]), np.array([1.5, 0.0])
    hops = HopTrace(np.array([300, 900, 1499]), 1500, 0.02, 0.0)
    p = pr.predict(hops, s, e)
    assert p.kind == "end" and p.p_success is None  # no registry yet: no probability
    np.testing.assert_allclose(p.position_nm, [1.5 / 1.02 - 0.08, 0.0], atol=1e-9)
    early = HopTrace(np.array([300, 600]), 1500, 0.02, 0.0)
    p = pr.predict(early, s, e)
    assert p.kind == "chain"
    np.testing.assert_allclose(p.position_nm, [600 / 1499 * 1.5 / 1.02 - 0.08, 0.0], atol=1e-9)
    assert pr.predict(HopTrace(np.zeros(0, int), 1500, 0.02, 0.0), s, e) is None
    assert pr.predict(HopTrace(np.array([700]), 1500, 0.02, 0.3), s, e) is None  # a tip change: no prediction


def test_predictor_learns_scale_and_lag_from_scanned_outcomes():
    rng = np.random.default_rng(1)
    pr = LandingPredictor(piezo_scale=1.0, lag_nm=0.0, min_records=5)
    k_true, lag_true = 1.03, 0.10
    for _ in range(200):
        d = rng.uniform(0.5, 2.0)
        th = rng.uniform(0, 2 * math.pi)
        u = np.array([math.cos(th), math.sin(th)])
        s = rng.normal(0, 0.1, 2)
        f = rng.uniform(0.3, 1.0)
        after = s + (f * d / k_true - lag_true) * u + rng.normal(0, 0.02, 2)
        pr.record(HopTrace(np.array([int(f * 999)]), 1000, 0.02, 0.0), s, s + d * u, s, after)
    assert pr.piezo_scale == pytest.approx(k_true, abs=0.01)
    assert pr.lag_nm == pytest.approx(lag_true, abs=0.01)
    assert pr.n_records >= 190 and not pr.ready  # moves under 0.1 nm teach nothing; no registry: not trusted


def test_scale_and_lag_fit_ignores_chains_that_broke_though_they_looked_followed():
    """Outcomes far off the landing law (a chain that stopped hops short of the end) are left out of the fit:
    with 15 % of them the plain least squares puts k at 1.03 here."""
    rng = np.random.default_rng(3)
    pr = LandingPredictor(piezo_scale=1.02, lag_nm=0.08, min_records=5)
    k_true, lag_true = 1.02, 0.08
    for _ in range(300):
        d = rng.uniform(0.5, 2.0)
        u = np.array([1.0, 0.0])
        short = rng.uniform(0.3, 0.8) if rng.random() < 0.15 else 0.0
        after = (d / k_true - lag_true - short) * u + rng.normal(0, 0.03, 2)
        pr.record(HopTrace(np.array([999]), 1000, 0.02, 0.0), np.zeros(2), d * u, np.zeros(2), after)
    assert pr.piezo_scale == pytest.approx(k_true, abs=0.01)
    assert pr.lag_nm == pytest.approx(lag_true, abs=0.015)


def _fitted_predictor(lat, rng, **kw):
    pr = LandingPredictor(min_records=0, **kw)
    for p in _walk(lat, 15, rng):
        pr.observe_position(p)
    assert pr.ready
    return pr


def test_p_success_high_on_target_site_low_far_away():
    rng = np.random.default_rng(2)
    lat = Lattice(orientation_rad=0.2)
    pr = _fitted_predictor(lat, rng, piezo_scale=1.0, lag_nm=0.0)
    pr.sigma_nm = 0.04  # a tight landing spread (fitted from scans in use)
    site = lat.sites_near((0.6, 0.3), 0.2)[0][0]
    s = site - np.array([1.0, 0.0])
    hops = HopTrace(np.array([400, 999]), 1000, 0.02, 0.0)
    p = pr.predict(hops, s, site, target_nm=site, threshold_nm=THR)
    assert p.p_success > 0.99
    assert np.linalg.norm(p.position_nm - site) < 0.02  # snapped onto the site
    far = pr.predict(hops, s, site, target_nm=site + [0.6, 0.0], threshold_nm=THR)
    assert far.p_success < 0.01
    # a target on a top site: every hollow site is ~a/√3 away, so success is uncertain
    top = lat.sites_near(site, 0.3, kinds="top")[0][0]
    amb = pr.predict(hops, s, top, target_nm=top, threshold_nm=THR)
    assert amb.p_success < 0.99
    pr.sigma_nm = 0.08  # a wide spread: the neighbouring sites (a/√3 away, outside the threshold) count
    assert 0.01 < pr.predict(hops, s, site, target_nm=site, threshold_nm=THR).p_success < 0.99


# -- the decision rules ----------------------------------------------------------------------------------------
class FixedProb:
    """A stand-in classifier: always the same P(moved)."""

    def __init__(self, p):
        self.p = p

    def predict_proba(self, trace):
        return self.p


class StubPredictor:
    """A predictor that always predicts the same site and P(success); records what the env feeds it."""

    def __init__(self, p_success, position=(0.5, 0.0), ready=True, p_site=1.0):
        self.p = p_success
        self.p_site = p_site
        self.pos = np.asarray(position, float)
        self.ready = ready
        self.seen: list[np.ndarray] = []
        self.records: list[tuple] = []

    def predict(self, hops, start, end, target=None, threshold=None):
        return LandingPrediction(self.pos.copy(), self.p, "end", self.pos.copy(), int(hops.indices.size), self.p_site)

    def observe_position(self, p):
        self.seen.append(np.asarray(p).copy())

    def record(self, hops, s, e, before, after):
        self.records.append((s, e, before, after))


def _moved_trace(seed=0):
    return synth_current_trace(1200, [0.3, 0.6, 1.0], 10.0, 6.0, np.random.default_rng(seed))


def _policy(p_success, random_p=0.0, **kw):
    return ScanPolicy(None, formula=None, random_scan_prob=random_p, seed=0, predictor=StubPredictor(p_success), **kw)


PATH = {"start_nm": np.zeros(2), "end_nm": np.array([1.2, 0.0]), "target_nm": np.array([0.5, 0.0]), "threshold_nm": THR}


def test_decision_rules_with_a_predictor():
    tr = _moved_trace()
    d = _policy(0.999).decide(tr, **PATH)
    assert not d.scan and d.reason == "predicted_success" and d.predicted_success
    np.testing.assert_allclose(d.predicted_nm, [0.5, 0.0])
    d = _policy(0.001).decide(tr, **PATH)
    assert not d.scan and d.reason == "predicted" and not d.predicted_success and d.predicted_nm is not None
    pol = ScanPolicy(None, formula=None, random_scan_prob=0.0, predictor=StubPredictor(0.001, p_site=0.5))
    assert pol.decide(tr, **PATH).reason == "uncertain"  # sure it is no success, unsure where it is: scan
    d = _policy(0.5).decide(tr, **PATH)
    assert d.scan and d.reason == "uncertain" and d.predicted_nm is None
    d = _policy(0.999, confirm_success=True).decide(tr, **PATH)
    assert d.scan and d.reason == "confirm" and d.predicted_nm is None
    d = _policy(0.999, random_p=1.0).decide(tr, **PATH)
    assert d.scan and d.reason == "random"  # the verification scan comes first
    d = _policy(0.999).decide(tr, episode_end=True, **PATH)
    assert not d.scan and d.predicted_success  # a confident success on the last step needs no scan
    d = _policy(0.001).decide(tr, episode_end=True, **PATH)
    assert d.scan and d.reason == "episode_end"
    d = _policy(0.999).decide(tr)  # no tip path given: cannot predict, so a move is scanned
    assert d.scan and d.reason == "uncertain"
    pol = ScanPolicy(None, formula=None, random_scan_prob=0.0, predictor=StubPredictor(0.999, ready=False))
    assert pol.decide(tr, **PATH).reason == "uncertain"  # not ready (warming up): scan
    quiet = synth_current_trace(1200, [], 10.0, 6.0, np.random.default_rng(1))
    d = _policy(0.999).decide(quiet, **PATH)
    assert not d.scan and d.reason == "none" and d.predicted_nm is None  # no spike: unchanged, as the paper
    d = _policy(0.999).decide(np.full(300, np.nan), **PATH)
    assert d.scan and d.reason == "invalid_trace"
    # nothing moved while the position is a prediction: the tip missed the predicted site, so look
    pol = _policy(0.001)
    assert pol.decide(tr, **PATH).reason == "predicted"
    d = pol.decide(quiet, **PATH)
    assert d.scan and d.reason == "lost_track"
    assert pol.decide(quiet, **PATH).reason == "none"  # that scan found it again
    pol.decide(tr, **PATH)
    pol.observe_position([0.0, 0.0])  # any scan (a reset) ends the doubt too
    assert pol.decide(quiet, **PATH).reason == "none"
    with pytest.raises(ValueError, match="confidence"):
        ScanPolicy(None, predictor=StubPredictor(0.5), confidence=0.3)
    with pytest.raises(TypeError, match="predictor"):
        ScanPolicy(None, predictor=object())


# -- the env ---------------------------------------------------------------------------------------------------
class ScriptedPolicy(ScanPolicy):
    """A ScanPolicy whose decisions come from a list (scan / predicted site / predicted success)."""

    def __init__(self, script):
        super().__init__(None, formula=None, random_scan_prob=0.0, predictor=StubPredictor(0.5))
        self.script = list(script)
        self.calls: list[dict] = []

    def decide(self, current_A, *, episode_end=False, **ctx):
        self.calls.append(ctx)
        kind, pos = self.script.pop(0)
        if kind == "scan":
            return ScanDecision(True, "uncertain", None, None, None, False, hops=detect_hops(current_A))
        return ScanDecision(False, kind, None, None, None, False, predicted_nm=np.asarray(pos, float),
                            p_success=0.999 if kind == "predicted_success" else 0.001,
                            predicted_success=kind == "predicted_success")


def _act(env, obs, d=0.6):
    v = obs["desired_goal"] - obs["achieved_goal"]
    return env.physical_to_action(np.zeros(2), v * 1.02 + 0.08 * v / np.linalg.norm(v), 15.0, 6.0)


def test_env_observes_the_predicted_site_and_declares_predicted_success():
    pol = ScriptedPolicy([("predicted", None), ("predicted_success", None)])
    env = AtomManipulationEnv(tip="tip2", sim_seed=4, scan_policy=pol)
    obs, info = env.reset(seed=4)
    assert len(pol.predictor.seen) == 1  # the reset scan fed the lattice registry
    origin = info["adatom_nm"]
    pol.script[0] = ("predicted", origin + [0.7, 0.7])  # far from the target: no success
    obs, r, term, _trunc, info = env.step(_act(env, obs))
    assert set(pol.calls[0]) == {"start_nm", "end_nm", "target_nm", "threshold_nm", "bias_mV", "conductance_uA_per_V"}
    assert info["predicted"] and not info["scanned"] and info["scans"] == 0
    np.testing.assert_allclose(obs["achieved_goal"], [0.7, 0.7])
    np.testing.assert_allclose(info["predicted_nm"], origin + [0.7, 0.7])
    assert not term and info["p_success"] == pytest.approx(0.001)
    pol.script[0] = ("predicted_success", info["target_nm"] + [0.02, 0.0])
    obs, r, term, _trunc, info = env.step(_act(env, obs))
    assert term and info["is_success"] and info["predicted"] and not info["scanned"]
    assert r == pytest.approx(float(env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)))
    assert pol.predictor.records == []  # nothing was scanned after a scanned state


def test_env_feeds_scans_to_the_predictor_and_a_far_predicted_success_is_not_a_success():
    pol = ScriptedPolicy([("scan", None), ("predicted_success", None)])
    env = AtomManipulationEnv(tip="tip2", sim_seed=5, scan_policy=pol)
    obs, info = env.reset(seed=5)
    obs, _r, term, _trunc, info = env.step(_act(env, obs))
    assert info["scanned"] and not info["predicted"] and info["predicted_nm"] is None
    assert len(pol.predictor.seen) == 2 and len(pol.predictor.records) == 1  # scan after a scanned state
    *_, after = pol.predictor.records[0]
    np.testing.assert_allclose(after, info["adatom_nm"])
    if not term:
        pol.script[0] = ("predicted_success", info["target_nm"] + [0.5, 0.0])  # outside the threshold
        obs, _r, term, _trunc, info = env.step(_act(env, obs))
        assert not info["is_success"] and not term


def test_env_with_a_real_predictor_passes_check_env_and_default_is_unchanged():
    from gymnasium.utils.env_checker import check_env

    from atomlib.landing import LandingPredictor

    pol = ScanPolicy(FixedProb(0.2), random_scan_prob=0.3, seed=0, predictor=LandingPredictor(min_records=10**6))
    check_env(AtomManipulationEnv(tip="tip1", sim_seed=1, scan_policy=pol), skip_render_check=True)
    # without a scan policy the info has none of the predictor's keys
    env = AtomManipulationEnv(tip="tip1", sim_seed=1)
    obs, _ = env.reset(seed=1)
    _, _, _, _, info = env.step(_act(env, obs))
    assert "predicted" not in info and info["scanned"]


@pytest.mark.slow
def test_predictor_saves_scans_without_losing_true_success():
    """End to end on tip2 (fast to succeed): fewer scans, same true success as scanning every time."""
    from atomlib.landing import LandingPredictor
    from atomlib.policies import FixedPolicy

    pol = FixedPolicy(10.0, 6.0, 1.01, 0.0707)  # the baseline bias: tip2 hops at random above 11 mV

    def run(sp):
        env = AtomManipulationEnv(tip="tip2", sim_seed=7, scan_policy=sp)
        ok, scans, n = [], 0, 0
        for ep in range(150):
            obs, info = env.reset(seed=100 + ep)
            for _ in range(5):
                obs, _r, term, trunc, info = env.step(pol.action(env, obs))
                n += 1
                scans += bool(info["scanned"])
                if term or trunc:
                    break
            ok.append(info["true_error_nm"] < THR)
        return np.mean(ok), scans / n

    base_ok, base_scans = run(None)
    ok, scans = run(ScanPolicy(None, random_scan_prob=0.2, seed=0, predictor=LandingPredictor()))
    assert base_scans == 1.0 and scans < 0.7
    assert ok >= base_ok - 0.02
