"""The pretrained agent on tips it never saw: success and error against online episodes, and the gap per tip."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from atomlib.analysis import require_columns
from atomlib.figures import style

LABELS = {"finetuned": "pretrained, fine-tuned (0: zero-shot)", "scratch": "atomlib SAC from scratch",
          "sb3": "SB3 SAC + HER from scratch", "tuned": "tuned fixed parameters"}
"""Legend text of each method of :data:`atomlib.pipeline.pretraining.METHODS` drawn as a curve or line."""
_COLOR = {"finetuned": style.OKABE_ITO["blue"], "scratch": style.OKABE_ITO["orange"],
          "sb3": style.OKABE_ITO["green"], "tuned": style.OKABE_ITO["black"], "zero_shot": style.OKABE_ITO["blue"]}


def _over_tips(curve: pd.DataFrame, column: str, scale: float, top: float | None) -> pd.DataFrame:
    """Per method and episode count: the mean over tips of ``column`` (× ``scale``) and the mean ± its standard
    error across tips, kept within [0, ``top``] (a rate never below 0 or above 100 %, an error never below 0)."""
    g = curve.groupby(["method", "episodes"])[column]
    mean, sem = g.mean() * scale, (g.std(ddof=1) / np.sqrt(g.count())).fillna(0.0) * scale
    return pd.DataFrame({"mean": mean, "lo": (mean - sem).clip(lower=0.0),
                         "hi": (mean + sem).clip(upper=top)}).reset_index()


@style.paper_style
def fig_pretrain_unseen_tips(curve: pd.DataFrame, final: pd.DataFrame) -> plt.Figure:
    """(a) success and (b) mean error of the learners' deterministic policies against the online episodes on the
    unseen prior tips (mean over tips, band: ± its standard error across tips), the pretrained agent starting
    from its zero-shot value, with the tuned policy's mean as a line; (c) per tip (unseen prior tips and
    presets) the zero-shot and fine-tuned success minus the tuned policy's, with the issue's bars (−3 and −1
    points) and the worst tip named.

    ``curve``: columns ``tip``, ``method`` (finetuned, scratch, sb3), ``episodes``, ``success_rate``,
    ``mean_error_nm``; ``final``: columns ``tip``, ``method`` (tuned, zero_shot, finetuned, …), ``success_rate``,
    ``mean_error_nm`` (one row per tip and method). A tip named ``prior:K`` counts as unseen.
    """
    require_columns(curve, ("tip", "method", "episodes", "success_rate", "mean_error_nm"), "curve")
    require_columns(final, ("tip", "method", "success_rate", "mean_error_nm"), "final")
    if len(curve) == 0 or len(final) == 0:
        raise ValueError("curve and final must not be empty")
    unseen = curve[curve["tip"].str.startswith("prior:")]
    unseen = unseen if len(unseen) else curve  # no prior tips: the presets' curves
    tuned = final[(final["method"] == "tuned") & final["tip"].isin(unseen["tip"])]
    fig, (axa, axb, axc) = plt.subplots(1, 3, figsize=(style.PAPER_WIDTH_IN, 2.8), constrained_layout=True,
                                        gridspec_kw={"width_ratios": [1, 1, 1.3]})
    n_tips = unseen["tip"].nunique()
    for ax, col, scale, top, ylabel in ((axa, "success_rate", 100.0, 100.0, "success rate (%)"),
                                        (axb, "mean_error_nm", 1.0, None, "mean error (nm)")):
        agg = _over_tips(unseen.dropna(subset=[col]), col, scale, top)
        for m in ("finetuned", "scratch", "sb3"):
            sub = agg[agg["method"] == m].sort_values("episodes")
            if not len(sub):
                continue
            ax.plot(sub["episodes"], sub["mean"], "o-", ms=3, color=_COLOR[m], label=LABELS[m])
            ax.fill_between(sub["episodes"], sub["lo"], sub["hi"], color=_COLOR[m], alpha=0.2, lw=0)
        ref = tuned[col].dropna()
        if len(ref):
            ax.axhline(scale * float(ref.mean()), color=_COLOR["tuned"], ls="--", lw=1, label=LABELS["tuned"])
        ax.set_xlabel("online episodes on the tip")
        ax.set_ylabel(ylabel)
    axa.set_ylim(0, 105)
    axb.set_ylim(bottom=0)
    style.panel_label(axa, "a", f"{n_tips} unseen tip{'s' if n_tips != 1 else ''} (mean ± s.e.)")
    style.panel_label(axb, "b")
    _gap_panel(axc, final)
    fig.legend(*axa.get_legend_handles_labels(), loc="outside upper center", ncol=2, frameon=False)
    return fig


def _gap_panel(ax, final: pd.DataFrame) -> None:
    """(c): success minus the tuned policy's per tip, zero-shot and fine-tuned, the worst zero-shot tip named."""
    wide = final.pivot_table(index="tip", columns="method", values="success_rate", aggfunc="mean")
    tips = sorted(wide.index, key=lambda t: (not t.startswith("prior:"), int(t[6:]) if t.startswith("prior:") else 0, t))
    x = np.arange(len(tips))
    lowest = 0.0
    for m, marker, dx in (("zero_shot", "o", -0.15), ("finetuned", "s", 0.15)):
        if m not in wide or "tuned" not in wide:
            continue
        gap = 100.0 * (wide.loc[tips, m] - wide.loc[tips, "tuned"]).to_numpy(float)
        ax.scatter(x + dx, gap, marker=marker, s=12, color=_COLOR[m], label={"zero_shot": "zero-shot",
                   "finetuned": "fine-tuned"}[m], zorder=3, **({"facecolors": "none"} if m == "zero_shot" else {}))
        if np.isfinite(gap).any():
            lowest = min(lowest, float(np.nanmin(gap)))
            if m == "zero_shot":
                w = int(np.nanargmin(gap))
                ax.annotate(f"worst: {tips[w]}", xy=(x[w] + dx, gap[w]), xytext=(0, -8), textcoords="offset points",
                            ha="center", va="top", fontsize=6)
    ax.axhline(0, color="0.5", lw=0.6)
    for bar, ls in ((-3.0, ":"), (-1.0, "--")):
        ax.axhline(bar, color=style.COLORS["limit"], lw=0.8, ls=ls)
    ax.set_xticks(x, [t.replace("prior:", "") for t in tips], rotation=90, fontsize=5)
    ax.set_xlabel("tip (prior:K as K, then presets)")
    ax.set_ylabel("success − tuned (points)")
    ax.set_ylim(min(-5.0, lowest - 8.0), 5.0)
    style.panel_label(ax, "c", "per tip (lines: −1 and −3 points)")
    style.legend_outside(ax, ncol=2)
