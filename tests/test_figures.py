"""Figure functions return Figures built from data (smoke + content checks)."""

import numpy as np
import pandas as pd
import pytest

from atomlib import figures


def test_fig1b_marks_the_precision_limit():
    fig = figures.fig1b_adsorption_sites()
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert any("0.166" in t for t in labels)


def test_fig2c_reports_integrated_probabilities():
    e = np.full(50, 0.05)  # all errors below a/(2√3): both probabilities are 100 %
    fig = figures.fig2c_error_histogram(e)
    texts = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert any("fcc: 100 %" in t for t in texts) and any("fcc+hcp: 100 %" in t for t in texts)
    with pytest.raises(ValueError):
        figures.fig2c_error_histogram([])


def test_fig_baseline_success_needs_columns():
    df = pd.DataFrame({"tip": ["tip1", "tip1"], "policy": ["baseline", "tuned"], "success_rate": [0.9, 1.0],
                       "success_stderr": [0.01, 0.0]})
    fig = figures.fig_baseline_success(df)
    assert len(fig.axes[0].patches) == 2
    with pytest.raises(ValueError, match="lacks columns"):
        figures.fig_baseline_success(df.drop(columns="policy"))


def test_save_figure_writes_png_and_pdf(tmp_path):
    paths = figures.save_figure(figures.fig1b_adsorption_sites(), str(tmp_path / "f"))
    assert [p.endswith(ext) for p, ext in zip(paths, ("png", "pdf"))] == [True, True]
    assert not list(tmp_path.glob(".*tmp"))


def test_fig3a_shows_six_peaks_at_a_over_sqrt3():
    from atomlib.lattice import A_AG111_NM, Lattice

    lat = Lattice(orientation_rad=0.2)
    shift = lat.hcp_shift_nm
    rng = np.random.default_rng(0)
    rot = [np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]) for t in np.arange(6) * np.pi / 3]
    d = np.array([rot[k] @ shift for k in rng.integers(0, 6, 300)]) + rng.normal(0, 0.005, (300, 2))
    d = np.vstack([d, np.zeros((500, 2))])  # non-moves are left out of the density
    fig = figures.fig3a_displacement_kde(d, orientation_rad=0.2)
    cut = fig.axes[1].lines[0]  # the cut through the peaks (axes: density, cuts, colour bar)
    x, y = cut.get_xdata(), cut.get_ydata()
    peak = abs(x[np.argmax(y)])
    assert peak == pytest.approx(A_AG111_NM / np.sqrt(3), abs=0.01)
    assert y[np.argmin(abs(x))] < 0.05 * y.max()
    with pytest.raises(ValueError, match="at least 5"):
        figures.fig3a_displacement_kde(np.zeros((10, 2)))
