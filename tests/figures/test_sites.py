"""Figures of sites and displacements (atomlib.figures.sites): Fig. 1b, 3a, S4."""

import numpy as np
import pytest

from atomlib.figures import sites


def test_fig1b_marks_the_precision_limit():
    fig = sites.fig1b_adsorption_sites()
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert any("0.166" in t for t in labels)


def test_fig3a_shows_six_peaks_at_a_over_sqrt3():
    from atomlib.lattice import A_AG111_NM, Lattice

    lat = Lattice(orientation_rad=0.2)
    shift = lat.hcp_shift_nm
    rng = np.random.default_rng(0)
    rot = [np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]) for t in np.arange(6) * np.pi / 3]
    d = np.array([rot[k] @ shift for k in rng.integers(0, 6, 300)]) + rng.normal(0, 0.005, (300, 2))
    d = np.vstack([d, np.zeros((500, 2))])  # non-moves are left out of the density
    fig = sites.fig3a_displacement_kde(d, orientation_rad=0.2)
    cut = fig.axes[1].lines[0]  # the cut through the peaks (axes: density, cuts, colour bar)
    x, y = cut.get_xdata(), cut.get_ydata()
    peak = abs(x[np.argmax(y)])
    assert peak == pytest.approx(A_AG111_NM / np.sqrt(3), abs=0.01)
    assert y[np.argmin(abs(x))] < 0.05 * y.max()
    with pytest.raises(ValueError, match="at least 5"):
        sites.fig3a_displacement_kde(np.zeros((10, 2)))


def test_fig_s4_sampled_targets_follow_closed_form(vlines_at):
    from atomlib.lattice import p_nearest_given_error, success_threshold_nm

    fig = sites.fig_s4_site_probability(n_targets=6000, seed=1)
    axr = fig.axes[1]
    assert success_threshold_nm() in vlines_at(axr)
    for line, kind in ((axr.lines[1], "fcc"), (axr.lines[3], "fcc+hcp")):  # the sampled markers
        x, y = line.get_xdata(), line.get_ydata()
        np.testing.assert_allclose(y, p_nearest_given_error(x, kind), atol=0.12)
    with pytest.raises(ValueError, match="n_targets"):
        sites.fig_s4_site_probability(n_targets=3)
