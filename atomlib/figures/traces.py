"""Current traces vs movement: Fig. S3 (and the kinds of trace of docs/TRACES.md, simulated)."""

from __future__ import annotations

from dataclasses import replace

import matplotlib.pyplot as plt
import numpy as np

from atomlib.sim.microscope import SimulatedMicroscope
from atomlib.sim.presets import get_tip
from atomlib.sim.trace import TraceGeometry, physical_current_trace
from atomlib.traces import validate_trace

__all__ = ["fig_s3_current_traces", "trace_kind_examples"]


def fig_s3_current_traces(
    traces,
    distances_nm,
    *,
    probabilities=None,
    kinds=None,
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
    kinds : optional name of each trace's kind (e.g. from :func:`trace_kind_examples`), shown as its title;
        with kinds, moved traces go in the left column and the others in the right one.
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
    if kinds is not None and len(kinds) != len(trs):
        raise ValueError(f"kinds has {len(kinds)} entries for {len(trs)} traces")
    k = min(len(trs), int(max_traces))
    moved = d > moved_threshold_nm
    if kinds is None:
        cells = [(i, 0) for i in range(k)]
        rows, cols = k, 1
    else:
        left = [i for i in range(k) if moved[i]]
        right = [i for i in range(k) if not moved[i]]
        rows, cols = max(len(left), len(right), 1), 2
        cells = [(r, 0) for r in range(len(left))] + [(r, 1) for r in range(len(right))]
        order = left + right
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 1.5 + 1.3 * rows), constrained_layout=True,
                             squeeze=False)
    used = set()
    for n, (r, c) in enumerate(cells):
        i = n if kinds is None else order[n]
        ax = axes[r, c]
        used.add((r, c))
        y = validate_trace(trs[i], min_samples=2) * 1e9
        x = np.arange(len(y)) * sample_spacing_nm if sample_spacing_nm else np.arange(len(y))
        ax.plot(x, y, lw=0.7, color="C3" if moved[i] else "C0")
        label = f"d = {d[i]:.3f} nm ({'moved' if moved[i] else 'stayed'})"
        if p is not None:
            label += f", P(moved) = {p[i]:.2f}"
        ax.text(0.01, 0.95, label, transform=ax.transAxes, va="top", fontsize=8,
                bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "none"})
        if kinds is not None:
            ax.set_title(str(kinds[i]), fontsize=9)
        ax.set_ylabel("I (nA)")
    for r in range(rows):
        for c in range(cols):
            if (r, c) not in used:
                axes[r, c].axis("off")
    for c in range(cols):
        axes[-1, c].set_xlabel("tip travel (nm)" if sample_spacing_nm else "sample")
    fig.suptitle("Tunnelling current during manipulation and atom movement")
    return fig


def _drag(tip: str, seed: int, start_rel_nm, end_rel_nm, g: float, want) -> tuple[np.ndarray, float]:
    """The first simulated drag (seeds ``seed``, ``seed + 1``, …) whose metadata satisfies ``want``: its
    current trace and the adatom's displacement, nm."""
    for s in range(seed, seed + 500):
        m = SimulatedMicroscope(tip=tip, seed=s)
        a = m.true_adatom_positions_nm()[0]
        r = m.lateral_manipulation(a + np.asarray(start_rel_nm), a + np.asarray(end_rel_nm), 10.0, g)
        dist = float(np.linalg.norm(r.metadata["true_after_nm"][0] - r.metadata["true_before_nm"][0]))
        if want(r.metadata, dist):
            return r.current_A, dist
    raise RuntimeError(f"no drag on {tip} with the wanted outcome in 500 seeds from {seed}")


def trace_kind_examples(tip: str = "tip2", seed: int = 0) -> list[dict]:
    """One simulated current trace of each kind docs/TRACES.md names, moved and not moved, on ``tip``.

    Returns dicts with ``kind``, ``trace`` (A), ``distance_nm`` and ``moved``. The moved kinds and the pass over
    an adatom that stays are real drags of the simulated microscope (the first seed from ``seed`` on with that
    outcome); the tip instability and the hop and back are the same tip's trace model with that event forced.
    """
    out = []

    def add(kind, trace, dist):
        out.append({"kind": kind, "trace": np.asarray(trace), "distance_nm": float(dist), "moved": dist > 0.1})

    add("pulled, several hops: the sawtooth",
        *_drag(tip, seed, (0.0, 0.0), (1.5, 0.3), 5.0, lambda md, d: md["n_hops"] >= 5 and d > 0.5))
    add("small move: one hop", *_drag(tip, seed, (0.0, 0.0), (0.3, 0.0), 5.0,
                                      lambda md, d: md["n_hops"] == 1 and 0.1 < d < 0.25))
    add("sliding (9 µA/V): only the capture shows",
        *_drag(tip, seed, (0.0, 0.0), (1.5, 0.3), 9.0, lambda md, d: md["n_hops"] >= 5 and d > 0.5))
    add("the tip passes over an adatom that stays",
        *_drag(tip, seed, (-0.6, 0.0), (0.9, 0.0), 2.0, lambda md, d: d < 0.01 and md["moved_index"] is not None))
    tt = get_tip(tip).trace
    n, end = 1500, np.array([1.5, 0.0])
    none_near = TraceGeometry(start_nm=np.zeros(2), end_nm=end, adatoms_nm=np.array([[0.75, 2.0]]))
    rng = np.random.default_rng(seed)
    for _ in range(500):
        tr = physical_current_trace(n, none_near, 10.0, 5.0, replace(tt, instability_per_nm=1.0), rng)
        if np.abs(np.diff(tr)).max() > 0.15 * tr.mean():
            break
    add("tip instability, no adatom near the path", tr, 0.0)
    over = TraceGeometry(start_nm=np.zeros(2), end_nm=end, adatoms_nm=np.array([[0.5, 0.0]]))
    add("hop and back: the trace shows a hop, the scans none",
        physical_current_trace(n, over, 10.0, 5.0, replace(tt, hop_back_prob=1.0, instability_per_nm=0.0),
                               np.random.default_rng(seed + 1)), 0.0)
    return out
