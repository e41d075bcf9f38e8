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
    k_base = policies.index("baseline") if "baseline" in policies else 0
    ax.scatter(x + (k_base - (len(policies) - 1) / 2) * width, paper, marker="_", s=900 * width, color="k",
               linewidths=2.5, zorder=5, label="paper baseline")
    ax.set_xticks(x, tips)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title("Fixed parameters per tip condition", fontsize=10)
    return fig


def fig1b_adsorption_sites(lattice=None, target_nm=(0.05, 0.03), extent_nm: float = 0.75) -> plt.Figure:
    """Fig. 1b: fcc and hcp hollow sites of Ag(111), a target, and the a/√3 precision limit around it."""
    from atomlib.lattice import FCC, HCP, TOP, Lattice

    lat = lattice or Lattice()
    fig, ax = plt.subplots(figsize=(4.2, 4.0), constrained_layout=True)
    for kinds, code, style in (("top", TOP, dict(s=260, c="0.85", label="top (surface atom)")),
                               ("fcc", FCC, dict(s=40, c="tab:blue", label="fcc hollow")),
                               ("hcp", HCP, dict(s=40, c="tab:red", marker="^", label="hcp hollow"))):
        pos, _ = lat.sites_near((0.0, 0.0), extent_nm * 1.5, kinds)
        ax.scatter(pos[:, 0], pos[:, 1], zorder=2 if code != TOP else 1, **style)
    t = np.asarray(target_nm, float)
    r = lat.a_nm / np.sqrt(3)
    ax.add_patch(plt.Circle(t, r, fill=False, ls="--", color="k", label=f"a/√3 = {r:.3f} nm"))
    ax.scatter(*t, marker="x", c="k", s=60, zorder=3, label="target")
    site, _ = lat.nearest_site(t)
    ax.plot([t[0], site[0]], [t[1], site[1]], "k-", lw=1)
    ax.set_xlim(-extent_nm, extent_nm)
    ax.set_ylim(-extent_nm, extent_nm)
    ax.set_aspect("equal")
    ax.set_xlabel("x (nm)")
    ax.set_ylabel("y (nm)")
    ax.legend(fontsize=7, loc="upper right", framealpha=0.9)
    ax.set_title("Ag(111) adsorption sites")
    return fig


def fig1c_scan(scan, positions_nm=None) -> plt.Figure:
    """Fig. 1c: an STM topograph (forward image) with the adatom positions found by vision."""
    from atomlib.vision import remove_background

    img = remove_background(scan.forward_nm)
    x0, y0 = scan.region.origin_nm
    ext = [x0, x0 + scan.region.size_nm, y0, y0 + scan.region.size_nm]
    fig, ax = plt.subplots(figsize=(4.2, 3.6), constrained_layout=True)
    im = ax.imshow(1000 * img, origin="lower", extent=ext, cmap="afmhot")
    fig.colorbar(im, ax=ax, label="apparent height (pm)")
    if positions_nm is not None and len(positions_nm):
        p = np.asarray(positions_nm)
        ax.scatter(p[:, 0], p[:, 1], marker="+", c="c", s=80)
    ax.set_xlabel("x (nm)")
    ax.set_ylabel("y (nm)")
    ax.set_title(f"scan {scan.region.size_nm:g} nm, {scan.region.pixels} px, {scan.bias_mV:g} mV")
    return fig


def fig2c_error_histogram(errors_nm, a_nm: float | None = None) -> plt.Figure:
    """Fig. 2c: error histogram (e.g. of the best 100 consecutive episodes) with P(nearest | ε) for fcc-only and
    fcc+hcp, and the two integrated probabilities in the legend."""
    from atomlib.lattice import A_AG111_NM, integrated_p_nearest, p_nearest_given_error

    a = a_nm or A_AG111_NM
    e = np.asarray(errors_nm, dtype=float)
    if e.size == 0:
        raise ValueError("fig2c_error_histogram needs at least one error value")
    eps = np.linspace(0, a / np.sqrt(3) * 1.05, 400)
    fig, ax = plt.subplots(figsize=(4.6, 3.4), constrained_layout=True)
    ax.hist(e, bins=np.linspace(0, a / np.sqrt(3) * 1.05, 22), density=True, color="0.7", label=f"errors (n={e.size}, mean {e.mean():.3f} nm)")
    ax2 = ax.twinx()
    for kinds, c in (("fcc", "tab:blue"), ("fcc+hcp", "tab:red")):
        ax2.plot(eps, p_nearest_given_error(eps, kinds, a), c=c,
                 label=f"P(nearest | ε), {kinds}: {100 * integrated_p_nearest(e, kinds, a):.0f} %")
    ax.set_xlabel("error ε (nm)")
    ax.set_ylabel("density (1/nm)")
    ax2.set_ylabel("P(nearest | ε)")
    ax2.set_ylim(0, 1.05)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper left")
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
    from atomlib.classifier import validate_trace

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


def _build_draw_scans(ax, scans, shift_nm=(0.0, 0.0), vmax_pm=None):
    """Draw levelled forward images of scan tiles on one axes, shifted by ``-shift_nm`` (into the surface frame)."""
    from atomlib.vision import remove_background

    im = None
    sx, sy = (float(v) for v in shift_nm)
    for scan in scans:
        img = 1000 * remove_background(scan.forward_nm)
        x0, y0 = scan.region.origin_nm
        s = scan.region.size_nm
        im = ax.imshow(img, origin="lower", extent=[x0 - sx, x0 - sx + s, y0 - sy, y0 - sy + s], cmap="afmhot",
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
    before_scans, after_scans : lists of :class:`~atomlib.drivers.base.Scan` (survey tiles) before and after.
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

    from atomlib.lattice import A_AG111_NM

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
    fig, (ax, axc) = plt.subplots(1, 2, figsize=(8.2, 3.6), constrained_layout=True,
                                  gridspec_kw={"width_ratios": [1.1, 1]})
    im = ax.imshow(z, origin="lower", extent=[-window_nm, window_nm, -window_nm, window_nm], cmap="viridis")
    fig.colorbar(im, ax=ax, label="density (1/nm²)")
    ax.add_patch(plt.Circle((0, 0), a / np.sqrt(3), fill=False, ls=":", color="w", label="a/√3"))
    r = np.linspace(-window_nm, window_nm, 241)
    cuts = []
    if orientation_rad is not None:
        for k in range(6):
            ang = orientation_rad + np.pi / 6 + k * np.pi / 3
            ax.plot([0, 1.3 * a / np.sqrt(3) * np.cos(ang)], [0, 1.3 * a / np.sqrt(3) * np.sin(ang)], "w-", lw=0.6)
        cuts = [(orientation_rad + np.pi / 6, "through peaks ⟨11-2⟩", "tab:red"), (orientation_rad, "along row ⟨1-10⟩", "tab:blue")]
        title = f"orientation {np.degrees(orientation_rad) % 60:.1f}° (mod 60°)"
    else:
        cuts = [(0.0, "x", "tab:red"), (np.pi / 2, "y", "tab:blue")]
        title = "displacement density"
    for ang, label, c in cuts:
        ax.plot(r * np.cos(ang), r * np.sin(ang), "--", c=c, lw=1)
        axc.plot(r, kde(np.vstack([r * np.cos(ang), r * np.sin(ang)])), c=c, label=label)
    for s in (-1, 1):
        axc.axvline(s * a / np.sqrt(3), c="0.5", ls=":", lw=1)
    ax.set_xlabel("Δx (nm)")
    ax.set_ylabel("Δy (nm)")
    ax.set_title(title, fontsize=9)
    axc.set_xlabel("distance along cut (nm)")
    axc.set_ylabel("density (1/nm²)")
    axc.legend(fontsize=7)
    axc.set_title(f"line cuts (n = {len(d)})", fontsize=9)
    return fig
