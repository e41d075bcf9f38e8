"""Success curves of a training run: the rolling success and error, the episodes until they reach a reference,
and whether a run that learnt the task kept it. Pure functions of the episode outcomes."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["ROLLING_WINDOW", "episodes_to_threshold", "learnt_stability", "rolling_metrics"]

ROLLING_WINDOW = 100
"""Episodes of the rolling metrics (the paper's Fig. 2a,b)."""


def rolling_metrics(success: Sequence[bool], error_nm: Sequence[float], window: int = ROLLING_WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """Rolling success rate and rolling mean error of the successful episodes, over the last ``window`` episodes.

    Entry i covers episodes max(0, i − window + 1) … i. The error is NaN where the window has no success.
    """
    s = np.asarray(success, dtype=float)
    e = np.where(s > 0, np.asarray(error_nm, dtype=float), 0.0)
    cs, ce = np.concatenate([[0.0], np.cumsum(s)]), np.concatenate([[0.0], np.cumsum(e)])
    i = np.arange(1, len(s) + 1)
    lo = np.maximum(i - window, 0)
    n_ok = cs[i] - cs[lo]
    rate = n_ok / (i - lo)
    with np.errstate(invalid="ignore", divide="ignore"):
        err = np.where(n_ok > 0, (ce[i] - ce[lo]) / n_ok, np.nan)
    return rate, err


def episodes_to_threshold(
    success: Sequence[bool],
    error_nm: Sequence[float],
    ref_success: float,
    ref_error_nm: float,
    *,
    success_tol: float = 0.02,
    error_tol_nm: float = 0.005,
    window: int = ROLLING_WINDOW,
    start: int = 0,
) -> int | None:
    """Episodes after ``start`` until the rolling-``window`` success is within ``success_tol`` of ``ref_success``
    and its mean error within ``error_tol_nm`` of ``ref_error_nm`` (windows lie wholly after ``start``).

    Returns n such that the window ending at episode ``start + n − 1`` first meets both, or None if none does.
    """
    s = np.asarray(success, dtype=bool)[start:]
    e = np.asarray(error_nm, dtype=float)[start:]
    if len(s) < window:
        return None
    rate, err = rolling_metrics(s, e, window)
    ok = (rate >= ref_success - success_tol - 1e-12) & (err <= ref_error_nm + error_tol_nm)
    ok[: window - 1] = False
    hit = np.flatnonzero(ok)
    return int(hit[0] + 1) if len(hit) else None


def learnt_stability(success: Sequence[bool], window: int = ROLLING_WINDOW, reach: float = 0.95) -> dict[str, Any]:
    """Whether a run that learnt the task kept it: the success over every ``window`` consecutive episodes after
    the first such window at ``reach`` or better, at its worst.

    Episodes are counted as done: a window "at episode n" covers episodes n − ``window`` … n − 1 (0-based).
    Returns ``window``, ``reach``, ``last`` (the success of the last window; NaN with fewer than ``window``
    episodes), ``reached_episode`` (where the success first reached ``reach``; None if never),
    ``worst_after`` and ``worst_after_episode`` (the lowest success of the windows from there on, and the
    first episode where it is; None if never reached).
    """
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"window must be a positive integer (episodes), got {window!r}")
    if not (isinstance(reach, (int, float)) and 0.0 < reach <= 1.0):
        raise ValueError(f"reach must be a success rate in (0, 1], got {reach!r}")
    s = np.asarray(success, dtype=float)
    out: dict[str, Any] = {"window": window, "reach": float(reach), "last": math.nan, "reached_episode": None,
                           "worst_after": None, "worst_after_episode": None}
    if len(s) < window:
        return out
    c = np.concatenate([[0.0], np.cumsum(s)])
    rate = (c[window:] - c[:-window]) / window  # rate[j]: the window at episode j + window
    out["last"] = float(rate[-1])
    hit = np.flatnonzero(rate >= reach - 1e-12)
    if len(hit):
        after = rate[hit[0]:]
        worst = int(np.argmin(after))
        out.update(reached_episode=int(hit[0] + window), worst_after=float(after[worst]),
                   worst_after_episode=int(hit[0] + worst + window))
    return out
