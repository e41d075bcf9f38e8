"""Adsorption sites and displacements: Fig. 1b, 1c, 3a and S4."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from atomlib.figures import style
from atomlib.figures.scan_image import scan_image_pm
from atomlib.lattice import (
    A_AG111_NM,
    FCC,
    HCP,
    TOP,
    Lattice,
    p_nearest_given_error,
    success_threshold_nm,
)


@style.paper_style
def fig1b_adsorption_sites(lattice=None, target_nm=(0.05, 0.03), extent_nm: float = 0.75) -> plt.Figure:
    """Fig. 1b: fcc and hcp hollow sites of Ag(111), a target, and the a/√3 precision limit around it."""

    lat = lattice or Lattice()
    fig, ax = plt.subplots(figsize=(3.4, 3.6), constrained_layout=True)
    for kinds, code, look in (("top", TOP, {"s": 260, "c": style.COLORS["top"], "label": "top (surface atom)"}),
                              ("fcc", FCC, {"s": 40, "c": style.COLORS["fcc"], "label": "fcc hollow"}),
                              ("hcp", HCP, {"s": 40, "c": style.COLORS["hcp"], "marker": "^", "label": "hcp hollow"})):
        pos, _ = lat.sites_near((0.0, 0.0), extent_nm * 1.5, kinds)
        ax.scatter(pos[:, 0], pos[:, 1], zorder=2 if code != TOP else 1, **look)
    t = np.asarray(target_nm, float)
    r = success_threshold_nm(lat.a_nm)
    ax.add_patch(plt.Circle(t, r, fill=False, ls="--", color="k", label=f"a/√3 = {r:.3f} nm"))
    ax.scatter(*t, marker="x", c="k", s=60, zorder=3, label="target")
    site, _ = lat.nearest_site(t)
    ax.plot([t[0], site[0]], [t[1], site[1]], "k-", lw=1)
    ax.set_xlim(-extent_nm, extent_nm)
    ax.set_ylim(-extent_nm, extent_nm)
    ax.set_aspect("equal")
    ax.set_xlabel("x (nm)")
    ax.set_ylabel("y (nm)")
    style.panel_label(ax, "b", "Ag(111) adsorption sites")
    style.legend_outside(ax, ncol=3, fontsize=6.5)
    return fig


@style.paper_style
def fig1c_scan(scan, positions_nm=None) -> plt.Figure:
    """Fig. 1c: an STM topograph (forward image) with the adatom positions found by vision.

    The title says what was imaged: size, pixels and the scan's bias. A simulated scan (``metadata['backend']``
    ``'sim'``) says so, and that its image does not depend on bias or setpoint (the simulator renders each adatom
    as a bump of the tip's imaging height and width), so the recorded bias is the species' default imaging bias
    rather than the paper's Fig. 1c setting (1 V, 500 pA)."""
    img, ext = scan_image_pm(scan)
    fig, ax = plt.subplots(figsize=(3.4, 3.3), constrained_layout=True)
    im = ax.imshow(img, origin="lower", extent=ext, cmap=style.TOPOGRAPH_CMAP)
    fig.colorbar(im, ax=ax, label="apparent height (pm)")
    if positions_nm is not None and len(positions_nm):
        p = np.asarray(positions_nm)
        ax.scatter(p[:, 0], p[:, 1], marker="+", c=style.COLORS["marker"], s=80, label="found by vision")
    ax.set_xlabel("x (nm)")
    ax.set_ylabel("y (nm)")
    what = f"{scan.region.size_nm:g} nm, {scan.region.pixels} px, bias {scan.bias_mV:g} mV"
    if (getattr(scan, "metadata", None) or {}).get("backend") == "sim":
        what = (f"simulated topograph: {what}\n(a simulated image does not depend on bias or setpoint;"
                f"\nthe paper's Fig. 1c: 1 V, 500 pA)")
    ax.text(0.5, -0.2, what, transform=ax.transAxes, ha="center", va="top", fontsize=6.5)
    style.panel_label(ax, "c")
    if ax.get_legend_handles_labels()[0]:
        style.legend_outside(ax)
    return fig


@style.paper_style
def fig3a_displacement_kde(displacements_nm, orientation_rad: float | None = None, a_nm: float | None = None,
                           window_nm: float = 0.6, bandwidth_nm: float = 0.02, min_move_nm: float = 0.05
                           ) -> plt.Figure:
    """Fig. 3a: density of manipulation-induced adatom displacements near the origin, with two line cuts.

    Single hops land at a/√3 from the origin in six directions (fcc ↔ hcp), so the density shows six peaks whose
    angle gives the surface lattice orientation. ``orientation_rad`` (a close-packed row, e.g. from
    :func:`atomlib.planning.registry.orientation_from_displacements`) draws the expected peak directions and sets
    the cuts: one through a pair of peaks (⟨11-2⟩) and one along the row (⟨1-10⟩), between them.
    """
    from scipy.stats import gaussian_kde


    a = a_nm or A_AG111_NM
    d = np.asarray(displacements_nm, dtype=float).reshape(-1, 2)
    # Manipulations that did not move the adatom (|d| < min_move_nm) would swamp the origin: movements only.
    d = d[np.all(np.isfinite(d), axis=1) & np.all(np.abs(d) <= window_nm * 1.2, axis=1)
          & (np.linalg.norm(d, axis=1) >= min_move_nm)]
    if len(d) < 5:
        raise ValueError(f"fig3a_displacement_kde needs at least 5 displacements within ±{window_nm} nm, got {len(d)}")
    # Duplicates (e.g. 'did not move' at exactly 0) make the covariance singular: jitter below the bandwidth.
    jitter = np.random.default_rng(0).normal(0, 1e-4, d.shape)
    kde = gaussian_kde((d + jitter).T, bw_method=bandwidth_nm / max(float(np.std(d)), 1e-6))
    g = np.linspace(-window_nm, window_nm, 161)
    xx, yy = np.meshgrid(g, g)
    z = kde(np.vstack([xx.ravel(), yy.ravel()])).reshape(xx.shape)
    # the paper's layout: the density on top, the line cuts below (their density axis apart from the colour bar's)
    fig, (ax, axc) = plt.subplots(2, 1, figsize=(3.6, 6.0), constrained_layout=True,
                                  gridspec_kw={"height_ratios": [1.5, 1]})
    im = ax.imshow(z, origin="lower", extent=[-window_nm, window_nm, -window_nm, window_nm],
                   cmap=style.SEQUENTIAL_CMAP)
    fig.colorbar(im, ax=ax, label="density (1/nm²)")
    thr = success_threshold_nm(a)
    ax.add_patch(plt.Circle((0, 0), thr, fill=False, ls=":", color="w", label="a/√3"))
    r = np.linspace(-window_nm, window_nm, 241)
    cuts = []
    if orientation_rad is not None:
        for k in range(6):
            ang = orientation_rad + np.pi / 6 + k * np.pi / 3
            ax.plot([0, 1.3 * thr * np.cos(ang)], [0, 1.3 * thr * np.sin(ang)], "w-", lw=0.6)
        cuts = [(orientation_rad + np.pi / 6, "r₁: through peaks ⟨11-2⟩", style.OKABE_ITO["vermillion"]),
                (orientation_rad, "r₂: along row ⟨1-10⟩", style.OKABE_ITO["sky"])]
        title = f"orientation {np.degrees(orientation_rad) % 60:.1f}° (mod 60°)"
    else:
        cuts = [(0.0, "x", style.OKABE_ITO["vermillion"]), (np.pi / 2, "y", style.OKABE_ITO["sky"])]
        title = "displacement density"
    for ang, label, c in cuts:
        ax.plot(r * np.cos(ang), r * np.sin(ang), "--", c=c, lw=1)
        axc.plot(r, kde(np.vstack([r * np.cos(ang), r * np.sin(ang)])), c=c, label=label)
    for s in (-1, 1):
        axc.axvline(s * thr, c="0.5", ls=":", lw=1)
    ax.set_xlabel("Δx (nm)")
    ax.set_ylabel("Δy (nm)")
    style.panel_label(ax, "a", f"{title}, n = {len(d)} movements")
    axc.set_xlabel("distance along cut (nm)")
    axc.set_ylabel("density along the cut (1/nm²)")
    style.legend_outside(axc)
    return fig


@style.paper_style
def fig_s4_site_probability(lattice=None, n_targets: int = 2000, seed: int = 0, bins: int = 15) -> plt.Figure:
    """Fig. S4: P(adatom on the site nearest to the target | error ε), by integrating over target positions.

    An adatom sits on an fcc site; ``n_targets`` targets are drawn at a distance ε uniform in [0, a/√3) and a
    uniform direction (``np.random.default_rng(seed)``). Left: the unit cell, its fcc, hcp and top sites, and the
    targets coloured by whether the adatom's site is the nearest one to them (fcc+hcp, fcc only, neither).
    Right: the closed forms of :func:`atomlib.lattice.p_nearest_given_error` for both geometries, the fraction of
    sampled targets per ε bin (markers), and the a/√3 limit.
    """

    lat = lattice or Lattice()
    a, r_max = lat.a_nm, success_threshold_nm(lat.a_nm)
    if int(n_targets) != n_targets or n_targets < bins:
        raise ValueError(f"n_targets must be an integer >= bins={bins}, got {n_targets!r}")
    rng = np.random.default_rng(seed)
    eps = rng.uniform(0, r_max, int(n_targets))
    th = rng.uniform(0, 2 * np.pi, int(n_targets))
    site = np.asarray(lat.offset_nm)
    targets = site + eps[:, None] * np.stack([np.cos(th), np.sin(th)], axis=1)
    nearest = {k: np.linalg.norm(lat.nearest_site(targets, k)[0] - site, axis=1) < 1e-9 for k in ("fcc", "fcc+hcp")}

    fig, (axl, axr) = plt.subplots(1, 2, figsize=(style.PAPER_WIDTH_IN, 3.6), constrained_layout=True)
    v1, v2 = lat.vectors_nm
    cell = site + np.array([[0, 0], v1, v1 + v2, v2, [0, 0]])
    axl.plot(cell[:, 0], cell[:, 1], "k-", lw=0.8, label="unit cell")
    for kind, look in (("fcc", {"c": style.COLORS["fcc"], "s": 70}),
                       ("hcp", {"c": style.COLORS["hcp"], "marker": "^", "s": 70}), ("top", {"c": "0.6", "s": 160})):
        pos, _ = lat.sites_near(site + (v1 + v2) / 2, 1.6 * a, kind)
        axl.scatter(pos[:, 0], pos[:, 1], zorder=1 if kind == "top" else 3, label=f"{kind} site", **look)
    groups = ((nearest["fcc+hcp"], style.OKABE_ITO["green"], "nearest (fcc+hcp)"),
              (nearest["fcc"] & ~nearest["fcc+hcp"], style.OKABE_ITO["yellow"], "nearest among fcc only"),
              (~nearest["fcc"], "0.3", "not nearest"))
    for mask, c, label in groups:
        axl.scatter(targets[mask, 0], targets[mask, 1], s=2, c=c, zorder=2, label=f"targets: {label}")
    axl.add_patch(plt.Circle(site, r_max, fill=False, ls="--", color="k"))
    axl.set_aspect("equal")
    axl.set_xlabel("x (nm)")
    axl.set_ylabel("y (nm)")
    axl.legend(fontsize=6.5, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, markerscale=0.8)
    axl.set_title(f"{int(n_targets)} targets within a/√3 of the adatom's fcc site")

    grid = np.linspace(0, r_max * 1.05, 400)
    edges = np.linspace(0, r_max, bins + 1)
    which = np.clip(np.digitize(eps, edges) - 1, 0, bins - 1)
    mid = (edges[:-1] + edges[1:]) / 2
    for kind, c in (("fcc", style.COLORS["fcc"]), ("fcc+hcp", style.COLORS["fcc+hcp"])):
        axr.plot(grid, p_nearest_given_error(grid, kind, a), c=c, label=f"{kind} (closed form)")
        frac = np.array([nearest[kind][which == b].mean() if np.any(which == b) else np.nan for b in range(bins)])
        axr.plot(mid, frac, "o", c=c, ms=4, label=f"{kind} (sampled targets)")
    axr.axvline(r_max, color="k", ls="--", lw=1, label=f"a/√3 = {r_max:.3f} nm")
    axr.set_xlabel("error ε (nm)")
    axr.set_ylabel("P(nearest | ε)")
    axr.set_ylim(-0.02, 1.05)
    style.legend_outside(axr, ncol=2)
    return fig
