"""Fidelity from data: the simulator's statistics beside the published dataset's.

The simulator is calibrated against the paper's text; this module checks it against the paper's data. Each
manipulation of the published dataset (its commanded tip path relative to the adatom, bias and conductance) is
replayed on the simulated microscope (:func:`replay_on_simulator`), and the two sets are compared
(:func:`compare_with_simulator`):

* trace features, for moved and not-moved manipulations apart (moved: the adatom went more than
  :data:`~atomlib.traces.MOVED_THRESHOLD_NM`): length (samples), spike height (the largest rise of |I| above
  its median, relative to the median), the paper's formula statistic max dI/dτ / σ(I), the white-noise level
  (relative to the median current) and the noise spectrum (Welch, per sample: the published traces carry no
  sampling rate);
* the movement-distance distribution;
* success (the adatom within a/√3 of the target after the manipulation) and movement against bias and
  conductance;
* the paper's CNN trained on each set and tested on held-out traces of both (:func:`cross_train`).

Each comparison of distributions carries the two-sample Kolmogorov–Smirnov statistic (0: the same, 1: disjoint).
Everything takes data and returns numbers; :func:`read_manipulations` is the one reader (an episode log).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy import signal, stats

from atomlib.classifier import ClassifierConfig, MovementClassifier, classification_metrics
from atomlib.classifier_data import TraceDataset
from atomlib.data.store import EpisodeLog
from atomlib.lattice import success_threshold_nm
from atomlib.sim.microscope import SimulatedMicroscope
from atomlib.traces import MOVED_THRESHOLD_NM, EmpiricalFormula, TraceError, validate_trace

__all__ = [
    "FEATURES",
    "SPECTRUM_SEGMENT_SAMPLES",
    "FidelityResult",
    "Manipulations",
    "compare_with_simulator",
    "cross_train",
    "manipulations_from_log",
    "noise_spectrum",
    "read_manipulations",
    "replay_on_simulator",
    "skipped",
    "trace_features",
]

FEATURES = ("samples", "spike_height_rel", "slope_over_std", "noise_rel")
"""Per-trace features (:func:`trace_features`): length, samples; spike height, relative to the median |I|;
max dI/dτ / σ(I) (the empirical formula's statistic); white-noise level, relative to the median |I|."""
SPECTRUM_SEGMENT_SAMPLES = 64
"""Welch segment of the noise spectrum, samples (every simulated trace has at least 64)."""
_TABLE_COLUMNS = ("displacement_nm", "moved", "success", "bias_mV", "conductance_uA_per_V")
_MAD_TO_STD = 1.4826  # σ of white noise from the median absolute deviation


@dataclass
class Manipulations:
    """One source's manipulations, one row each, with their current traces."""

    name: str
    """Where they come from (``published``, ``simulator``)."""
    table: pd.DataFrame
    """``displacement_nm``, ``moved``, ``success``, ``bias_mV``, ``conductance_uA_per_V`` and the commanded
    geometry relative to the adatom before: ``start_x_nm``/``start_y_nm``, ``end_x_nm``/``end_y_nm`` (tip path),
    ``target_x_nm``/``target_y_nm``."""
    traces: list[np.ndarray]
    """Current trace of each row, A."""

    def __post_init__(self) -> None:
        missing = sorted(set(_TABLE_COLUMNS) - set(self.table.columns))
        if missing:
            raise ValueError(f"Manipulations {self.name!r}: table lacks columns {missing}")
        if len(self.table) != len(self.traces):
            raise ValueError(f"Manipulations {self.name!r}: {len(self.table)} rows but {len(self.traces)} traces")

    def __len__(self) -> int:
        return len(self.traces)

    def dataset(self) -> TraceDataset:
        """The labelled traces (moved as label, displacement as distance) for the classifier."""
        t = self.table
        return TraceDataset(list(self.traces), t["moved"].to_numpy(bool), t["displacement_nm"].to_numpy(float),
                            meta={"source": self.name})


def skipped(reason: str) -> dict[str, Any]:
    """The fidelity metrics of a run without the published dataset: ``{"skipped": True, "reason": ...}``."""
    return {"skipped": True, "reason": str(reason)}


# -- reading ------------------------------------------------------------------------------------------------
def manipulations_from_log(log: pd.DataFrame, traces_by_row: Sequence[np.ndarray | None],
                           name: str = "published") -> tuple[Manipulations, int]:
    """The manipulations of an episode log (one row per manipulation, :mod:`atomlib.data.schema`) whose trace is
    readable (:func:`~atomlib.traces.validate_trace`) and whose positions are finite; returns them with the
    number of rows left out."""
    xy = lambda p: log[[f"{p}_x_nm", f"{p}_y_nm"]].to_numpy(float)
    before, after, target = xy("atom_before"), xy("atom_after"), xy("target")
    start, end = xy("tip_start") - before, xy("tip_end") - before
    d = np.linalg.norm(after - before, axis=1)
    keep, traces = [], []
    for i, tr in enumerate(traces_by_row):
        if tr is None or not np.isfinite(d[i]) or not np.all(np.isfinite(target[i])):
            continue
        try:
            traces.append(validate_trace(tr))
        except TraceError:
            continue
        keep.append(i)
    k = np.asarray(keep, dtype=int)
    table = pd.DataFrame({
        "displacement_nm": d[k], "moved": d[k] > MOVED_THRESHOLD_NM, "success": log["success"].to_numpy(bool)[k],
        "bias_mV": log["bias_mV"].to_numpy(float)[k],
        "conductance_uA_per_V": log["conductance_uA_per_V"].to_numpy(float)[k],
        "start_x_nm": start[k, 0], "start_y_nm": start[k, 1], "end_x_nm": end[k, 0], "end_y_nm": end[k, 1],
        "target_x_nm": (target - before)[k, 0], "target_y_nm": (target - before)[k, 1],
    })
    return Manipulations(name, table, traces), len(log) - len(k)


def read_manipulations(log_root: str | os.PathLike, name: str = "published") -> tuple[Manipulations, int]:
    """:func:`manipulations_from_log` of the episode log at ``log_root`` (e.g. the ingest stage's
    ``data/ingest/episodes``, converted from the published dataset)."""
    log = EpisodeLog(log_root, durable=False)
    df = log.read()
    rows: list[np.ndarray | None] = []
    for ep in log.episodes():
        tr = log.traces(ep)
        rows.extend(tr.get(int(s)) for s in df.loc[df["episode"] == ep, "step"])
    return manipulations_from_log(df, rows, name)


# -- the simulator's twin of a data set ---------------------------------------------------------------------
def replay_on_simulator(real: Manipulations, *, tips: Sequence[str] = ("tip1", "tip2", "tip3"), seed: int = 0,
                        species: str = "ag", max_rows: int | None = None) -> tuple[Manipulations, int]:
    """Each manipulation of ``real`` (its tip path and target relative to the adatom, bias and conductance) done
    on a simulated microscope; rows go to ``tips`` in turn, one microscope per tip.

    The displacement and success come from the simulator's true positions (what the scans of the real data
    measure to within 0.01–0.02 nm). Returns the simulated manipulations and the number of rows the simulator
    refused (outside its safety limits) or could not do (a tip path shorter than 1 pm); ``max_rows`` replays an
    evenly spaced subset.
    """
    if not tips:
        raise ValueError("tips must name at least one tip condition")
    t = real.table
    idx = np.arange(len(t))
    if max_rows is not None and len(idx) > max_rows:
        idx = np.unique(np.linspace(0, len(idx) - 1, int(max_rows)).round().astype(int))
    children = np.random.SeedSequence(seed).spawn(len(tips))
    mics = [SimulatedMicroscope(species=species, tip=tip, seed=int(c.generate_state(1)[0]))
            for tip, c in zip(tips, children)]
    threshold = success_threshold_nm()
    rows, traces, refused = [], [], 0
    for j, i in enumerate(idx):
        mic = mics[j % len(mics)]
        p = mic.true_adatom_positions_nm()[0]
        if np.linalg.norm(p) > 3.0:  # keep the adatom near the origin, as an experiment re-centres
            mic.place_adatoms([[0.0, 0.0]])
            p = mic.true_adatom_positions_nm()[0]
        r = t.iloc[int(i)]
        s = p + np.array([r["start_x_nm"], r["start_y_nm"]])
        e = p + np.array([r["end_x_nm"], r["end_y_nm"]])
        if np.linalg.norm(e - s) < 1e-3:
            refused += 1
            continue
        try:
            m = mic.lateral_manipulation(s, e, float(r["bias_mV"]), float(r["conductance_uA_per_V"]))
            trace = validate_trace(m.current_A)
        except ValueError:  # a safety limit of the simulated instrument, or a trace it could not record
            refused += 1
            continue
        before, after = m.metadata["true_before_nm"], m.metadata["true_after_nm"]
        if len(after) == 0:  # the adatom is gone: start again from a fresh one
            mic.place_adatoms([[0.0, 0.0]])
            refused += 1
            continue
        d = float(np.max(np.linalg.norm(after - before, axis=1)))
        goal = p + np.array([r["target_x_nm"], r["target_y_nm"]])
        err = float(np.min(np.linalg.norm(after - goal, axis=1)))
        rows.append({**{k: r[k] for k in t.columns if k not in ("displacement_nm", "moved", "success")},
                     "displacement_nm": d, "moved": d > MOVED_THRESHOLD_NM, "success": err < threshold})
        traces.append(trace)
    table = pd.DataFrame(rows, columns=list(t.columns)) if rows else pd.DataFrame(columns=list(t.columns))
    return Manipulations("simulator", table.astype({"moved": bool, "success": bool}), traces), refused


# -- trace statistics ---------------------------------------------------------------------------------------
def trace_features(traces: Sequence[np.ndarray]) -> pd.DataFrame:
    """:data:`FEATURES` of each trace (sign-flipped first when the current is negative, like the CNN's input)."""
    formula = EmpiricalFormula()
    out = []
    for i, tr in enumerate(traces):
        try:
            x = validate_trace(tr)
        except TraceError as exc:
            raise TraceError(f"trace {i}: {exc}") from None
        if x.mean() < 0:
            x = -x
        med = float(np.median(x))
        scale = abs(med) if med != 0 else float(np.mean(np.abs(x)))
        noise = _MAD_TO_STD * float(np.median(np.abs(np.diff(x) - np.median(np.diff(x))))) / math.sqrt(2)
        out.append({"samples": float(x.size), "spike_height_rel": (float(x.max()) - med) / scale,
                    "slope_over_std": formula.score(x), "noise_rel": noise / scale})
    return pd.DataFrame(out, columns=list(FEATURES))


def noise_spectrum(traces: Sequence[np.ndarray], segment: int = SPECTRUM_SEGMENT_SAMPLES
                   ) -> tuple[np.ndarray, np.ndarray | None]:
    """Mean Welch power spectrum of the relative current fluctuation I/median(I) − 1 (linear trend removed per
    segment) over the traces of at least ``segment`` samples: (frequency in cycles per sample, power per
    cycle-per-sample); the power is None when no trace is long enough."""
    freq = np.fft.rfftfreq(segment)
    acc, n = np.zeros(freq.size), 0
    for tr in traces:
        x = np.abs(np.asarray(tr, dtype=float))
        if x.size < segment:
            continue
        med = float(np.median(x))
        if not med > 0:
            continue
        _, p = signal.welch(x / med - 1.0, fs=1.0, nperseg=segment, detrend="linear")
        acc += p
        n += 1
    return freq, (acc / n if n else None)


def _summary(v: np.ndarray) -> dict[str, Any]:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0, "mean": None, "median": None, "q25": None, "q75": None}
    q25, med, q75 = np.quantile(v, [0.25, 0.5, 0.75])
    return {"n": int(v.size), "mean": float(v.mean()), "median": float(med), "q25": float(q25), "q75": float(q75)}


def _ks(a: np.ndarray, b: np.ndarray) -> float | None:
    a, b = np.asarray(a, float), np.asarray(b, float)
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    return float(stats.ks_2samp(a, b).statistic) if a.size and b.size else None


def _rates_by_bin(values: np.ndarray, flags: np.ndarray, edges: np.ndarray) -> tuple[list[float | None], list[int]]:
    which = np.clip(np.digitize(values, edges[1:-1]), 0, len(edges) - 2)
    rates, counts = [], []
    for b in range(len(edges) - 1):
        m = which == b
        counts.append(int(m.sum()))
        rates.append(float(flags[m].mean()) if m.any() else None)
    return rates, counts


# -- the comparison -----------------------------------------------------------------------------------------
@dataclass
class FidelityResult:
    """The published and the simulated manipulations side by side; :meth:`metrics` is the JSON of the step."""

    real: Manipulations
    sim: Manipulations
    features: dict[str, pd.DataFrame]
    """:func:`trace_features` of each set, keyed by set name (``published``, ``simulator``)."""
    spectra: dict[str, dict[str, np.ndarray | None]]
    """Noise power spectrum of each set, ``moved`` and ``stayed`` traces apart (``frequency`` shared)."""
    distance_edges_nm: np.ndarray
    """Bins of the movement-distance histograms, nm."""
    bias_edges_mV: np.ndarray
    conductance_edges_uA_per_V: np.ndarray
    cross: dict[str, Any]
    """:func:`cross_train`'s report."""
    left_out: dict[str, int]
    """Rows left out: unreadable published rows, rows the simulator refused."""

    def sets(self) -> list[Manipulations]:
        return [self.real, self.sim]

    def metrics(self) -> dict[str, Any]:
        """Every statistic of both sets, with the KS statistic of each pair of distributions."""
        out: dict[str, Any] = {"skipped": False, "n": {s.name: len(s) for s in self.sets()},
                               "left_out": dict(self.left_out), "features": {}}
        for f in FEATURES:
            per: dict[str, Any] = {}
            for cls, want in (("moved", True), ("stayed", False)):
                vals = {s.name: self.features[s.name][f].to_numpy()[s.table["moved"].to_numpy(bool) == want]
                        for s in self.sets()}
                per[cls] = {**{k: _summary(v) for k, v in vals.items()}, "ks": _ks(*vals.values())}
            out["features"][f] = per
        freq = self.spectra["frequency"]
        out["noise_spectrum"] = {"frequency_per_sample": freq.tolist(),
                                 **{name: {cls: (None if p is None else p.tolist()) for cls, p in d.items()}
                                    for name, d in self.spectra.items() if name != "frequency"}}
        d = {s.name: s.table["displacement_nm"].to_numpy(float) for s in self.sets()}
        out["distance"] = {"edges_nm": self.distance_edges_nm.tolist(), "ks": _ks(*d.values()),
                           **{k: {"moved_fraction": float(np.mean(v > MOVED_THRESHOLD_NM)) if v.size else None,
                                  "moved_nm": _summary(v[v > MOVED_THRESHOLD_NM]),
                                  "density": (np.histogram(v, self.distance_edges_nm, density=True)[0].tolist()
                                              if v.size else None)} for k, v in d.items()}}
        for col, edges in (("bias_mV", self.bias_edges_mV), ("conductance_uA_per_V", self.conductance_edges_uA_per_V)):
            block: dict[str, Any] = {"edges": edges.tolist()}
            for s in self.sets():
                x = s.table[col].to_numpy(float)
                succ, n = _rates_by_bin(x, s.table["success"].to_numpy(bool), edges)
                moved, _ = _rates_by_bin(x, s.table["moved"].to_numpy(bool), edges)
                block[s.name] = {"success": succ, "moved": moved, "n": n}
            out[f"by_{col}"] = block
        out["cross_training"] = self.cross
        return out


def _edges(col: str, sets: Sequence[Manipulations], bins: int) -> np.ndarray:
    """``bins`` equal bins over the range of ``col`` in all ``sets``."""
    v = np.concatenate([s.table[col].to_numpy(float) for s in sets])
    lo, top = float(np.nanmin(v)), float(np.nanmax(v))
    return np.linspace(lo, top if top > lo else lo + 1e-9, bins + 1)


def _split(ds: TraceDataset, test_fraction: float, seed: int, max_traces: int | None) -> tuple[TraceDataset, TraceDataset]:
    if max_traces is not None and len(ds) > max_traces:
        ds = ds.subset(np.sort(np.random.default_rng(seed).permutation(len(ds))[:max_traces]))
    if len(ds) < 2:
        raise ValueError(f"{ds.meta.get('source')}: {len(ds)} labelled trace(s); at least 2 are needed to train and test")
    train, test = ds.split(test_fraction, seed=seed)
    if len(test) == 0:  # a tiny set: hold out one trace rather than none
        train, test = ds.subset(np.arange(1, len(ds))), ds.subset([0])
    return train, test


def cross_train(a: TraceDataset, b: TraceDataset, *, config: ClassifierConfig | None = None, seed: int = 0,
                test_fraction: float = 0.2, max_traces: int | None = None) -> dict[str, Any]:
    """The paper's CNN trained on each data set and tested on held-out traces of both.

    Returns ``{"train_<a>": {"test_<a>": metrics, "test_<b>": metrics}, "train_<b>": {...}, "n_train": {...}}``
    with :func:`~atomlib.classifier.classification_metrics`; sets are named by their ``meta["source"]``. Each set is
    first cut to ``max_traces`` (a seeded random subset), so the cost stays bounded.
    """
    names = [str(ds.meta.get("source", f"set{i}")) for i, ds in enumerate((a, b))]
    if names[0] == names[1]:
        raise ValueError(f"both data sets are called {names[0]!r}; give them different meta['source']")
    parts = {n: _split(ds, test_fraction, seed, max_traces) for n, ds in zip(names, (a, b))}
    out: dict[str, Any] = {"n_train": {n: len(p[0]) for n, p in parts.items()}}
    for n, (train, _) in parts.items():
        clf = MovementClassifier(config, seed=seed)
        clf.fit(train)
        out[f"train_{n}"] = {f"test_{m}": classification_metrics(clf.predict(test.traces), test.labels)
                             for m, (_, test) in parts.items()}
    return out


def compare_with_simulator(real: Manipulations, *, tips: Sequence[str] = ("tip1", "tip2", "tip3"), seed: int = 0,
                           max_traces: int | None = 2000, epochs: int = 4, left_out: int = 0,
                           distance_bins: int = 30, param_bins: int = 5) -> FidelityResult:
    """Replay ``real`` on the simulator (up to ``max_traces`` rows) and compare the two (see the module doc).

    ``epochs``: passes of each CNN of :func:`cross_train` (the paper's 8 is more than the comparison needs);
    ``left_out``: rows of the source already left out (reported with the simulator's refusals).
    """
    if len(real) == 0:
        raise ValueError(f"{real.name}: no manipulation with a readable trace to compare")
    sim, refused = replay_on_simulator(real, tips=tips, seed=seed, max_rows=max_traces)
    if len(sim) == 0:
        raise ValueError(f"the simulator refused every one of the {len(real)} manipulations of {real.name}")
    feats = {s.name: trace_features(s.traces) for s in (real, sim)}
    spectra: dict[str, Any] = {}
    for s in (real, sim):
        moved = s.table["moved"].to_numpy(bool)
        for cls, want in (("moved", True), ("stayed", False)):
            spectra["frequency"], p = noise_spectrum([t for t, m in zip(s.traces, moved) if m == want])
            spectra.setdefault(s.name, {})[cls] = p
    d_all = np.concatenate([real.table["displacement_nm"].to_numpy(float), sim.table["displacement_nm"].to_numpy(float)])
    hi = max(float(np.nanquantile(d_all, 0.995)), 3 * MOVED_THRESHOLD_NM)
    cross = cross_train(real.dataset(), sim.dataset(), config=ClassifierConfig(epochs=int(epochs)), seed=seed,
                        max_traces=max_traces)
    return FidelityResult(real, sim, feats, spectra, np.linspace(0.0, hi, distance_bins + 1),
                          _edges("bias_mV", (real, sim), param_bins), _edges("conductance_uA_per_V", (real, sim), param_bins),
                          cross,
                          {real.name: int(left_out), "simulator_refused": int(refused)})
