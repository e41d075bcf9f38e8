"""Current traces vs movement: Fig. S3."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from atomlib.traces import validate_trace


def fig_s3_current_traces(
    traces,
    distances_nm,
    *,
    probabilities=None,
    sample_spacing_nm: float | None = 0.001,
    moved_threshold_nm: float = 0.1,
    max_traces: int = 6,
) -> plt.Figure:
    """Fig. S3: tunnelling-current traces recorded during manipulations, with the movement distance d from scans.

    Parameters
    ----------
    traces : sequence of 1-D current traces, A (one per manipulation; drawn in nA).
    distances_nm : adatom displacement between the scans before and after each manipulation, nm.
    probabilities : optional classifier P(moved) per trace, shown beside d.
    sample_spacing_nm : tip travel per sample, nm (the simulator's 0.001 nm); None plots against sample index.
    moved_threshold_nm : d above which a trace is marked "moved" (the classifier's label), nm.
    max_traces : draw at most this many (the first ones), one panel each.
    """

    trs = list(traces)
    d = np.asarray(distances_nm, dtype=float).ravel()
    if len(trs) == 0:
        raise ValueError("fig_s3_current_traces needs at least one trace")
    if d.shape != (len(trs),) or not np.all(np.isfinite(d)) or np.any(d < 0):
        raise ValueError(f"distances_nm must be {len(trs)} finite distances ≥ 0 nm, got {np.round(d, 3).tolist()}")
    p = None if probabilities is None else np.asarray(probabilities, dtype=float).ravel()
    if p is not None and p.shape != d.shape:
        raise ValueError(f"probabilities has {p.size} entries for {len(trs)} traces")
    k = min(len(trs), int(max_traces))
    fig, axes = plt.subplots(k, 1, figsize=(5.5, 1.5 + 1.3 * k), constrained_layout=True, squeeze=False)
    for i in range(k):
        ax = axes[i, 0]
        y = validate_trace(trs[i], min_samples=2) * 1e9
        x = np.arange(len(y)) * sample_spacing_nm if sample_spacing_nm else np.arange(len(y))
        moved = d[i] > moved_threshold_nm
        ax.plot(x, y, lw=0.7, color="C3" if moved else "C0")
        label = f"d = {d[i]:.3f} nm ({'moved' if moved else 'stayed'})"
        if p is not None:
            label += f", P(moved) = {p[i]:.2f}"
        ax.text(0.01, 0.95, label, transform=ax.transAxes, va="top", fontsize=8,
                bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "none"})
        ax.set_ylabel("I (nA)")
    axes[-1, 0].set_xlabel("tip travel (nm)" if sample_spacing_nm else "sample")
    axes[0, 0].set_title("Tunnelling current during manipulation and atom movement")
    return fig
