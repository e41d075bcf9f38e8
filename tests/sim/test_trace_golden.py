"""Golden values of seeded current traces: a change to what :func:`physical_current_trace` draws or computes
fails here (the exact, sample-by-sample comparison to a reference version is benchmarks/trace_identity.py).

Each case reduces its traces to a few numbers (sums over every sample, a few single samples), compared at a
relative 1e-12: far below any change of the model, the draws or their order, far above the last-bit differences
of exp/cos/FFT between CPUs. The trace parameters are written out here (the values of tip1–tip3 and prior:4 when
the golden values were taken), so recalibrating the presets does not touch these cases; a deliberate change of
the model needs new golden values (``_summary`` of each case).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from atomlib.sim.microscope import SimulatedMicroscope
from atomlib.sim.presets import get_tip
from atomlib.sim.trace import TipTraceParams, TraceGeometry, physical_current_trace

ADATOMS_NM = [[0.0, 0.0], [0.6, 0.1], [-0.3, 0.7]]
TRACES = {
    "tip1": TipTraceParams(contrast=0.36, width_nm=0.12, corrugation_rel=0.01, white_rel=0.075, pink_rel=0.035,
                           bandwidth_Hz=600.0, instability_per_nm=1.0, instability_rel=(0.05, 0.4),
                           slide_conductance_uA_per_V=7.0, slide_shrink=0.05, hop_back_prob=0.3,
                           feedback_time_s=0.05),
    "tip2": TipTraceParams(contrast=0.48, width_nm=0.1, corrugation_rel=0.01, white_rel=0.06, pink_rel=0.025,
                           bandwidth_Hz=800.0, instability_per_nm=0.8, instability_rel=(0.05, 0.4),
                           slide_conductance_uA_per_V=8.0, slide_shrink=0.05, hop_back_prob=0.25,
                           feedback_time_s=0.08),
    "tip3": TipTraceParams(contrast=0.25, width_nm=0.16, corrugation_rel=0.01, white_rel=0.09, pink_rel=0.05,
                           bandwidth_Hz=500.0, instability_per_nm=1.4, instability_rel=(0.05, 0.4),
                           slide_conductance_uA_per_V=6.5, slide_shrink=0.05, hop_back_prob=0.35,
                           feedback_time_s=0.03),
    "prior:4": TipTraceParams(contrast=0.4520482850646046, width_nm=0.0978492961349493,
                              corrugation_rel=0.016324650291906072, white_rel=0.09407033019895662,
                              pink_rel=0.020801203094019324, bandwidth_Hz=565.4735870265699,
                              instability_per_nm=1.4898209096827868, instability_rel=(0.05, 0.44995280880956323),
                              slide_conductance_uA_per_V=7.612564956297709, slide_shrink=0.05,
                              hop_back_prob=0.3882753666205392, feedback_time_s=0.06967770783898333),
}
RECIPROCAL_NM = np.array([[25.1, 0.0], [12.6, 21.8], [12.6, -21.8]])


def _summary(traces: list[np.ndarray]) -> list[float]:
    """Sum and sum of squares of every sample (relative to 1 nA), and samples 0, 37 and −1 of the last trace."""
    flat = np.concatenate(traces) * 1e9
    last = traces[-1] * 1e9
    return [math.fsum(flat), math.fsum(flat * flat), float(last[0]), float(last[37]), float(last[-1])]


def _microscope_traces(tip: str, seed: int, extra_draw: bool = False) -> list[np.ndarray]:
    """Twelve drags of 0.4–2.6 nm from the first of three adatoms, conductance 1–9 µA/V (pulling and sliding);
    ``extra_draw``: one draw from the trace generator first."""
    # without the excitation hops of tip2's apex (taken after the golden values): these cases check the trace model
    m = SimulatedMicroscope(tip=replace(get_tip(tip), trace=TRACES[tip], excitation_bias_mV=math.inf), seed=seed,
                            adatoms_nm=ADATOMS_NM)
    if extra_draw:
        m.trace_rng.random()
    out = []
    for k in range(12):
        a = m.true_adatom_positions_nm()[0]
        th = 0.9 * k
        out.append(m.lateral_manipulation(a, a + (0.4 + 0.2 * k) * np.array([np.cos(th), np.sin(th)]),
                                          8.0 + k, 1.0 + (8.0 * k) / 11).current_A)
    return out


def _direct_traces(kind: str) -> list[np.ndarray]:
    """Six direct calls on a 1.2 nm drag past two adatoms, one captured with hops, tip1's trace parameters made
    to show one behaviour."""
    tip = TRACES["tip1"]
    call_kw: dict = {}
    if kind == "hop_and_back":
        tip = replace(tip, hop_back_prob=1.0)
    elif kind == "instabilities":
        tip = replace(tip, instability_per_nm=20.0)
    elif kind == "slow_preamplifier":
        tip = replace(tip, bandwidth_Hz=20.0, feedback_time_s=0.005)
    elif kind == "tip_change":
        call_kw["tip_change_at"] = 0.4
    fr = np.array([0.2, 0.35, 0.5, 0.65, 0.8])
    geom = TraceGeometry(start_nm=np.zeros(2), end_nm=np.array([1.2, 0.1]), adatoms_nm=np.array([[0.0, 0.0],
                         [0.7, 0.05]]), captured=0, hop_sites_nm=np.array([[0.17 * (i + 1), 0.01] for i in range(5)]),
                         hop_fractions=fr, reciprocal_nm=RECIPROCAL_NM, lattice_offset_nm=np.array([0.1, -0.2]))
    rng = np.random.default_rng(3)
    return [physical_current_trace(1200 + 97 * k, geom, 10.0, 4.0 + k, tip, rng, **call_kw) for k in range(6)]


GOLDEN = {
    'microscope:tip1': [1781176.6590204786, 222060267.32994223, 142.23836598423756,
                       157.52070886588365, 137.09232823792289],
    'microscope:tip2': [1779206.7804513518, 222708155.07906654, 178.22588778773581,
                       184.53832481428387, 157.74581220094802],
    'microscope:tip3': [1786496.8745649687, 223278077.0906512, 193.26497625785098,
                       169.23650699523708, 167.55661094120694],
    'microscope:prior:4': [1789268.4154578962, 226206814.47613886, 214.20387732644755,
                          175.91909380690768, 162.00519324300288],
    'direct:pulling': [574383.2546674008, 40998786.55519246, 91.64694569115647,
                      86.36366520080533, 90.95270719928567],
    'direct:hop_and_back': [576149.387533683, 41413022.54205662, 67.03912491020502,
                           91.8043497585358, 97.95682307978709],
    'direct:instabilities': [585032.049910818, 43490126.570994325, 96.5345781204324,
                            87.00397787252993, 68.2964044970842],
    'direct:slow_preamplifier': [579129.7019379188, 41285614.67740379, 91.64694569115647,
                                90.46929665590159, 91.78916365525711],
    'direct:tip_change': [573287.2380057665, 41830470.411424115, 84.00521510051848,
                         82.15741615098543, 89.09761342793871],
}


@pytest.mark.parametrize("case", sorted(GOLDEN))
def test_seeded_traces_are_what_they_were(case):
    kind, _, arg = case.partition(":")
    traces = _microscope_traces(arg, 5) if kind == "microscope" else _direct_traces(arg)
    np.testing.assert_allclose(_summary(traces), GOLDEN[case], rtol=1e-12, atol=0)


def test_the_golden_values_catch_a_changed_draw():
    """One extra draw from the trace generator before the drags shifts every trace: the check must see it."""
    traces = _microscope_traces("tip1", 5, extra_draw=True)
    assert not np.allclose(_summary(traces), GOLDEN["microscope:tip1"], rtol=1e-12, atol=0)
