"""Training: the curves of Fig. 2a,b, S1, S2 and S6, the error histogram of Fig. 2c, the actions of Fig. S5
and S8, the tip-change scans of Fig. S7."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from atomlib import analysis
from atomlib.analysis import require_columns
from atomlib.figures import style
from atomlib.figures.scan_image import scan_image_pm
from atomlib.lattice import (
    A_AG111_NM,
    integrated_p_nearest,
    p_nearest_given_error,
    success_threshold_nm,
)
from atomlib.sim.presets import get_species


@style.paper_style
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
    fig, ax = plt.subplots(figsize=(3.6, 3.3), constrained_layout=True)
    if e.size:
        ax.hist(e, bins=np.linspace(0, thr * 1.05, 22), density=True, color="0.75",
                label=f"errors (n={e.size}, mean {e.mean():.3f} nm)")
    else:
        ax.text(0.5, 0.5, "no successful episode to histogram", transform=ax.transAxes, ha="center")
    ax2 = ax.twinx()
    for kinds, c in (("fcc", style.COLORS["fcc"]), ("fcc+hcp", style.COLORS["fcc+hcp"])):
        p = f"{100 * integrated_p_nearest(e, kinds, a):.0f} %" if e.size else "n/a"
        ax2.plot(eps, p_nearest_given_error(eps, kinds, a), c=c, label=f"P(nearest | ε), {kinds}: {p}")
    ax.set_xlabel("error ε (nm)")
    ax.set_ylabel("density (1/nm)")
    ax2.set_ylabel("P(nearest | ε)")
    ax2.set_ylim(0, 1.05)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    style.panel_label(ax, "c")
    style.legend_outside(ax, h1 + h2, l1 + l2)
    return fig


_TRAINING_PANELS = (("return", "episode reward"), ("success", "success rate (%)"), ("error_nm", "error (nm)"),
                    ("length", "episode length\n(manipulations)"))
"""The four panels of Fig. 2a,b (and S1, S2): an :func:`atomlib.analysis.episode_table` column and its label."""

_PANEL_LETTERS = {"return": "a", "error_nm": "b"}
"""The paper's letters: (a) reward and success rate, (b) error and episode length."""


def _success_band(mean: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """The 68 % Wilson interval of a trailing rolling success rate (``mean`` over min(k, ``window``) episodes):
    a binomial spread that stays within 0-1, where the percentiles of 0/1 outcomes would be 0 or 1."""
    n = np.minimum(np.arange(1, len(mean) + 1), int(window)).astype(float)
    z2 = 1.0
    centre = (mean + z2 / (2 * n)) / (1 + z2 / n)
    half = np.sqrt(mean * (1 - mean) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, 0.0, 1.0)


def _success_note(ax, e: pd.DataFrame, window: int) -> None:
    """Mark the best ``window`` episodes on a success panel and say the rate there and over the last ``window``
    episodes: when training collapses at the end, the last value is not the run's result, and the figure says so."""
    if len(e) < window:
        return
    best = analysis.best_window(e, window)
    final = 100 * float(e["success"].astype(float).to_numpy()[-window:].mean())
    best_rate = 100 * float(best["success"].mean())
    b0, b1 = int(best["episode"].iloc[0]), int(best["episode"].iloc[-1])
    ax.hlines(best_rate, b0, b1, color=style.OKABE_ITO["green"], lw=3, zorder=5, label=f"best {window} episodes")
    note = f"best {window}: {best_rate:.0f} % (episodes {b0}–{b1}); last {window}: {final:.0f} %"
    if best_rate - final >= 10:
        note += " — success fell at the end of the run"
    ax.text(0.01, 0.04, note, transform=ax.transAxes, fontsize=6.5, va="bottom",
            bbox={"facecolor": "w", "alpha": 0.85, "lw": 0, "pad": 1.5})


def _rolling_panels(episodes: pd.DataFrame, panels, window: int, tip_changes=None, title: str | None = None,
                    limits=None) -> plt.Figure:
    """Stacked panels of the rolling mean (line) and spread (shaded) of ``episodes`` columns against the episode,
    with dashed lines and an arrow labelled with the new tip at each tip change after the first episode.

    The spread is the 16th-84th percentile of the episodes in the window (mean ± std for normal data, but never
    outside the data's range: an error below 0 nm, an action past its maximum); for the success rate the 68 %
    Wilson interval. ``panels`` is a sequence of (column, y label); ``tip_changes`` a list of (episode, tip)
    (default: from the ``tip`` column with :func:`atomlib.analysis.tip_changes`); ``limits`` maps a column to
    its (low, high) range, drawn as dotted lines.
    """

    require_columns(episodes, ["episode", *(c for c, _ in panels), *(["tip"] if tip_changes is None else [])],
                    "episodes")
    if len(episodes) == 0:
        raise ValueError("episodes is empty: no episode to draw")
    e = episodes.sort_values("episode", kind="stable")
    x = e["episode"].to_numpy()
    changes = analysis.tip_changes(e) if tip_changes is None else [(int(k), str(t)) for k, t in tip_changes]
    changes = [(k, t) for k, t in changes if k > x[0]]
    fig, axes = plt.subplots(len(panels), 1, figsize=(style.PAPER_WIDTH_IN * 0.75, 1.45 * len(panels) + 0.9),
                             sharex=True, constrained_layout=True, squeeze=False)
    axes = axes[:, 0]
    for ax, (col, label) in zip(axes, panels):
        v = e[col].astype(float).to_numpy()
        mean, _ = analysis.rolling_stats(v, window)
        scale = 100.0 if col == "success" else 1.0
        lo, hi = _success_band(mean, window) if col == "success" else style.rolling_band(v, window)
        ax.fill_between(x, scale * lo, scale * hi, color=style.COLORS["spread"], alpha=0.45, lw=0,
                        label="16th–84th percentile in the window\n(success rate: 68 % binomial interval)")
        ax.plot(x, scale * mean, color=style.COLORS["mean"], label=f"rolling mean ({window} episodes)")
        ax.set_ylabel(label)
        if col == "success":
            ax.set_ylim(-3, 103)
            _success_note(ax, e, window)
        if col == "error_nm":
            ax.axhline(success_threshold_nm(), color="k", ls=":", lw=0.8, label="success threshold a/√3")
            ax.set_ylim(bottom=0)
        for bound in (limits or {}).get(col, ()):
            ax.axhline(bound, color=style.COLORS["limit"], ls=":", lw=0.8, label="action range")
        for k, _ in changes:
            ax.axvline(k, color="0.4", ls="--", lw=0.8)
        if col in _PANEL_LETTERS and panels is _TRAINING_PANELS:
            style.panel_label(ax, _PANEL_LETTERS[col])
    for k, tip in changes:
        axes[0].annotate(tip, xy=(k, 1.0), xycoords=("data", "axes fraction"), xytext=(0, 14),
                         textcoords="offset points", ha="center", fontsize=7, annotation_clip=False,
                         arrowprops={"arrowstyle": "->", "color": "k"})
    _figure_legend(fig)
    axes[-1].set_xlabel("episode")
    if title:
        fig.suptitle(title)
    return fig


def _figure_legend(fig: plt.Figure) -> None:
    """One legend below the panels for every labelled artist of every panel (each label once), replacing the
    figure's legend where it has one: an artist added after the panels are drawn gets its entry too."""
    for old in list(fig.legends):
        old.remove()
    handles = {}
    for ax in fig.axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    fig.legend(list(handles.values()), list(handles), loc="outside lower center", ncol=3, frameon=False)


@style.paper_style
def fig2ab_training_curves(episodes: pd.DataFrame, window: int = 100, tip_changes=None) -> plt.Figure:
    """Fig. 2a,b: rolling mean ± std over ``window`` episodes of reward, success rate, error and episode length,
    with arrows at the tip changes (labelled with the new tip).

    ``episodes`` is an :func:`atomlib.analysis.episode_table`; ``tip_changes`` a list of (episode, tip), by
    default computed from its ``tip`` column (the first episode is not marked). The error panel shows the success
    threshold a/√3 as a dotted line (as does every ``error_nm`` panel of these training figures).
    """
    return _rolling_panels(episodes, _TRAINING_PANELS, window, tip_changes)


@style.paper_style
def fig_s1s2_co_training(episodes: pd.DataFrame, regime: str, window: int = 100, tip_changes=None,
                         learnt: dict | None = None) -> plt.Figure:
    """Fig. S1/S2: Co/Ag(111) training curves (as Fig. 2a,b) for one regime preset (``co_close``,
    ``co_highbias``), titled with the regime and its bias and conductance ranges; ``tip_changes`` as there.

    ``learnt`` (:func:`atomlib.agent.learnt_stability` of these episodes) marks, on the success panel, the worst
    ``window`` episodes after the success first reached its ``reach`` and says their rate: a run that fell after
    learning shows it, and one that did not says so."""

    sp = get_species(regime)
    (vlo, vhi), (glo, ghi) = sp.bias_mV, sp.conductance_uA_per_V
    # The high-bias regime reads better in V and nA/V (the paper's 1.5-3 V, 8-24 nA/V).
    bias = f"{vlo / 1000:g}–{vhi / 1000:g} V" if vlo >= 1000 else f"{vlo:g}–{vhi:g} mV"
    cond = f"{glo:g}–{ghi:g} µA/V" if glo >= 1 else f"{1000 * glo:g}–{1000 * ghi:g} nA/V"
    fig = _rolling_panels(episodes, _TRAINING_PANELS, window, tip_changes,
                          title=f"{sp.label}: bias {bias}, conductance {cond}")
    if learnt is not None and learnt.get("worst_after") is not None:
        ax = fig.axes[[c for c, _ in _TRAINING_PANELS].index("success")]
        first = int(episodes["episode"].min())
        end = first + int(learnt["worst_after_episode"])
        rate = 100 * float(learnt["worst_after"])
        ax.hlines(rate, end - int(learnt["window"]), end - 1, color=style.OKABE_ITO["vermillion"], lw=3, zorder=5,
                  label=f"worst {learnt['window']} episodes after reaching {100 * learnt['reach']:.0f} %")
        ax.text(0.01, 0.17, f"after reaching {100 * learnt['reach']:.0f} % (episode {first + learnt['reached_episode']}):"
                f" worst {learnt['window']} {rate:.0f} % (episodes {end - learnt['window']}–{end - 1})",
                transform=ax.transAxes, fontsize=6.5, va="bottom",
                bbox={"facecolor": "w", "alpha": 0.85, "lw": 0, "pad": 1.5})
        _figure_legend(fig)
    return fig


@style.paper_style
def fig_s6_bias_conductance(episodes: pd.DataFrame, window: int = 100, tip_changes=None,
                            species: str = "ag") -> plt.Figure:
    """Fig. S6: rolling mean and spread over ``window`` episodes of the episodes' mean bias and conductance, with
    the tip changes marked and the action range of ``species`` dotted (``episodes`` as for
    :func:`fig2ab_training_curves`)."""
    sp = get_species(species)
    return _rolling_panels(episodes, (("bias_mV", "bias (mV)"), ("conductance_uA_per_V", "conductance (µA/V)")),
                           window, tip_changes,
                           limits={"bias_mV": sp.bias_mV, "conductance_uA_per_V": sp.conductance_uA_per_V})


_ACTION_LABELS = {"start_x_nm": "x_start (nm)", "start_y_nm": "y_start (nm)", "end_x_nm": "x_end (nm)",
                  "end_y_nm": "y_end (nm)", "bias_mV": "bias (mV)", "conductance_uA_per_V": "conductance (µA/V)"}


def _end_vs_target(ax, samples: pd.DataFrame, axis: str, fit) -> None:
    """x_end (or y_end) vs x_target: stochastic and mean actions, and the fitted line with its equation."""
    t = samples[f"target_{axis}_nm"].to_numpy(float)
    mean = samples[f"mean_end_{axis}_nm"].to_numpy(float)
    fit = fit or analysis.fit_linear(t, mean)
    # the stochastic actions scatter around the mean ones: drawn over them, half transparent, in another hue
    ax.scatter(t, mean, s=2, c=style.COLORS["mean"], lw=0, label="mean action", zorder=2)
    ax.scatter(t, samples[f"sto_end_{axis}_nm"], s=5, c=style.OKABE_ITO["orange"], alpha=0.45, lw=0,
               label="stochastic action", zorder=3)
    g = np.array([t.min(), t.max()])
    sign = "+" if fit["intercept"] >= 0 else "−"
    ax.plot(g, fit["slope"] * g + fit["intercept"], "-", color=style.COLORS["fit"], lw=1.0, zorder=4,
            label=f"fit to the mean: {axis}_end = {fit['slope']:.2f} {axis}_target {sign} "
                  f"{abs(fit['intercept']):.2f} nm")
    ax.set_xlabel(f"{axis}_target (nm)")
    ax.set_ylabel(f"{axis}_end (nm)")
    style.legend_outside(ax, markerscale=2.5, fontsize=6.5)


@style.paper_style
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
    fig = plt.figure(figsize=(style.PAPER_WIDTH_IN * 1.5, 4.6), constrained_layout=True)
    gs = fig.add_gridspec(2, 4, width_ratios=[1, 1, 1, 1.5])
    tx, ty = samples["target_x_nm"], samples["target_y_nm"]
    for i, f in enumerate(fields):
        ax = fig.add_subplot(gs[i // 3, i % 3])
        sc = ax.scatter(tx, ty, c=samples[f"mean_{f}"], s=3, lw=0, cmap=style.SEQUENTIAL_CMAP)
        fig.colorbar(sc, ax=ax, shrink=0.9, label=_ACTION_LABELS[f])
        ax.set_aspect("equal")
        if i == 0:
            style.panel_label(ax, "a", f"mean {_ACTION_LABELS[f]}")
        else:
            ax.set_title(f"mean {_ACTION_LABELS[f]}")
        if i % 3 == 0:
            ax.set_ylabel("y_target (nm)")
        if i // 3 == 1:
            ax.set_xlabel("x_target (nm)")
    for row, (axis, fit) in enumerate((("x", fit_x), ("y", fit_y))):
        ax = fig.add_subplot(gs[row, 3])
        style.panel_label(ax, "bc"[row])
        _end_vs_target(ax, samples, axis, fit)
    return fig


def _saturation_note(v: np.ndarray, lo: float, hi: float, unit: str) -> str | None:
    """Why a histogram of ``v`` is one bar: all values within 1 % of the action range ``lo``-``hi`` of one
    value (at its maximum, its minimum, or inside); ``None`` when the values spread over more than that."""
    span = hi - lo
    if np.ptp(v) > 0.01 * span:
        return None
    m = float(np.mean(v))
    where = ("the maximum of" if hi - m <= 0.01 * span else "the minimum of" if m - lo <= 0.01 * span
             else "one value in")
    if where == "one value in":
        return f"all {v.size} mean actions\nat {m:.3g} {unit}, one value\nin the action range\n{lo:g}–{hi:g} {unit}"
    return (f"all {v.size} mean actions\nat {m:.3g} {unit}: {where}\nthe action range {lo:g}–{hi:g} {unit}"
            f"\n(the policy's mean\nis saturated)")


@style.paper_style
def fig_s8_actions_by_tip(samples_by_tip: dict[str, pd.DataFrame], species: str = "ag") -> plt.Figure:
    """Fig. S8: the mean actions of the agents continually trained under each tip condition.

    One row per tip (``samples_by_tip``: tip label → :func:`atomlib.analysis.agent_action_samples` table): the
    distributions of the mean bias and conductance over the action range of ``species`` (its bounds dotted; a
    distribution that is a single bar says why: the policy's mean sits at one value, e.g. the range's maximum),
    and the tip end's overshoot along the target direction against the target distance (the baseline's constant
    0.1 nm dotted).
    """
    if not samples_by_tip:
        raise ValueError("samples_by_tip is empty: give at least one tip's action samples")
    for tip, s in samples_by_tip.items():
        require_columns(s, ("target_x_nm", "target_y_nm", "mean_bias_mV", "mean_conductance_uA_per_V",
                            "mean_end_x_nm", "mean_end_y_nm"), f"samples_by_tip[{tip!r}]")
    sp = get_species(species)
    tips = list(samples_by_tip)
    cols = (("mean_bias_mV", "bias (mV)", "mV", sp.bias_mV),
            ("mean_conductance_uA_per_V", "conductance (µA/V)", "µA/V", sp.conductance_uA_per_V))
    edges = {}
    for c, _, _, (lo, hi) in cols:
        v = np.concatenate([samples_by_tip[t][c].to_numpy(float) for t in tips])
        pad = 0.04 * (hi - lo)
        edges[c] = np.linspace(min(lo, v.min()) - pad, max(hi, v.max()) + pad, 41)
    fig, axes = plt.subplots(len(tips), 3, figsize=(style.PAPER_WIDTH_IN, 1.7 * len(tips) + 0.7),
                             constrained_layout=True, squeeze=False, sharex="col")
    for row, tip in enumerate(tips):
        s = samples_by_tip[tip]
        color = style.CYCLE[row % len(style.CYCLE)]
        for k, (c, label, unit, (lo, hi)) in enumerate(cols):
            ax, v = axes[row, k], s[c].to_numpy(float)
            ax.hist(v, bins=edges[c], color=color)
            for bound in (lo, hi):
                ax.axvline(bound, color=style.COLORS["limit"], ls=":", lw=0.8)
            note = _saturation_note(v, lo, hi, unit)
            ax.text(0.03, 0.95, note or f"mean {v.mean():.3g} {unit}", transform=ax.transAxes, va="top",
                    fontsize=6.5)
            ax.set_ylabel(f"{tip}\ncount" if k == 0 else "count")
            axes[-1, k].set_xlabel(f"mean {label} (dotted: action range)")
        dist = np.hypot(s["target_x_nm"], s["target_y_nm"])
        axes[row, 2].scatter(dist, analysis.tip_end_overshoot(s), s=2, lw=0, c=color)
        axes[row, 2].axhline(0.1, color="k", ls=":", lw=1, label="baseline (0.1 nm)")
        axes[row, 2].set_ylabel("tip end past target (nm)")
    style.legend_outside(axes[0, 2])
    axes[-1, 2].set_xlabel("target distance (nm)")
    fig.suptitle("Mean actions per tip condition")
    return fig


@style.paper_style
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
            ax.set_title(f"{label}: {when} ({scan.bias_mV:g} mV)")
            ax.set_xlabel("x (nm)")
        axes[row, 0].set_ylabel("y (nm)")
        fig.colorbar(im, ax=list(axes[row]), label="apparent height (pm)", shrink=0.9)
    return fig
