"""Labelled current traces for the movement classifier: datasets, labels, and a simulated "earlier experiment".

The paper pretrained its CNN on ~10 000 labelled traces of an earlier experiment. Here they come from the
published traces (:func:`dataset_from_arrays`) or from the simulator (:func:`simulate_labelled_traces`, the only
code of the classifier that needs :mod:`atomlib.sim`). A trace is labelled moved when the adatom went more than
:data:`~atomlib.traces.MOVED_THRESHOLD_NM` between the scans (or true positions) before and after.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from atomlib.sim.microscope import SimulatedMicroscope
from atomlib.sim.presets import get_species
from atomlib.traces import MOVED_THRESHOLD_NM, TraceError, validate_trace

__all__ = [
    "TraceDataset",
    "check_labels",
    "dataset_from_arrays",
    "labels_from_positions",
    "simulate_labelled_traces",
]


def check_labels(labels: Any, n: int) -> np.ndarray:
    """``n`` moved labels (booleans or 0/1, 1 = moved) as a boolean array; ValueError naming what is wrong."""
    y = np.asarray(labels)
    if y.shape != (n,):
        raise ValueError(f"need one label per trace: {n} traces, labels of shape {y.shape}")
    if y.dtype.kind == "b":
        return y.astype(bool)
    if y.dtype.kind in "iuf" and np.all(np.isin(y, (0, 1))):
        return y.astype(bool)
    raise ValueError(f"labels must be booleans or 0/1 (1 = moved), got values {np.unique(y)[:5]!r}")


@dataclass
class TraceDataset:
    """Labelled current traces: one entry per manipulation."""

    traces: list[np.ndarray]
    """Current traces, A (variable length)."""
    labels: np.ndarray
    """True where the adatom moved (displacement > 0.1 nm between the scans/true positions before and after)."""
    distances_nm: np.ndarray | None = None
    """Displacement of the adatom, nm (NaN where unknown)."""
    tips: np.ndarray | None = None
    """Tip condition of each manipulation (names)."""
    n_hops: np.ndarray | None = None
    """Hops in the simulator's chain (simulated data only)."""
    meta: dict[str, Any] = field(default_factory=dict)
    """Where the data came from."""

    def __post_init__(self) -> None:
        self.labels = np.asarray(self.labels, dtype=bool)
        n = len(self.traces)
        for name in ("labels", "distances_nm", "tips", "n_hops"):
            v = getattr(self, name)
            if v is not None and len(v) != n:
                raise ValueError(f"TraceDataset.{name} has {len(v)} entries for {n} traces")

    def __len__(self) -> int:
        return len(self.traces)

    def subset(self, index: Any) -> TraceDataset:
        """The entries at ``index`` (a boolean mask or integer indices)."""
        idx = np.arange(len(self))[np.asarray(index)]
        pick = lambda v: None if v is None else np.asarray(v)[idx]
        return TraceDataset([self.traces[i] for i in idx], self.labels[idx], pick(self.distances_nm),
                            pick(self.tips), pick(self.n_hops), dict(self.meta))

    def split(self, test_fraction: float, seed: int = 0) -> tuple[TraceDataset, TraceDataset]:
        """A random (train, test) split."""
        if not 0 < test_fraction < 1:
            raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction!r}")
        order = np.random.default_rng(seed).permutation(len(self))
        k = round(test_fraction * len(self))
        return self.subset(np.sort(order[k:])), self.subset(np.sort(order[:k]))

    @staticmethod
    def concat(parts: Sequence[TraceDataset]) -> TraceDataset:
        """Join several datasets."""
        def cat(name):
            vals = [getattr(p, name) for p in parts]
            return None if any(v is None for v in vals) else np.concatenate(vals)
        return TraceDataset([t for p in parts for t in p.traces], np.concatenate([p.labels for p in parts]),
                            cat("distances_nm"), cat("tips"), cat("n_hops"), {"parts": [p.meta for p in parts]})


def labels_from_positions(before_nm: Any, after_nm: Any, threshold_nm: float = MOVED_THRESHOLD_NM) -> np.ndarray:
    """Moved labels from adatom positions before and after each manipulation ((n, 2) nm each, from scans)."""
    b = np.asarray(before_nm, dtype=float).reshape(-1, 2)
    a = np.asarray(after_nm, dtype=float).reshape(-1, 2)
    if a.shape != b.shape:
        raise ValueError(f"before_nm {b.shape} and after_nm {a.shape} differ")
    return np.linalg.norm(a - b, axis=1) > threshold_nm


def dataset_from_arrays(
    traces: Sequence[Any],
    labels: Any | None = None,
    *,
    distances_nm: Any | None = None,
    tips: Any | None = None,
    moved_threshold_nm: float = MOVED_THRESHOLD_NM,
    source: str = "arrays",
) -> TraceDataset:
    """Labelled traces from plain arrays, e.g. the published dataset's ``transitions.info.current_series``.

    Give ``labels`` (True/1 = moved) or ``distances_nm`` (the displacement between the scans before and
    after; moved when > ``moved_threshold_nm``). Each trace is checked (:func:`validate_trace`); a bad one
    raises naming its index. Only transitions whose before/after positions both came from scans carry a valid
    label (the paper skipped scans too); leave the others out.
    """
    tr = list(traces)
    for i, t in enumerate(tr):
        try:
            tr[i] = validate_trace(t)
        except TraceError as exc:
            raise TraceError(f"trace {i}: {exc}") from None
    d = None if distances_nm is None else np.asarray(distances_nm, dtype=float).ravel()
    if labels is None:
        if d is None:
            raise ValueError("give labels or distances_nm")
        if d.shape != (len(tr),) or not np.all(np.isfinite(d)):
            raise ValueError(f"distances_nm must be {len(tr)} finite values, got shape {d.shape}")
        y = d > moved_threshold_nm
    else:
        y = check_labels(labels, len(tr))
    return TraceDataset(tr, y, d, None if tips is None else np.asarray(tips), None, {"source": source})


def simulate_labelled_traces(
    n: int,
    *,
    tips: Sequence[Any] = ("tip1", "tip2", "tip3"),
    seed: int = 0,
    species: str = "ag",
    random_action_fraction: float = 0.5,
    moved_threshold_nm: float = MOVED_THRESHOLD_NM,
) -> TraceDataset:
    """Labelled traces of a simulated "earlier experiment": ``n`` manipulations spread evenly over ``tips``.

    Half the manipulations (``random_action_fraction``) are uniformly random actions in the env's ranges (tip
    start within ±0.4 nm of the adatom, end within ±2 nm, bias and conductance over the species' ranges), like
    an untrained agent's; the rest aim at a random target 0.288–2 nm away with a random overshoot, like a
    trained one's. Labels come from the true positions before and after (moved if > 0.1 nm), which is what
    scans give to within vision's 0.01–0.02 nm. Hazards are on, so the rare tip changes and their current
    steps appear too.

    Parameters
    ----------
    n : number of traces.
    tips : tip preset names or :class:`~atomlib.sim.presets.TipCondition` objects.
    seed : seed of everything (the microscopes and the actions).
    """
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if not tips:
        raise ValueError("tips must name at least one tip condition")
    if not 0.0 <= random_action_fraction <= 1.0:
        raise ValueError(f"random_action_fraction must be in [0, 1], got {random_action_fraction!r}")
    sp = get_species(species)
    (vlo, vhi), (glo, ghi) = sp.bias_mV, sp.conductance_uA_per_V
    ss = np.random.SeedSequence(seed)
    counts = np.full(len(tips), n // len(tips))
    counts[: n % len(tips)] += 1
    traces, labels, dists, names, hops = [], [], [], [], []
    for tip, k, child in zip(tips, counts, ss.spawn(len(tips))):
        s_mic, s_act = child.spawn(2)
        mic = SimulatedMicroscope(species=sp, tip=tip, seed=int(s_mic.generate_state(1)[0]))
        rng = np.random.default_rng(s_act)
        for _ in range(int(k)):
            p = mic.true_adatom_positions_nm()[0]
            if np.linalg.norm(p) > 3.0:  # keep the adatom near the origin, as an experiment re-centres
                mic.place_adatoms([[0.0, 0.0]])
                p = mic.true_adatom_positions_nm()[0]
            if rng.random() < random_action_fraction:
                start = p + rng.uniform(-0.4, 0.4, 2)
                end = p + rng.uniform(-2.0, 2.0, 2)
            else:
                d = rng.uniform(sp.a_nm, 2.0)
                th = rng.uniform(0, 2 * math.pi)
                u = np.array([math.cos(th), math.sin(th)])
                start = p + rng.normal(0.0, 0.05, 2)
                end = p + (1.02 * d + rng.uniform(0.0, 0.15)) * u
            if np.linalg.norm(end - start) < 1e-3:
                end = start + np.array([0.05, 0.0])
            m = mic.lateral_manipulation(start, end, float(rng.uniform(vlo, vhi)), float(rng.uniform(glo, ghi)))
            md = m.metadata
            before, after = md["true_before_nm"], md["true_after_nm"]
            if len(after) == 0:  # adatom gone (cannot happen without a pick-up that keeps it)
                mic.place_adatoms([[0.0, 0.0]])
                continue
            dist = float(np.max(np.linalg.norm(after - before, axis=1)))
            traces.append(m.current_A)
            labels.append(dist > moved_threshold_nm)
            dists.append(dist)
            names.append(tip if isinstance(tip, str) else tip.name)
            hops.append(int(md["n_hops"]))
    return TraceDataset(traces, np.array(labels), np.array(dists), np.array(names), np.array(hops),
                        {"source": "simulated", "seed": seed, "species": sp.key,
                         "tips": [t if isinstance(t, str) else t.name for t in tips]})
