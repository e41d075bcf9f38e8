"""Training: the curves of Fig. 2a,b, S1, S2 and S6, the error histogram of Fig. 2c, the actions of Fig. S5
and S8, the tip-change scans of Fig. S7."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from atomlib import analysis
from atomlib.analysis import require_columns
from atomlib.figures.scan_image import scan_image_pm
from atomlib.lattice import (
    A_AG111_NM,
    integrated_p_nearest,
    p_nearest_given_error,
    success_threshold_nm,
)
from atomlib.sim.presets import get_species


def fig2c_error_histogram(errors_nm, a_nm: float | None = None) -> plt.Figure:
    """Fig. 2c: error histogram (e.g. of the best 100 consecutive episodes) with P(nearest | ε) for fcc-only and
    fcc+hcp, and the two integrated probabilities in the legend.

    No errors (a short run without a successful episode) draws the two curves alone and says so; non-finite
    errors raise ``ValueError``."""

    a = a_nm or A_AG111_NM
    e = np.asarray(errors_nm, dtype=float).ravel()
    if not np.all(np.isfinite(e)):
        raise ValueError(f"fig2c_error_histogram: {int(np.sum(~np.isfinite(e)))} errors are not finite")
    thr = success_threshold_nm(a)
    eps = np.linspace(0, thr * 1.05, 400)
    fig, ax = plt.subplots(figsize=(4.6, 3.4), constrained_layout=True)
    if e.size:
        ax.hist(e, bins=np.linspace(0, thr * 1.05, 22), density=True, color="0.7",
                label=f"errors (n={e.size}, mean {e.mean():.3f} nm)")
    else:
        ax.set_title("no successful episode to histogram", fontsize=9)
    ax2 = ax.twinx()
    for kinds, c in (("fcc", "tab:blue"), ("fcc+hcp", "tab:red")):
        p = f"{100 * integrated_p_nearest(e, kinds, a):.0f} %" if e.size else "n/a"
        ax2.plot(eps, p_nearest_given_error(eps, kinds, a), c=c, label=f"P(nearest | ε), {kinds}: {p}")
    ax.set_xlabel("error ε (nm)")
    ax.set_ylabel("density (1/nm)")
    ax2.set_ylabel("P(nearest | ε)")
    ax2.set_ylim(0, 1.05)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper left")
    return fig


_TRAINING_PANELS = (("return", "episode reward"), ("success", "success rate"), ("error_nm", "error (nm)"),
                    ("length", "episode length"))
"""The four panels of Fig. 2a,b (and S1, S2): an :func:`atomlib.analysis.episode_table` column and its label."""


def _rolling_panels(episodes: pd.DataFrame, panels, window: int, tip_changes=None, title: str | None = None
                    ) -> plt.Figure:
    """Stacked panels of the rolling mean (line) ± std (shaded) of ``episodes`` columns against the episode, with
    dashed lines and an arrow labelled with the new tip at each tip change after the first episode.

    ``panels`` is a sequence of (column, y label); ``tip_changes`` a list of (episode, tip) (default: from the
    ``tip`` column with :func:`atomlib.analysis.tip_changes`).
    """

    require_columns(episodes, ["episode", *(c for c, _ in panels), *(["tip"] if tip_changes is None else [])],
                    "episodes")
    if len(episodes) == 0:
        raise ValueError("episodes is empty: no episode to draw")
    e = episodes.sort_values("episode", kind="stable")
    x = e["episode"].to_numpy()
    changes = analysis.tip_changes(e) if tip_changes is None else [(int(k), str(t)) for k, t in tip_changes]
    changes = [(k, t) for k, t in changes if k > x[0]]
    fig, axes = plt.subplots(len(panels), 1, figsize=(6.0, 1.7 * len(panels) + 0.6), sharex=True,
                             constrained_layout=True, squeeze=False)
    axes = axes[:, 0]
    for ax, (col, label) in zip(axes, panels):
        mean, std = analysis.rolling_stats(e[col].astype(float).to_numpy(), window)
        ax.plot(x, mean, lw=1.2, color="C0", label=f"rolling mean ({window} episodes)")
        lo, hi = mean - std, mean + std
        if col == "success":  # a rate: the band stops at its bounds
            lo, hi = np.clip(lo, 0.0, 1.0), np.clip(hi, 0.0, 1.0)
        ax.fill_between(x, lo, hi, color="C0", alpha=0.25, lw=0, label="± std")
        ax.set_ylabel(label)
        if col == "error_nm":
            ax.axhline(success_threshold_nm(), color="k", ls=":", lw=0.8, label="a/√3")
        for k, _ in changes:
            ax.axvline(k, color="0.4", ls="--", lw=0.8)
    for k, tip in changes:
        axes[0].annotate(tip, xy=(k, 1.0), xycoords=("data", "axes fraction"), xytext=(0, 16),
                         textcoords="offset points", ha="center", fontsize=8, annotation_clip=False,
                         arrowprops={"arrowstyle": "->", "color": "k"})
    axes[0].legend(fontsize=7, loc="lower right")
    axes[-1].set_xlabel("episode")
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def fig2ab_training_curves(episodes: pd.DataFrame, window: int = 100, tip_changes=None) -> plt.Figure:
    """Fig. 2a,b: rolling mean ± std over ``window`` episodes of reward, success rate, error and episode length,
    with arrows at the tip changes (labelled with the new tip).

    ``episodes`` is an :func:`atomlib.analysis.episode_table`; ``tip_changes`` a list of (episode, tip), by
    default computed from its ``tip`` column (the first episode is not marked). The error panel shows the success
    threshold a/√3 as a dotted line (as does every ``error_nm`` panel of these training figures).
    """
    return _rolling_panels(episodes, _TRAINING_PANELS, window, tip_changes)


def fig_s1s2_co_training(episodes: pd.DataFrame, regime: str, window: int = 100, tip_changes=None) -> plt.Figure:
    """Fig. S1/S2: Co/Ag(111) training curves (as Fig. 2a,b) for one regime preset (``co_close``,
    ``co_highbias``), titled with the regime and its bias and conductance ranges; ``tip_changes`` as there."""

    sp = get_species(regime)
    (vlo, vhi), (glo, ghi) = sp.bias_mV, sp.conductance_uA_per_V
    # The high-bias regime reads better in V and nA/V (the paper's 1.5-3 V, 8-24 nA/V).
    bias = f"{vlo / 1000:g}–{vhi / 1000:g} V" if vlo >= 1000 else f"{vlo:g}–{vhi:g} mV"
    cond = f"{glo:g}–{ghi:g} µA/V" if glo >= 1 else f"{1000 * glo:g}–{1000 * ghi:g} nA/V"
    return _rolling_panels(episodes, _TRAINING_PANELS, window, tip_changes,
                           title=f"{sp.label}: bias {bias}, conductance {cond}")


def fig_s6_bias_conductance(episodes: pd.DataFrame, window: int = 100, tip_changes=None) -> plt.Figure:
    """Fig. S6: rolling mean ± std over ``window`` episodes of the episodes' mean bias and conductance, with the tip
    changes marked (``episodes`` as for :func:`fig2ab_training_curves`)."""
    return _rolling_panels(episodes, (("bias_mV", "bias (mV)"), ("conductance_uA_per_V", "conductance (µA/V)")),
                           window, tip_changes)


_ACTION_LABELS = {"start_x_nm": "x_start (nm)", "start_y_nm": "y_start (nm)", "end_x_nm": "x_end (nm)",
                  "end_y_nm": "y_end (nm)", "bias_mV": "bias (mV)", "conductance_uA_per_V": "conductance (µA/V)"}


def _end_vs_target(ax, samples: pd.DataFrame, axis: str, fit) -> None:
    """x_end (or y_end) vs x_target: stochastic and mean actions, and the fitted line with its equation."""
    t = samples[f"target_{axis}_nm"].to_numpy(float)
    mean = samples[f"mean_end_{axis}_nm"].to_numpy(float)
    fit = fit or analysis.fit_linear(t, mean)
    ax.scatter(t, samples[f"sto_end_{axis}_nm"], s=3, c="0.65", alpha=0.6, label="stochastic")
    ax.scatter(t, mean, s=3, c="tab:blue", label="mean")
    g = np.array([t.min(), t.max()])
    sign = "+" if fit["intercept"] >= 0 else "−"
    ax.plot(g, fit["slope"] * g + fit["intercept"], "k-", lw=1.2,
            label=f"{axis}_end = {fit['slope']:.2f} {axis}_target {sign} {abs(fit['intercept']):.2f}")
    ax.set_xlabel(f"{axis}_target (nm)")
    ax.set_ylabel(f"{axis}_end (nm)")
    ax.legend(fontsize=7, loc="upper left", markerscale=3)


def fig_s5_agent_actions(samples: pd.DataFrame, fit_x=None, fit_y=None) -> plt.Figure:
    """Fig. S5: a trained agent's actions for random targets, adatom at (0, 0).

    (a) the six mean actions against the target position (scatter coloured by value); (b) x_end vs x_target and
    (c) y_end vs y_target for the mean and the stochastic actions, with the linear fit (paper: x_end =
    1.02 x_target + 0.08). ``samples`` is an :func:`atomlib.analysis.agent_action_samples` table; ``fit_x`` /
    ``fit_y`` are ``{"slope", "intercept"}`` dicts, fitted to the mean actions when not given.
    """
    fields = list(analysis.ACTION_FIELDS)
    require_columns(samples, ["target_x_nm", "target_y_nm", *(f"{p}{f}" for p in ("mean_", "sto_") for f in fields)],
                    "samples")
    fig = plt.figure(figsize=(13.0, 5.6), constrained_layout=True)
    gs = fig.add_gridspec(2, 4, width_ratios=[1, 1, 1, 1.5])
    tx, ty = samples["target_x_nm"], samples["target_y_nm"]
    for i, f in enumerate(fields):
        ax = fig.add_subplot(gs[i // 3, i % 3])
        sc = ax.scatter(tx, ty, c=samples[f"mean_{f}"], s=4, cmap="viridis")
        fig.colorbar(sc, ax=ax, shrink=0.9).ax.tick_params(labelsize=7)
        ax.set_aspect("equal")
        ax.set_title(f"{'(a) ' if i == 0 else ''}mean {_ACTION_LABELS[f]}", fontsize=9)
        ax.tick_params(labelsize=7)
        if i % 3 == 0:
            ax.set_ylabel("y_target (nm)")
        if i // 3 == 1:
            ax.set_xlabel("x_target (nm)")
    for row, (axis, fit) in enumerate((("x", fit_x), ("y", fit_y))):
        ax = fig.add_subplot(gs[row, 3])
        _end_vs_target(ax, samples, axis, fit)
        ax.set_title(f"({'bc'[row]})", fontsize=9, loc="left")
    return fig


def fig_s8_actions_by_tip(samples_by_tip: dict[str, pd.DataFrame]) -> plt.Figure:
    """Fig. S8: the mean actions of the agents continually trained under each tip condition.

    One row per tip (``samples_by_tip``: tip label → :func:`atomlib.analysis.agent_action_samples` table): the
    distributions of the mean bias and conductance (shared bins per column, means in the legend), and the tip
    end's overshoot along the target direction against the target distance (the baseline's constant 0.1 nm
    dotted).
    """
    if not samples_by_tip:
        raise ValueError("samples_by_tip is empty: give at least one tip's action samples")
    for tip, s in samples_by_tip.items():
        require_columns(s, ("target_x_nm", "target_y_nm", "mean_bias_mV", "mean_conductance_uA_per_V",
                            "mean_end_x_nm", "mean_end_y_nm"), f"samples_by_tip[{tip!r}]")
    tips = list(samples_by_tip)
    cols = (("mean_bias_mV", "bias (mV)"), ("mean_conductance_uA_per_V", "conductance (µA/V)"))
    edges = {c: np.histogram_bin_edges(np.concatenate([samples_by_tip[t][c].to_numpy(float) for t in tips]), 25)
             for c, _ in cols}
    fig, axes = plt.subplots(len(tips), 3, figsize=(10.0, 2.3 * len(tips) + 0.5), constrained_layout=True,
                             squeeze=False, sharex="col")
    for row, tip in enumerate(tips):
        s = samples_by_tip[tip]
        for k, (c, label) in enumerate(cols):
            v = s[c].to_numpy(float)
            axes[row, k].hist(v, bins=edges[c], color=f"C{row}", label=f"mean {v.mean():.3g}")
            axes[row, k].legend(fontsize=7, loc="upper left")
            axes[row, k].set_ylabel(f"{tip}\ncount" if k == 0 else "count")
            axes[-1, k].set_xlabel(label)
        dist = np.hypot(s["target_x_nm"], s["target_y_nm"])
        axes[row, 2].scatter(dist, analysis.tip_end_overshoot(s), s=3, c=f"C{row}")
        axes[row, 2].axhline(0.1, color="k", ls=":", lw=1, label="baseline (0.1 nm)")
        axes[row, 2].legend(fontsize=7, loc="upper left")
        axes[row, 2].set_ylabel("tip end past target (nm)")
    axes[-1, 2].set_xlabel("target distance (nm)")
    axes[0, 1].set_title("Mean actions per tip condition", fontsize=10)
    return fig


def fig_s7_tip_change_scans(pairs) -> plt.Figure:
    """Fig. S7: the scans before and after each tip change, side by side with one colour scale per pair (pm).

    ``pairs`` is a sequence of ``(label, scan_before, scan_after)`` with :class:`~atomlib.instrument.Scan`
    scans; the images are levelled as in :func:`fig1c_scan`.
    """
    pairs = list(pairs)
    if not pairs or any(len(p) != 3 for p in pairs):
        raise ValueError("pairs must be a non-empty list of (label, scan_before, scan_after)")
    fig, axes = plt.subplots(len(pairs), 2, figsize=(7.6, 3.4 * len(pairs)), constrained_layout=True,
                             squeeze=False)
    for row, (label, before, after) in enumerate(pairs):
        imgs = [scan_image_pm(s) for s in (before, after)]
        lo, hi = np.percentile(np.concatenate([img.ravel() for img, _ in imgs]), [0.5, 99.9])
        for ax, (img, ext), when, scan in zip(axes[row], imgs, ("before", "after"), (before, after)):
            im = ax.imshow(img, origin="lower", extent=ext, cmap="afmhot", vmin=lo, vmax=hi)
            ax.set_title(f"{label}: {when} ({scan.bias_mV:g} mV)", fontsize=9)
            ax.set_xlabel("x (nm)")
        axes[row, 0].set_ylabel("y (nm)")
        fig.colorbar(im, ax=list(axes[row]), label="apparent height (pm)", shrink=0.9)
    return fig
