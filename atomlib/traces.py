"""Current traces of a lateral manipulation: what a trace must be to be judged, how it is shaped for the CNN,
and the paper's empirical movement formula.

A leaf (numpy only, so that the env and the scan policy need not import torch) shared by the movement
classifier (:mod:`atomlib.classifier`), the landing predictor (:mod:`atomlib.landing`), the scan policy
(:mod:`atomlib.scan_policy`) and the labelled datasets (:mod:`atomlib.classifier_data`).

Bad input (empty or too short traces, NaN/inf, integer or complex dtype, wrong shape, a flat trace) raises
:class:`TraceError`; :class:`~atomlib.scan_policy.ScanPolicy` turns it into the documented decision "scan"
(``reason="invalid_trace"``): when the trace cannot be read, look.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "INPUT_SAMPLES",
    "MIN_TRACE_SAMPLES",
    "MOVED_THRESHOLD_NM",
    "EmpiricalFormula",
    "TraceError",
    "as_trace_list",
    "median_1d",
    "slope_score",
    "standardise_trace",
    "trace_windows",
    "trace_and_stats",
    "validate_trace",
]

INPUT_SAMPLES = 2048
"""The CNN's input length (the paper's), samples."""
MIN_TRACE_SAMPLES = 32
"""Shortest trace accepted, samples. Repeating fewer samples to 2048 makes a periodic signal the CNN has never
seen; every simulated trace has ≥ 64 samples (0.064 nm of tip travel) and a real one has hundreds."""
MOVED_THRESHOLD_NM = 0.1
"""An adatom displaced by more than this between the scans before and after a manipulation moved, nm
(below the 0.166 nm of one hop, above the 0.01–0.02 nm error of vision)."""


class TraceError(ValueError):
    """A current trace the classifier cannot judge (empty, too short, not finite, wrong dtype or shape, flat)."""


def _from_torch(x: Any) -> Any:
    """A torch tensor as a numpy array, anything else unchanged (a tensor exists only once torch is imported,
    so this module need not import it)."""
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return x


def validate_trace(trace: Any, *, min_samples: int = MIN_TRACE_SAMPLES) -> np.ndarray:
    """Check one current trace and return it as a float64 1-D array (A).

    Parameters
    ----------
    trace : 1-D array of floating-point current samples, A.
    min_samples : fewest samples allowed.

    Raises
    ------
    TraceError
        Not a 1-D floating-point array, fewer than ``min_samples`` samples, any NaN or inf, or no variation at
        all (a flat trace carries no information and cannot be standardised).
    """
    return trace_and_stats(trace, min_samples=min_samples)[0]


def trace_and_stats(trace: Any, *, min_samples: int = MIN_TRACE_SAMPLES) -> tuple[np.ndarray, float, float]:
    """:func:`validate_trace` and the mean and standard deviation (A) it computes on the way, for a caller that
    needs them too (the numbers ``x.mean()`` and ``x.std()`` give)."""
    # a plain float vector as it is (a subclass — masked, memmap — goes through np.asarray, as it always did)
    arr = trace if type(trace) is np.ndarray and trace.dtype.kind == "f" and trace.ndim == 1 else _float_1d(trace)
    if arr.size < min_samples:
        raise TraceError(f"current trace has {arr.size} samples; at least {min_samples} are needed")
    if not np.isfinite(arr).all():
        bad = ~np.isfinite(arr)
        raise TraceError(f"current trace has {int(bad.sum())} non-finite samples (NaN or inf), first at index "
                         f"{int(np.argmax(bad))}")
    x = arr.astype(np.float64, copy=False)
    mean, std = float(np.mean(x)), float(np.std(x))
    # relative test: a constant trace has a rounding-level std of ~1e-16 of its mean, never a real noise floor
    if not std > 1e-9 * abs(mean):
        raise TraceError(f"current trace is flat (every sample {x[0]!r} A): nothing to classify")
    return x, mean, std


def _float_1d(trace: Any) -> np.ndarray:
    """Anything given as a trace → a 1-D floating-point array, or TraceError saying why it is not one."""
    trace = _from_torch(trace)
    try:
        arr = np.asarray(trace)
    except (ValueError, TypeError) as exc:  # ragged nested lists and the like
        raise TraceError(f"current trace must be a 1-D float array (A); could not read {type(trace).__name__}: {exc}") from None
    if arr.dtype.kind != "f":
        raise TraceError(
            f"current trace must have a floating-point dtype (current in A), got dtype {arr.dtype}; "
            "convert ADC counts to amperes first"
        )
    if arr.ndim != 1:
        raise TraceError(f"current trace must be 1-D (samples,), got shape {arr.shape}")
    return arr


def median_1d(values: np.ndarray) -> np.floating:
    """``np.median`` of a finite 1-D float array — the same number (a numpy scalar, which divides by zero as
    numpy does), by one ``np.partition`` without ``np.median``'s generality (axes, NaN checks), which costs
    more than the partition on a trace."""
    n = values.size
    k = n // 2
    if n % 2:
        return np.partition(values, k)[k]
    p = np.partition(values, (k - 1, k))
    return (p[k - 1] + p[k]) / 2


def standardise_trace(trace: Any, *, min_samples: int = MIN_TRACE_SAMPLES) -> np.ndarray:
    """Zero mean, unit standard deviation (float32), spikes pointing up.

    A trace recorded at negative bias has negative current; it is sign-flipped first so that a hop's spike is
    a rise in |I| for either polarity.
    """
    x = validate_trace(trace, min_samples=min_samples)
    if x.mean() < 0:
        x = -x
    return ((x - x.mean()) / x.std()).astype(np.float32)


def trace_windows(z: np.ndarray, length: int = INPUT_SAMPLES, long_traces: str = "windows") -> np.ndarray:
    """Fit a standardised trace to the CNN input: (n_windows, length) float32.

    Shorter traces are repeated (numpy.resize) to ``length``, as in the paper. Longer ones are truncated to
    the first ``length`` samples (``"truncate"``, the paper) or cut into ceil(n/length) evenly spaced,
    overlapping windows that cover every sample (``"windows"``).
    """
    n = len(z)
    if n <= length:
        return np.resize(z, length)[None, :].astype(np.float32, copy=False)
    if long_traces == "truncate":
        return z[None, :length].astype(np.float32, copy=False)
    if long_traces != "windows":
        raise ValueError(f"long_traces must be 'windows' or 'truncate', got {long_traces!r}")
    k = math.ceil(n / length)
    starts = np.round(np.linspace(0, n - length, k)).astype(int)
    return np.stack([z[s:s + length] for s in starts]).astype(np.float32, copy=False)


def as_trace_list(traces: Any) -> tuple[list[Any], bool]:
    """One trace (1-D) or a batch (sequence of 1-D traces, or a 2-D array of rows) → (list, was_single)."""
    traces = _from_torch(traces)
    if isinstance(traces, np.ndarray):
        if traces.ndim == 1:
            return [traces], True
        if traces.ndim == 2:
            return list(traces), False
        raise TraceError(f"traces must be one 1-D trace or a batch (sequence or 2-D array), got shape {traces.shape}")
    if isinstance(traces, (list, tuple)):
        if len(traces) == 0:
            raise TraceError("empty batch of traces (and an empty trace is not a trace either)")
        if all(np.isscalar(t) for t in traces):
            return [np.asarray(traces)], True  # a plain list of numbers: one trace
        return list(traces), False
    raise TraceError(f"traces must be a numpy array or a sequence of arrays, got {type(traces).__name__}")


# -- the empirical formula ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EmpiricalFormula:
    """The paper's empirical rule: the adatom moved when max dI/dτ ≥ c·σ(I).

    dI/dτ is the central difference per sample (``numpy.gradient``), σ(I) the standard deviation of the
    whole trace. A departure from the paper on purpose: the one-sided difference doubles the noise variance of
    dI/dτ, and then fires on nearly every trace of the microscope at c ≤ 3, moved or not.

    What fires it on the microscope's traces (docs/TRACES.md, "The scan rule in training"): the junction and
    amplifier noise pass the preamplifier nearly unfiltered (tip1–3's 500–800 Hz bandwidth is at or above the
    500 Hz Nyquist frequency of the 1 kHz sampling), so consecutive samples are independent and the largest
    sample-to-sample rise of the noise alone is ≈ 2.3·σ(I) on a trace whose σ(I) is mostly that noise, while a
    hop's jump (at most the tip's contrast, 0.25–0.5 I₀, halved by the central difference) stays below 3·σ(I)
    on a trace whose σ(I) is the adatom's bump and sawtooth. So at c ≥ 3 the formula fires on ≤ 6 % of the
    train stage's manipulations (c = 4: 1.2 %, effectively off), at c = 2 on about half of them, moved or not:
    on the largest spike of the noise, of an apex instability or of a hop, wherever it stands out of σ(I).
    Measured in ``benchmarks/bench_scan_fraction.py``.
    """

    c: float = 2.0
    """Threshold in units of the trace's standard deviation; the paper's range is 2–5. The default, the paper's
    lower bound, is the one at which the formula fires at all on the microscope's traces (see above), as the
    paper's rule needs it to for its ~90 % of manipulations scanned in training."""

    def __post_init__(self) -> None:
        if not (isinstance(self.c, (int, float)) and 2.0 <= self.c <= 5.0):
            raise ValueError(f"EmpiricalFormula.c must be in [2, 5] (the paper's range), got {self.c!r}")

    def score(self, trace: Any) -> float:
        """max dI/dτ / σ(I), dimensionless (sign-flipped for negative currents like the CNN's input)."""
        x, mean, std = trace_and_stats(trace)
        return slope_score(-x if mean < 0 else x, std)

    def predict(self, trace: Any) -> bool:
        """Whether the formula says the adatom moved."""
        return self.score(trace) >= self.c

    __call__ = predict


def slope_score(x: np.ndarray, std: float) -> float:
    """max dI/dτ / σ(I) of a validated trace (:func:`trace_and_stats`) whose spikes point up, given its
    standard deviation: :meth:`EmpiricalFormula.score` without the checks, for a caller that made them. dI/dτ
    is ``np.gradient``'s (central differences inside, one-sided at the ends), the same numbers."""
    inner = float(((x[2:] - x[:-2]) / 2.0).max())
    return max(inner, float(x[1] - x[0]), float(x[-1] - x[-2])) / std
