"""Training figures (atomlib.figures.training): Fig. 2a–c, S1/S2, S5–S8."""

import numpy as np
import pandas as pd
import pytest

from atomlib.figures import training


def make_episodes(n=300, change_at=(120, 200)):
    """An episode table whose success switches on at episode 60 and whose tip changes at ``change_at``."""
    ep = np.arange(n)
    tip = np.where(ep < change_at[0], "tip1", np.where(ep < change_at[1], "tip2", "tip3"))
    success = ep >= 60
    return pd.DataFrame({"episode": ep, "tip": tip, "return": np.where(success, 2.0, -3.0), "success": success,
                         "error_nm": np.where(success, 0.1, 0.6), "length": np.where(success, 1, 5),
                         "bias_mV": 5 + ep / 30, "conductance_uA_per_V": 3 + ep / 100})


def make_samples(n=200, seed=0):
    rng = np.random.default_rng(seed)
    t = rng.uniform(-2, 2, (n, 2))
    out = {"target_x_nm": t[:, 0], "target_y_nm": t[:, 1]}
    for p, noise in (("mean_", 0.0), ("sto_", 0.1)):
        out |= {f"{p}start_x_nm": rng.normal(0, 0.1, n), f"{p}start_y_nm": rng.normal(0, 0.1, n),
                f"{p}end_x_nm": 1.02 * t[:, 0] + 0.08 + rng.normal(0, noise, n),
                f"{p}end_y_nm": 1.04 * t[:, 1] + 0.03 + rng.normal(0, noise, n),
                f"{p}bias_mV": rng.uniform(10, 15, n), f"{p}conductance_uA_per_V": rng.uniform(4, 6, n)}
    return pd.DataFrame(out)


def _scan(height_nm, seed):
    from atomlib.instrument import Scan, ScanRegion

    rng = np.random.default_rng(seed)
    img = rng.normal(0, 0.002, (32, 32))
    img[14:18, 14:18] += height_nm
    return Scan(img, img.copy(), ScanRegion((1.0, 2.0), 4.0, 32), bias_mV=1000.0)


def test_fig2c_reports_integrated_probabilities():
    e = np.full(50, 0.05)  # all errors below a/(2√3): both probabilities are 100 %
    fig = training.fig2c_error_histogram(e)
    texts = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert any("fcc: 100 %" in t for t in texts) and any("fcc+hcp: 100 %" in t for t in texts)
    empty = training.fig2c_error_histogram([])
    assert any("no successful episode" in t.get_text() for t in empty.axes[0].texts)
    assert any("n/a" in t.get_text() for t in empty.axes[0].get_legend().get_texts())
    with pytest.raises(ValueError, match="not finite"):
        training.fig2c_error_histogram([0.05, np.nan])


def test_fig2ab_rolling_means_and_tip_changes(vlines_at):
    eps = make_episodes()
    fig = training.fig2ab_training_curves(eps, window=20)
    axes = fig.axes
    assert len(axes) == 4
    success_line = axes[1].lines[0]
    y = success_line.get_ydata()
    assert y[59] == 0.0 and y[79] == pytest.approx(100.0) and y[69] == pytest.approx(50.0)  # trailing 20, in %
    for ax in axes:
        assert vlines_at(ax) == [120.0, 200.0]  # episode 0 is not marked
    labels = [t.get_text() for t in axes[0].texts]
    assert labels == ["tip2", "tip3"]
    explicit = training.fig2ab_training_curves(eps, window=20, tip_changes=[(0, "tip1"), (150, "new")])
    assert vlines_at(explicit.axes[0]) == [150.0]
    with pytest.raises(ValueError, match="error_nm"):
        training.fig2ab_training_curves(eps.drop(columns="error_nm"))


def test_fig_s6_and_s1s2(vlines_at):
    eps = make_episodes()
    fig = training.fig_s6_bias_conductance(eps, window=10)
    assert len(fig.axes) == 2 and vlines_at(fig.axes[0]) == [120.0, 200.0]
    assert fig.axes[0].lines[0].get_ydata()[-1] == pytest.approx(np.mean(eps["bias_mV"].iloc[-10:]))
    s2 = training.fig_s1s2_co_training(eps.assign(tip="tip1"), "co_highbias", window=10)
    assert len(s2.axes) == 4 and vlines_at(s2.axes[0]) == []
    title = s2._suptitle.get_text()
    assert "high bias" in title and "1.5–3 V" in title and "8–24 nA/V" in title
    assert "5–15 mV" in training.fig_s1s2_co_training(eps, "co_close")._suptitle.get_text()
    with pytest.raises(ValueError, match="unknown species"):
        training.fig_s1s2_co_training(eps, "xx")


def test_fig_s5_fits_and_labels_the_end_positions():
    s = make_samples()
    fig = training.fig_s5_agent_actions(s)
    texts = [t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()]
    assert "fit to the mean: x_end = 1.02 x_target + 0.08 nm" in texts
    assert "fit to the mean: y_end = 1.04 y_target + 0.03 nm" in texts
    assert len(fig.axes) == 6 + 6 + 2  # six action maps with their colour bars, (b), (c)
    given = training.fig_s5_agent_actions(s, fit_x={"slope": 2.0, "intercept": -1.0})
    texts = [t.get_text() for ax in given.axes if ax.get_legend() for t in ax.get_legend().get_texts()]
    assert "fit to the mean: x_end = 2.00 x_target − 1.00 nm" in texts
    with pytest.raises(ValueError, match="sto_bias_mV"):
        training.fig_s5_agent_actions(s.drop(columns="sto_bias_mV"))


def test_fig_s8_rows_per_tip():
    s = make_samples()
    fig = training.fig_s8_actions_by_tip({"tip1": s, "tip2": s.assign(mean_bias_mV=s["mean_bias_mV"] - 3)})
    assert len(fig.axes) == 6
    notes = [t.get_text() for t in fig.axes[3].texts]  # row tip2, bias
    assert notes == [f"mean {s['mean_bias_mV'].mean() - 3:.3g} mV"]
    assert fig.axes[3].get_xlim()[0] <= 5.0 and fig.axes[3].get_xlim()[1] >= 15.0  # the whole action range
    with pytest.raises(ValueError, match="empty"):
        training.fig_s8_actions_by_tip({})
    with pytest.raises(ValueError, match="mean_end_x_nm"):
        training.fig_s8_actions_by_tip({"tip1": s.drop(columns="mean_end_x_nm")})


def test_fig_s7_shares_the_colour_scale_per_pair():
    fig = training.fig_s7_tip_change_scans([("tip1 → tip2", _scan(0.1, 0), _scan(0.05, 1)),
                                           ("tip2 → tip3", _scan(0.08, 2), _scan(0.02, 3))])
    images = [ax.images[0] for ax in fig.axes if ax.images]
    assert len(images) == 4
    assert images[0].get_clim() == images[1].get_clim() != images[2].get_clim()
    assert images[0].get_extent() == [-1.0, 3.0, 0.0, 4.0]
    assert fig.axes[0].get_title().startswith("tip1 → tip2: before")
    with pytest.raises(ValueError, match="label, scan_before, scan_after"):
        training.fig_s7_tip_change_scans([])


def test_fig_s8_says_why_a_distribution_is_one_bar():
    s = make_samples().assign(mean_bias_mV=15.0, mean_conductance_uA_per_V=4.5)
    fig = training.fig_s8_actions_by_tip({"tip1": s})
    bias_note, cond_note = (fig.axes[k].texts[0].get_text() for k in (0, 1))
    assert "all 200 mean actions" in bias_note and "maximum of" in bias_note and "5–15 mV" in bias_note
    assert "one value" in cond_note and "maximum" not in cond_note


def test_training_spreads_stay_inside_the_data_range():
    rng = np.random.default_rng(1)
    eps = make_episodes().assign(error_nm=rng.exponential(0.05, 300), bias_mV=np.minimum(15.0, rng.normal(14.5, 1, 300)))
    for fig, col in ((training.fig2ab_training_curves(eps, window=30), 2), (training.fig_s6_bias_conductance(eps, 30), 0)):
        band = fig.axes[col].collections[0].get_paths()[0].vertices[:, 1]
        assert band.min() >= 0.0 and band.max() <= (15.0 if col == 0 else eps["error_nm"].max()) + 1e-12


def test_success_panel_names_the_best_and_the_last_window():
    eps = make_episodes(300).assign(success=lambda d: (d["episode"] >= 60) & (d["episode"] < 250))
    note = " ".join(t.get_text() for t in training.fig2ab_training_curves(eps, window=40).axes[1].texts)
    assert "best 40: 100 %" in note and "last 40: 0 %" in note and "fell" in note


def test_fig_s1s2_marks_the_worst_window_after_learning():
    from atomlib.agent import learnt_stability

    eps = make_episodes().assign(tip="tip1")
    eps.loc[230:249, "success"] = False  # a late fall
    learnt = learnt_stability(eps["success"].tolist(), 10, 0.95)
    fig = training.fig_s1s2_co_training(eps, "co_highbias", window=10, learnt=learnt)
    ax = fig.axes[1]
    notes = [t.get_text() for t in ax.texts]
    assert any("worst 10 0 % (episodes 230–239)" in t and "episode 70" in t for t in notes), notes
    worst = [c for c in ax.collections if c.get_label().startswith("worst 10 episodes")]
    assert len(worst) == 1 and worst[0].get_segments()[0][0].tolist() == [230.0, 0.0]
    # the figure's one legend names the worst-window bar beside the curves' entries
    assert len(fig.legends) == 1
    entries = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any(e.startswith("worst 10 episodes") for e in entries) and len(entries) > 1, entries
    plain = training.fig_s1s2_co_training(eps, "co_highbias", window=10)
    assert not any("after reaching" in t.get_text() for t in plain.axes[1].texts)
