"""Building structures: the kagome lattice of Fig. 3c and the units of Fig. S9."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from atomlib.figures import style
from atomlib.figures.scan_image import scan_image_pm
from atomlib.planning.footprint import CLEAN_RADIUS_NM, Footprint
from atomlib.vision import locate_adatoms


def _build_draw_scans(ax, scans, shift_nm=(0.0, 0.0), vmax_pm=None):
    """Draw levelled forward images of scan tiles on one axes, shifted by ``-shift_nm`` (into the surface frame)."""
    im = None
    for scan in scans:
        img, ext = scan_image_pm(scan, shift_nm)
        im = ax.imshow(img, origin="lower", extent=ext, cmap=style.TOPOGRAPH_CMAP,
                       vmin=-10, vmax=vmax_pm or float(np.percentile(img, 99.9)), interpolation="nearest")
    return im


def _scanned_box(scans, shift_nm=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """The (low, high) corners of the area the scan tiles cover, shifted by ``-shift_nm``, nm."""
    ext = np.array([scan_image_pm(s, shift_nm)[1] for s in scans])
    return np.array([ext[:, 0].min(), ext[:, 2].min()]), np.array([ext[:, 1].max(), ext[:, 3].max()])


def _design_bonds(sites: np.ndarray, tol: float = 0.15) -> list[tuple[np.ndarray, np.ndarray]]:
    """Pairs of design sites at the nearest-neighbour distance (within ``tol`` of it): the lattice's bonds."""
    if len(sites) < 2:
        return []
    d = np.linalg.norm(sites[:, None] - sites[None], axis=-1)
    nn = np.min(d[d > 1e-9])
    i, j = np.nonzero(np.triu(np.abs(d - nn) <= tol * nn, 1))
    return [(sites[a], sites[b]) for a, b in zip(i, j)]


def _adatoms_found(scans, shift_nm=(0.0, 0.0)) -> np.ndarray:
    """Adatom positions vision finds in the scan tiles, shifted by ``-shift_nm`` (duplicates of overlaps merged)."""
    found = [np.asarray(locate_adatoms(s), float).reshape(-1, 2) - np.asarray(shift_nm, float) for s in scans]
    pts = np.concatenate(found) if found else np.empty((0, 2))
    keep: list[np.ndarray] = []
    for p in pts:
        if all(np.linalg.norm(p - q) > 0.3 for q in keep):
            keep.append(p)
    return np.array(keep).reshape(-1, 2)


def _clean_zone_outline(sites: np.ndarray, radius_nm: float = CLEAN_RADIUS_NM) -> np.ndarray:
    """The closed outline of the area within ``radius_nm`` of the sites' footprint (their convex hull), nm."""
    t = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    ring = Footprint(sites).vertices_nm[:, None] + radius_nm * np.stack([np.cos(t), np.sin(t)], 1)[None]
    v = Footprint(ring.reshape(-1, 2)).vertices_nm
    return np.vstack([v, v[:1]])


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


@style.paper_style
def fig3c_build(before_scans, after_scans, sites_nm, moves=None, drift_nm=(0.0, 0.0), a_nm: float = 0.288,
                title: str | None = None) -> plt.Figure:
    """Fig. 3c: the build area before (with every manipulation's path) and after (the design's lattice drawn over
    the image, its sites circled, the spare adatoms, those vision finds away from every site, crossed out, and the
    outline of the area within 1 nm of the design's footprint that a clean build leaves free of them).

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
    # the scanned area: the overlays (a zone that runs past the survey's edge) must not widen the axes into an
    # empty strip beside the image
    limits = axes[1].get_xlim(), axes[1].get_ylim()
    colors = style.CYCLE[:-1]  # black would vanish on the dark substrate
    for key, segs in sorted(_build_move_paths(moves).items()):
        color = "w" if key < 0 else colors[key % len(colors)]
        for a, b in segs:
            if np.linalg.norm(b - a) > 1e-3:
                axes[0].annotate("", xy=b, xytext=a, arrowprops={"arrowstyle": "->", "color": color, "lw": 1.0})
    for ax in axes:
        ax.set_aspect("equal")
        ax.set_xlabel("x (nm)")
    axes[0].scatter(sites[:, 0], sites[:, 1], s=40, facecolors="none", edgecolors=style.COLORS["marker"],
                    linewidths=0.8, label="design sites")
    # After: the lattice drawn over the image (its bonds), its sites, and the spare adatoms crossed out, so the
    # kagome stands out from the adatoms that were deposited but not needed.
    for k, (p, q) in enumerate(_design_bonds(sites)):
        axes[1].plot([p[0], q[0]], [p[1], q[1]], "-", color=style.COLORS["marker"], lw=1.0, alpha=0.9,
                     label="design lattice" if k == 0 else None)
    axes[1].scatter(sites[:, 0], sites[:, 1], s=40, facecolors="none", edgecolors=style.COLORS["marker"],
                    linewidths=0.8)
    found = _adatoms_found(after_scans, drift_nm)
    spare = found[np.min(np.linalg.norm(found[:, None] - sites[None], axis=-1), axis=1) > 2 * a_nm] \
        if len(found) and len(sites) else found
    near = int((Footprint(sites).distance_nm(spare) <= CLEAN_RADIUS_NM).sum()) if len(spare) and len(sites) else 0
    if len(sites):
        zone = _clean_zone_outline(sites)
        axes[1].plot(zone[:, 0], zone[:, 1], "--", color=style.OKABE_ITO["orange"], lw=1.0,
                     label=f"{CLEAN_RADIUS_NM:g} nm around the footprint: {near} spare inside")
    axes[1].scatter(spare[:, 0], spare[:, 1], marker="x", s=25, c="0.6", linewidths=1.0,
                    label=f"{len(spare)} spare adatoms (not in the design)")
    axes[0].set_ylabel("y (nm)")
    if after_scans:
        axes[1].set_xlim(*limits[0])
        axes[1].set_ylim(*limits[1])
    n = len(moves or [])
    style.panel_label(axes[0], "c", f"before, with the paths of {n} manipulations")
    axes[1].set_title(f"after: the {len(sites)}-site design")
    style.legend_outside(axes[1], ncol=2)
    style.legend_outside(axes[0])
    if im is not None:
        fig.colorbar(im, ax=axes, label="apparent height (pm)", shrink=0.8)
    if title:
        fig.suptitle(title)
    return fig


@style.paper_style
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
    # the view stops at the edge of the scanned area: no empty strip beside a unit near the edge
    (b_lo, b_hi), (a_lo, a_hi) = _scanned_box(before_scans), _scanned_box(after_scans, drift_nm)
    box_lo, box_hi = np.maximum(b_lo, a_lo), np.minimum(b_hi, a_hi)
    for row, unit in enumerate(units):
        us = sites[list(unit)]
        lo = np.maximum(us.min(axis=0) - margin_nm, box_lo)
        hi = np.minimum(us.max(axis=0) + margin_nm, box_hi)
        _build_draw_scans(axes[row, 0], before_scans)
        _build_draw_scans(axes[row, 1], after_scans, drift_nm)
        for k, (key, segs) in enumerate(sorted(_build_move_paths(moves, set(unit)).items())):
            for a, b in segs:
                axes[row, 0].plot([a[0], b[0]], [a[1], b[1]], "-", color=style.CYCLE[k % (len(style.CYCLE) - 1)],
                                  lw=1.5)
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
