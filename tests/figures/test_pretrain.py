"""The pretrained agent's figure (atomlib.figures.pretrain): curves over the unseen tips, gaps per tip."""

import numpy as np
import pandas as pd
import pytest

from atomlib.figures import pretrain


def _data():
    curve = pd.DataFrame([{"tip": tip, "method": m, "episodes": n, "success_rate": s + 0.01 * n,
                           "mean_error_nm": 0.1 - 0.0002 * n}
                          for tip, s in (("prior:1000", 0.5), ("prior:1001", 0.7), ("tip1", 0.0))
                          for m in ("finetuned", "scratch", "sb3") for n in (0, 10, 25)])
    final = pd.DataFrame([{"tip": tip, "method": m, "success_rate": v, "mean_error_nm": 0.09}
                          for tip, vals in (("prior:1000", (1.0, 0.9, 0.99)), ("prior:1001", (0.9, 0.88, 0.9)),
                                            ("tip1", (1.0, 0.7, 0.95)))
                          for m, v in zip(("tuned", "zero_shot", "finetuned"), vals)])
    return curve, final


def test_curves_are_means_over_the_unseen_prior_tips_with_the_tuned_line():
    curve, final = _data()
    fig = pretrain.fig_pretrain_unseen_tips(curve, final)
    axa, axb, axc = fig.axes[:3]
    ft = next(line for line in axa.lines if line.get_label() == pretrain.LABELS["finetuned"])
    # mean of prior:1000 and prior:1001 (tip1 is a preset, not in the curves), in %
    assert np.asarray(ft.get_ydata()) == pytest.approx([60.0, 70.0, 85.0])
    tuned = next(line for line in axa.lines if line.get_label() == pretrain.LABELS["tuned"])
    assert tuned.get_ydata()[0] == pytest.approx(95.0)
    assert axa.get_ylabel() == "success rate (%)" and axb.get_ylabel() == "mean error (nm)"
    assert all(ax.get_xlabel() for ax in (axa, axb, axc))
    for coll in axa.collections:  # the bands across tips stay inside the data's range
        ys = np.concatenate([p.vertices[:, 1] for p in coll.get_paths()])
        assert ys.min() >= 0.0 and ys.max() <= 100.0


def test_gap_panel_shows_every_tip_and_names_the_worst():
    curve, final = _data()
    axc = pretrain.fig_pretrain_unseen_tips(curve, final).axes[2]
    zero = next(c for c in axc.collections if c.get_label() == "zero-shot")
    assert zero.get_offsets()[:, 1].tolist() == pytest.approx([-10.0, -2.0, -30.0])
    assert [t.get_text() for t in axc.get_xticklabels()] == ["1000", "1001", "tip1"]
    assert any(t.get_text() == "worst: tip1" for t in axc.texts)
    assert axc.get_legend() is not None


def test_the_figure_needs_its_columns_and_rows():
    curve, final = _data()
    with pytest.raises(ValueError, match="lacks columns"):
        pretrain.fig_pretrain_unseen_tips(curve.drop(columns="episodes"), final)
    with pytest.raises(ValueError, match="must not be empty"):
        pretrain.fig_pretrain_unseen_tips(curve.iloc[:0], final)
