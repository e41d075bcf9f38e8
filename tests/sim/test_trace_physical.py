"""Tests of the physical current-trace model (atomlib.sim.trace.physical_current_trace, docs/TRACES.md)."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest

from atomlib.sim.microscope import SimulatedMicroscope, trace_generator
from atomlib.sim.presets import TIP_PRESETS, get_tip, random_tip
from atomlib.sim.trace import (
    DEFAULT_TIP_TRACE,
    TipTraceParams,
    TraceGeometry,
    _pink,
    advance_like_idealised,
    physical_current_trace,
    synth_current_trace,
)

I0 = 10e-3 * 6e-6  # 10 mV × 6 µA/V = 60 nA
# a quiet tip: no noise, no instabilities, no hop-and-back, a feedback too slow to matter
QUIET = TipTraceParams(contrast=0.5, width_nm=0.12, corrugation_rel=0.0, white_rel=0.0, pink_rel=0.0,
                       bandwidth_Hz=1e9, instability_per_nm=0.0, hop_back_prob=0.0, feedback_time_s=1e6,
                       slide_conductance_uA_per_V=8.0)
HOP_NM = 0.1667


def _geom(adatoms=((0.5, 0.0),), captured=None, hops=(), end=(1.0, 0.0)) -> TraceGeometry:
    hops = np.asarray(hops, dtype=float)
    sites = np.array([[0.0 + HOP_NM * (k + 1), 0.0] for k in range(len(hops))]).reshape(-1, 2)
    return TraceGeometry(start_nm=np.zeros(2), end_nm=np.asarray(end, float), adatoms_nm=np.asarray(adatoms, float),
                         captured=captured, hop_sites_nm=sites, hop_fractions=hops)


def _rel(tip, geom, n=1000, g=6.0, seed=0, **kw) -> np.ndarray:
    return physical_current_trace(n, geom, 10.0, g, tip, np.random.default_rng(seed), **kw) / (10e-3 * g * 1e-6)


def test_no_adatom_no_noise_is_flat_at_g_times_v():
    tr = physical_current_trace(800, _geom(adatoms=np.zeros((0, 2))), 10.0, 6.0, QUIET, np.random.default_rng(0))
    assert tr.shape == (800,) and tr.dtype == np.float64
    np.testing.assert_allclose(tr, I0, rtol=1e-12)


def test_noise_mean_and_rms():
    tip = replace(QUIET, white_rel=0.05)
    rel = _rel(tip, _geom(adatoms=np.zeros((0, 2))), n=20_000)
    assert rel.mean() == pytest.approx(1.0, abs=0.005)
    assert rel.std() == pytest.approx(0.05, rel=0.05)
    # the preamplifier's bandwidth smooths: at 100 Hz of a 1 kHz sampling the sample-to-sample steps shrink
    slow = _rel(replace(tip, bandwidth_Hz=100.0), _geom(adatoms=np.zeros((0, 2))), n=20_000)
    assert np.std(np.diff(slow)) < 0.5 * np.std(np.diff(rel))


def test_pink_noise_has_a_one_over_f_spectrum():
    x = np.stack([_pink(4096, np.random.default_rng(i)) for i in range(40)])
    assert x.std() == pytest.approx(1.0, rel=0.1)
    p = (np.abs(np.fft.rfft(x, axis=1)) ** 2).mean(axis=0)
    f = np.arange(len(p))
    sel = (f >= 8) & (f <= 1024)
    slope = np.polyfit(np.log(f[sel]), np.log(p[sel]), 1)[0]
    assert -1.3 < slope < -0.7


def test_the_current_rises_over_an_adatom_that_does_not_move():
    rel = _rel(QUIET, _geom(adatoms=[(0.5, 0.0)]))
    k = int(np.argmax(rel))
    assert abs(k - 500) <= 2  # the tip is over the adatom half way along the 1 nm path
    assert rel[k] == pytest.approx(1.0 + QUIET.contrast, rel=0.01)
    assert rel[0] == pytest.approx(1.0, abs=1e-3) and rel[-1] == pytest.approx(1.0, abs=1e-3)
    # an adatom 1 nm off the path: nothing
    np.testing.assert_allclose(_rel(QUIET, _geom(adatoms=[(0.5, 1.0)])), 1.0, atol=1e-9)
    # the z feedback compensates a slow change: the same bump is smaller with a 20 ms loop
    fb = _rel(replace(QUIET, feedback_time_s=0.02), _geom(adatoms=[(0.5, 0.0)]))
    assert fb.max() - 1.0 < 0.7 * QUIET.contrast


def test_pulling_mode_sawtooth_jumps_at_each_hop():
    fr = np.array([0.25, 0.4, 0.55, 0.7])
    rel = _rel(QUIET, _geom(adatoms=[(0.0, 0.0)], captured=0, hops=fr, end=(1.0, 0.0)))
    idx = np.round(fr * 999).astype(int)
    for k in idx:
        assert rel[k + 1] - rel[k - 2] > 0.2 * QUIET.contrast, k  # a jump up at the hop
    # between hops the tip runs away from the adatom it left behind: the current falls
    for a, b in itertools.pairwise(idx):
        assert rel[b - 2] < rel[a + 2]
    # nothing jumps anywhere else
    d = np.diff(rel)
    far = np.ones(len(d), bool)
    for k in idx:
        far[k - 3:k + 3] = False
    assert d[far].max() < 0.05 * QUIET.contrast


def test_sliding_at_high_conductance_hides_the_hops():
    fr = np.array([0.25, 0.4, 0.55, 0.7])
    geom = _geom(adatoms=[(0.0, 0.0)], captured=0, hops=fr)
    pull = _rel(QUIET, geom, g=6.0)
    slide = _rel(QUIET, geom, g=9.0)
    idx = np.round(fr * 999).astype(int)

    def jump(r, k):
        return r[k + 1] - r[k - 2]

    for k in idx[1:]:  # after the capture the adatom rides under the tip
        assert abs(jump(slide, k)) < 0.1 * jump(pull, k)


def test_instabilities_step_without_any_adatom():
    tip = replace(QUIET, instability_per_nm=20.0, instability_rel=(0.2, 0.3), feedback_time_s=0.02)
    rel = _rel(tip, _geom(adatoms=np.zeros((0, 2))))
    assert np.abs(np.diff(rel)).max() > 0.15  # sudden steps …
    assert abs(rel[-50:].mean() - 1.0) < 0.3  # … that the feedback pulls back toward the setpoint


def test_hop_and_back_shows_a_hop_of_an_adatom_that_stays():
    tip = replace(QUIET, hop_back_prob=1.0)
    quiet = _rel(QUIET, _geom(adatoms=[(0.4, 0.0)]))
    back = _rel(tip, _geom(adatoms=[(0.4, 0.0)]))
    assert np.abs(back - quiet).max() > 0.1 * QUIET.contrast
    assert back[-1] == pytest.approx(quiet[-1], abs=1e-6)  # the adatom is back where it was


def test_tip_change_multiplies_the_rest_of_the_trace():
    rel = _rel(QUIET, _geom(adatoms=np.zeros((0, 2))), tip_change_at=0.5)
    assert rel[:499].std() < 1e-12 and rel[600:].std() < 1e-12
    assert 0.8 <= rel[-1] <= 1.25 and rel[-1] != pytest.approx(1.0)


def test_same_generator_same_trace():
    g = _geom(adatoms=[(0.0, 0.0)], captured=0, hops=[0.3, 0.6])
    a = physical_current_trace(900, g, 10.0, 6.0, DEFAULT_TIP_TRACE, np.random.default_rng(3))
    b = physical_current_trace(900, g, 10.0, 6.0, DEFAULT_TIP_TRACE, np.random.default_rng(3))
    c = physical_current_trace(900, g, 10.0, 6.0, DEFAULT_TIP_TRACE, np.random.default_rng(4))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("kw, match", [({"n_samples": 1}, "n_samples"), ({"sample_rate_Hz": 0.0}, "sample_rate_Hz")])
def test_bad_arguments(kw, match):
    args = {"n_samples": 100, "sample_rate_Hz": 1000.0, **kw}
    with pytest.raises(ValueError, match=match):
        physical_current_trace(args["n_samples"], _geom(), 10.0, 6.0, QUIET, np.random.default_rng(0),
                               sample_rate_Hz=args["sample_rate_Hz"])


@pytest.mark.parametrize("field, value", [("contrast", 0.0), ("width_nm", -0.1), ("white_rel", -0.01),
                                          ("hop_back_prob", 1.5), ("feedback_time_s", float("nan")),
                                          ("instability_rel", (0.5, 0.1))])
def test_tip_trace_params_are_checked(field, value):
    with pytest.raises(ValueError, match=field):
        replace(DEFAULT_TIP_TRACE, **{field: value})


@pytest.mark.parametrize("n, hops, tip_change", [(64, 0, False), (1200, 3, False), (2000, 0, True), (777, 7, True)])
def test_advance_like_idealised_draws_what_the_idealised_trace_draws(n, hops, tip_change):
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    synth_current_trace(n, np.linspace(0.1, 0.9, hops), 10.0, 6.0, a, tip_change_at=0.5 if tip_change else None)
    advance_like_idealised(b, n, hops, tip_change)
    assert a.bit_generator.state == b.bit_generator.state


def test_the_trace_does_not_touch_the_physics_stream():
    """Two tips alike in everything but their trace parameters move the adatom identically for one seed."""
    loud = replace(get_tip("tip1"), trace=replace(get_tip("tip1").trace, white_rel=0.2, instability_per_nm=5.0))
    runs = []
    for tip in ("tip1", loud):
        m = SimulatedMicroscope(tip=tip, seed=11)
        pos, cur = [], []
        for k in range(40):
            a = m.true_adatom_positions_nm()[0]
            th = 0.7 * k
            r = m.lateral_manipulation(a, a + 1.0 * np.array([np.cos(th), np.sin(th)]), 10.0, 6.0)
            pos.append(r.metadata["true_after_nm"])
            cur.append(r.current_A)
        runs.append((np.array(pos), cur))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert not np.array_equal(runs[0][1][0], runs[1][1][0])


def test_restart_reproduces_the_traces():
    m = SimulatedMicroscope(seed=2)
    first = [m.lateral_manipulation(m.true_adatom_positions_nm()[0], [1.0, 0.2], 10.0, 6.0).current_A
             for _ in range(3)]
    m.restart(2)
    again = [m.lateral_manipulation(m.true_adatom_positions_nm()[0], [1.0, 0.2], 10.0, 6.0).current_A
             for _ in range(3)]
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)


def test_trace_generator_seeds():
    assert trace_generator(1).random() == trace_generator(1).random()
    assert trace_generator(1).random() != np.random.default_rng(1).random()
    ss = np.random.SeedSequence(9)
    assert trace_generator(ss).random() == trace_generator(np.random.SeedSequence(9)).random()
    with pytest.raises(TypeError, match="seed"):
        trace_generator("9")


def test_every_tip_has_its_own_trace_parameters():
    traces = [t.trace for t in TIP_PRESETS.values()]
    assert len({(t.contrast, t.white_rel, t.instability_per_nm) for t in traces}) == len(traces)
    a, b = random_tip(np.random.default_rng(1)), random_tip(np.random.default_rng(2))
    assert a.trace != b.trace
    assert random_tip(np.random.default_rng(1)).trace == a.trace


def test_random_tip_draws_from_its_generator_what_it_drew_before_trace_parameters():
    """The trace parameters come from a generator of their own: the caller's stream (the microscope's
    physics) advances by the eleven draws of the tip's other parameters, as before."""
    rng = np.random.default_rng(7)
    random_tip(rng)
    ref = np.random.default_rng(7)
    ref.uniform(size=4)
    ref.normal()
    ref.uniform(size=6)
    assert rng.bit_generator.state == ref.bit_generator.state
