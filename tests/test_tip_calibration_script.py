"""The per-tip calibration measured in benchmarks/results/2026-12-25/tip_calibration.py reads only what an
instrument knows: the same tip's earlier manipulations (their traces, no label), never a later one or another
tip's."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "results" / "2026-12-25" / "tip_calibration.py"


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("tip_calibration_script", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _inputs(n, rng):
    from atomlib.classifier_context import CONTEXT_CHANNELS, N_GLOBALS

    x = rng.normal(size=(n, CONTEXT_CHANNELS, 16)).astype(np.float32)
    x[:, 6] = 0.0
    x[:, 6, 7:9] = 1.0  # the tip near the adatom in bins 7 and 8
    return x, rng.normal(size=(n, N_GLOBALS)).astype(np.float32)


def test_medians_of_the_same_tips_earlier_manipulations_only(script):
    rng = np.random.default_rng(0)
    x, g = _inputs(12, rng)
    tips = np.array(["a", "b"] * 6)
    out = script.calibration(x, g, tips, window=3)
    assert out.shape == (12, script.N_CAL)
    assert not out[0].any() and not out[1].any()  # each tip's first: nothing known yet
    height = x[:, 0, 7:9].max(axis=1)
    for i in range(2, 12):
        prev = np.flatnonzero(tips[:i] == tips[i])[-3:]
        np.testing.assert_allclose(out[i, 0], np.median(height[prev]), rtol=1e-6)
        np.testing.assert_allclose(out[i, 1:-1], np.median(g[prev][:, list(script.COLS)], axis=0), rtol=1e-6)
        np.testing.assert_allclose(out[i, -1], np.log1p(len(prev)) / np.log1p(3), rtol=1e-6)


def test_a_later_or_other_tips_manipulation_changes_nothing_before_it(script):
    rng = np.random.default_rng(1)
    x, g = _inputs(10, rng)
    tips = np.array(["a"] * 5 + ["b"] * 5)
    ref = script.calibration(x, g, tips)
    x2, g2 = x.copy(), g.copy()
    x2[4], g2[4] = 100.0, 100.0  # tip a's last
    x2[5:], g2[5:] = -100.0, -100.0  # all of tip b
    out = script.calibration(x2, g2, tips)
    np.testing.assert_array_equal(out[:5], ref[:5])
    np.testing.assert_array_equal(out[5], ref[5])  # b's first: zeros either way
