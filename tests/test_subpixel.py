"""The Gaussian bump fits under vision: the bounded shared-width fit and the model image."""

import numpy as np
import pytest

from atomlib.subpixel import fit_bounded, joint_fit, render_gaussians

G = np.arange(0.0, 3.0, 0.05) + 0.025  # pixel centres, nm


def test_render_is_a_sum_of_gaussians_cut_at_4_sigma():
    img = render_gaussians(G, G, np.array([[1.0, 1.5], [2.0, 1.5]]), np.array([0.1, 0.2]), 0.3)
    x = G[None, :]
    y = G[:, None]
    full = sum(h * np.exp(-((x - cx) ** 2 + (y - 1.5) ** 2) / (2 * 0.09)) for cx, h in ((1.0, 0.1), (2.0, 0.2)))
    np.testing.assert_allclose(img, full, atol=0.2 * np.exp(-8) + 1e-12)


def test_bounded_fit_recovers_a_pair_with_the_width_fixed():
    truth = np.array([[1.2, 1.4, 0.1], [1.9, 1.6, 0.11]])
    img = render_gaussians(G, G, truth[:, :2], truth[:, 2], 0.3)
    init = truth + np.array([[0.06, -0.05, 0.01], [-0.05, 0.04, -0.01]])
    fit, ssr = fit_bounded(img, G, G, init, 0.3, bounds_h=(0.05, 0.2))
    np.testing.assert_allclose(fit, truth, atol=1e-5)
    assert ssr < 1e-6  # the model is cut at 4 σ


def test_bounded_fit_with_a_free_width_appends_it_and_respects_the_height_bounds():
    img = render_gaussians(G, G, np.array([[1.5, 1.5]]), np.array([0.1]), 0.28)
    fit, _ = fit_bounded(img, G, G, np.array([[1.45, 1.52, 0.08]]), None)
    assert fit.shape == (2, 3)
    assert fit[1, 0] == pytest.approx(0.28, abs=1e-5)
    capped, _ = fit_bounded(img, G, G, np.array([[1.5, 1.5, 0.05]]), 0.28, bounds_h=(0.0, 0.06))
    assert capped[0, 2] == pytest.approx(0.06)


def test_the_two_fitters_agree_within_half_a_picometre_on_a_clean_bump():
    img = render_gaussians(G, G, np.array([[1.5, 1.4]]), np.array([0.1]), 0.3)
    a, _ = fit_bounded(img, G, G, np.array([[1.46, 1.43, 0.09]]), None)
    b = joint_fit(img, G, G, np.array([[1.46, 1.43, 0.09, 0.35]]), 0.9, 40)
    np.testing.assert_allclose(a[0, :2], [1.5, 1.4], atol=1e-6)
    np.testing.assert_allclose(b[0, :2], [1.5, 1.4], atol=5e-4)  # joint_fit stops once its steps are < 5 pm
