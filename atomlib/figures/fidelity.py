"""The simulator beside the published data (:mod:`atomlib.fidelity`): one figure of eight panels."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import NullFormatter

from atomlib.fidelity import FidelityResult
from atomlib.traces import MOVED_THRESHOLD_NM, EmpiricalFormula

_COLOURS = {"published": "tab:blue", "simulator": "tab:orange"}
_STYLES = {"moved": "-", "stayed": "--"}


def _by_class(res: FidelityResult, feature: str):
    """(set name, class, values) of one trace feature."""
    for s in res.sets():
        moved = s.table["moved"].to_numpy(bool)
        v = res.features[s.name][feature].to_numpy(float)
        for cls, want in (("moved", True), ("stayed", False)):
            yield s.name, cls, v[moved == want]


def _feature_panel(ax, res: FidelityResult, feature: str, xlabel: str, log: bool = False) -> None:
    allv = np.concatenate([v for _, _, v in _by_class(res, feature)])
    allv = allv[np.isfinite(allv) & ((allv > 0) if log else True)]
    if allv.size == 0:
        ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
        return
    lo, hi = float(allv.min()), float(allv.max())
    hi = hi if hi > lo else lo + 1.0
    edges = np.geomspace(lo, hi, 25) if log and lo > 0 else np.linspace(lo, hi, 25)
    for name, cls, v in _by_class(res, feature):
        v = v[np.isfinite(v)]
        if v.size:
            ax.hist(v, bins=edges, density=True, histtype="step", color=_COLOURS.get(name), ls=_STYLES[cls],
                    label=f"{name}, {cls} (n={v.size})")
    if log:
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())  # labelled minor ticks overlap over one decade
    ax.set_xlabel(xlabel)
    ax.set_ylabel("density")


def fig_fidelity(res: FidelityResult) -> plt.Figure:
    """The published manipulations and their replay on the simulator, side by side.

    Top row: trace length, spike height, the empirical formula's statistic (its default threshold c dotted) for
    moved (solid) and not-moved (dashed) manipulations, and the noise power spectra. Bottom row: the
    movement-distance distribution (0.1 nm moved threshold dotted), success and movement against bias and
    conductance (success solid, moved dashed), and the held-out accuracy of the CNN trained on each set and tested
    on each (TPR/TNR in the cells).
    """
    fig, axes = plt.subplots(2, 4, figsize=(16.0, 7.0), constrained_layout=True)
    _feature_panel(axes[0, 0], res, "samples", "trace length (samples)", log=True)
    _feature_panel(axes[0, 1], res, "spike_height_rel", "spike height (max |I| − median) / median")
    _feature_panel(axes[0, 2], res, "slope_over_std", "max dI/dτ / σ(I)")
    axes[0, 2].axvline(EmpiricalFormula().c, color="k", ls=":", lw=1)
    ax = axes[0, 3]
    freq = res.spectra["frequency"]
    for name, per in res.spectra.items():
        if name == "frequency":
            continue
        for cls, p in per.items():
            if p is not None:
                ax.loglog(freq[1:], p[1:], color=_COLOURS.get(name), ls=_STYLES[cls], label=f"{name}, {cls}")
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("frequency (cycles per sample)")
    ax.set_ylabel("power of I/median − 1 (per cycle/sample)")
    axes[0, 0].legend(fontsize=7)
    if ax.lines:
        ax.legend(fontsize=7)

    ax = axes[1, 0]
    for s in res.sets():
        d = s.table["displacement_nm"].to_numpy(float)
        ax.hist(d, bins=res.distance_edges_nm, density=True, histtype="step", color=_COLOURS.get(s.name),
                label=f"{s.name} (moved {np.mean(d > MOVED_THRESHOLD_NM):.0%} of {d.size})")
    ax.axvline(MOVED_THRESHOLD_NM, color="k", ls=":", lw=1)
    ax.set_xlabel("adatom displacement (nm)")
    ax.set_ylabel("density (1/nm)")
    ax.legend(fontsize=7)

    for ax, col, edges, label in ((axes[1, 1], "bias_mV", res.bias_edges_mV, "bias (mV)"),
                                  (axes[1, 2], "conductance_uA_per_V", res.conductance_edges_uA_per_V,
                                   "conductance (µA/V)")):
        centres = 0.5 * (edges[1:] + edges[:-1])
        which_bins = len(edges) - 2
        for s in res.sets():
            x = s.table[col].to_numpy(float)
            b = np.clip(np.digitize(x, edges[1:-1]), 0, which_bins)
            for flag, ls in (("success", "-"), ("moved", "--")):
                y = s.table[flag].to_numpy(bool)
                rate = np.array([y[b == k].mean() if np.any(b == k) else np.nan for k in range(which_bins + 1)])
                ax.plot(centres, rate, ls=ls, marker="o", ms=3, color=_COLOURS.get(s.name), label=f"{s.name}, {flag}")
        ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel(label)
        ax.set_ylabel("fraction of manipulations")
    axes[1, 1].legend(fontsize=7)

    ax = axes[1, 3]
    names = [s.name for s in res.sets()]
    acc = np.full((2, 2), np.nan)
    for i, tr in enumerate(names):
        for j, te in enumerate(names):
            m = res.cross[f"train_{tr}"][f"test_{te}"]
            acc[i, j] = np.nan if m["accuracy"] is None else m["accuracy"]
            rate = lambda v: "–" if v is None else f"{v:.2f}"
            ax.text(j, i, f"{rate(m['accuracy'])}\nTPR {rate(m['tpr'])}\nTNR {rate(m['tnr'])}\nn={m['n']}",
                    ha="center", va="center", fontsize=8)
    ax.imshow(acc, vmin=0.5, vmax=1.0, cmap="Greens")
    ax.set_xticks([0, 1], [f"test {n}" for n in names])
    ax.set_yticks([0, 1], [f"train {n}" for n in names])
    ax.set_title("CNN held-out accuracy", fontsize=9)
    return fig


def fig_fidelity_skipped(reason: str) -> plt.Figure:
    """The fidelity figure of a run without the published dataset: the reason, so the stage's output exists and
    says why it is empty."""
    fig, ax = plt.subplots(figsize=(6.0, 1.6), constrained_layout=True)
    ax.axis("off")
    ax.text(0.5, 0.5, f"simulator vs published data: skipped\n{reason}", ha="center", va="center", wrap=True,
            fontsize=9, transform=ax.transAxes)
    return fig
