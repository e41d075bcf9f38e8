"""Tests of SafetyLimits / SafetyError (atomlib.instrument): strict validation; errors say what and why."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from atomlib.instrument import SafetyError, SafetyLimits, ScanRegion

AG = SafetyLimits(bias_mV=(1.0, 20.0), conductance_uA_per_V=(0.5, 10.0), max_current_A=200e-9,
                  max_travel_nm=4.0)
# A high-bias regime (like Co on Ag(111) at 1.5–3 V) where the damage corner is reachable.
HIGH = SafetyLimits(bias_mV=(1.0, 3500.0), conductance_uA_per_V=(0.002, 10.0), max_current_A=200e-9,
                    max_travel_nm=4.0, damage_bias_mV=500.0, damage_conductance_uA_per_V=0.1,
                    scan_bias_mV=(10.0, 3500.0))
OK = dict(start_nm=(0.0, 0.0), end_nm=(1.0, 0.5), bias_mV=10.0, conductance_uA_per_V=6.0)


def test_safety_error_is_a_value_error():
    assert issubclass(SafetyError, ValueError)


def test_defaults_and_paper_command_are_allowed():
    AG.check_manipulation(**OK)
    AG.check_manipulation((0, 0), (0, 0), -10.0, 6.0)  # bias limits are magnitudes
    AG.check_manipulation((0, 0), (4.0, 0), 20.0, 10.0)  # the corners themselves are allowed
    AG.check_scan(ScanRegion((0.0, 0.0), 7.0, 128), 500.0)
    HIGH.check_manipulation((0, 0), (1, 0), 2500.0, 0.016)  # high-bias regime, low conductance


# -- inconsistent limits ----------------------------------------------------------------------------------

@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"bias_mV": (20.0, 1.0)}, "bias_mV"),
        ({"conductance_uA_per_V": (10.0, 0.5)}, "conductance_uA_per_V"),
        ({"scan_bias_mV": (2000.0, 10.0)}, "scan_bias_mV"),
        ({"bias_mV": (math.nan, 20.0)}, "bias_mV"),
        ({"conductance_uA_per_V": (0.5, math.inf)}, "conductance_uA_per_V"),
        ({"scan_bias_mV": (-math.inf, 10.0)}, "scan_bias_mV"),
        ({"bias_mV": (-1.0, 20.0)}, "bias_mV"),
        ({"conductance_uA_per_V": (0.0, 10.0)}, "conductance_uA_per_V"),
        ({"scan_bias_mV": (-5.0, 10.0)}, "scan_bias_mV"),
        ({"max_current_A": 0.0}, "max_current_A"),
        ({"max_current_A": math.inf}, "max_current_A"),
        ({"max_travel_nm": -1.0}, "max_travel_nm"),
        ({"max_travel_nm": math.nan}, "max_travel_nm"),
        ({"frame_half_width_nm": 0.0}, "frame_half_width_nm"),
        ({"max_scan_size_nm": -7.0}, "max_scan_size_nm"),
        ({"damage_bias_mV": 0.0}, "damage_bias_mV"),
        ({"damage_conductance_uA_per_V": math.nan}, "damage_conductance_uA_per_V"),
        # The smallest allowed |V|·G (5 mV × 5 µA/V = 25 nA) is already above max_current_A.
        ({"bias_mV": (5.0, 20.0), "conductance_uA_per_V": (5.0, 10.0), "max_current_A": 10e-9},
         "max_current_A"),
    ],
)
def test_inconsistent_limits_raise_naming_the_field(kwargs, field):
    with pytest.raises(SafetyError, match=re.escape(field)):
        SafetyLimits(**kwargs)


@pytest.mark.parametrize("center", [(math.nan, 0.0), (math.nan, math.nan)])
def test_non_finite_frame_center_is_refused(center):
    with pytest.raises(SafetyError, match="frame_center_nm"):
        SafetyLimits(frame_center_nm=center)


def test_nan_frame_center_never_lets_a_far_point_through():
    """Whatever SafetyLimits does with a NaN centre, a command 1e9 nm away must not pass."""
    try:
        lim = SafetyLimits(frame_center_nm=(math.nan, 0.0))
    except SafetyError:
        return  # refusing the limits is correct
    with pytest.raises(SafetyError):
        lim.check_manipulation((1e9, 0.0), (1e9 + 1.0, 0.0), 10.0, 6.0)


# -- check_manipulation -----------------------------------------------------------------------------------

@pytest.mark.parametrize(
    "change, needles",
    [
        ({"bias_mV": 25.0}, ["25", "[1.0, 20.0]", "bias"]),
        ({"bias_mV": -25.0}, ["-25", "[1.0, 20.0]"]),
        ({"bias_mV": 0.5}, ["0.5", "[1.0, 20.0]"]),
        ({"bias_mV": math.nan}, ["nan", "bias"]),
        ({"conductance_uA_per_V": 12.0}, ["12", "[0.5, 10.0]", "conductance"]),
        ({"conductance_uA_per_V": 0.1}, ["0.1", "[0.5, 10.0]"]),
        ({"conductance_uA_per_V": -6.0}, ["-6", "[0.5, 10.0]"]),
        ({"conductance_uA_per_V": math.inf}, ["inf", "conductance"]),
        ({"end_nm": (5.0, 0.0), "start_nm": (0.0, 0.0)}, ["5.000", "max_travel_nm=4.0"]),
        ({"start_nm": (1500.0, 0.0), "end_nm": (1500.5, 0.0)}, ["tip start", "1500", "1000"]),
        ({"end_nm": (0.0, -1000.5)}, ["tip end", "-1000.5", "1000"]),
        ({"start_nm": (math.nan, 0.0)}, ["tip start", "finite"]),
        ({"end_nm": (0.0, math.inf)}, ["tip end", "finite"]),
        ({"end_nm": (0.0, 1.0, 2.0)}, ["tip end", "(x, y)"]),
    ],
)
def test_check_manipulation_refuses_and_says_why(change, needles):
    cmd = {**OK, **change}
    with pytest.raises(SafetyError) as info:
        AG.check_manipulation(**cmd)
    msg = str(info.value)
    for needle in needles:
        assert needle in msg, (needle, msg)


def test_check_manipulation_refuses_current_above_max():
    lim = SafetyLimits(max_current_A=100e-9)
    lim.check_manipulation((0, 0), (1, 0), 10.0, 6.0)  # 60 nA
    with pytest.raises(SafetyError, match="max_current_A") as info:
        lim.check_manipulation((0, 0), (1, 0), -15.0, 8.0)  # |V·G| = 120 nA
    assert "1.2e-07" in str(info.value)


def test_check_manipulation_refuses_the_damage_combination():
    # 600 mV × 0.15 µA/V = 90 nA is within max_current_A, but high bias with high conductance damages the tip.
    with pytest.raises(SafetyError, match="damage") as info:
        HIGH.check_manipulation((0, 0), (1, 0), 600.0, 0.15)
    assert "500" in str(info.value) and "0.1" in str(info.value)
    with pytest.raises(SafetyError, match="damage"):
        HIGH.check_manipulation((0, 0), (1, 0), -600.0, 0.15)
    # Either factor alone is fine.
    HIGH.check_manipulation((0, 0), (1, 0), 600.0, 0.05)
    HIGH.check_manipulation((0, 0), (1, 0), 10.0, 6.0)


# -- check_scan ------------------------------------------------------------------------------------------

@pytest.mark.parametrize(
    "region, bias, needles",
    [
        (ScanRegion((0.0, 0.0), 7.0, 128), 5.0, ["5.0", "[10.0, 2000.0]"]),
        (ScanRegion((0.0, 0.0), 7.0, 128), -3000.0, ["-3000", "[10.0, 2000.0]"]),
        (ScanRegion((0.0, 0.0), 7.0, 128), math.nan, ["nan"]),
        (ScanRegion((0.0, 0.0), 250.0, 128), 500.0, ["250", "max_scan_size_nm=200"]),
        (ScanRegion((998.0, 0.0), 7.0, 128), 500.0, ["scan frame corner", "1000"]),
        (ScanRegion((0.0, -998.0), 7.0, 128), 500.0, ["scan frame corner"]),
    ],
)
def test_check_scan_refuses_and_says_why(region, bias, needles):
    with pytest.raises(SafetyError) as info:
        AG.check_scan(region, bias)
    for needle in needles:
        assert needle in str(info.value), (needle, str(info.value))


def test_check_scan_allows_negative_bias_within_magnitude():
    AG.check_scan(ScanRegion((0.0, 0.0), 7.0, 64), -500.0)
    AG.check_scan(ScanRegion((990.0, 990.0), 20.0, 64), 500.0)  # touching the frame edge is allowed


# -- property: a command passes exactly when every value is within the limits -------------------------------

def _allowed(lim: SafetyLimits, s, e, v, g) -> bool:
    """The rules of the SafetyLimits docstring, written out independently."""
    pts = np.array([s, e], dtype=float)
    if not np.all(np.isfinite(pts)) or not (math.isfinite(v) and math.isfinite(g)):
        return False
    if np.any(np.abs(pts - np.asarray(lim.frame_center_nm)) > lim.frame_half_width_nm):
        return False
    if not (lim.bias_mV[0] <= abs(v) <= lim.bias_mV[1]):
        return False
    if not (lim.conductance_uA_per_V[0] <= g <= lim.conductance_uA_per_V[1]):
        return False
    if abs(v) * 1e-3 * g * 1e-6 > lim.max_current_A:
        return False
    if abs(v) >= lim.damage_bias_mV and g >= lim.damage_conductance_uA_per_V:
        return False
    return float(np.linalg.norm(pts[1] - pts[0])) <= lim.max_travel_nm


_coord = st.one_of(st.floats(-1100, 1100), st.sampled_from([math.nan, math.inf, 0.0, 1000.0]))
_delta = st.floats(-4.0, 4.0)


@settings(max_examples=300, deadline=None)
@given(
    lim=st.sampled_from([AG, HIGH, SafetyLimits(max_current_A=50e-9, frame_center_nm=(100.0, -50.0),
                                                frame_half_width_nm=3.0, max_travel_nm=1.5)]),
    sx=_coord, sy=_coord, dx=_delta, dy=_delta,
    v=st.one_of(st.floats(-4000, 4000), st.floats(-30, 30), st.just(math.nan)),
    g=st.one_of(st.floats(-1, 15), st.floats(0.0, 0.3), st.just(math.inf)),
)
def test_random_commands_pass_iff_within_limits(lim, sx, sy, dx, dy, v, g):
    s = (sx, sy)
    e = (sx + dx, sy + dy)
    try:
        lim.check_manipulation(s, e, v, g)
    except SafetyError:
        assert not _allowed(lim, s, e, v, g)
    else:
        assert _allowed(lim, s, e, v, g)
        assert lim.bias_mV[0] <= abs(v) <= lim.bias_mV[1]
        assert lim.conductance_uA_per_V[0] <= g <= lim.conductance_uA_per_V[1]
        assert abs(v) * g * 1e-9 <= lim.max_current_A * (1 + 1e-12)


@settings(max_examples=100, deadline=None)
@given(
    lo=st.floats(0.0, 100.0), width=st.floats(-50.0, 50.0),
    glo=st.floats(0.001, 5.0), gwidth=st.floats(-5.0, 5.0),
)
def test_random_limit_ranges_are_accepted_iff_consistent(lo, width, glo, gwidth):
    bias, cond = (lo, lo + width), (glo, glo + gwidth)
    consistent = (bias[0] <= bias[1] and cond[0] <= cond[1]
                  and bias[0] * 1e-3 * cond[0] * 1e-6 <= 200e-9)
    try:
        lim = SafetyLimits(bias_mV=bias, conductance_uA_per_V=cond, max_current_A=200e-9)
    except SafetyError:
        assert not consistent
    else:
        assert consistent
        assert lim.bias_mV == bias
