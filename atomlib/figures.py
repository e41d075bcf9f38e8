"""One function per paper figure: each takes data and returns a matplotlib Figure (never reads files)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from atomlib import analysis
from atomlib.analysis import require_columns
from atomlib.data.store import atomic_write, write_json
from atomlib.traces import validate_trace

PAPER_BASELINE_SUCCESS = {"tip1": 0.92, "tip2": 1.00, "tip3": 0.68}
"""The paper's baseline success per tip condition (Fig. 2d,e)."""


def fig_baseline_success(results: pd.DataFrame) -> plt.Figure:
    """Fig. 2d-style comparison: success per tip condition for each policy, with the paper's baseline marked.

    ``results`` has columns ``tip``, ``policy``, ``success_rate``, ``success_stderr`` (one row per tip, policy and
    seed; seeds are averaged).
    """
    require_columns(results, ("tip", "policy", "success_rate", "success_stderr"), "results")
    agg = results.groupby(["tip", "policy"], sort=True).agg(
        success=("success_rate", "mean"), err=("success_stderr", lambda s: float(np.sqrt(np.sum(np.square(s)))) / len(s))
    ).reset_index()
    fig, ax = plt.subplots(figsize=(5.0, 3.4), constrained_layout=True)
    tips, policies = sorted(agg["tip"].unique()), sorted(agg["policy"].unique())
    _grouped_bars(ax, agg, tips, policies, "success", "err", scale=100)
    _mark_paper_baseline(ax, tips, policies)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title("Fixed parameters per tip condition", fontsize=10)
    return fig


def _bar_offsets(tips, policies) -> tuple[np.ndarray, float, dict[str, np.ndarray]]:
    """Bar centres of a grouped bar chart: group positions, bar width and each policy's x positions."""
    width = 0.8 / max(len(policies), 1)
    x = np.arange(len(tips))
    return x, width, {p: x + (k - (len(policies) - 1) / 2) * width for k, p in enumerate(policies)}


def _grouped_bars(ax, agg: pd.DataFrame, tips, policies, value: str, err: str, scale: float = 1.0) -> None:
    """Bars of ``agg[value]`` (± ``agg[err]``) per tip (groups) and policy (colours); x ticks named by tip."""
    x, width, pos = _bar_offsets(tips, policies)
    for pol in policies:
        sub = agg[agg["policy"] == pol].set_index("tip").reindex(tips)
        ax.bar(pos[pol], scale * sub[value], width, yerr=scale * sub[err], capsize=3, label=pol)
    ax.set_xticks(x, tips)


def _mark_paper_baseline(ax, tips, policies) -> None:
    """The paper's baseline success (%) per tip as a black bar-wide tick over the baseline's bars."""
    _, width, pos = _bar_offsets(tips, policies)
    paper = [100 * PAPER_BASELINE_SUCCESS.get(t, np.nan) for t in tips]
    ax.scatter(pos["baseline" if "baseline" in policies else policies[0]], paper, marker="_", s=900 * width,
               color="k", linewidths=2.5, zorder=5, label="paper baseline")


def fig1b_adsorption_sites(lattice=None, target_nm=(0.05, 0.03), extent_nm: float = 0.75) -> plt.Figure:
    """Fig. 1b: fcc and hcp hollow sites of Ag(111), a target, and the a/√3 precision limit around it."""
    from atomlib.lattice import FCC, HCP, TOP, Lattice

    lat = lattice or Lattice()
    fig, ax = plt.subplots(figsize=(4.2, 4.0), constrained_layout=True)
    for kinds, code, style in (("top", TOP, {"s": 260, "c": "0.85", "label": "top (surface atom)"}),
                               ("fcc", FCC, {"s": 40, "c": "tab:blue", "label": "fcc hollow"}),
                               ("hcp", HCP, {"s": 40, "c": "tab:red", "marker": "^", "label": "hcp hollow"})):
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


def _scan_image_pm(scan, shift_nm=(0.0, 0.0)) -> tuple[np.ndarray, list[float]]:
    """A scan's levelled forward image in pm and its imshow extent in nm, shifted by ``-shift_nm``."""
    from atomlib.vision import remove_background

    sx, sy = (float(v) for v in shift_nm)
    x0, y0 = scan.region.origin_nm
    s = scan.region.size_nm
    return 1000 * remove_background(scan.forward_nm), [x0 - sx, x0 - sx + s, y0 - sy, y0 - sy + s]


def fig1c_scan(scan, positions_nm=None) -> plt.Figure:
    """Fig. 1c: an STM topograph (forward image) with the adatom positions found by vision."""
    img, ext = _scan_image_pm(scan)
    fig, ax = plt.subplots(figsize=(4.2, 3.6), constrained_layout=True)
    im = ax.imshow(img, origin="lower", extent=ext, cmap="afmhot")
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
    fcc+hcp, and the two integrated probabilities in the legend.

    No errors (a short run without a successful episode) draws the two curves alone and says so; non-finite
    errors raise ``ValueError``."""
    from atomlib.lattice import A_AG111_NM, integrated_p_nearest, p_nearest_given_error

    a = a_nm or A_AG111_NM
    e = np.asarray(errors_nm, dtype=float).ravel()
    if not np.all(np.isfinite(e)):
        raise ValueError(f"fig2c_error_histogram: {int(np.sum(~np.isfinite(e)))} errors are not finite")
    eps = np.linspace(0, a / np.sqrt(3) * 1.05, 400)
    fig, ax = plt.subplots(figsize=(4.6, 3.4), constrained_layout=True)
    if e.size:
        ax.hist(e, bins=np.linspace(0, a / np.sqrt(3) * 1.05, 22), density=True, color="0.7",
                label=f"errors (n={e.size}, mean {e.mean():.3f} nm)")
    else:
        ax.set_title("no successful episode to histogram", fontsize=9)
    ax2 = ax.twinx()
    for kinds, c in (("fcc", "tab:blue"), ("fcc+hcp", "tab:red")):
        p = f"{100 * integrated_p_nearest(e, kinds, a):.0f} %" if e.size else "n/a"
        ax2.plot(eps, p_nearest_given_error(eps, kinds, a), c=c, label=f"P(nearest | ε), {kinds}: {p}")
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
    out = []
    for ext in ("png", "pdf"):
        path = Path(f"{stem}.{ext}")
        path.parent.mkdir(parents=True, exist_ok=True)
        # tight bounding box: titles and colourbars of equal-aspect panels are never clipped
        atomic_write(path, lambda f, ext=ext: fig.savefig(f, format=ext, dpi=150, bbox_inches="tight",
                                                          pad_inches=0.05), durable=False)
        out.append(str(path))
    plt.close(fig)
    return out


def write_json_atomic(obj: Any, path: str) -> None:
    """Write JSON to ``path`` through a temporary file and a rename (sorted keys, indent 2)."""
    write_json(path, obj, indent=2, sort_keys=True, durable=False)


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


def _build_draw_scans(ax, scans, shift_nm=(0.0, 0.0), vmax_pm=None):
    """Draw levelled forward images of scan tiles on one axes, shifted by ``-shift_nm`` (into the surface frame)."""
    im = None
    for scan in scans:
        img, ext = _scan_image_pm(scan, shift_nm)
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


# -- training curves (Fig. 2a,b, S1, S2, S6) -----------------------------------------------------------------
_TRAINING_PANELS = (("return", "episode reward"), ("success", "success rate"), ("error_nm", "error (nm)"),
                    ("length", "episode length"))
"""The four panels of Fig. 2a,b (and S1, S2): an :func:`atomlib.analysis.episode_table` column and its label."""


def _rolling_panels(episodes: pd.DataFrame, panels, window: int, tip_changes=None, title: str | None = None
                    ) -> plt.Figure:
    """Stacked panels of the rolling mean (line) ± std (shaded) of ``episodes`` columns against the episode, with
    dashed lines and an arrow labelled with the new tip at each tip change after the first episode.

    ``panels`` is a sequence of (column, y label); ``tip_changes`` a list of (episode, tip) (default: from the
    ``tip`` column with :func:`atomlib.analysis.tip_changes`).
    """
    from atomlib.lattice import success_threshold_nm

    require_columns(episodes, ["episode", *(c for c, _ in panels), *(["tip"] if tip_changes is None else [])],
                    "episodes")
    if len(episodes) == 0:
        raise ValueError("episodes is empty: no episode to draw")
    e = episodes.sort_values("episode", kind="stable")
    x = e["episode"].to_numpy()
    changes = analysis.tip_changes(e) if tip_changes is None else [(int(k), str(t)) for k, t in tip_changes]
    changes = [(k, t) for k, t in changes if k > x[0]]
    fig, axes = plt.subplots(len(panels), 1, figsize=(6.0, 1.7 * len(panels) + 0.6), sharex=True,
                             constrained_layout=True, squeeze=False)
    axes = axes[:, 0]
    for ax, (col, label) in zip(axes, panels):
        mean, std = analysis.rolling_stats(e[col].astype(float).to_numpy(), window)
        ax.plot(x, mean, lw=1.2, color="C0", label=f"rolling mean ({window} episodes)")
        lo, hi = mean - std, mean + std
        if col == "success":  # a rate: the band stops at its bounds
            lo, hi = np.clip(lo, 0.0, 1.0), np.clip(hi, 0.0, 1.0)
        ax.fill_between(x, lo, hi, color="C0", alpha=0.25, lw=0, label="± std")
        ax.set_ylabel(label)
        if col == "error_nm":
            ax.axhline(success_threshold_nm(), color="k", ls=":", lw=0.8, label="a/√3")
        for k, _ in changes:
            ax.axvline(k, color="0.4", ls="--", lw=0.8)
    for k, tip in changes:
        axes[0].annotate(tip, xy=(k, 1.0), xycoords=("data", "axes fraction"), xytext=(0, 16),
                         textcoords="offset points", ha="center", fontsize=8, annotation_clip=False,
                         arrowprops={"arrowstyle": "->", "color": "k"})
    axes[0].legend(fontsize=7, loc="lower right")
    axes[-1].set_xlabel("episode")
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def fig2ab_training_curves(episodes: pd.DataFrame, window: int = 100, tip_changes=None) -> plt.Figure:
    """Fig. 2a,b: rolling mean ± std over ``window`` episodes of reward, success rate, error and episode length,
    with arrows at the tip changes (labelled with the new tip).

    ``episodes`` is an :func:`atomlib.analysis.episode_table`; ``tip_changes`` a list of (episode, tip), by
    default computed from its ``tip`` column (the first episode is not marked). The error panel shows the success
    threshold a/√3 as a dotted line (as does every ``error_nm`` panel of these training figures).
    """
    return _rolling_panels(episodes, _TRAINING_PANELS, window, tip_changes)


def fig_s1s2_co_training(episodes: pd.DataFrame, regime: str, window: int = 100, tip_changes=None) -> plt.Figure:
    """Fig. S1/S2: Co/Ag(111) training curves (as Fig. 2a,b) for one regime preset (``co_close``,
    ``co_highbias``), titled with the regime and its bias and conductance ranges; ``tip_changes`` as there."""
    from atomlib.sim.presets import get_species

    sp = get_species(regime)
    (vlo, vhi), (glo, ghi) = sp.bias_mV, sp.conductance_uA_per_V
    # The high-bias regime reads better in V and nA/V (the paper's 1.5-3 V, 8-24 nA/V).
    bias = f"{vlo / 1000:g}–{vhi / 1000:g} V" if vlo >= 1000 else f"{vlo:g}–{vhi:g} mV"
    cond = f"{glo:g}–{ghi:g} µA/V" if glo >= 1 else f"{1000 * glo:g}–{1000 * ghi:g} nA/V"
    return _rolling_panels(episodes, _TRAINING_PANELS, window, tip_changes,
                           title=f"{sp.label}: bias {bias}, conductance {cond}")


def fig_s6_bias_conductance(episodes: pd.DataFrame, window: int = 100, tip_changes=None) -> plt.Figure:
    """Fig. S6: rolling mean ± std over ``window`` episodes of the episodes' mean bias and conductance, with the tip
    changes marked (``episodes`` as for :func:`fig2ab_training_curves`)."""
    return _rolling_panels(episodes, (("bias_mV", "bias (mV)"), ("conductance_uA_per_V", "conductance (µA/V)")),
                           window, tip_changes)


# -- site geometry (Fig. S4) ----------------------------------------------------------------------------------
def fig_s4_site_probability(lattice=None, n_targets: int = 2000, seed: int = 0, bins: int = 15) -> plt.Figure:
    """Fig. S4: P(adatom on the site nearest to the target | error ε), by integrating over target positions.

    An adatom sits on an fcc site; ``n_targets`` targets are drawn at a distance ε uniform in [0, a/√3) and a
    uniform direction (``np.random.default_rng(seed)``). Left: the unit cell, its fcc, hcp and top sites, and the
    targets coloured by whether the adatom's site is the nearest one to them (fcc+hcp, fcc only, neither).
    Right: the closed forms of :func:`atomlib.lattice.p_nearest_given_error` for both geometries, the fraction of
    sampled targets per ε bin (markers), and the a/√3 limit.
    """
    from atomlib.lattice import Lattice, p_nearest_given_error, success_threshold_nm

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

    fig, (axl, axr) = plt.subplots(1, 2, figsize=(9.0, 4.0), constrained_layout=True)
    v1, v2 = lat.vectors_nm
    cell = site + np.array([[0, 0], v1, v1 + v2, v2, [0, 0]])
    axl.plot(cell[:, 0], cell[:, 1], "k-", lw=0.8, label="unit cell")
    for kind, style in (("fcc", {"c": "tab:blue", "s": 70}), ("hcp", {"c": "tab:red", "marker": "^", "s": 70}),
                        ("top", {"c": "0.6", "s": 160})):
        pos, _ = lat.sites_near(site + (v1 + v2) / 2, 1.6 * a, kind)
        axl.scatter(pos[:, 0], pos[:, 1], zorder=1 if kind == "top" else 3, label=f"{kind} site", **style)
    groups = ((nearest["fcc+hcp"], "tab:green", "nearest (fcc+hcp)"),
              (nearest["fcc"] & ~nearest["fcc+hcp"], "tab:orange", "nearest among fcc only"),
              (~nearest["fcc"], "0.3", "not nearest"))
    for mask, c, label in groups:
        axl.scatter(targets[mask, 0], targets[mask, 1], s=2, c=c, zorder=2, label=f"targets: {label}")
    axl.add_patch(plt.Circle(site, r_max, fill=False, ls="--", color="k"))
    axl.set_aspect("equal")
    axl.set_xlabel("x (nm)")
    axl.set_ylabel("y (nm)")
    axl.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, markerscale=0.8)
    axl.set_title(f"{int(n_targets)} targets within a/√3 of the adatom's fcc site", fontsize=9)

    grid = np.linspace(0, r_max * 1.05, 400)
    edges = np.linspace(0, r_max, bins + 1)
    which = np.clip(np.digitize(eps, edges) - 1, 0, bins - 1)
    mid = (edges[:-1] + edges[1:]) / 2
    for kind, c in (("fcc", "tab:blue"), ("fcc+hcp", "tab:red")):
        axr.plot(grid, p_nearest_given_error(grid, kind, a), c=c, label=f"{kind} (closed form)")
        frac = np.array([nearest[kind][which == b].mean() if np.any(which == b) else np.nan for b in range(bins)])
        axr.plot(mid, frac, "o", c=c, ms=4, label=f"{kind} (sampled targets)")
    axr.axvline(r_max, color="k", ls="--", lw=1, label=f"a/√3 = {r_max:.3f} nm")
    axr.set_xlabel("error ε (nm)")
    axr.set_ylabel("P(nearest | ε)")
    axr.set_ylim(-0.02, 1.05)
    axr.legend(fontsize=7, loc="lower left")
    return fig


# -- the agent's actions (Fig. S5, S8) ------------------------------------------------------------------------
_ACTION_LABELS = {"start_x_nm": "x_start (nm)", "start_y_nm": "y_start (nm)", "end_x_nm": "x_end (nm)",
                  "end_y_nm": "y_end (nm)", "bias_mV": "bias (mV)", "conductance_uA_per_V": "conductance (µA/V)"}


def _end_vs_target(ax, samples: pd.DataFrame, axis: str, fit) -> None:
    """x_end (or y_end) vs x_target: stochastic and mean actions, and the fitted line with its equation."""
    t = samples[f"target_{axis}_nm"].to_numpy(float)
    mean = samples[f"mean_end_{axis}_nm"].to_numpy(float)
    fit = fit or analysis.fit_linear(t, mean)
    ax.scatter(t, samples[f"sto_end_{axis}_nm"], s=3, c="0.65", alpha=0.6, label="stochastic")
    ax.scatter(t, mean, s=3, c="tab:blue", label="mean")
    g = np.array([t.min(), t.max()])
    sign = "+" if fit["intercept"] >= 0 else "−"
    ax.plot(g, fit["slope"] * g + fit["intercept"], "k-", lw=1.2,
            label=f"{axis}_end = {fit['slope']:.2f} {axis}_target {sign} {abs(fit['intercept']):.2f}")
    ax.set_xlabel(f"{axis}_target (nm)")
    ax.set_ylabel(f"{axis}_end (nm)")
    ax.legend(fontsize=7, loc="upper left", markerscale=3)


def fig_s5_agent_actions(samples: pd.DataFrame, fit_x=None, fit_y=None) -> plt.Figure:
    """Fig. S5: a trained agent's actions for random targets, adatom at (0, 0).

    (a) the six mean actions against the target position (scatter coloured by value); (b) x_end vs x_target and
    (c) y_end vs y_target for the mean and the stochastic actions, with the linear fit (paper: x_end =
    1.02 x_target + 0.08). ``samples`` is an :func:`atomlib.analysis.agent_action_samples` table; ``fit_x`` /
    ``fit_y`` are ``{"slope", "intercept"}`` dicts, fitted to the mean actions when not given.
    """
    fields = list(analysis.ACTION_FIELDS)
    require_columns(samples, ["target_x_nm", "target_y_nm", *(f"{p}{f}" for p in ("mean_", "sto_") for f in fields)],
                    "samples")
    fig = plt.figure(figsize=(13.0, 5.6), constrained_layout=True)
    gs = fig.add_gridspec(2, 4, width_ratios=[1, 1, 1, 1.5])
    tx, ty = samples["target_x_nm"], samples["target_y_nm"]
    for i, f in enumerate(fields):
        ax = fig.add_subplot(gs[i // 3, i % 3])
        sc = ax.scatter(tx, ty, c=samples[f"mean_{f}"], s=4, cmap="viridis")
        fig.colorbar(sc, ax=ax, shrink=0.9).ax.tick_params(labelsize=7)
        ax.set_aspect("equal")
        ax.set_title(f"{'(a) ' if i == 0 else ''}mean {_ACTION_LABELS[f]}", fontsize=9)
        ax.tick_params(labelsize=7)
        if i % 3 == 0:
            ax.set_ylabel("y_target (nm)")
        if i // 3 == 1:
            ax.set_xlabel("x_target (nm)")
    for row, (axis, fit) in enumerate((("x", fit_x), ("y", fit_y))):
        ax = fig.add_subplot(gs[row, 3])
        _end_vs_target(ax, samples, axis, fit)
        ax.set_title(f"({'bc'[row]})", fontsize=9, loc="left")
    return fig


def fig_s8_actions_by_tip(samples_by_tip: dict[str, pd.DataFrame]) -> plt.Figure:
    """Fig. S8: the mean actions of the agents continually trained under each tip condition.

    One row per tip (``samples_by_tip``: tip label → :func:`atomlib.analysis.agent_action_samples` table): the
    distributions of the mean bias and conductance (shared bins per column, means in the legend), and the tip
    end's overshoot along the target direction against the target distance (the baseline's constant 0.1 nm
    dotted).
    """
    if not samples_by_tip:
        raise ValueError("samples_by_tip is empty: give at least one tip's action samples")
    for tip, s in samples_by_tip.items():
        require_columns(s, ("target_x_nm", "target_y_nm", "mean_bias_mV", "mean_conductance_uA_per_V",
                            "mean_end_x_nm", "mean_end_y_nm"), f"samples_by_tip[{tip!r}]")
    tips = list(samples_by_tip)
    cols = (("mean_bias_mV", "bias (mV)"), ("mean_conductance_uA_per_V", "conductance (µA/V)"))
    edges = {c: np.histogram_bin_edges(np.concatenate([samples_by_tip[t][c].to_numpy(float) for t in tips]), 25)
             for c, _ in cols}
    fig, axes = plt.subplots(len(tips), 3, figsize=(10.0, 2.3 * len(tips) + 0.5), constrained_layout=True,
                             squeeze=False, sharex="col")
    for row, tip in enumerate(tips):
        s = samples_by_tip[tip]
        for k, (c, label) in enumerate(cols):
            v = s[c].to_numpy(float)
            axes[row, k].hist(v, bins=edges[c], color=f"C{row}", label=f"mean {v.mean():.3g}")
            axes[row, k].legend(fontsize=7, loc="upper left")
            axes[row, k].set_ylabel(f"{tip}\ncount" if k == 0 else "count")
            axes[-1, k].set_xlabel(label)
        dist = np.hypot(s["target_x_nm"], s["target_y_nm"])
        axes[row, 2].scatter(dist, analysis.tip_end_overshoot(s), s=3, c=f"C{row}")
        axes[row, 2].axhline(0.1, color="k", ls=":", lw=1, label="baseline (0.1 nm)")
        axes[row, 2].legend(fontsize=7, loc="upper left")
        axes[row, 2].set_ylabel("tip end past target (nm)")
    axes[-1, 2].set_xlabel("target distance (nm)")
    axes[0, 1].set_title("Mean actions per tip condition", fontsize=10)
    return fig


# -- tip changes (Fig. S7) ------------------------------------------------------------------------------------
def fig_s7_tip_change_scans(pairs) -> plt.Figure:
    """Fig. S7: the scans before and after each tip change, side by side with one colour scale per pair (pm).

    ``pairs`` is a sequence of ``(label, scan_before, scan_after)`` with :class:`~atomlib.drivers.base.Scan`
    scans; the images are levelled as in :func:`fig1c_scan`.
    """
    pairs = list(pairs)
    if not pairs or any(len(p) != 3 for p in pairs):
        raise ValueError("pairs must be a non-empty list of (label, scan_before, scan_after)")
    fig, axes = plt.subplots(len(pairs), 2, figsize=(7.6, 3.4 * len(pairs)), constrained_layout=True,
                             squeeze=False)
    for row, (label, before, after) in enumerate(pairs):
        imgs = [_scan_image_pm(s) for s in (before, after)]
        lo, hi = np.percentile(np.concatenate([img.ravel() for img, _ in imgs]), [0.5, 99.9])
        for ax, (img, ext), when, scan in zip(axes[row], imgs, ("before", "after"), (before, after)):
            im = ax.imshow(img, origin="lower", extent=ext, cmap="afmhot", vmin=lo, vmax=hi)
            ax.set_title(f"{label}: {when} ({scan.bias_mV:g} mV)", fontsize=9)
            ax.set_xlabel("x (nm)")
        axes[row, 0].set_ylabel("y (nm)")
        fig.colorbar(im, ax=list(axes[row]), label="apparent height (pm)", shrink=0.9)
    return fig


# -- baseline vs RL (Fig. 2d-f) -------------------------------------------------------------------------------
def _policy_order(policies) -> list[str]:
    """The baseline first, then the other policies alphabetically."""
    ps = sorted(set(policies))
    return (["baseline"] if "baseline" in ps else []) + [p for p in ps if p != "baseline"]


def fig2de_baseline_vs_rl(results: pd.DataFrame) -> plt.Figure:
    """Fig. 2d,e: success rate (d) and mean error (e) per tip condition for the baseline, the continually trained
    RL agent and any other policy in ``results``.

    ``results`` has columns ``tip``, ``policy``, ``success_rate`` (fraction), ``mean_error_nm``, one row per tip,
    policy and seed: bars are the means over seeds, error bars their std, dots the single seeds. The paper's
    baseline success per tip (:data:`PAPER_BASELINE_SUCCESS`) is a black tick over the baseline's bars.
    """
    require_columns(results, ("tip", "policy", "success_rate", "mean_error_nm"), "results")
    if len(results) == 0:
        raise ValueError("results is empty")
    agg = results.groupby(["tip", "policy"], sort=True).agg(
        success=("success_rate", "mean"), success_std=("success_rate", lambda s: float(np.std(s))),
        error=("mean_error_nm", "mean"), error_std=("mean_error_nm", lambda s: float(np.std(s))),
    ).reset_index()
    tips, policies = sorted(agg["tip"].unique()), _policy_order(agg["policy"])
    _, _, pos = _bar_offsets(tips, policies)
    fig, (axd, axe) = plt.subplots(1, 2, figsize=(9.0, 3.4), constrained_layout=True)
    for ax, value, col, scale in ((axd, "success", "success_rate", 100.0), (axe, "error", "mean_error_nm", 1.0)):
        _grouped_bars(ax, agg, tips, policies, value, f"{value}_std", scale=scale)
        for pol in policies:  # the single seeds
            sub = results[results["policy"] == pol]
            xs = pos[pol][[tips.index(t) for t in sub["tip"]]]
            ax.scatter(xs, scale * sub[col].to_numpy(float), s=8, c="k", alpha=0.6, zorder=4)
    _mark_paper_baseline(axd, tips, policies)
    axd.set_ylabel("success rate (%)")
    axd.set_ylim(0, 105)
    axd.set_title("(d)", loc="left", fontsize=9)
    axd.legend(fontsize=7, loc="lower left")
    axe.set_ylabel("mean error (nm)")
    axe.set_title("(e)", loc="left", fontsize=9)
    return fig


def fig2f_baseline_tip_path(extension_nm: float = 0.1, target_nm=(0.6, 0.3)) -> plt.Figure:
    """Fig. 2f: the baseline's tip path, from the adatom (at the origin) to the target extended by
    ``extension_nm`` along the adatom–target direction (:class:`atomlib.policies.FixedPolicy`)."""
    from atomlib.policies import FixedPolicy

    if not (np.isfinite(extension_nm) and extension_nm >= 0):
        raise ValueError(f"extension_nm must be finite and >= 0, got {extension_nm!r}")
    t = np.asarray(target_nm, dtype=float)
    end = FixedPolicy(overshoot_nm=float(extension_nm)).tip_end_rel_nm(t)
    fig, ax = plt.subplots(figsize=(4.4, 3.2), constrained_layout=True)
    ax.plot([0, end[0]], [0, end[1]], "-", color="tab:orange", lw=2, label="tip path", zorder=1)
    ax.annotate("", xy=end, xytext=0.8 * end, arrowprops={"arrowstyle": "->", "color": "tab:orange", "lw": 2})
    ax.scatter([0], [0], s=300, c="0.5", edgecolors="k", zorder=2, label="adatom")
    ax.scatter(*t, marker="x", s=80, c="k", zorder=3, label="target")
    ax.plot([t[0], end[0]], [t[1], end[1]], "-", color="tab:red", lw=3, zorder=1.5, label="extension")
    mid = (t + end) / 2
    normal = np.array([-t[1], t[0]]) / np.linalg.norm(t)
    ax.annotate(f"{extension_nm:g} nm", xy=mid, xytext=mid + 0.12 * normal, ha="center", fontsize=8,
                arrowprops={"arrowstyle": "-", "color": "0.4", "lw": 0.6})
    ax.set_aspect("equal")
    ax.set_xlim(-0.3, max(end[0], t[0]) + 0.3)
    ax.set_ylim(-0.3, max(end[1], t[1]) + 0.3)
    ax.set_xlabel("x (nm)")
    ax.set_ylabel("y (nm)")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title("Baseline tip movement", fontsize=10)
    return fig


# -- reward ablation (Fig. S10) -------------------------------------------------------------------------------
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
    fig, ax = plt.subplots(figsize=(5.0, 3.4), constrained_layout=True)
    for v, label, c in zip(sets, ("Eq. 1 reward", "with r' ∝ Δx_adatom·x_target"), ("tab:blue", "tab:red")):
        ax.hist(v, bins=edges, density=True, histtype="stepfilled", alpha=0.45, color=c,
                label=f"{label}: mean {v.mean():+.3f} nm (n={v.size})")
    ax.axvline(0.0, color="k", ls="--", lw=1)
    ax.set_xlabel("overshoot along the target direction (nm)")
    ax.set_ylabel("density (1/nm)")
    ax.legend(fontsize=7, loc="upper left")
    return fig
