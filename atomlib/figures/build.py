"""Building structures: the kagome lattice of Fig. 3c and the units of Fig. S9."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from atomlib.figures.scan_image import scan_image_pm


def _build_draw_scans(ax, scans, shift_nm=(0.0, 0.0), vmax_pm=None):
    """Draw levelled forward images of scan tiles on one axes, shifted by ``-shift_nm`` (into the surface frame)."""
    im = None
    for scan in scans:
        img, ext = scan_image_pm(scan, shift_nm)
        im = ax.imshow(img, origin="lower", extent=ext, cmap="afmhot",
                       vmin=-10, vmax=vmax_pm or float(np.percentile(img, 99.9)), interpolation="nearest")
    return im


def _build_move_paths(moves, sites=None):
    """Executed paths per site: {site: (k, 2) polyline of the adatom's observed positions}; parking under -1."""
    paths: dict[int, list] = {}
    for m in moves or []:
        key = int(m.get("site", -1)) if m.get("kind") == "site" else -1
        if sites is not None and key not in sites:
            continue
        seg = [np.asarray(m["atom_before_nm"], float), np.asarray(m["atom_after_nm"], float)]
        paths.setdefault(key, []).append(seg)
    return paths


def fig3c_build(before_scans, after_scans, sites_nm, moves=None, drift_nm=(0.0, 0.0), a_nm: float = 0.288,
                title: str | None = None) -> plt.Figure:
    """Fig. 3c: the build area before (with every manipulation's path) and after (with the design sites).

    Parameters
    ----------
    before_scans, after_scans : lists of :class:`~atomlib.instrument.Scan` (survey tiles) before and after.
    sites_nm : ``(m, 2)`` design sites in the builder's surface frame, nm.
    moves : the builder's move records (``BuildResult.moves``): dicts with ``atom_before_nm``, ``atom_after_nm``,
        ``kind`` and ``site``, surface frame; each manipulation is drawn as an arrow, coloured per site.
    drift_nm : drift at the end of the build (instrument = surface + drift), nm: shifts the after scans back.
    """
    sites = np.asarray(sites_nm, dtype=float).reshape(-1, 2)
    fig, axes = plt.subplots(1, 2, figsize=(10.5, 4.8), constrained_layout=True, sharex=True, sharey=True)
    _build_draw_scans(axes[0], before_scans)
    im = _build_draw_scans(axes[1], after_scans, drift_nm)
    cmap = plt.get_cmap("tab20")
    for key, segs in sorted(_build_move_paths(moves).items()):
        color = "w" if key < 0 else cmap(key % 20)
        for a, b in segs:
            if np.linalg.norm(b - a) > 1e-3:
                axes[0].annotate("", xy=b, xytext=a, arrowprops={"arrowstyle": "->", "color": color, "lw": 1.0})
    for ax in axes:
        ax.scatter(sites[:, 0], sites[:, 1], s=40, facecolors="none", edgecolors="c", linewidths=0.8)
        ax.set_aspect("equal")
        ax.set_xlabel("x (nm)")
    axes[0].set_ylabel("y (nm)")
    n = len(moves or [])
    axes[0].set_title(f"before, with the paths of {n} manipulations")
    axes[1].set_title(f"after: {len(sites)} design sites (circles)")
    if im is not None:
        fig.colorbar(im, ax=axes, label="apparent height (pm)", shrink=0.8)
    if title:
        fig.suptitle(title)
    return fig


def fig_s9_units(before_scans, after_scans, sites_nm, units, moves=None, drift_nm=(0.0, 0.0), max_units: int = 3,
                 margin_nm: float = 2.0) -> plt.Figure:
    """Fig. S9: building 8-atom units — per unit, the area before (with the manipulation paths, coloured per
    site) and after (white circles: the adatoms' final sites).

    ``units`` is a sequence of site-index tuples (``Design.units``); other arguments as for :func:`fig3c_build`.
    """
    sites = np.asarray(sites_nm, dtype=float).reshape(-1, 2)
    units = [tuple(u) for u in units][: int(max_units)]
    if not units:
        raise ValueError("fig_s9_units needs at least one unit (a tuple of site indices)")
    fig, axes = plt.subplots(len(units), 2, figsize=(7.0, 3.3 * len(units)), constrained_layout=True, squeeze=False)
    cmap = plt.get_cmap("tab10")
    for row, unit in enumerate(units):
        us = sites[list(unit)]
        lo, hi = us.min(axis=0) - margin_nm, us.max(axis=0) + margin_nm
        _build_draw_scans(axes[row, 0], before_scans)
        _build_draw_scans(axes[row, 1], after_scans, drift_nm)
        for k, (key, segs) in enumerate(sorted(_build_move_paths(moves, set(unit)).items())):
            for a, b in segs:
                axes[row, 0].plot([a[0], b[0]], [a[1], b[1]], "-", color=cmap(k % 10), lw=1.5)
        axes[row, 1].scatter(us[:, 0], us[:, 1], s=90, facecolors="none", edgecolors="w", linewidths=1.2)
        for ax in axes[row]:
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_aspect("equal")
        axes[row, 0].set_ylabel("y (nm)")
        axes[row, 0].set_title(f"unit {row + 1}: before, paths")
        axes[row, 1].set_title(f"unit {row + 1}: after")
    for ax in axes[-1]:
        ax.set_xlabel("x (nm)")
    return fig
