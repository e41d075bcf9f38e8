"""Baseline vs RL figures (atomlib.figures.baseline): Fig. 2d–f."""

import numpy as np
import pandas as pd
import pytest

from atomlib.figures import baseline


def test_fig_baseline_success_needs_columns():
    df = pd.DataFrame({"tip": ["tip1", "tip1"], "policy": ["baseline", "tuned"], "success_rate": [0.9, 1.0],
                       "success_stderr": [0.01, 0.0]})
    fig = baseline.fig_baseline_success(df)
    assert len(fig.axes[0].patches) == 2
    with pytest.raises(ValueError, match="lacks columns"):
        baseline.fig_baseline_success(df.drop(columns="policy"))


def test_fig2de_means_over_seeds_and_paper_baseline():
    res = pd.DataFrame({"tip": ["tip1"] * 4 + ["tip3"] * 2, "policy": ["baseline", "baseline", "rl", "rl", "baseline", "rl"],
                        "success_rate": [0.8, 1.0, 1.0, 1.0, 0.6, 0.9], "mean_error_nm": [0.1, 0.2, 0.08, 0.1, 0.3, 0.1]})
    fig = baseline.fig2de_baseline_vs_rl(res)
    axd, axe = fig.axes
    heights = [p.get_height() for p in axd.patches]
    assert heights == pytest.approx([90.0, 60.0, 100.0, 90.0])  # baseline (tip1, tip3), then rl
    assert [p.get_height() for p in axe.patches] == pytest.approx([0.15, 0.3, 0.09, 0.1])
    paper = next(c for c in axd.collections if c.get_label() == "paper baseline")
    assert paper.get_offsets()[:, 1].tolist() == pytest.approx([92.0, 68.0])
    with pytest.raises(ValueError, match="mean_error_nm"):
        baseline.fig2de_baseline_vs_rl(res.drop(columns="mean_error_nm"))


def test_fig2f_tip_path_is_extended():
    t = np.array([0.6, 0.3])
    fig = baseline.fig2f_baseline_tip_path(t + 0.1 * t / np.linalg.norm(t), t)
    path = next(line for line in fig.axes[0].lines if line.get_label() == "tip path")
    end = np.array([path.get_xdata()[1], path.get_ydata()[1]])
    assert np.linalg.norm(end) == pytest.approx(np.hypot(0.6, 0.3) + 0.1)
    assert any("0.1 nm" in t.get_text() for t in fig.axes[0].texts)
