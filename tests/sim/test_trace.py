"""Tests of atomlib.sim.trace: the current trace the hop classifier sees (SIMULATOR.md "Current trace")."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.ndimage import median_filter, uniform_filter1d

from atomlib.sim.trace import DEFAULT_TRACE, samples_for_travel, synth_current_trace

I0 = 10e-3 * 6e-6  # 10 mV × 6 µA/V = 60 nA


def _rel_residual(trace: np.ndarray, i0: float = I0) -> np.ndarray:
    """Trace relative to I₀ minus a slow running-median baseline: what is left are spikes and noise."""
    rel = trace / i0
    return rel - median_filter(rel, size=101, mode="nearest")


def test_about_one_sample_per_pm():
    for travel_nm in (0.5, 1.0, 2.0, 3.7):
        n = samples_for_travel(travel_nm)
        assert n / (travel_nm * 1000) == pytest.approx(1.0, rel=0.01)
    assert samples_for_travel(2.0) == pytest.approx(2000, abs=2)
    assert samples_for_travel(0.0) >= 1  # even a zero-length path records something
    assert samples_for_travel(0.001) == samples_for_travel(0.0)


def test_trace_length_and_dtype():
    for n in (64, 777, 2000):
        tr = synth_current_trace(n, [], 10.0, 6.0, np.random.default_rng(0))
        assert tr.shape == (n,) and tr.dtype == np.float64 and np.all(np.isfinite(tr))


@pytest.mark.parametrize("bias_mV, g, i0", [(10.0, 6.0, 60e-9), (5.0, 3.0, 15e-9), (15.0, 6.0, 90e-9),
                                            (-10.0, 6.0, 60e-9)])
def test_baseline_is_g_times_v(bias_mV, g, i0):
    for seed in range(5):
        tr = synth_current_trace(2000, [], bias_mV, g, np.random.default_rng(seed))
        assert tr.mean() == pytest.approx(i0, rel=0.02)
        # 1–3 % white noise plus a ~1 % slow wander.
        rel_std = np.std(tr / i0)
        assert 0.005 < rel_std < 0.05
        # The white part: sample-to-sample differences have rms √2·σ with σ in 1–3 %.
        white = np.std(np.diff(tr / i0)) / np.sqrt(2)
        assert 0.008 < white < 0.033


def test_no_hops_no_spikes():
    for seed in range(30):
        tr = synth_current_trace(2000, [], 10.0, 6.0, np.random.default_rng(seed))
        smooth = uniform_filter1d(_rel_residual(tr), 5)  # a 5-sample average: spikes survive, noise shrinks
        assert smooth.max() < 0.10, seed


def test_each_hop_adds_a_spike_of_20_to_80_percent():
    heights = []
    for seed in range(40):
        fracs = np.array([0.15, 0.45, 0.8])
        n = 2000
        tr = synth_current_trace(n, fracs, 10.0, 6.0, np.random.default_rng(seed))
        res = _rel_residual(tr)
        smooth = uniform_filter1d(res, 5)
        for c in np.round(fracs * (n - 1)).astype(int):
            window = res[c - 5:c + 15]
            peak = window.max()
            heights.append(peak)
            assert 0.2 - 0.1 <= peak <= 0.8 + 0.1, (seed, c, peak)  # ±0.1 for noise on top of the spike
            assert np.argmax(window) - 5 <= 10  # near the hop's sample
            assert smooth[c - 5:c + 15].max() > 0.10  # clearly above the no-hop level
        # Away from the hops there is nothing of that size.
        far = np.ones(n, dtype=bool)
        for c in np.round(fracs * (n - 1)).astype(int):
            far[max(c - 30, 0):c + 100] = False
        assert uniform_filter1d(res, 5)[far].max() < 0.10
    heights = np.array(heights)
    # Heights vary from hop to hop over a wide range, not one fixed value.
    assert heights.max() - heights.min() > 0.25


@pytest.mark.parametrize("height", [0.2, 0.8])
@pytest.mark.parametrize("decay", [5.0, 10.0])
def test_spike_peak_equals_its_nominal_height(height, decay):
    """Noise-free trace: a hop spike of nominal height h peaks at ≈ h·I₀ (SIMULATOR.md: +20…80 %)."""
    params = replace(DEFAULT_TRACE, noise_rel=(0.0, 0.0), wander_rel=0.0, sag_rel=0.0,
                     spike_rel=(height, height), spike_decay_samples=(decay, decay))
    tr = synth_current_trace(2000, [0.5], 10.0, 6.0, np.random.default_rng(0), params=params)
    assert tr.max() / I0 - 1 == pytest.approx(height, rel=0.1)


def test_hop_count_visible_in_the_trace():
    rng = np.random.default_rng(1)
    for n_hops in (1, 2, 5):
        fracs = np.sort(rng.uniform(0.05, 0.95, n_hops))
        fracs = fracs[np.concatenate([[True], np.diff(fracs) > 0.05])]  # keep spikes well apart
        tr = synth_current_trace(2000, fracs, 10.0, 6.0, rng)
        above = uniform_filter1d(_rel_residual(tr), 5) > 0.10
        # Count separate runs above the threshold.
        runs = int(np.sum(above[1:] & ~above[:-1]) + above[0])
        assert runs == len(fracs)


def test_tip_change_adds_a_step_in_the_mean_level():
    ratios, control = [], []
    n, j = 2000, 1000
    for seed in range(40):
        tr = synth_current_trace(n, [], 10.0, 6.0, np.random.default_rng(seed), tip_change_at=0.5)
        ratios.append(tr[j + 5:j + 105].mean() / tr[j - 105:j - 5].mean())
        tr0 = synth_current_trace(n, [], 10.0, 6.0, np.random.default_rng(1000 + seed))
        control.append(tr0[j + 5:j + 105].mean() / tr0[j - 105:j - 5].mean())
    ratios, control = np.array(ratios), np.array(control)
    lo, hi = DEFAULT_TRACE.step_range
    assert np.all((ratios > lo - 0.05) & (ratios < hi + 0.05))
    assert np.all(np.abs(control - 1) < 0.05)
    # Steps of both signs, clearly larger than the wander (uniform in 0.8–1.25 has std ≈ 0.13).
    assert ratios.min() < 0.92 and ratios.max() > 1.08
    assert ratios.std() > 3 * control.std()


def test_tip_change_step_is_permanent():
    checked = 0
    for seed in range(40):
        tr = synth_current_trace(2000, [], 10.0, 6.0, np.random.default_rng(seed), tip_change_at=0.3)
        j = int(0.3 * 1999)
        near = tr[j + 5:j + 105].mean() / tr[j - 105:j - 5].mean()
        if abs(near - 1) < 0.1:
            continue
        checked += 1
        # Far from the step (end of the path vs start) the ratio is the same: the step does not decay.
        far = tr[-300:].mean() / tr[:300].mean()
        assert far == pytest.approx(near, abs=0.07), seed
    assert checked >= 8


def test_same_seed_same_trace():
    a = synth_current_trace(1500, [0.2, 0.7], 12.0, 5.0, np.random.default_rng(42), tip_change_at=0.5)
    b = synth_current_trace(1500, [0.2, 0.7], 12.0, 5.0, np.random.default_rng(42), tip_change_at=0.5)
    c = synth_current_trace(1500, [0.2, 0.7], 12.0, 5.0, np.random.default_rng(43), tip_change_at=0.5)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_hops_at_the_path_ends_stay_in_bounds():
    tr = synth_current_trace(100, [0.0, 1.0], 10.0, 6.0, np.random.default_rng(0))
    assert tr.shape == (100,) and np.all(np.isfinite(tr))
    assert tr[-10:].max() > 1.1 * I0  # the spike at the very end is still recorded
