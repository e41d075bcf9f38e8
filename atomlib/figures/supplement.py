"""The reward ablation: Fig. S10."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from atomlib.figures import style


@style.paper_style
def fig_s10_alternative_reward(overshoot_eq1_nm, overshoot_alt_nm, bins: int = 40) -> plt.Figure:
    """Fig. S10: the adatom's signed overshoot along the target direction (> 0: past the target; from
    :func:`atomlib.analysis.overshoot_along_target`) for agents trained with the Eq. 1 reward and with the extra
    term r' ∝ Δx_adatom · x_target, as histograms on shared bins with their means in the legend."""
    sets = []
    for name, v in (("overshoot_eq1_nm", overshoot_eq1_nm), ("overshoot_alt_nm", overshoot_alt_nm)):
        v = np.asarray(v, dtype=float).ravel()
        v = v[np.isfinite(v)]
        if v.size == 0:
            raise ValueError(f"{name} has no finite values")
        sets.append(v)
    edges = np.histogram_bin_edges(np.concatenate(sets), bins)
    fig, ax = plt.subplots(figsize=(3.6, 3.2), constrained_layout=True)
    for v, label, c in zip(sets, ("Eq. 1 reward", "with r' ∝ Δx_adatom·x_target"), (style.COLORS["eq1"], style.COLORS["alt"])):
        ax.hist(v, bins=edges, density=True, histtype="stepfilled", alpha=0.45, color=c,
                label=f"{label}: mean {v.mean():+.3f} nm (n={v.size})")
    ax.axvline(0.0, color="k", ls="--", lw=1)
    ax.set_xlabel("overshoot along the target direction (nm)")
    ax.set_ylabel("density (1/nm)")
    style.legend_outside(ax)
    return fig
