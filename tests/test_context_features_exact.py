"""The context classifier's features and ensemble are the straightforward computation's, number for number.

``context_inputs`` and the ensemble's forward are written for one manipulation's speed (one validation, one
running median shared with the hop detection, partitions for medians and quantiles, index ranges for the
masks along the monotonic tip path; the members' layers stacked into one forward, in numpy for a few
manipulations). The reference below is the
computation as first written — every statement spelled out with numpy's general functions — kept here only
to check against: a feature that changes makes these tests fail.
"""

from __future__ import annotations

import math
import pickle
from typing import Any

import numpy as np
import pytest
import torch
from scipy.ndimage import median_filter

from atomlib.classifier_context import ContextClassifier, ContextConfig, context_inputs, history_inputs, action_inputs
from atomlib.context_data import simulate_context_traces
from atomlib.landing import HopTrace, detect_hops
from atomlib.traces import EmpiricalFormula, TraceError, median_1d, validate_trace

torch.set_num_threads(1)

_PROXIMITY_NM = 0.2
_STEP_SAMPLES = 10
_TOOTH_SIGMA = 5.0
_HOP_NM = 0.167
_FIRST_HOP_NM = (0.16, 0.32)
_HOP_BACK_NM = (0.03, 0.13)
N_HISTORY_GLOBALS = 2


def _ref_validate(trace: Any, min_samples: int = 32) -> np.ndarray:
    arr = np.asarray(trace)
    if arr.dtype.kind != "f":
        raise TraceError(
            f"current trace must have a floating-point dtype (current in A), got dtype {arr.dtype}; "
            "convert ADC counts to amperes first"
        )
    if arr.ndim != 1:
        raise TraceError(f"current trace must be 1-D (samples,), got shape {arr.shape}")
    if arr.size < min_samples:
        raise TraceError(f"current trace has {arr.size} samples; at least {min_samples} are needed")
    bad = ~np.isfinite(arr)
    if bad.any():
        raise TraceError(
            f"current trace has {int(bad.sum())} non-finite samples (NaN or inf), first at index {int(np.argmax(bad))}"
        )
    x = arr.astype(np.float64, copy=False)
    if not float(np.std(x)) > 1e-9 * abs(float(np.mean(x))):
        raise TraceError(f"current trace is flat (every sample {x[0]!r} A): nothing to classify")
    return x


def _ref_detect_hops(x: np.ndarray, window: int = 101, k_sigma: float = 6.0, floor_rel: float = 0.08,
                     merge_samples: int = 15) -> HopTrace:
    x = _ref_validate(x)
    if x.mean() < 0:
        x = -x
    w = int(min(window, len(x) // 2 * 2 - 1))
    base = median_filter(x, size=max(w, 3), mode="mirror")
    base = np.where(np.abs(base) > 0, base, np.mean(np.abs(x)))
    r = x / base - 1.0
    d = np.diff(r)
    noise = float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2))
    thr = max(floor_rel, k_sigma * noise)
    above = np.flatnonzero(r > thr)
    peaks: list[int] = []
    if above.size:
        for g in np.split(above, np.flatnonzero(np.diff(above) > merge_samples) + 1):
            peaks.append(int(g[np.argmax(r[g])]))
    tenth = max(len(x) // 10, 4)
    step = float(np.median(x[-tenth:]) / np.median(x[:tenth]) - 1.0)
    return HopTrace(np.asarray(peaks, dtype=int), len(x), noise, step)


def _ref_formula_score(trace: Any) -> float:
    x = _ref_validate(trace)
    if x.mean() < 0:
        x = -x
    return float(np.gradient(x).max() / x.std())


def reference_inputs(current_A: Any, start_nm: Any, end_nm: Any, adatom_nm: Any, *, bins: int = 128,
                   bias_mV: Any = None, conductance_uA_per_V: Any = None, history: Any = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    x = _ref_validate(current_A)
    if x.mean() < 0:
        x = -x
    s, e, a = (np.asarray(v, dtype=float).reshape(2) for v in (start_nm, end_nm, adatom_nm))
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(e)) and np.all(np.isfinite(a))):
        raise ValueError(f"tip path and adatom position must be finite, got {s}, {e}, {a}")
    n = len(x)
    i0 = float(np.median(x))
    if not i0 > 0:
        i0 = float(np.mean(np.abs(x)))
    r = x / i0 - 1.0
    w = int(min(101, n // 2 * 2 - 1))
    base = median_filter(x, size=max(w, 3), mode="mirror")
    base = np.where(base > 0, base, i0)
    hp = x / base - 1.0
    starts = (np.arange(bins) * n) // bins
    counts = np.maximum(np.diff(np.append(starts, n)), 1)
    mean = np.add.reduceat(r, starts) / counts
    mx, mn = np.maximum.reduceat(hp, starts), np.minimum.reduceat(hp, starts)
    # sample-to-sample jumps in units of the robust noise: the pulling sawtooth's drop and rise at each hop
    d = np.diff(r, append=r[-1])
    noise = max(float(1.4826 * np.median(np.abs(d - np.median(d)))), 1e-6)
    dz = d / noise
    jmax, jmin = np.maximum.reduceat(dz, starts), np.minimum.reduceat(dz, starts)
    v = e - s
    length = float(np.linalg.norm(v))
    u = v / length if length > 1e-9 else np.array([1.0, 0.0])
    nrm = np.array([-u[1], u[0]])
    fb = (np.arange(bins) + 0.5) / bins
    along = (s - a) @ u + fb * length  # tip's distance past the adatom along the path, nm
    perp = float((s - a) @ nrm)
    dist = np.hypot(along, perp)
    step = _ref_step_score(r)
    smax = np.maximum.reduceat(step, starts)
    to_end = (1.0 - fb) * length  # path left to the end, nm: an adatom that followed hops until near the end
    channels = np.stack([mean, mx, mn, np.clip(jmax, -50, 50), np.clip(jmin, -50, 50), np.clip(along, -2.5, 2.5),
                         np.exp(-dist**2 / (2 * _PROXIMITY_NM**2)), np.clip(smax, -20, 20), np.clip(to_end, 0, 1)])
    # the crossing: where along the path the tip is nearest the adatom
    f_cross = float(np.clip(-((s - a) @ u) / length, 0.0, 1.0)) if length > 1e-9 else 0.0
    d_min = float(np.linalg.norm(s + f_cross * v - a))
    hops = _ref_detect_hops(x)
    fr = hops.indices / max(n - 1, 1)
    past = (fr - f_cross) * length  # nm past the crossing of each spike
    after = int(np.sum(past > 0.15))
    far = np.abs(along) > 0.3
    before, beyond = along < -0.25, along > 0.3  # before the tip reaches the adatom; well past it
    # a pulled adatom stays under the tip after the crossing (raised current, a sawtooth); a still one is left
    # behind (the current falls back to the baseline)
    lift = float(mean[beyond].mean() - (mean[before].mean() if before.any() else 0.0)) if beyond.any() else 0.0
    along_s = (s - a) @ u + np.arange(n) / max(n - 1, 1) * length  # per sample, nm
    past_s = along_s > 0.3
    peak, centroid, width = _ref_bump_shape(r, along_s)
    rough = float(np.sqrt(np.mean(dz[past_s] ** 2))) if past_s.any() else 0.0
    jumps = float(np.mean(np.abs(jmin[beyond]) > 5)) if beyond.any() else 0.0
    g = np.array([
        math.log10(i0 / 1e-9), length, float((s - a) @ u), abs(perp), float((e - a) @ u), d_min, f_cross,
        math.log1p(hops.indices.size), math.log1p(after), float(hops.last_fraction or 0.0),
        float(hops.indices.size > 0), float(mx.max()), float(mx[far].max()) if far.any() else 0.0,
        hops.step_rel, math.log10(max(hops.noise_rel, 1e-6)), _ref_formula_score(x), lift, rough, jumps,
        peak, centroid, width, *_ref_teeth(step, along_s, length), *_ref_first_hop(step, along_s),
    ])
    hist = history_inputs(*history) if history is not None else np.zeros(N_HISTORY_GLOBALS, np.float32)
    g = np.concatenate([g, action_inputs(bias_mV, conductance_uA_per_V), hist])
    return channels.astype(np.float32), g.astype(np.float32)


def _ref_step_score(r: np.ndarray) -> np.ndarray:
    w = max(1, min(_STEP_SAMPLES, len(r) // 4))
    c = np.concatenate(([0.0], np.cumsum(r)))
    k = np.arange(len(r))
    lo, hi = np.clip(k - w, 0, len(r)), np.clip(k + w, 0, len(r))
    after = (c[hi] - c[k]) / np.maximum(hi - k, 1)
    before = (c[k] - c[lo]) / np.maximum(k - lo, 1)
    sc = np.where((k >= w) & (k + w <= len(r)), after - before, 0.0)
    noise = max(float(1.4826 * np.median(np.abs(sc - np.median(sc)))), 1e-6)
    return sc / noise


def _ref_teeth(step: np.ndarray, along_nm: np.ndarray, length_nm: float) -> tuple[float, ...]:
    n = len(step)
    pos = along_nm - along_nm[0]  # distance along the path from the start, nm
    sep = max(1, int(0.05 / max(length_nm, 1e-9) * (n - 1)))
    cand = np.flatnonzero(step > _TOOTH_SIGMA)
    peaks: list[int] = []
    for i in cand[np.argsort(-step[cand], kind="stable")].tolist():
        if all(abs(i - j) >= sep for j in peaks):
            peaks.append(i)
    peaks.sort()
    last = length_nm - pos[peaks[-1]] if peaks else 2.0
    tail = pos >= length_nm - 0.35
    in_tail = sum(1 for i in peaks if tail[i])
    past = max(float(along_nm[-1]) - max(float(along_nm[0]), 0.0), 0.1)  # path beyond the adatom, nm
    return (min(last, 2.0), float(in_tail), float(np.clip(step[tail].max(), -20, 20)) if tail.any() else 0.0,
            math.log1p(len(peaks)), len(peaks) * _HOP_NM / past)


def _ref_first_hop(step: np.ndarray, along_nm: np.ndarray) -> tuple[float, float, float, float, float]:
    def top(m: np.ndarray, sign: float = 1.0) -> float:
        return float(np.clip(sign * (sign * step[m]).max(), -20, 20)) if m.any() else 0.0

    first = (along_nm >= _FIRST_HOP_NM[0]) & (along_nm <= _FIRST_HOP_NM[1])
    back = (along_nm >= _HOP_BACK_NM[0]) & (along_nm <= _HOP_BACK_NM[1])
    other = (along_nm > _FIRST_HOP_NM[1] + 0.05) | ((along_nm > -0.3) & (along_nm < _HOP_BACK_NM[0] - 0.03))
    a, b, c = top(first), top(back), top(other)
    d = top((along_nm > 0.1) & (along_nm < 0.25), -1.0)
    return a, b, c, d, float(a > max(b, c))


def _ref_bump_shape(r: np.ndarray, along_nm: np.ndarray, half_nm: float = 0.6) -> tuple[float, float, float]:
    near = np.abs(along_nm) < half_nm
    if near.sum() < 5:
        return 0.0, 0.0, 0.0
    k = max(3, int(near.sum()) // 40)
    sm = np.convolve(r, np.ones(k) / k, mode="same")[near]
    al = along_nm[near]
    w = np.clip(sm - np.quantile(sm, 0.2), 0.0, None)
    tot = float(w.sum())
    if not tot > 0:
        return 0.0, 0.0, 0.0
    c = float((w * al).sum() / tot)
    return float(al[int(np.argmax(sm))]), c, float(np.sqrt((w * (al - c) ** 2).sum() / tot))



def _manipulations(n: int, seed: int) -> list[tuple[tuple, dict]]:
    """Simulated manipulations (their traces, tip paths and adatoms), with the action and a history on every
    other one."""
    d = simulate_context_traces(n, seed=seed)
    out = []
    for i in range(len(d)):
        kw = {} if i % 2 else {"bias_mV": float(d.bias_mV[i]), "conductance_uA_per_V": float(d.conductance_uA_per_V[i]),
                               "history": (0.25 * (i % 5), i % 30)}
        out.append(((d.traces[i], d.start_nm[i], d.end_nm[i], d.adatom_nm[i]), kw))
    return out


def _assert_same(args: tuple, kw: dict) -> None:
    x0, g0 = reference_inputs(*args, **kw)
    x1, g1 = context_inputs(*args, **kw)
    assert x1.dtype == x0.dtype == np.float32 and g1.dtype == g0.dtype == np.float32
    assert x1.shape == x0.shape and g1.shape == g0.shape
    np.testing.assert_allclose(x1, x0, rtol=1e-9, atol=0)
    np.testing.assert_allclose(g1, g0, rtol=1e-9, atol=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_features_are_the_reference_ones_on_simulated_manipulations(seed):
    for args, kw in _manipulations(40, seed):
        _assert_same(args, kw)


def test_the_features_are_the_reference_ones_at_other_bin_counts():
    for args, kw in _manipulations(10, 3):
        for bins in (8, 37, 256):
            _assert_same(args, {**kw, "bins": bins})


def test_the_features_are_the_reference_ones_on_odd_paths_and_traces():
    """Negative current, the shortest trace, a zero-length path, a path far from the adatom or running towards
    it from beyond, an odd and an even length, samples on the masks' bounds, and traces whose median and
    running median are zero (their fall-backs)."""
    rng = np.random.default_rng(7)
    d = simulate_context_traces(4, seed=5)
    tr = d.traces[0]
    cases = [
        (-tr, d.start_nm[0], d.end_nm[0], d.adatom_nm[0]),
        (tr[:32], d.start_nm[0], d.end_nm[0], d.adatom_nm[0]),
        (tr[:33], [0.0, 0.0], [0.5, 0.0], [0.1, 0.0]),
        (tr, [0.3, 0.2], [0.3, 0.2], [0.3, 0.25]),
        (tr, [0.0, 0.0], [1.0, 0.0], [0.5, 3.0]),
        (tr, [1.5, 0.0], [0.0, 0.1], [0.4, 0.0]),
        (tr, [0.0, 0.0], [1.2, 0.9], [2.5, 1.9]),
        (np.where(rng.random(500) < 0.6, 0.0, 1e-9 * rng.random(500)), [0, 0], [1, 0], [0.5, 0]),
        (-np.where(rng.random(400) < 0.6, 0.0, 1e-9 * rng.random(400)), [0, 0], [1, 0], [0.5, 0]),
        (np.where(np.arange(300) % 50 < 30, -1e-9, 2e-9) + 1e-11 * rng.standard_normal(300), [0, 0], [1, 0], [0.5, 0]),
        (tr.astype(np.float32), d.start_nm[0], d.end_nm[0], d.adatom_nm[0]),
        # 1001 samples over 1 nm: sample k is k/1000 nm along, so the masks' bounds (0.03, 0.1, ..., 0.3 nm
        # past the adatom) fall on samples: ties of "<" against "<="
        *((np.resize(d.traces[1], 1001), [0.0, 0.0], [1.0, 0.0], [at, 0.0]) for at in (0.0, 0.25, 0.5)),
        (list(tr[:200]), (0, 0), (0.4, 0), (0.2, 0.01)),
    ]
    with np.errstate(invalid="ignore", divide="ignore"):  # the zero-median traces' baseline step is 0/0
        for args in cases:
            _assert_same(args, {})
            _assert_same(args, {"bias_mV": -20.0, "conductance_uA_per_V": 2.0, "history": (1.0, 80)})


def test_a_bad_manipulation_raises_what_the_reference_raises():
    tr = simulate_context_traces(1, seed=0).traces[0]
    bad = [np.r_[tr[:50], np.nan, tr[51:]], np.r_[tr[:5], np.inf], np.arange(100), tr[:31], np.full(100, 1e-9),
           np.stack([tr, tr]), np.zeros(64)]
    for trace in bad:
        with pytest.raises(TraceError) as ref:
            reference_inputs(trace, [0, 0], [1, 0], [0.5, 0])
        with pytest.raises(TraceError) as new:
            context_inputs(trace, [0, 0], [1, 0], [0.5, 0])
        assert str(new.value) == str(ref.value)
    for pos in ([np.nan, 0], [0, np.inf]):
        with pytest.raises(ValueError, match="finite"):
            context_inputs(tr, [0, 0], [1, 0], pos)


def test_validation_median_slope_and_hops_are_the_plain_numpy_ones():
    for (trace, *_), _kw in _manipulations(20, 4):
        for t in (trace, -trace, trace[:33]):
            x = validate_trace(t)
            np.testing.assert_array_equal(x, _ref_validate(t))
            assert median_1d(x) == np.median(x) and median_1d(x[:-1]) == np.median(x[:-1])
            assert EmpiricalFormula().score(t) == _ref_formula_score(t)
            new, ref = detect_hops(t), _ref_detect_hops(t)
            np.testing.assert_array_equal(new.indices, ref.indices)
            assert (new.noise_rel, new.step_rel, new.n_samples) == (ref.noise_rel, ref.step_rel, ref.n_samples)


def _per_member(clf: ContextClassifier, x: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Each member's own forward in turn (the modules as trained), P(moved) (members, n)."""
    xt, gt = clf._normalise(x, g)
    with torch.inference_mode():
        return 1 / (1 + np.exp(-np.stack([m(xt, gt).numpy() for m in clf.members]).astype(np.float64)))


@pytest.mark.parametrize("bins", [128, 37])
def test_the_stacked_ensemble_is_each_member_in_turn_in_torch_and_in_numpy(bins):
    """A batch goes through the stacked torch forward, one manipulation through its numpy twin; both are the
    members' own forward to float32 round-off (an odd bin count: the pooling drops a sample)."""
    d = simulate_context_traces(40, seed=8)
    clf = ContextClassifier(ContextConfig(epochs=1, bins=bins, members=4), seed=3).fit(d)
    x, g = clf.prepare(d.traces, d.start_nm, d.end_nm, d.adatom_nm, d.bias_mV, d.conductance_uA_per_V)
    ens = clf._ensemble()
    for rows in (slice(None), slice(0, 1), slice(3, 11), slice(5, 6)):
        p = clf._member_probs(x[rows], g[rows])
        assert p.shape == (4, len(x[rows]))
        np.testing.assert_allclose(p, _per_member(clf, x[rows], g[rows]), rtol=0, atol=1e-6)
        numpy_logits = ens.numpy_forward(*clf._normalised(x[rows], g[rows]))  # whatever the batch
        np.testing.assert_allclose(1 / (1 + np.exp(-numpy_logits.astype(np.float64))), p, rtol=0, atol=1e-6)


def test_the_stacked_ensemble_follows_the_members_weights(tmp_path):
    d = simulate_context_traces(80, seed=6)
    clf = ContextClassifier(ContextConfig(epochs=1), seed=1).fit(d)
    hist = np.tile([0.4, 10.0], (len(d), 1))
    x, g = clf.prepare(d.traces, d.start_nm, d.end_nm, d.adatom_nm, d.bias_mV, d.conductance_uA_per_V, hist)
    np.testing.assert_allclose(clf._member_probs(x, g), _per_member(clf, x, g), rtol=0, atol=1e-6)
    np.testing.assert_allclose(clf._member_probs(x[:1], g[:1]), _per_member(clf, x[:1], g[:1]), rtol=0, atol=1e-6)
    before = clf._member_probs(x, g)
    clf.fit(d, epochs=1)  # trained further: the stacked weights follow
    assert np.abs(clf._member_probs(x, g) - before).max() > 1e-4
    np.testing.assert_allclose(clf._member_probs(x, g), _per_member(clf, x, g), rtol=0, atol=1e-6)
    np.testing.assert_allclose(clf._member_probs(x[:1], g[:1]), _per_member(clf, x[:1], g[:1]), rtol=0, atol=1e-6)
    other = ContextClassifier(ContextConfig(epochs=1), seed=2)
    for m, o in zip(clf.members, other.members, strict=True):  # weights loaded in place
        m.load_state_dict(o.state_dict())
    np.testing.assert_allclose(clf._member_probs(x, g), _per_member(clf, x, g), rtol=0, atol=1e-6)
    np.testing.assert_allclose(clf._member_probs(x[:2], g[:2]), _per_member(clf, x[:2], g[:2]), rtol=0, atol=1e-6)
    fresh = ContextClassifier(ContextConfig(epochs=1), seed=1).fit(d)
    unused = pickle.dumps(fresh)
    p = fresh.predict_proba(d.traces, d.start_nm, d.end_nm, d.adatom_nm)
    assert pickle.dumps(fresh) == unused  # the stacked weights are a cache, not pickled
    np.testing.assert_array_equal(ContextClassifier.load(fresh.save(tmp_path / "c.pt")).predict_proba(
        d.traces, d.start_nm, d.end_nm, d.adatom_nm), p)
    again = pickle.loads(unused)
    np.testing.assert_array_equal(again.predict_proba(d.traces, d.start_nm, d.end_nm, d.adatom_nm), p)
