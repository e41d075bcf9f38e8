"""One function per paper figure: each takes data and returns a matplotlib Figure (never reads files)."""

from __future__ import annotations

from typing import Any

import matplotlib

matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

PAPER_BASELINE_SUCCESS = {"tip1": 0.92, "tip2": 1.00, "tip3": 0.68}
"""The paper's baseline success per tip condition (Fig. 2d,e)."""


def fig_baseline_success(results: pd.DataFrame) -> plt.Figure:
    """Fig. 2d-style comparison: success per tip condition for each policy, with the paper's baseline marked.

    ``results`` has columns ``tip``, ``policy``, ``success_rate``, ``success_stderr`` (one row per tip, policy and
    seed; seeds are averaged).
    """
    need = {"tip", "policy", "success_rate", "success_stderr"}
    missing = need - set(results.columns)
    if missing:
        raise ValueError(f"results lacks columns {sorted(missing)}")
    agg = results.groupby(["tip", "policy"], sort=True).agg(
        success=("success_rate", "mean"), err=("success_stderr", lambda s: float(np.sqrt(np.sum(np.square(s)))) / len(s))
    ).reset_index()
    tips = sorted(agg["tip"].unique())
    policies = sorted(agg["policy"].unique())
    fig, ax = plt.subplots(figsize=(5.0, 3.4), constrained_layout=True)
    width = 0.8 / max(len(policies), 1)
    x = np.arange(len(tips))
    for k, pol in enumerate(policies):
        sub = agg[agg["policy"] == pol].set_index("tip").reindex(tips)
        ax.bar(x + (k - (len(policies) - 1) / 2) * width, 100 * sub["success"], width, yerr=100 * sub["err"],
               capsize=3, label=pol)
    paper = [100 * PAPER_BASELINE_SUCCESS.get(t, np.nan) for t in tips]
    ax.scatter(x, paper, marker="_", s=600, color="k", zorder=5, label="paper baseline")
    ax.set_xticks(x, tips)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title("Baseline and tuned fixed parameters per tip condition")
    return fig


def save_figure(fig: plt.Figure, stem: str) -> list[str]:
    """Save ``fig`` as ``stem.png`` and ``stem.pdf`` (atomically: temp file, then rename); returns the paths."""
    import os
    from pathlib import Path

    out = []
    for ext in ("png", "pdf"):
        path = Path(f"{stem}.{ext}")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        fig.savefig(tmp, format=ext, dpi=150)
        os.replace(tmp, path)
        out.append(str(path))
    plt.close(fig)
    return out


def write_json_atomic(obj: Any, path: str) -> None:
    """Write JSON to ``path`` through a temporary file and a rename."""
    import json
    import os
    from pathlib import Path

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=float) + "\n")
    os.replace(tmp, p)
