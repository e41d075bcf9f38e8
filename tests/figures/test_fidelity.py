"""The simulator-beside-the-published-data figure (atomlib.figures.fidelity)."""

import numpy as np
import pandas as pd

from atomlib import fidelity
from atomlib.figures.fidelity import fig_fidelity, fig_fidelity_skipped
from atomlib.traces import EmpiricalFormula


def _set(name, rng, n=20, spike=0.3):
    moved = np.arange(n) % 2 == 0
    traces = []
    for m in moved:
        x = 1e-8 * (1 + 0.01 * rng.standard_normal(int(rng.integers(100, 300))))
        if m:
            x[50:52] += spike * 1e-8
        traces.append(x)
    t = pd.DataFrame({"displacement_nm": np.where(moved, 0.288, 0.01), "moved": moved, "success": moved & (np.arange(n) % 4 == 0),
                      "bias_mV": np.linspace(5, 15, n), "conductance_uA_per_V": np.linspace(3, 6, n)})
    return fidelity.Manipulations(name, t, traces)


def _result():
    rng = np.random.default_rng(0)
    real, sim = _set("published", rng), _set("simulator", rng, spike=0.6)
    feats = {s.name: fidelity.trace_features(s.traces) for s in (real, sim)}
    freq, p = fidelity.noise_spectrum(real.traces)
    spectra = {"frequency": freq, "published": {"moved": p, "stayed": p}, "simulator": {"moved": p, "stayed": None}}
    m = {"n": 2, "n_moved": 1, "n_stayed": 1, "accuracy": 0.5, "tpr": 1.0, "tnr": 0.0}
    cross = {f"train_{a}": {f"test_{b}": dict(m, accuracy=None if a == b == "simulator" else 0.5) for b in ("published", "simulator")}
             for a in ("published", "simulator")}
    return fidelity.FidelityResult(real, sim, feats, spectra, np.linspace(0, 1, 11), np.linspace(5, 15, 6),
                                   np.linspace(3, 6, 6), cross, {"published": 0, "simulator_refused": 0})


def test_fig_fidelity_panels(vlines_at):
    res = _result()
    fig = fig_fidelity(res)
    axes = fig.axes
    assert len(axes) == 8
    labels = [t.get_text() for t in axes[0].get_legend().get_texts()]
    assert labels == ["published, moved (n=10)", "published, stayed (n=10)", "simulator, moved (n=10)",
                      "simulator, stayed (n=10)"]
    assert vlines_at(axes[2]) == [EmpiricalFormula().c]  # the empirical formula's default threshold
    assert vlines_at(axes[4]) == [0.1]  # the moved threshold on the distance histogram
    assert len(axes[3].lines) == 3  # the simulator's stayed spectrum is missing, not drawn
    # success and movement against bias: published moved every other manipulation in every bias bin
    moved_line = next(ln for ln in axes[5].lines if ln.get_label() == "published, moved")
    np.testing.assert_allclose(moved_line.get_ydata(), 0.5)
    cells = [t.get_text() for t in axes[7].texts]
    assert len(cells) == 4 and cells[3].startswith("–") and all("TPR 1.00" in c for c in cells)


def test_fig_fidelity_skipped_says_why():
    fig = fig_fidelity_skipped("no published dataset under 'data/raw'")
    assert "no published dataset under 'data/raw'" in fig.axes[0].texts[0].get_text()
