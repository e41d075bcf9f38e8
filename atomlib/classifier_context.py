"""Did the adatom move? A classifier that reads the current trace *together with what the agent knows*.

The paper's CNN (:mod:`atomlib.classifier`) sees a standardised trace and nothing else. The main confounder
of a real trace is the tip passing over an adatom that does not move: the current rises there as it does at a
hop. Whoever commanded the manipulation knows where along the path that crossing is (the tip path is
commanded, the adatom's position is the last scan's), so the trace can be read against it:

* :func:`context_inputs` — per manipulation, ``CONTEXT_CHANNELS`` channels over ``bins`` equal stretches of
  the tip path (the trace relative to its median; the high-pass residual's max and min, which keep a
  one-sample spike; the largest rise and fall between samples in noise units, the pulling sawtooth's teeth;
  the tip's signed distance along the path past the adatom; its proximity to the adatom; the step score —
  the mean of the next samples minus that of the previous ones in noise units, which shows a hop's jump
  through the white noise; the path left to the end) and ``N_GLOBALS``
  numbers (setpoint current G·V, path length, where the path starts/ends/passes relative to the adatom, the
  hop spikes :func:`~atomlib.landing.detect_hops` finds before and after the crossing, the baseline step, the
  noise, the empirical formula's score, and how the current past the crossing differs from before it: its
  level, its roughness, its share of stretches with a sharp fall — a pulled adatom stays under the tip, a
  still one is left behind — and where the bump near the crossing peaks, its centroid and width relative to
  the adatom's position: a single hop cuts the bump and shifts it by one site; the sawtooth's teeth — how far
  before the end the last one is, how many in the last 0.35 nm, their number against the hops the path
  allows: an adatom pulled to the end hops until about one hop before it, a chain that broke stops early; the
  step score where the first hop must sit, one hop length plus the lag past the adatom, where a passed adatom's
  hop-and-back would (just past it) and its way back, and the largest elsewhere — a one-hop move jumps at one
  place, a hop and back at another, a tip instability anywhere).
* :class:`ContextNet` — a small 1-D CNN over the channels (global max and mean pooling), an MLP over the
  numbers, a joint head; one logit.
* :class:`ContextClassifier` — an ensemble of ``members`` such nets (different seeds): P(moved) is their mean,
  the spread of their probabilities its uncertainty (:meth:`~ContextClassifier.predict_uncertainty`), which
  :class:`~atomlib.scan_policy.ContextScanPolicy` scans on. Inputs are normalised with the training
  set's statistics (saved with the weights).

Bias and conductance enter only as the setpoint current the trace itself shows (the env hands a scan policy
the trace and the tip path, not the bias and conductance). Bad input raises
:class:`~atomlib.traces.TraceError` naming the manipulation.
"""

from __future__ import annotations

import functools
import io
import math
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.ndimage import median_filter
from scipy.special import expit
from torch import nn

from atomlib.classifier import classification_metrics
from atomlib.context_data import ContextDataset
from atomlib.data.safeload import read_regular_file
from atomlib.data.store import atomic_write
from atomlib.landing import hops_on_baseline
from atomlib.torch_state import state_to_arrays, state_to_tensors
from atomlib.traces import TraceError, median_1d, slope_score, trace_and_stats

__all__ = ["CONTEXT_CHANNELS", "HISTORY_LENGTH", "N_ACTION_GLOBALS", "N_GLOBALS", "N_HISTORY_GLOBALS",
           "N_TRACE_GLOBALS", "ContextClassifier", "ContextConfig", "ContextNet", "action_inputs", "balanced_metrics",
           "class_weights", "context_inputs", "history_inputs", "tip_history"]

CONTEXT_CHANNELS = 9
N_TRACE_GLOBALS = 32
"""Numbers read from the trace against the tip path (see :func:`context_inputs`)."""
N_ACTION_GLOBALS = 3
"""The action's bias and conductance (log10 |V|/mV, log10 G/(µA/V)) and whether they are known (1/0)."""
N_HISTORY_GLOBALS = 2
"""The tip's recent history: the share of its last labelled manipulations that moved the adatom, and how many
there were (log1p(n) / log1p(HISTORY_LENGTH)); zeros without history."""
HISTORY_LENGTH = 50
"""Labelled manipulations of the same tip the history looks back over."""
N_GLOBALS = N_TRACE_GLOBALS + N_ACTION_GLOBALS + N_HISTORY_GLOBALS
_FORMAT = "atomlib.classifier_context"
_FORMAT_VERSION = 3
_MAX_BYTES = 2**28
_PROXIMITY_NM = 0.2
"""Width of the proximity channel (about an adatom's apparent radius in the current), nm."""
_STEP_SAMPLES = 10
"""Half-window of the step score (mean of the next samples minus mean of the previous ones), samples."""
_TOOTH_SIGMA = 5.0
"""A step score this many robust noise units up is a tooth of the pulling sawtooth (a hop)."""
_HOP_NM = 0.167
"""The hop length on Ag(111) (fcc to hcp, a/√3): the sawtooth's period along the path, nm."""


def balanced_metrics(predicted: Any, labels: Any) -> dict[str, Any]:
    """:func:`~atomlib.classifier.classification_metrics` plus ``balanced_accuracy`` = (TPR + TNR)/2 (None when
    a class is absent)."""
    m = classification_metrics(predicted, labels)
    m["balanced_accuracy"] = None if m["tpr"] is None or m["tnr"] is None else (m["tpr"] + m["tnr"]) / 2
    return m


def class_weights(labels: Any, tips: Any = None) -> np.ndarray:
    """Loss weight of each manipulation, (n,) float32: each class weighs half of the total (a class's weight
    capped at 10), over the whole set or, with ``tips``, within each tip (a tip with only one class: 1)."""
    y = np.asarray(labels, dtype=bool).reshape(-1)
    groups = np.zeros(len(y), dtype=int) if tips is None else np.unique(np.asarray(tips), return_inverse=True)[1]
    w = np.ones(len(y), np.float32)
    for k in np.unique(groups):
        m = groups == k
        frac = float(y[m].mean())
        if 0 < frac < 1:
            w[m & y], w[m & ~y] = min(0.5 / frac, 10.0), min(0.5 / (1 - frac), 10.0)
    return w


def action_inputs(bias_mV: Any = None, conductance_uA_per_V: Any = None) -> np.ndarray:
    """The action's part of the numbers, (N_ACTION_GLOBALS,): log10 |V| (mV), log10 G (µA/V), 1; zeros when
    either is unknown (None or not a finite positive number)."""
    try:
        v, g = abs(float(bias_mV)), float(conductance_uA_per_V)
    except (TypeError, ValueError):
        return np.zeros(N_ACTION_GLOBALS, np.float32)
    if not (math.isfinite(v) and math.isfinite(g) and v > 0 and g > 0):
        return np.zeros(N_ACTION_GLOBALS, np.float32)
    return np.array([math.log10(v), math.log10(g), 1.0], np.float32)


def history_inputs(moved_share: Any = None, n_labelled: Any = 0) -> np.ndarray:
    """The history's part of the numbers, (N_HISTORY_GLOBALS,): the moved share of the tip's last ``n_labelled``
    labelled manipulations and log1p(n)/log1p(HISTORY_LENGTH); zeros without any."""
    try:
        n = min(int(n_labelled), HISTORY_LENGTH)
        share = float(moved_share) if n > 0 else 0.0
    except (TypeError, ValueError):
        return np.zeros(N_HISTORY_GLOBALS, np.float32)
    if n <= 0 or not 0.0 <= share <= 1.0:
        return np.zeros(N_HISTORY_GLOBALS, np.float32)
    return np.array([share, math.log1p(n) / math.log1p(HISTORY_LENGTH)], np.float32)


def tip_history(labels: Any, tips: Any, length: int = HISTORY_LENGTH) -> np.ndarray:
    """Per manipulation, (moved share, count) of the ``length`` manipulations of the same tip before it, in the
    order given (a dataset's order is its manipulations' order per tip), (n, 2)."""
    y = np.asarray(labels, dtype=float)
    t = np.asarray(tips)
    out = np.zeros((len(y), 2))
    for name in np.unique(t):
        idx = np.flatnonzero(t == name)
        c = np.concatenate(([0.0], np.cumsum(y[idx])))
        k = np.arange(len(idx))
        lo = np.maximum(k - length, 0)
        cnt = k - lo
        out[idx, 0] = np.where(cnt > 0, (c[k] - c[lo]) / np.maximum(cnt, 1), 0.0)
        out[idx, 1] = cnt
    return out


def context_inputs(current_A: Any, start_nm: Any, end_nm: Any, adatom_nm: Any, *, bins: int = 128,
                   bias_mV: Any = None, conductance_uA_per_V: Any = None, history: Any = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The classifier's input for one manipulation: ((CONTEXT_CHANNELS, bins), (N_GLOBALS,)) float32.

    Parameters
    ----------
    current_A : the current trace, A (sign-flipped when negative).
    start_nm, end_nm : the commanded tip path, nm.
    adatom_nm : where the adatom was believed to be before the manipulation (the last scan), nm.
    bins : stretches of the path the trace is pooled over.
    bias_mV, conductance_uA_per_V : the action's bias and conductance (:func:`action_inputs`; None: unknown).
        They set the chance of each hop (the drive of the hop model grows with log G and log |V|), so the
        prior of a move: at low conductance the captured adatom mostly stays, and a lone spike is more
        likely an instability.
    history : (moved share, count) of the tip's last labelled manipulations (:func:`history_inputs`; None:
        none). The hops' chance at a given action differs between tips (their G₅₀ spans 0.7–7.5 µA/V over the
        prior); how often the tip's recent manipulations moved the adatom tells it.

    Raises
    ------
    TraceError
        The trace cannot be read; ValueError for a position that is not two finite numbers.
    """
    # Written for one manipulation's speed, the same numbers as the plain numpy of each step: one validation
    # (its mean and std reused), one running median (shared with the hop detection), partitions for medians
    # and quantiles, and index ranges for the masks along the path (the per-sample positions rise with the
    # index, so every "position in [lo, hi]" mask is a slice found by searchsorted).
    x, x_mean, x_std = trace_and_stats(current_A)
    if x_mean < 0:
        x = -x
    s, e, a = (np.asarray(v, dtype=float).reshape(2) for v in (start_nm, end_nm, adatom_nm))
    if not np.isfinite((s, e, a)).all():
        raise ValueError(f"tip path and adatom position must be finite, got {s}, {e}, {a}")
    n = len(x)
    i0 = float(median_1d(x))
    if not i0 > 0:
        i0 = float(np.mean(np.abs(x)))
    r = x / i0 - 1.0
    w = int(min(101, n // 2 * 2 - 1))
    running = median_filter(x, size=max(w, 3), mode="mirror")
    base = running if np.all(running > 0) else np.where(running > 0, running, i0)
    hp = x / base - 1.0
    starts, counts, fb, frac = _layout(n, bins)
    mean = np.add.reduceat(r, starts) / counts
    mx, mn = np.maximum.reduceat(hp, starts), np.minimum.reduceat(hp, starts)
    # sample-to-sample jumps in units of the robust noise: the pulling sawtooth's drop and rise at each hop
    d = np.empty(n)
    np.subtract(r[1:], r[:-1], out=d[:-1])
    d[-1] = 0.0
    noise = max(float(1.4826 * median_1d(np.abs(d - median_1d(d)))), 1e-6)
    dz = d / noise
    jmax, jmin = np.maximum.reduceat(dz, starts), np.minimum.reduceat(dz, starts)
    v = e - s
    length = float(np.linalg.norm(v))
    u = v / length if length > 1e-9 else np.array([1.0, 0.0])
    nrm = np.array([-u[1], u[0]])
    sa = s - a
    start_along = sa @ u  # where the path starts, nm past the adatom
    along = start_along + fb * length  # tip's distance past the adatom along the path, nm
    perp = float(sa @ nrm)
    dist = np.hypot(along, perp)
    step = _step_score(r)
    smax = np.maximum.reduceat(step, starts)
    to_end = (1.0 - fb) * length  # path left to the end, nm: an adatom that followed hops until near the end
    channels = np.empty((CONTEXT_CHANNELS, bins), np.float32)
    channels[0], channels[1], channels[2] = mean, mx, mn
    channels[3], channels[4] = np.minimum(np.maximum(jmax, -50), 50), np.minimum(np.maximum(jmin, -50), 50)
    channels[5] = np.minimum(np.maximum(along, -2.5), 2.5)
    channels[6] = np.exp(-dist**2 / (2 * _PROXIMITY_NM**2))
    channels[7], channels[8] = np.minimum(np.maximum(smax, -20), 20), np.minimum(np.maximum(to_end, 0), 1)
    # the crossing: where along the path the tip is nearest the adatom
    f_cross = min(max(float(-start_along / length), 0.0), 1.0) if length > 1e-9 else 0.0
    d_min = float(np.linalg.norm(s + f_cross * v - a))
    hops = hops_on_baseline(x, running)
    fr = hops.indices / max(n - 1, 1)
    past = (fr - f_cross) * length  # nm past the crossing of each spike
    after = int(np.count_nonzero(past > 0.15))
    far = np.abs(along) > 0.3
    before, beyond = along < -0.25, along > 0.3  # before the tip reaches the adatom; well past it
    # a pulled adatom stays under the tip after the crossing (raised current, a sawtooth); a still one is left
    # behind (the current falls back to the baseline)
    lift = float(mean[beyond].mean() - (mean[before].mean() if before.any() else 0.0)) if beyond.any() else 0.0
    along_s = start_along + frac * length  # per sample, nm (non-decreasing with the index)
    past_from = int(np.searchsorted(along_s, 0.3, "right"))  # along_s > 0.3 from here on
    peak, centroid, width = _bump_shape(r, along_s)
    rough = float(np.sqrt(np.mean(dz[past_from:] ** 2))) if past_from < n else 0.0
    jumps = float(np.mean(np.abs(jmin[beyond]) > 5)) if beyond.any() else 0.0
    out = np.empty(N_GLOBALS, np.float32)
    out[:N_TRACE_GLOBALS] = (
        math.log10(i0 / 1e-9), length, float(start_along), abs(perp), float((e - a) @ u), d_min, f_cross,
        math.log1p(hops.indices.size), math.log1p(after), float(hops.last_fraction or 0.0),
        float(hops.indices.size > 0), float(mx.max()), float(mx[far].max()) if far.any() else 0.0,
        hops.step_rel, math.log10(max(hops.noise_rel, 1e-6)), slope_score(x, x_std), lift, rough, jumps,
        peak, centroid, width, *_teeth(step, along_s, length), *_first_hop(step, along_s),
    )
    out[N_TRACE_GLOBALS:N_TRACE_GLOBALS + N_ACTION_GLOBALS] = action_inputs(bias_mV, conductance_uA_per_V)
    out[N_TRACE_GLOBALS + N_ACTION_GLOBALS:] = history_inputs(*history) if history is not None else 0.0
    return channels, out


@functools.lru_cache(maxsize=64)
def _layout(n: int, bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What depends only on the trace's length and the bins (read-only): each bin's first sample and its
    sample count, its centre as a path fraction, and each sample's path fraction."""
    starts = (np.arange(bins) * n) // bins
    counts = np.maximum(np.diff(np.append(starts, n)), 1)
    fb = (np.arange(bins) + 0.5) / bins
    frac = np.arange(n) / max(n - 1, 1)
    for arr in (starts, counts, fb, frac):
        arr.flags.writeable = False
    return starts, counts, fb, frac


def _clip(value: float, lo: float, hi: float) -> float:
    """``np.clip`` of one finite number, as a float."""
    return float(min(max(value, lo), hi))


def _step_score(r: np.ndarray) -> np.ndarray:
    """Mean of the next ``_STEP_SAMPLES`` samples minus that of the previous ones, in robust noise units: a hop
    (the adatom jumps back under the tip: the current jumps up) stands out of white noise that a single
    sample-to-sample jump does not. Zero within the half-window of either end."""
    n = len(r)
    w = max(1, min(_STEP_SAMPLES, n // 4))
    c = np.empty(n + 1)
    c[0] = 0.0
    np.cumsum(r, out=c[1:])
    sc = np.zeros(n)
    mid = c[w:n - w + 1]
    sc[w:n - w + 1] = (c[2 * w:] - mid) / w - (mid - c[:n - 2 * w + 1]) / w
    noise = max(float(1.4826 * median_1d(np.abs(sc - median_1d(sc)))), 1e-6)
    return sc / noise


def _teeth(step: np.ndarray, along_nm: np.ndarray, length_nm: float) -> tuple[float, ...]:
    """The sawtooth's teeth (step-score peaks over ``_TOOTH_SIGMA``, one per 0.05 nm at most): how far before
    the path's end the last one is (an adatom that followed to the end hops until about one hop before it; a
    chain that broke stops earlier), how many fall in the last 0.35 nm, the largest score there, their number,
    and that number against the hops the path past the adatom allows (length / hop length)."""
    n = len(step)
    start = float(along_nm[0])
    sep = max(1, int(0.05 / max(length_nm, 1e-9) * (n - 1)))
    cand = np.flatnonzero(step > _TOOTH_SIGMA)
    # the highest first (ties: the earlier); each peak blocks the samples closer than ``sep`` to it
    peaks: list[int] = []
    blocked = bytearray(n)
    for i in cand[np.argsort(-step[cand], kind="stable")].tolist():
        if not blocked[i]:
            peaks.append(i)
            lo, hi = max(i - sep + 1, 0), min(i + sep, n)
            blocked[lo:hi] = b"\x01" * (hi - lo)
    peaks.sort()
    pos = along_nm - start  # distance along the path from the start, nm (non-decreasing)
    last = length_nm - pos[peaks[-1]] if peaks else 2.0
    tail = int(np.searchsorted(pos, length_nm - 0.35, "left"))  # the last 0.35 nm from here on
    in_tail = sum(1 for i in peaks if i >= tail)
    past = max(float(along_nm[-1]) - max(start, 0.0), 0.1)  # path beyond the adatom, nm
    return (min(last, 2.0), float(in_tail), _clip(step[tail:].max(), -20, 20) if tail < n else 0.0,
            math.log1p(len(peaks)), len(peaks) * _HOP_NM / past)


_FIRST_HOP_NM = (0.16, 0.32)
"""Where past the adatom's start the tip is when a pulled adatom makes its first hop: one hop length (0.14–0.17 nm
along the path, by the direction's zig-zag) plus the tip's lag (0.05–0.11 nm over the prior), nm."""
_HOP_BACK_NM = (0.03, 0.13)
"""Where the tip is when an adatom it passes without taking hops ahead to the next site (and back soon after):
just past it, about 0.08 nm (docs/TRACES.md, hop and back), nm."""


def _first_hop(step: np.ndarray, along_nm: np.ndarray) -> tuple[float, float, float, float, float]:
    """The step score where a pulled adatom's first hop must sit (``_FIRST_HOP_NM`` past its start), where a
    passed adatom's hop-and-back would (``_HOP_BACK_NM``), the largest elsewhere, the lowest just after the
    hop-and-back's window (its way back), and whether the first is the largest: a one-hop move — the move that
    barely shows — makes its one jump at one place, a hop and back at another, a tip instability anywhere."""
    lo_l, hi_l = np.searchsorted(along_nm, (_FIRST_HOP_NM[0], _HOP_BACK_NM[0]), "left").tolist()
    lo_r, hi_r, end_r, start_r, low_r = np.searchsorted(
        along_nm, (_FIRST_HOP_NM[1], _HOP_BACK_NM[1], _FIRST_HOP_NM[1] + 0.05, -0.3, 0.1), "right").tolist()
    other_end, low_end = np.searchsorted(along_nm, (_HOP_BACK_NM[0] - 0.03, 0.25), "left").tolist()

    def top(*ranges: tuple[int, int]) -> float:
        parts = [float(step[i:j].max()) for i, j in ranges if j > i]
        return _clip(max(parts), -20, 20) if parts else 0.0

    a = top((lo_l, lo_r))  # first: along in [first hop's lo, hi]
    b = top((hi_l, hi_r))  # back: along in [hop-and-back's lo, hi]
    c = top((end_r, len(step)), (start_r, other_end))  # beyond the first hop's window, or before the back's
    d = _clip(float(step[low_r:low_end].min()), -20, 20) if low_end > low_r else 0.0  # its way back
    return a, b, c, d, float(a > max(b, c))


def _bump_shape(r: np.ndarray, along_nm: np.ndarray, half_nm: float = 0.6) -> tuple[float, float, float]:
    """Where the current's bump near the crossing peaks and its centroid, relative to the adatom's believed
    position, and its rms width, nm (0, 0, 0 when the path does not come within ``half_nm``).

    A still adatom gives a bump centred on it; one that hopped once (the moves that barely show) gives a bump
    cut at the hop and continued one site (~0.17 nm) further, so shifted and wider.
    """
    lo = int(np.searchsorted(along_nm, -half_nm, "right"))
    hi = int(np.searchsorted(along_nm, half_nm, "left"))  # |along| < half_nm in [lo, hi)
    if hi - lo < 5:
        return 0.0, 0.0, 0.0
    k = max(3, (hi - lo) // 40)
    sm = np.convolve(r, _box(k), mode="same")[lo:hi]
    al = along_nm[lo:hi]
    w = np.maximum(sm - _quantile(sm, 0.2), 0.0)
    tot = float(np.add.reduce(w))  # = w.sum()
    if not tot > 0:
        return 0.0, 0.0, 0.0
    c = float(np.add.reduce(w * al) / tot)
    return float(al[int(np.argmax(sm))]), c, math.sqrt(np.add.reduce(w * (al - c) ** 2) / tot)


@functools.lru_cache(maxsize=64)
def _box(k: int) -> np.ndarray:
    """The running mean's kernel, ``np.ones(k) / k`` (read-only)."""
    box = np.ones(k) / k
    box.flags.writeable = False
    return box


def _quantile(values: np.ndarray, q: float) -> float:
    """``np.quantile(values, q)`` (its default, linear interpolation) of a finite 1-D array, the same number:
    the two order statistics by one partition, interpolated as numpy does."""
    n = values.size
    virtual = (n - 1) * q
    i = math.floor(virtual)
    j = min(i + 1, n - 1)
    p = np.partition(values, (i, j))
    lo, hi, t = p[i], p[j], virtual - i
    diff = hi - lo
    return float(hi - diff * (1 - t) if t >= 0.5 else lo + diff * t)


@dataclass(frozen=True)
class ContextConfig:
    """Architecture and training of the context classifier."""

    bins: int = 128
    """Stretches of the tip path the trace is pooled over."""
    channels: int = 16
    """Feature maps of the convolutions."""
    hidden: int = 32
    """Width of the MLP layers."""
    members: int = 3
    """Nets in the ensemble (their spread is the uncertainty)."""
    epochs: int = 15
    learning_rate: float = 3e-3
    weight_decay: float = 1e-4
    batch_size: int = 128
    threshold: float = 0.5
    """P(moved) at or above which :meth:`ContextClassifier.predict` says moved."""
    use_action: bool = True
    """Read the action's bias and conductance (:func:`action_inputs`) where they are given."""
    use_history: bool = True
    """Read the tip's recent history (:func:`history_inputs`) where it is given."""
    balance_per_tip: bool = False
    """Balance the classes of the loss within each tip of the training data (where it names them) instead of
    over the whole set (:func:`class_weights`)."""
    action_dropout: float = 0.1
    """Share of the training manipulations shown without their action, and (drawn apart) without their history
    (the net learns to do without)."""

    def __post_init__(self) -> None:
        for name in ("bins", "channels", "hidden", "members", "epochs", "batch_size"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v >= (0 if name == "epochs" else 1)):
                raise ValueError(f"ContextConfig.{name} must be a positive integer, got {v!r}")
        if self.bins < 8:
            raise ValueError(f"ContextConfig.bins must be >= 8, got {self.bins}")
        for name in ("learning_rate", "weight_decay"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"ContextConfig.{name} must be >= 0, got {v!r}")
        if not 0.0 <= self.action_dropout < 1.0:
            raise ValueError(f"ContextConfig.action_dropout must be in [0, 1), got {self.action_dropout!r}")
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"ContextConfig.threshold must be in (0, 1), got {self.threshold!r}")


class ContextNet(nn.Module):
    """Channels (batch, CONTEXT_CHANNELS, bins) and numbers (batch, N_GLOBALS) → (batch,) logits of P(moved)."""

    def __init__(self, c: ContextConfig) -> None:
        super().__init__()
        k = c.channels
        self.conv = nn.Sequential(
            nn.Conv1d(CONTEXT_CHANNELS, k, 5, padding=2), nn.ReLU(), nn.MaxPool1d(2),
            nn.Conv1d(k, k, 5, padding=2), nn.ReLU(), nn.MaxPool1d(2),
            nn.Conv1d(k, k, 5, padding=2), nn.ReLU(),
        )
        self.glob = nn.Sequential(nn.Linear(N_GLOBALS, c.hidden), nn.ReLU())
        self.head = nn.Sequential(nn.Linear(2 * k + c.hidden, c.hidden), nn.ReLU(), nn.Linear(c.hidden, 1))

    def forward(self, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        h = self.conv(x)
        z = torch.cat([h.amax(dim=2), h.mean(dim=2), self.glob(g)], dim=1)
        return self.head(z).squeeze(1)


_ROWS = 1024
"""Manipulations per stacked forward (bounds the activations' memory on a large batch)."""


_NUMPY_ROWS = 1
"""Batches up to this many manipulations go through :meth:`_StackedEnsemble.numpy_forward`, larger ones
through torch (faster from two manipulations on, measured)."""


class _StackedEnsemble:
    """The members' forward as one: their layers stacked along the channels — the first convolution over the
    shared input, the later ones block-diagonal (member i's channels read only member i's), the linear layers
    of the head batched — the same arithmetic as each :class:`ContextNet` in turn (sums in another order, and
    over exact zeros: equal to float32 round-off) at a third of the operator calls, which is what a forward of
    one manipulation costs. In torch (:meth:`__call__`, for batches) or in numpy (:meth:`numpy_forward`, for
    one manipulation: after the numpy of its features, torch's operator calls cost more than the arithmetic,
    and slow the next features down too). A snapshot of the weights; :meth:`current` tells whether it still
    is theirs."""

    def __init__(self, members: list[ContextNet]) -> None:
        self.members = tuple(members)
        self.params = [p for m in members for p in m.parameters()]
        self.versions = self._versions()
        convs = [[layer for layer in m.conv if isinstance(layer, nn.Conv1d)] for m in members]
        k = convs[0][0].out_channels
        with torch.no_grad():
            self.conv = []
            for i in range(len(convs[0])):
                w = torch.cat([c[i].weight for c in convs]).clone()
                if i > 0:  # (members·k, k, width) → block-diagonal (members·k, members·k, width)
                    full = w.new_zeros(len(members) * k, len(members) * k, w.shape[2])
                    for j in range(len(members)):
                        full[j * k:(j + 1) * k, j * k:(j + 1) * k] = w[j * k:(j + 1) * k]
                    w = full
                self.conv.append((w, torch.cat([c[i].bias for c in convs]).clone()))
            self.glob = (torch.cat([m.glob[0].weight for m in members]).clone(),
                         torch.cat([m.glob[0].bias for m in members]).clone())
            # (members, in, out) weights and (members, 1, out) biases of the head's two layers
            self.head = [(torch.stack([m.head[i].weight.t() for m in members]).contiguous(),
                          torch.stack([m.head[i].bias for m in members])[:, None, :].clone()) for i in (0, 2)]
        self.k = k
        # numpy copies, per member (a leading axis): each convolution as an (in channels · width, out channels)
        # matrix over the input's windows, each linear layer as (in, out); biases (1, out)
        def arr(t: torch.Tensor) -> np.ndarray:
            return t.detach().numpy()

        self.np_conv = [(np.stack([arr(c[i].weight).reshape(k, -1).T for c in convs]),
                         np.stack([arr(c[i].bias)[None] for c in convs])) for i in range(len(convs[0]))]
        self.np_glob = (np.stack([arr(m.glob[0].weight).T for m in members]),
                        np.stack([arr(m.glob[0].bias)[None] for m in members]))
        self.np_head = [(arr(w), arr(b)) for w, b in self.head]

    def _versions(self) -> tuple[int, ...]:
        return tuple(p._version for p in self.params)  # torch counts every in-place change of a tensor

    def current(self, members: list[ContextNet]) -> bool:
        """Whether these are still ``members``' weights: the same nets, no parameter changed in place since
        (a training step, a ``load_state_dict``)."""
        return (len(members) == len(self.members) and all(a is b for a, b in zip(members, self.members))
                and self._versions() == self.versions)

    def __call__(self, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """(members, batch) logits."""
        f = nn.functional
        (w1, b1), (w2, b2), (w3, b3) = self.conv
        m, k, n = len(self.members), self.k, len(x)
        h = f.max_pool1d(f.relu(f.conv1d(x, w1, b1, padding=2)), 2)
        h = f.max_pool1d(f.relu(f.conv1d(h, w2, b2, padding=2)), 2)
        h = f.relu(f.conv1d(h, w3, b3, padding=2))
        glob = f.relu(f.linear(g, *self.glob)).view(n, m, -1)
        z = torch.cat([h.amax(dim=2).view(n, m, k), h.mean(dim=2).view(n, m, k), glob], dim=2).transpose(0, 1)
        (wa, ba), (wb, bb) = self.head
        return torch.baddbmm(bb, f.relu(torch.baddbmm(ba, z, wa)), wb).squeeze(2)

    def numpy_forward(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        """:meth:`__call__` in numpy (float32 arrays in and out): (members, batch) logits. Each member's
        activations channels last, its convolutions one matrix product over the windows (small products, which
        BLAS runs on one thread)."""
        n = len(x)
        h = x.transpose(0, 2, 1)[None]  # (1, batch, samples, channels): the members share the input
        for i, (w, b) in enumerate(self.np_conv):
            if i > 0:  # max-pool by 2 (an odd last sample dropped, as MaxPool1d does)
                half = h.shape[2] // 2
                h = h[:, :, :2 * half].reshape(h.shape[0], n, half, 2, h.shape[3]).max(axis=3)
            h = np.maximum(_conv_same(h, w, b), 0.0)  # (members, batch, samples, k)
        glob = np.maximum(g @ self.np_glob[0] + self.np_glob[1], 0.0)  # (members, batch, hidden)
        z = np.concatenate([h.max(axis=2), h.mean(axis=2), glob], axis=2)
        (wa, ba), (wb, bb) = self.np_head
        return (np.maximum(z @ wa + ba, 0.0) @ wb + bb)[:, :, 0]


def _conv_same(h: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``conv1d(padding=width // 2)`` of channels-last ``h`` (members or 1, batch, samples, channels) with
    each member's ``w`` (members, channels · width, out) — the matrix of the windows — and bias ``b`` (members,
    1, out): (members, batch, samples, out)."""
    m, n, length, c = h.shape
    width = w.shape[1] // c
    padded = np.zeros((m, n, length + width - 1, c), h.dtype)
    padded[:, :, width // 2:width // 2 + length] = h
    windows = np.lib.stride_tricks.sliding_window_view(padded, width, axis=2)  # (m, batch, samples, c, width)
    out = windows.reshape(m, n * length, c * width) @ w + b
    return out.reshape(len(w), n, length, -1)


class ContextClassifier:
    """An ensemble of :class:`ContextNet` with its input normalisation, training and checkpoints.

    Parameters
    ----------
    config : architecture and training (:class:`ContextConfig`).
    seed : seed of the weights and the shuffling (the global torch and numpy generators are left alone).

    Examples
    --------
    >>> clf = ContextClassifier().fit(simulate_context_traces(4000))                     # doctest: +SKIP
    >>> p, spread = clf.predict_uncertainty(trace, start_nm, end_nm, adatom_nm)          # doctest: +SKIP
    """

    history_length = HISTORY_LENGTH
    """Labelled manipulations of the tip the history input looks back over (a scan policy keeps as many)."""

    def __init__(self, config: ContextConfig | None = None, *, seed: int = 0) -> None:
        self.config = config if config is not None else ContextConfig()
        self.seed = int(seed)
        self._rng = np.random.default_rng(seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(self._rng.integers(2**62)))
            self.members = [ContextNet(self.config) for _ in range(self.config.members)]
        for m in self.members:
            m.eval()
        self._norm = {"x_mean": np.zeros((CONTEXT_CHANNELS, 1), np.float32), "x_std": np.ones((CONTEXT_CHANNELS, 1), np.float32),
                      "g_mean": np.zeros(N_GLOBALS, np.float32), "g_std": np.ones(N_GLOBALS, np.float32)}
        self.n_trained = 0

    # -- inputs -------------------------------------------------------------------------------------------
    def prepare(self, traces: Any, start_nm: Any, end_nm: Any, adatom_nm: Any, bias_mV: Any = None,
                conductance_uA_per_V: Any = None, history: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """:func:`context_inputs` of a batch (lists/arrays of equal length; bias and conductance arrays or None),
        stacked; errors name the entry. ``history``: (n, 2) (moved share, count) or None. With ``use_action`` /
        ``use_history`` off those numbers are left unknown."""
        if isinstance(traces, np.ndarray) and traces.ndim == 1:
            raise TraceError("prepare takes a batch of traces; use predict_proba for one manipulation")
        s, e, a = (np.asarray(v, dtype=float).reshape(-1, 2) for v in (start_nm, end_nm, adatom_nm))
        n = len(traces)
        if not (len(s) == len(e) == len(a) == n):
            raise ValueError(f"{n} traces need as many tip starts, ends and adatom positions, got {len(s)}, "
                             f"{len(e)}, {len(a)}")
        known = self.config.use_action and bias_mV is not None and conductance_uA_per_V is not None
        if known:
            v, g_ = (np.asarray(z, dtype=float).reshape(-1) for z in (bias_mV, conductance_uA_per_V))
            if not len(v) == len(g_) == n:
                raise ValueError(f"{n} traces need as many biases and conductances, got {len(v)}, {len(g_)}")
        hist = None
        if self.config.use_history and history is not None:
            hist = np.asarray(history, dtype=float).reshape(-1, 2)
            if len(hist) != n:
                raise ValueError(f"{n} traces need as many history entries, got {len(hist)}")
        xs, gs = [], []
        for i in range(n):
            try:
                x, g = context_inputs(traces[i], s[i], e[i], a[i], bins=self.config.bins,
                                      bias_mV=v[i] if known else None,
                                      conductance_uA_per_V=g_[i] if known else None,
                                      history=None if hist is None else hist[i])
            except (TraceError, ValueError) as exc:
                raise type(exc)(f"manipulation {i}: {exc}") from None
            xs.append(x)
            gs.append(g)
        return (xs[0][None], gs[0][None]) if n == 1 else (np.stack(xs), np.stack(gs))

    def _normalised(self, x: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nm = self._norm
        return ((x - nm["x_mean"]) / nm["x_std"]).astype(np.float32), ((g - nm["g_mean"]) / nm["g_std"]).astype(np.float32)

    def _normalise(self, x: np.ndarray, g: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        xn, gn = self._normalised(x, g)
        return torch.from_numpy(xn), torch.from_numpy(gn)

    # -- inference ----------------------------------------------------------------------------------------
    def _member_probs(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        ens = self._ensemble()
        if len(x) <= _NUMPY_ROWS:
            logits = ens.numpy_forward(*self._normalised(x, g))
        else:
            xt, gt = self._normalise(x, g)
            with torch.inference_mode():
                logits = torch.cat([ens(xt[b:b + _ROWS], gt[b:b + _ROWS]) for b in range(0, len(xt), _ROWS)],
                                   dim=1).numpy()
        return expit(logits.astype(np.float64))  # (members, n)

    def _ensemble(self) -> _StackedEnsemble:
        """The members as one :class:`_StackedEnsemble`, rebuilt when the members or any of their weights
        changed since it was built."""
        ens = self.__dict__.get("_stacked")
        if ens is None or not ens.current(self.members):
            ens = self.__dict__["_stacked"] = _StackedEnsemble(self.members)
        return ens

    def predict_uncertainty(self, traces: Any, start_nm: Any, end_nm: Any, adatom_nm: Any, *, bias_mV: Any = None,
                            conductance_uA_per_V: Any = None, history: Any = None) -> tuple[Any, Any]:
        """(P(moved), spread): the ensemble's mean probability and the standard deviation of its members'.

        One manipulation (a 1-D trace and three points; bias and conductance numbers) gives two floats; a batch
        gives two arrays. Without bias and conductance the action is read as unknown; ``history``: (moved share,
        count) of the tip's last labelled manipulations (one pair, or (n, 2)), or None.
        """
        single = isinstance(traces, np.ndarray) and traces.ndim == 1
        if single:
            traces, start_nm, end_nm, adatom_nm = [traces], [start_nm], [end_nm], [adatom_nm]
            if bias_mV is not None and conductance_uA_per_V is not None:
                bias_mV, conductance_uA_per_V = [bias_mV], [conductance_uA_per_V]
            if history is not None:
                history = [history]
        p = self._member_probs(*self.prepare(traces, start_nm, end_nm, adatom_nm, bias_mV, conductance_uA_per_V,
                                             history))
        mean, spread = p.mean(axis=0), p.std(axis=0)
        return (float(mean[0]), float(spread[0])) if single else (mean, spread)

    def predict_proba(self, traces: Any, start_nm: Any, end_nm: Any, adatom_nm: Any, *, bias_mV: Any = None,
                      conductance_uA_per_V: Any = None, history: Any = None) -> Any:
        """P(the adatom moved), one float or an array (see :meth:`predict_uncertainty`)."""
        return self.predict_uncertainty(traces, start_nm, end_nm, adatom_nm, bias_mV=bias_mV,
                                        conductance_uA_per_V=conductance_uA_per_V, history=history)[0]

    @staticmethod
    def dataset_history(data: ContextDataset) -> np.ndarray | None:
        """The tip history of each manipulation of ``data`` (:func:`tip_history`: its labels in order per tip);
        None without tip names."""
        return None if data.tips is None else tip_history(data.labels, data.tips)

    def predict_dataset(self, data: ContextDataset, *, history: Any = "labels") -> np.ndarray:
        """P(moved) of every manipulation of ``data`` (with its bias and conductance where it has them).

        ``history``: ``"labels"`` (each manipulation's tip history from the labels of the same tip's earlier
        ones, as an agent that scanned them knows it), None (no history) or an (n, 2) array."""
        h = self.dataset_history(data) if isinstance(history, str) and history == "labels" else history
        return np.asarray(self.predict_proba(data.traces, data.start_nm, data.end_nm, data.adatom_nm,
                                             bias_mV=data.bias_mV, conductance_uA_per_V=data.conductance_uA_per_V,
                                             history=h))

    def evaluate(self, data: ContextDataset) -> dict[str, Any]:
        """:func:`balanced_metrics` of P ≥ threshold against the labels of ``data``."""
        return balanced_metrics(self.predict_dataset(data) >= self.config.threshold, data.labels)

    # -- training -----------------------------------------------------------------------------------------
    def fit(self, data: ContextDataset, *, epochs: int | None = None) -> ContextClassifier:
        """Train every member on ``data`` (class-balanced BCE, over the set or per tip: ``balance_per_tip``; Adam);
        the normalisation comes from ``data``."""
        if not isinstance(data, ContextDataset):
            raise TypeError(f"fit takes a ContextDataset, got {type(data).__name__}")
        if len(data) < 2:
            raise ValueError(f"need at least 2 labelled manipulations to train on, got {len(data)}")
        c = self.config
        self.__dict__.pop("_stacked", None)
        x, g = self.prepare(data.traces, data.start_nm, data.end_nm, data.adatom_nm, data.bias_mV,
                            data.conductance_uA_per_V, self.dataset_history(data))
        a0, h0 = N_TRACE_GLOBALS, N_TRACE_GLOBALS + N_ACTION_GLOBALS
        if c.use_action and c.action_dropout > 0:
            # some manipulations seen without their action, so that a caller who cannot tell it is still served
            g[self._rng.random(len(g)) < c.action_dropout, a0:h0] = 0.0
        if c.use_history and c.action_dropout > 0:
            g[self._rng.random(len(g)) < c.action_dropout, h0:] = 0.0
        self._norm = {"x_mean": x.mean(axis=(0, 2))[:, None], "x_std": x.std(axis=(0, 2))[:, None] + 1e-6,
                      "g_mean": g.mean(axis=0), "g_std": g.std(axis=0) + 1e-6}
        xt, gt = self._normalise(x, g)
        y = torch.from_numpy(data.labels.astype(np.float32))
        weight = torch.from_numpy(class_weights(data.labels, data.tips if c.balance_per_tip else None))
        n = len(data)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(self._rng.integers(2**62)))
            for m in self.members:
                opt = torch.optim.Adam(m.parameters(), lr=c.learning_rate, weight_decay=c.weight_decay)
                m.train()
                for _ in range(c.epochs if epochs is None else int(epochs)):
                    order = torch.from_numpy(self._rng.permutation(n))
                    for b in range(0, n, c.batch_size):
                        idx = order[b:b + c.batch_size]
                        loss = nn.functional.binary_cross_entropy_with_logits(m(xt[idx], gt[idx]), y[idx],
                                                                              weight=weight[idx])
                        opt.zero_grad(set_to_none=True)
                        loss.backward()
                        opt.step()
                        self.n_trained += len(idx)
                m.eval()
        return self

    # -- checkpoints --------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Config, member weights and normalisation to ``path`` (a torch file without pickled code, atomic)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        blob = {"format": _FORMAT, "version": _FORMAT_VERSION, "config": asdict(self.config), "seed": self.seed,
                "members": [m.state_dict() for m in self.members], "n_trained": self.n_trained,
                "norm": {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in self._norm.items()}}
        atomic_write(path, lambda f: torch.save(blob, f), durable=False)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> ContextClassifier:
        """A classifier saved by :meth:`save`; ValueError naming the file when it is not one."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no context classifier file at {path}")
        data = read_regular_file(path, _MAX_BYTES, "context classifier file")
        try:
            blob = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - any failure to read means the same to the user
            raise ValueError(f"{path} is not a readable context classifier file: {exc}") from None
        if not isinstance(blob, dict) or blob.get("format") != _FORMAT:
            kind = (" (it is the paper's CNN: use it with --scan-policy paper/classifier)"
                    if isinstance(blob, dict) and blob.get("format") == "atomlib.classifier" else "")
            raise ValueError(f"{path} is not an atomlib context classifier file (no format tag {_FORMAT!r}){kind}")
        if blob.get("version") != _FORMAT_VERSION:
            raise ValueError(f"{path} has context classifier version {blob.get('version')!r}; this atomlib reads "
                             f"{_FORMAT_VERSION}")
        known = {f.name for f in fields(ContextConfig)}
        if set(blob["config"]) - known:
            raise ValueError(f"{path}: unknown config fields {sorted(set(blob['config']) - known)}")
        clf = cls(ContextConfig(**blob["config"]), seed=int(blob.get("seed", 0)))
        try:
            for m, sd in zip(clf.members, blob["members"], strict=True):
                m.load_state_dict(sd)
        except (RuntimeError, ValueError) as exc:
            raise ValueError(f"{path}: weights do not fit the architecture: {exc}") from None
        clf._norm = {k: v.numpy() for k, v in blob["norm"].items()}
        clf.n_trained = int(blob.get("n_trained", 0))
        return clf

    # -- pickling -----------------------------------------------------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        # the members' weights as numpy arrays: the same bytes in two identical runs, no torch class to unpickle
        state = {k: v for k, v in self.__dict__.items() if k != "_stacked"}  # a cache of the members, rebuilt
        return {**state, "members": [state_to_arrays(m.state_dict()) for m in self.members]}

    def __setstate__(self, state: dict[str, Any]) -> None:
        with torch.random.fork_rng(devices=[]):  # the fresh layers' initial draws must not move torch's generator
            members = [ContextNet(state["config"]) for _ in state["members"]]
        for m, w in zip(members, state["members"], strict=True):
            m.load_state_dict(state_to_tensors(w))
            m.eval()
        self.__dict__.update({**state, "members": members})  # same keys, same order: a re-pickle gives the same bytes

    def __repr__(self) -> str:
        return f"ContextClassifier(members={self.config.members}, trained on {self.n_trained} manipulations)"
