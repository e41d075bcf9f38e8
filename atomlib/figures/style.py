"""What every figure shares: the paper's look (sizes, a colour-blind-safe palette, panel letters, legends that
stay off the data), saving (PNG + PDF, atomically) and the metrics JSON.

A figure function is decorated with :func:`paper_style`, so every artist it creates uses :data:`RC` whatever the
caller's rcParams; it takes its colours from :data:`COLORS` / :data:`CYCLE` (Okabe & Ito's palette, told apart
with any colour vision deficiency), letters its panels with :func:`panel_label`, and puts legends that would cover
data outside the axes with :func:`legend_outside`.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib import cycler

from atomlib.data.store import atomic_write, write_json

OKABE_ITO = {"black": "#000000", "orange": "#E69F00", "sky": "#56B4E9", "green": "#009E73", "yellow": "#F0E442",
             "blue": "#0072B2", "vermillion": "#D55E00", "purple": "#CC79A7"}
"""Okabe & Ito's eight colours, distinguishable with protanopia, deuteranopia and tritanopia."""

CYCLE = [OKABE_ITO[k] for k in ("blue", "orange", "green", "vermillion", "purple", "sky", "yellow", "black")]
"""The order in which categorical series (policies, tips, sites) take their colours."""

COLORS = {"fcc": OKABE_ITO["blue"], "hcp": OKABE_ITO["vermillion"], "fcc+hcp": OKABE_ITO["vermillion"],
          "top": "0.8", "mean": OKABE_ITO["blue"], "spread": OKABE_ITO["sky"], "sample": "0.55",
          "fit": OKABE_ITO["black"], "marker": OKABE_ITO["sky"], "eq1": OKABE_ITO["blue"],
          "alt": OKABE_ITO["vermillion"], "limit": "0.35"}
"""Colours with a meaning kept across figures (the fcc site is always blue, a fit always black, …)."""

SEQUENTIAL_CMAP = "viridis"
"""Colour map of densities and action values (perceptually uniform, colour-blind safe)."""

TOPOGRAPH_CMAP = "afmhot"
"""Colour map of STM topographs (monotonic in lightness, as STM images are usually shown)."""

RC = {"font.size": 8, "axes.titlesize": 8, "axes.labelsize": 8, "xtick.labelsize": 7, "ytick.labelsize": 7,
      "legend.fontsize": 7, "legend.framealpha": 0.85, "figure.titlesize": 9, "axes.prop_cycle": cycler(color=CYCLE),
      "image.cmap": SEQUENTIAL_CMAP, "lines.linewidth": 1.2, "savefig.dpi": 200}
"""rcParams of every figure: the paper's sizes (a two-column page is ~18 cm: 7 in wide figures at 7-8 pt)."""

PAPER_WIDTH_IN = 7.0
"""Width of a full-page figure, inches (the paper's two columns)."""


def paper_style(func):
    """Decorator: run a figure function with :data:`RC` in force (restored afterwards)."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with plt.rc_context(RC):
            return func(*args, **kwargs)

    return wrapper


def panel_label(ax, letter: str, title: str | None = None) -> None:
    """The paper's panel letter, bold ``(a)``, at the top left of ``ax`` (with an optional title after it)."""
    ax.set_title(f"$\\bf{{({letter})}}$" + (f" {title}" if title else ""), loc="left")


def legend_outside(ax, handles=None, labels=None, ncol: int = 1, where: str = "above", **kw):
    """A legend outside ``ax`` (``above`` the axes or to the ``right``), so that it never covers data.

    Above the axes, the axes' titles (its panel letter) become the legend's title, on top of its entries: an
    axes title and a legend above the axes would otherwise be drawn over each other."""
    if handles is None:
        handles, labels = ax.get_legend_handles_labels()
    if where == "above":
        place = {"loc": "lower left", "bbox_to_anchor": (0.0, 1.01), "ncol": ncol, "borderaxespad": 0.0}
        titles = [ax.get_title(loc) for loc in ("left", "center", "right") if ax.get_title(loc)]
        if titles:
            for loc in ("left", "center", "right"):
                ax.set_title("", loc=loc)
            place.update(title="  ".join(titles), alignment="left")
    elif where == "right":
        place = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "ncol": ncol, "borderaxespad": 0.0}
    else:
        raise ValueError(f"where must be 'above' or 'right', got {where!r}")
    return ax.legend(handles, labels, frameon=False, **{**place, **kw})


def rolling_band(values, window: int, q=(0.16, 0.84)) -> tuple[np.ndarray, np.ndarray]:
    """Trailing rolling ``q`` quantiles over ``window`` values (min_periods 1), a spread that stays inside the
    range of the data (an error is never below 0 nm, an action never past its maximum), unlike mean ± std.

    The defaults are the 16th and 84th percentiles: for normal data they are mean ± std."""
    if int(window) != window or window < 1:
        raise ValueError(f"window must be a positive integer, got {window!r}")
    lo_q, hi_q = (float(v) for v in q)
    if not 0.0 <= lo_q < hi_q <= 1.0:
        raise ValueError(f"q must be two quantiles 0 <= low < high <= 1, got {q!r}")
    r = pd.Series(np.asarray(values, dtype=float).ravel()).rolling(int(window), min_periods=1)
    return r.quantile(lo_q).to_numpy(), r.quantile(hi_q).to_numpy()


FILE_METADATA = {"png": {}, "pdf": {"CreationDate": None}, "svg": {"Date": None}}
"""The ``metadata`` of ``savefig`` per format: no creation date (matplotlib's default is the time of saving), so
the same figure is the same file run to run (and so is its hash in dvc.lock). What is left is the same every time:
PNG's ``Software`` and PDF's ``Creator``/``Producer`` name matplotlib and its version."""


def save_figure(fig: plt.Figure, stem: str) -> list[str]:
    """Save ``fig`` as ``stem.png`` and ``stem.pdf`` (atomically: temp file, then rename; without a creation
    date, :data:`FILE_METADATA`); returns the paths."""
    out = []
    for ext in ("png", "pdf"):
        path = Path(f"{stem}.{ext}")
        path.parent.mkdir(parents=True, exist_ok=True)
        # tight bounding box: titles, legends outside the axes and colourbars are never clipped
        atomic_write(path, lambda f, ext=ext: fig.savefig(f, format=ext, dpi=RC["savefig.dpi"], bbox_inches="tight",
                                                          pad_inches=0.05, metadata=FILE_METADATA[ext]),
                     durable=False)
        out.append(str(path))
    plt.close(fig)
    return out


def write_json_atomic(obj: Any, path: str) -> None:
    """Write JSON to ``path`` through a temporary file and a rename (sorted keys, indent 2)."""
    write_json(path, obj, indent=2, sort_keys=True, durable=False)
