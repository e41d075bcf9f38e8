"""The reward ablation figure (atomlib.figures.supplement): Fig. S10."""

import numpy as np
import pytest

from atomlib.figures import supplement


def test_fig_s10_means_and_zero_line(vlines_at):
    fig = supplement.fig_s10_alternative_reward([-0.1, 0.0, 0.1, np.nan], [0.2, 0.4])
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "mean +0.000 nm (n=3)" in labels[0] and "mean +0.300 nm (n=2)" in labels[1]
    assert vlines_at(ax) == [0.0]
    with pytest.raises(ValueError, match="overshoot_alt_nm"):
        supplement.fig_s10_alternative_reward([0.1], [np.nan])
