"""Tests of atomlib.traces: trace checks, standardisation, the CNN's windows, the empirical formula."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from atomlib.sim.trace import synth_current_trace
from atomlib.traces import INPUT_SAMPLES, EmpiricalFormula, standardise_trace, trace_windows, validate_trace


def _trace(n=1500, hops=(), seed=0, bias_mV=10.0, g=6.0):
    return synth_current_trace(n, list(hops), bias_mV, g, np.random.default_rng(seed))


def test_standardised_then_repeated_or_cut():
    tr = _trace(700, hops=[0.5])
    z = standardise_trace(tr)
    assert z.dtype == np.float32 and abs(z.mean()) < 1e-5 and abs(z.std() - 1) < 1e-4
    w = trace_windows(z)
    assert w.shape == (1, INPUT_SAMPLES)
    np.testing.assert_array_equal(w[0, :700], z)
    np.testing.assert_array_equal(w[0, 700:1400], z)  # repeated, as in the paper
    long = standardise_trace(_trace(3000))
    assert trace_windows(long, long_traces="truncate").shape == (1, INPUT_SAMPLES)
    np.testing.assert_array_equal(trace_windows(long, long_traces="truncate")[0], long[:INPUT_SAMPLES])
    ws = trace_windows(long)
    assert ws.shape == (2, INPUT_SAMPLES)
    np.testing.assert_array_equal(ws[0], long[:INPUT_SAMPLES])
    np.testing.assert_array_equal(ws[-1], long[-INPUT_SAMPLES:])  # the windows cover the end of the path


def test_validate_accepts_float32_and_lists():
    assert validate_trace(_trace(100).astype(np.float32)).dtype == np.float64
    assert validate_trace(list(_trace(100))).shape == (100,)
    assert validate_trace(torch.tensor(_trace(100))).shape == (100,)


# -- the empirical formula ------------------------------------------------------------------------------------
def test_formula_flags_a_spike_and_not_noise():
    f = EmpiricalFormula(4.0)
    assert sum(f.predict(_trace(1500, seed=s)) for s in range(50)) <= 1
    # a clean, tall single spike is caught
    tr = _trace(1500, seed=1)
    tr[700:706] += tr.mean() * np.array([0.0, 0.8, 0.6, 0.4, 0.2, 0.1])
    assert f(tr) and f.score(tr) >= 4.0


def test_formula_c_must_be_in_the_papers_range():
    for c in (2, 3.5, 5):
        EmpiricalFormula(c)
    for c in (1.9, 5.1, float("nan")):
        with pytest.raises(ValueError, match=r"\[2, 5\]"):
            EmpiricalFormula(c)


def test_lower_c_flags_more():
    rng = np.random.default_rng(2)
    trs = [synth_current_trace(1500, np.sort(rng.uniform(0, 1, 2)), 10.0, 6.0, rng) for _ in range(60)]
    rates = [np.mean([EmpiricalFormula(c).predict(t) for t in trs]) for c in (2, 3, 4, 5)]
    assert rates == sorted(rates, reverse=True) and rates[0] > rates[-1]


def test_on_the_microscopes_traces_the_default_c_fires_and_c4_does_not():
    """The microscope's samples come through the preamplifier nearly independent, so max dI/dτ / σ(I) sits at
    the noise's extreme, ≈ 2–2.6, moved or not (docs/TRACES.md): the default c = 2 fires on a good part of the
    traces, c = 4 (the old default) on almost none, whatever the trace shows."""
    from atomlib.classifier_data import simulate_labelled_traces

    ds = simulate_labelled_traces(240, tips=("tip1", "tip2", "tip3"), seed=11)
    scores = np.array([EmpiricalFormula().score(t) for t in ds.traces])
    assert EmpiricalFormula().c == 2.0
    assert 0.25 <= np.mean(scores >= 2.0) <= 0.8, np.mean(scores >= 2.0)
    assert np.mean(scores >= 4.0) <= 0.03, np.mean(scores >= 4.0)
    assert abs(np.median(scores[ds.labels]) - np.median(scores[~ds.labels])) < 0.3  # it does not tell moves


def test_the_env_and_the_scan_policy_do_not_import_torch():
    """The formula and the trace checks are numpy-only so that the env (and the scan policy it types against)
    stay free of torch's import time."""
    code = "import sys, atomlib.env, atomlib.scan_policy; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)
