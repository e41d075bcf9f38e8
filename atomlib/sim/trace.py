"""Tunnelling-current traces recorded during a simulated lateral manipulation (SIMULATOR.md).

Baseline I₀ = G·V with white noise and a slow wander; each hop adds a spike (+20…80 % of I₀, rising over a
few samples after a small sag, decaying over 5–10 samples); a tip change adds a permanent step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TraceParams", "samples_for_travel", "synth_current_trace"]


@dataclass(frozen=True)
class TraceParams:
    """Shape of the simulated current trace."""

    samples_per_nm: float = 1000.0
    """Sampling density along the tip path (about one sample per pm)."""
    min_samples: int = 64
    """Fewest samples of any trace."""
    noise_rel: tuple[float, float] = (0.01, 0.03)
    """Range of the white-noise rms, relative to I₀."""
    wander_rel: float = 0.01
    """rms of the slow wander, relative to I₀."""
    spike_rel: tuple[float, float] = (0.2, 0.8)
    """Range of a hop spike's height, relative to I₀."""
    spike_decay_samples: tuple[float, float] = (5.0, 10.0)
    """Range of a spike's decay length, samples."""
    spike_rise_samples: float = 3.0
    """Rise length of a spike, samples."""
    sag_rel: float = 0.05
    """Depth of the small sag before a hop, relative to I₀."""
    step_range: tuple[float, float] = (0.8, 1.25)
    """Range of the permanent step factor a tip change adds."""


DEFAULT_TRACE = TraceParams()


def samples_for_travel(travel_nm: float, params: TraceParams = DEFAULT_TRACE) -> int:
    """Number of current samples recorded along a tip path of the given length."""
    return max(params.min_samples, int(round(travel_nm * params.samples_per_nm)))


def synth_current_trace(
    n_samples: int,
    hop_fractions,
    bias_mV: float,
    conductance_uA_per_V: float,
    rng: np.random.Generator,
    *,
    tip_change_at: float | None = None,
    params: TraceParams = DEFAULT_TRACE,
) -> np.ndarray:
    """Current (A) at ``n_samples`` points along the path; hops at the given path fractions (0–1)."""
    n = int(n_samples)
    i0 = abs(bias_mV) * 1e-3 * conductance_uA_per_V * 1e-6
    noise = rng.uniform(*params.noise_rel)
    x = np.arange(n, dtype=float)
    # Slow wander: a few random low-frequency cosines.
    k = rng.integers(1, 4, size=3)
    ph = rng.uniform(0, 2 * np.pi, size=3)
    amp = rng.normal(0.0, params.wander_rel / np.sqrt(1.5), size=3)
    wander = (amp[:, None] * np.cos(2 * np.pi * k[:, None] * x[None] / max(n, 1) + ph[:, None])).sum(axis=0)
    rel = 1.0 + wander + rng.normal(0.0, noise, size=n)
    hops = np.asarray(hop_fractions, dtype=float).ravel()
    if hops.size:
        centers = np.round(np.clip(hops * (n - 1), 0, n - 1))
        heights = rng.uniform(*params.spike_rel, size=hops.size)
        decays = rng.uniform(*params.spike_decay_samples, size=hops.size)
        # Only a window around each spike matters; do it with one small (hops × window) array.
        w = int(np.ceil(6 * params.spike_decay_samples[1] + 4 * params.spike_rise_samples)) + 4
        offs = np.arange(-w // 4, w)
        idx = np.round(centers).astype(int)[:, None] + offs[None]
        dt = idx - centers[:, None]
        # Gaussian rise that reaches the full height at the hop sample, then an exponential decay: the peak is
        # the nominal height (SIMULATOR.md: +20…80 % of I₀).
        rise = np.exp(-0.5 * (np.minimum(dt, 0.0) / (params.spike_rise_samples / 2)) ** 2)
        shape = heights[:, None] * rise * np.exp(-np.clip(dt, 0, None) / decays[:, None])
        shape -= params.sag_rel * np.exp(-((dt + 2 * params.spike_rise_samples) ** 2) / 4.0)
        ok = (idx >= 0) & (idx < n)
        np.add.at(rel, idx[ok], shape[ok])
    if tip_change_at is not None:
        j = int(np.clip(tip_change_at, 0, 1) * (n - 1))
        rel[j:] *= rng.uniform(*params.step_range)
    return (i0 * rel).astype(np.float64)
