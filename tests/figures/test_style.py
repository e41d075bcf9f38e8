"""Saving figures (atomlib.figures.style)."""


import matplotlib.pyplot as plt
import numpy as np
import pytest

from atomlib.figures import sites, style


def test_save_figure_writes_png_and_pdf(tmp_path):
    paths = style.save_figure(sites.fig1b_adsorption_sites(), str(tmp_path / "f"))
    assert [p.endswith(ext) for p, ext in zip(paths, ("png", "pdf"))] == [True, True]
    assert not list(tmp_path.glob(".*tmp"))


def test_rolling_band_stays_inside_the_data():
    v = np.r_[np.zeros(50), np.full(50, 0.2)]
    lo, hi = style.rolling_band(v, 20)
    assert lo.min() >= 0.0 and hi.max() <= 0.2 and lo[-1] == hi[-1] == 0.2
    with pytest.raises(ValueError, match="quantiles"):
        style.rolling_band(v, 20, q=(0.9, 0.1))


def test_legend_above_takes_the_axes_title():
    _, ax = plt.subplots()
    ax.plot([0, 1], label="data")
    style.panel_label(ax, "c", "title")
    leg = style.legend_outside(ax)
    assert ax.get_title(loc="left") == "" and "title" in leg.get_title().get_text()
    with pytest.raises(ValueError, match="above"):
        style.legend_outside(ax, where="inside")


def test_fig1c_says_what_was_simulated():
    from atomlib.instrument import ScanRegion
    from atomlib.sim.microscope import SimulatedMicroscope

    mic = SimulatedMicroscope(seed=0)
    mic.place_adatoms([[0.0, 0.0]])
    scan = mic.scan(ScanRegion(center_nm=(0.0, 0.0), size_nm=4.0, pixels=32))
    text = " ".join(t.get_text() for t in sites.fig1c_scan(scan).axes[0].texts)
    assert f"simulated topograph: 4 nm, 32 px, bias {scan.bias_mV:g} mV" in text and "1 V, 500 pA" in text
