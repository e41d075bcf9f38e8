"""Baseline vs continued RL: Fig. 2d,e, and the baseline's tip path, Fig. 2f."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from atomlib.analysis import require_columns
from atomlib.figures import style

PAPER_BASELINE_SUCCESS = {"tip1": 0.92, "tip2": 1.00, "tip3": 0.68}
"""The paper's baseline success per tip condition (Fig. 2d,e)."""


@style.paper_style
def fig_baseline_success(results: pd.DataFrame) -> plt.Figure:
    """Fig. 2d-style comparison: success per tip condition for each policy, with the paper's baseline marked.

    ``results`` has columns ``tip``, ``policy``, ``success_rate``, ``success_stderr`` (one row per tip, policy and
    seed; seeds are averaged).
    """
    require_columns(results, ("tip", "policy", "success_rate", "success_stderr"), "results")
    agg = results.groupby(["tip", "policy"], sort=True).agg(
        success=("success_rate", "mean"), err=("success_stderr", lambda s: float(np.sqrt(np.sum(np.square(s)))) / len(s))
    ).reset_index()
    fig, ax = plt.subplots(figsize=(5.0, 3.4), constrained_layout=True)
    tips, policies = sorted(agg["tip"].unique()), sorted(agg["policy"].unique())
    _grouped_bars(ax, agg, tips, policies, "success", "err", scale=100)
    _mark_paper_baseline(ax, tips, policies)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title("Fixed parameters per tip condition")
    style.legend_outside(ax, ncol=2)
    return fig


def _bar_offsets(tips, policies) -> tuple[np.ndarray, float, dict[str, np.ndarray]]:
    """Bar centres of a grouped bar chart: group positions, bar width and each policy's x positions."""
    width = 0.8 / max(len(policies), 1)
    x = np.arange(len(tips))
    return x, width, {p: x + (k - (len(policies) - 1) / 2) * width for k, p in enumerate(policies)}


def _grouped_bars(ax, agg: pd.DataFrame, tips, policies, value: str, err: str, scale: float = 1.0) -> None:
    """Bars of ``agg[value]`` (± ``agg[err]``) per tip (groups) and policy (colours); x ticks named by tip."""
    x, width, pos = _bar_offsets(tips, policies)
    for pol in policies:
        sub = agg[agg["policy"] == pol].set_index("tip").reindex(tips)
        ax.bar(pos[pol], scale * sub[value], width, yerr=scale * sub[err], capsize=3, label=pol,
               color=style.CYCLE[policies.index(pol) % len(style.CYCLE)])
    ax.set_xticks(x, tips)


def _mark_paper_baseline(ax, tips, policies) -> None:
    """The paper's baseline success (%) per tip as a black bar-wide tick over the baseline's bars."""
    _, width, pos = _bar_offsets(tips, policies)
    paper = [100 * PAPER_BASELINE_SUCCESS.get(t, np.nan) for t in tips]
    ax.scatter(pos["baseline" if "baseline" in policies else policies[0]], paper, marker="_", s=900 * width,
               color="k", linewidths=2.5, zorder=5, label="paper baseline")


def _policy_order(policies) -> list[str]:
    """The baseline first, then the other policies alphabetically."""
    ps = sorted(set(policies))
    return (["baseline"] if "baseline" in ps else []) + [p for p in ps if p != "baseline"]


@style.paper_style
def fig2de_baseline_vs_rl(results: pd.DataFrame) -> plt.Figure:
    """Fig. 2d,e: success rate (d) and mean error (e) per tip condition for the baseline, the continually trained
    RL agent and any other policy in ``results``.

    ``results`` has columns ``tip``, ``policy``, ``success_rate`` (fraction), ``mean_error_nm``, one row per tip,
    policy and seed: bars are the means over seeds, error bars their std, dots the single seeds. The paper's
    baseline success per tip (:data:`PAPER_BASELINE_SUCCESS`) is a black tick over the baseline's bars.
    """
    require_columns(results, ("tip", "policy", "success_rate", "mean_error_nm"), "results")
    if len(results) == 0:
        raise ValueError("results is empty")
    agg = results.groupby(["tip", "policy"], sort=True).agg(
        success=("success_rate", "mean"), success_std=("success_rate", lambda s: float(np.std(s))),
        error=("mean_error_nm", "mean"), error_std=("mean_error_nm", lambda s: float(np.std(s))),
    ).reset_index()
    tips, policies = sorted(agg["tip"].unique()), _policy_order(agg["policy"])
    _, _, pos = _bar_offsets(tips, policies)
    fig, (axd, axe) = plt.subplots(1, 2, figsize=(style.PAPER_WIDTH_IN, 3.0), constrained_layout=True)
    for ax, value, col, scale in ((axd, "success", "success_rate", 100.0), (axe, "error", "mean_error_nm", 1.0)):
        _grouped_bars(ax, agg, tips, policies, value, f"{value}_std", scale=scale)
        for pol in policies:  # the single seeds
            sub = results[results["policy"] == pol]
            xs = pos[pol][[tips.index(t) for t in sub["tip"]]]
            ax.scatter(xs, scale * sub[col].to_numpy(float), s=8, c="k", alpha=0.6, zorder=4,
                       label="single seeds" if pol == policies[0] else None)
    _mark_paper_baseline(axd, tips, policies)
    axd.set_ylabel("success rate (%)")
    axd.set_ylim(0, 105)
    axe.set_ylabel("mean error (nm)")
    # one legend for both panels, above them: bars reach the top of (d), so no corner of it is free of data
    fig.legend(*axd.get_legend_handles_labels(), loc="outside upper center", ncol=len(policies) + 2, frameon=False)
    style.panel_label(axd, "d")
    style.panel_label(axe, "e")
    return fig


@style.paper_style
def fig2f_baseline_tip_path(tip_end_nm, target_nm=(0.6, 0.3)) -> plt.Figure:
    """Fig. 2f: the baseline's tip path, from the adatom (at the origin) to its tip end ``tip_end_nm`` for the
    target ``target_nm`` (both nm, relative to the adatom; e.g. ``baseline_policy().tip_end_rel_nm(target)``),
    with the extension past the target annotated."""
    t = np.asarray(target_nm, dtype=float)
    end = np.asarray(tip_end_nm, dtype=float)
    if end.shape != (2,) or t.shape != (2,) or not (np.all(np.isfinite(end)) and np.all(np.isfinite(t))):
        raise ValueError(f"tip_end_nm and target_nm must be finite (x, y) pairs, got {tip_end_nm!r}, {target_nm!r}")
    extension_nm = round(float(np.linalg.norm(end) - np.linalg.norm(t)), 9)
    fig, ax = plt.subplots(figsize=(3.4, 3.0), constrained_layout=True)
    path_c, ext_c = style.OKABE_ITO["orange"], style.OKABE_ITO["blue"]
    ax.plot([0, end[0]], [0, end[1]], "-", color=path_c, lw=2, label="tip path", zorder=1)
    ax.annotate("", xy=end, xytext=0.8 * end, arrowprops={"arrowstyle": "->", "color": path_c, "lw": 2})
    ax.scatter([0], [0], s=300, c="0.5", edgecolors="k", zorder=2, label="adatom")
    ax.scatter(*t, marker="x", s=80, c="k", zorder=3, label="target")
    ax.plot([t[0], end[0]], [t[1], end[1]], "-", color=ext_c, lw=3, zorder=1.5, label="extension")
    mid = (t + end) / 2
    normal = np.array([-t[1], t[0]]) / np.linalg.norm(t)
    ax.annotate(f"{extension_nm:g} nm", xy=mid, xytext=mid + 0.12 * normal, ha="center", fontsize=8,
                arrowprops={"arrowstyle": "-", "color": "0.4", "lw": 0.6})
    ax.set_aspect("equal")
    ax.set_xlim(-0.3, max(end[0], t[0]) + 0.3)
    ax.set_ylim(-0.3, max(end[1], t[1]) + 0.3)
    ax.set_xlabel("x (nm)")
    ax.set_ylabel("y (nm)")
    style.legend_outside(ax, where="right")
    style.panel_label(ax, "f", "baseline tip movement")
    return fig
