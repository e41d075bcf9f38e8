"""Tunnelling-current traces recorded during a simulated lateral manipulation (SIMULATOR.md, docs/TRACES.md).

:func:`physical_current_trace` is what the simulated microscope records: the tip's path over the lattice and
over the adatoms (the current rises wherever the tip passes over one, moved or not), the pulling-mode sawtooth
with a jump at each hop, sliding at high conductance, tip instabilities, 1/f and amplifier noise through the
preamplifier's bandwidth, each tip with its own :class:`TipTraceParams`.

:func:`synth_current_trace` is an idealised trace kept for unit tests of the trace readers: I₀ = G·V with white
noise and a slow wander, one clean spike per hop (+20…80 % of I₀), a permanent step after a tip change.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "DEFAULT_TIP_TRACE",
    "TipTraceParams",
    "TraceGeometry",
    "TraceParams",
    "advance_like_idealised",
    "physical_current_trace",
    "samples_for_travel",
    "synth_current_trace",
]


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
    """Idealised current (A) at ``n_samples`` points along the path; a clean spike at each hop's path fraction."""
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


# -- the physical trace model (docs/TRACES.md) ---------------------------------------------------------------
@dataclass(frozen=True)
class TipTraceParams:
    """How one tip apex shows up in the current trace (docs/TRACES.md gives the physics and the sources).

    Every tip condition carries its own (``TipCondition.trace``): ``tip1``–``tip3`` fixed values, each draw
    of the prior its own.
    """

    contrast: float = 0.36
    """Relative current rise with an adatom straight under the tip during the drag (feedback on, so only part
    of the exp(2κ·0.1 nm) ≈ 9× of constant height survives), dimensionless."""
    width_nm: float = 0.12
    """Gaussian σ of the tip–adatom current profile at manipulation height, nm."""
    corrugation_rel: float = 0.01
    """Amplitude of the Ag(111) lattice corrugation sampled along the path, relative to I₀."""
    white_rel: float = 0.075
    """rms of the amplifier's white noise (before the preamplifier's low-pass), relative to I₀."""
    pink_rel: float = 0.035
    """rms of the 1/f noise of the junction, relative to I₀."""
    bandwidth_Hz: float = 600.0
    """−3 dB bandwidth of the current preamplifier (one pole)."""
    instability_per_nm: float = 1.0
    """Mean number of tip instabilities (the apex switching and mostly back, no adatom movement) per nm."""
    instability_rel: tuple[float, float] = (0.05, 0.4)
    """Range of an instability's current step, relative to I₀."""
    slide_conductance_uA_per_V: float = 7.0
    """At and above this conductance the tip is so close that the adatom slides under it (sliding mode: a
    flat top with small teeth) instead of being pulled behind it (sawtooth), µA/V."""
    slide_shrink: float = 0.05
    """Sliding mode: the tip–adatom distance the current sees is shrunk by this factor."""
    hop_back_prob: float = 0.3
    """Chance that an adatom the tip passes over without taking it hops to the next site and back (the trace
    shows a hop; the scans before and after show no movement)."""
    feedback_time_s: float = 0.05
    """Time constant of the z feedback during the drag: it pulls the current back to the setpoint, so slow
    changes (the pass over an adatom, the slow part of the sawtooth) are partly compensated and a sudden hop
    shows as a spike that decays over this time, s (the loop gain scales with the tip's apparent barrier)."""

    def __post_init__(self) -> None:
        o = "TipTraceParams"
        for name in ("contrast", "width_nm", "bandwidth_Hz", "slide_conductance_uA_per_V", "slide_shrink",
                     "feedback_time_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{o}.{name} must be a finite number > 0, got {v!r}")
        for name in ("corrugation_rel", "white_rel", "pink_rel", "instability_per_nm", "hop_back_prob"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{o}.{name} must be a finite number >= 0, got {v!r}")
        lo, hi = self.instability_rel
        if not (0 <= lo <= hi and math.isfinite(hi)):
            raise ValueError(f"{o}.instability_rel must be (low, high) with 0 <= low <= high, got {self.instability_rel!r}")
        if self.hop_back_prob > 1 or self.slide_shrink > 1:
            raise ValueError(f"{o}.hop_back_prob and slide_shrink must be <= 1, got {self.hop_back_prob!r}, "
                             f"{self.slide_shrink!r}")


DEFAULT_TIP_TRACE = TipTraceParams()


@dataclass(frozen=True)
class TraceGeometry:
    """What the physics knows about one drag, for the current trace (surface frame, nm)."""

    start_nm: np.ndarray
    """Where the tip really starts, (2,)."""
    end_nm: np.ndarray
    """Where the tip really stops (the commanded end scaled by the piezo), (2,)."""
    adatoms_nm: np.ndarray
    """Every adatom before the drag, (m, 2)."""
    captured: int | None = None
    """Index of the adatom the tip took along, or None."""
    hop_sites_nm: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    """Site the captured adatom reached at each hop, (h, 2)."""
    hop_fractions: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Fraction (0–1) of the path at which each hop happened, (h,)."""
    reciprocal_nm: np.ndarray | None = None
    """The three shortest reciprocal-lattice vectors of the surface (rows, rad/nm), for the corrugation."""
    lattice_offset_nm: np.ndarray = field(default_factory=lambda: np.zeros(2))
    """A lattice site (the corrugation's phase)."""


_CACHE: dict[tuple, tuple] = {}


def _cached(key: tuple, make):
    """A small cache of per-length / per-filter constants (cleared when it grows past 512 entries)."""
    v = _CACHE.get(key)
    if v is None:
        if len(_CACHE) > 512:
            _CACHE.clear()
        v = _CACHE[key] = make()
    return v


def _grid(n: int) -> tuple[np.ndarray, int, np.ndarray]:
    """Per-length constants, read-only: each sample's fraction of the path, the size of the slow grid (every
    8th sample) and its fractions."""
    def make():
        frac = np.arange(n) * (1.0 / (n - 1))
        nc = max(16, n // 8 + 1)
        fc = np.arange(nc) * (1.0 / (nc - 1))
        frac.flags.writeable = fc.flags.writeable = False
        return frac, nc, fc

    return _cached(("grid", n), make)


def _pink(n: int, rng: np.random.Generator) -> np.ndarray:
    """Unit-rms 1/f noise of ``n`` samples: a white Gaussian spectrum shaped by 1/√f."""
    m = n // 2 + 1

    def make():
        k = np.arange(1, m)
        # each bin k adds Re(X_k e^{iθ}) of variance 1/k, twice: var = (4/n²)·Σ 1/k
        return 1.0 / np.sqrt(k), n / (2.0 * math.sqrt(float(np.sum(1.0 / k))))

    weight, scale = _cached(("pink", n), make)
    spec = np.zeros(m, dtype=np.complex128)
    np.multiply(rng.standard_normal(2 * (m - 1)).view(np.complex128), weight, out=spec[1:])
    out = np.fft.irfft(spec, n)
    out *= scale
    return out


def _one_pole(x: np.ndarray, alpha: float, *, overwrite: bool = False) -> np.ndarray:
    """The one-pole low-pass y[k] = y[k−1] + α(x[k] − y[k−1]), settled on x[0] before the start.

    A short memory ((1 − α)^k < 1e-9 within 64 samples, the preamplifier's) is applied as its truncated impulse
    response, a short convolution exact to ~1e-8; a long one (the feedback's) in blocks,
    y = r^k·(y₀ + Σ α x_j r^−j), each block short enough that r^−j stays below 1e6 (exact to ~1e-9). Both are far
    cheaper than a general IIR filter call. ``overwrite``: the long memory's result may be written into ``x``.
    """
    r = 1.0 - alpha
    if r <= 0.0:
        return x
    taps = math.ceil(math.log(1e-9) / math.log(r))
    if taps <= 64:
        def fir():
            h = alpha * r ** np.arange(taps)
            h[-1] /= alpha  # the tail's weight: Σ h = 1, so a constant passes unchanged
            return h
        h = _cached(("fir", alpha), fir)
        padded = np.empty(len(x) + taps - 1)
        padded[:taps - 1] = x[0]
        padded[taps - 1:] = x
        return np.convolve(padded, h, mode="valid")
    n = len(x)
    block = max(1, min(n, int(math.log(1e6) / -math.log(r))))

    def powers():
        j = np.arange(1, block + 1, dtype=float)
        return alpha * r**-j, r**j

    up, down = _cached(("iir", alpha, block), powers)
    y = float(x[0])
    if n <= block:
        out = np.add.accumulate(x * up[:n])
        out += y
        out *= down[:n]
        return out
    out = x if overwrite else np.empty(n)
    for s0 in range(0, n, block):
        m = min(block, n - s0)
        seg = np.add.accumulate(x[s0:s0 + m] * up[:m])
        seg += y
        seg *= down[:m]
        out[s0:s0 + m] = seg
        y = float(seg[-1])
    return out


def _adatom_r2(geom: TraceGeometry, tip: TipTraceParams, conductance_uA_per_V: float, n: int, frac: np.ndarray,
               sx: float, sy: float, ux: float, uy: float, travel_nm: float, rng: np.random.Generator) -> list:
    """Per adatom the tip comes near, in order: the squared tip–adatom distance at each sample (nm²), with the
    captured one's hops, sliding and the hop-and-back draws (from ``rng``)."""
    out = []
    along_nm = None  # the tip's distance along the path at each sample (made when an adatom is near)
    ads = np.asarray(geom.adatoms_nm, dtype=float).reshape(-1, 2).tolist()
    for j, (ax, ay) in enumerate(ads):
        # the adatom in path coordinates: along the path from the start, and across it
        par, perp = (ax - sx) * ux + (ay - sy) * uy, -(ax - sx) * uy + (ay - sy) * ux
        nearest = min(max(par, 0.0), travel_nm)
        if j != geom.captured and math.hypot(par - nearest, perp) > 5 * tip.width_nm:
            continue  # the tip never comes near it
        if along_nm is None:
            along_nm = frac * travel_nm
        if j == geom.captured and len(geom.hop_fractions):
            # the captured adatom sits on each site from its hop's sample on (np.repeat over the segments)
            edges, last, top = [0], 0, n - 1
            for f in np.asarray(geom.hop_fractions, dtype=float).tolist():
                k = round(min(max(f, 0.0), 1.0) * top)
                if k > last:  # a side jump can land a hop behind the one before
                    last = k
                edges.append(last)
            edges.append(n)
            pars, perps2 = [par], [perp * perp]
            for hx, hy in np.asarray(geom.hop_sites_nm, dtype=float).reshape(-1, 2).tolist():
                hx -= sx
                hy -= sy
                pars.append(hx * ux + hy * uy)
                q = -hx * uy + hy * ux
                perps2.append(q * q)
            site = np.repeat(np.array((pars, perps2)), [b - a for a, b in itertools.pairwise(edges)], axis=1)
            r2 = along_nm - site[0]
            r2 *= r2
            r2 += site[1]
            if conductance_uA_per_V >= tip.slide_conductance_uA_per_V:
                r2[edges[1]:last + 1] *= tip.slide_shrink**2
        else:
            r2 = along_nm - par
            r2 *= r2
            r2 += perp * perp
            if rng.random() < tip.hop_back_prob:
                # it hops to the next site along the path while the tip is just ahead, and back a little later
                k0 = min(round((nearest + 0.08) / max(travel_nm, 1e-9) * (n - 1)), n - 1)
                k1 = min(n, k0 + int(rng.integers(20, 120)))
                seg = along_nm[k0:k1] - (par + 0.1667)
                seg *= seg
                seg += perp * perp
                r2[k0:k1] = seg
        out.append(r2)
    return out


def _add_instabilities(rel: np.ndarray, tip: TipTraceParams, travel_nm: float, rng: np.random.Generator) -> None:
    """Add the tip instabilities to ``rel``: each a step of random sign and height from a random sample on,
    lasting a geometric number of samples; the running sum of the steps, piece by piece between the samples
    where one starts or ends (exactly the cumulative sum over every sample)."""
    n_flips = int(rng.poisson(tip.instability_per_nm * travel_nm))
    if not n_flips:
        return
    n = len(rel)
    few = n_flips <= 4  # then one scalar draw at a time is cheaper; it takes from the stream what one array takes
    at = [int(rng.integers(0, n)) for _ in range(n_flips)] if few else rng.integers(0, n, size=n_flips).tolist()
    lo, hi = tip.instability_rel
    u = rng.random(2 * n_flips).tolist()  # the heights (as uniform(lo, hi) draws them), then the signs
    length = ([int(rng.geometric(1.0 / 400.0)) for _ in range(n_flips)] if few
              else rng.geometric(1.0 / 400.0, size=n_flips).tolist())
    step: dict[int, float] = {}
    span = hi - lo
    for k, a_k in enumerate(at):
        h_k = (lo + span * u[k]) * (1.0 if u[n_flips + k] < 0.7 else -1.0)
        s_k = min(n, a_k + length[k])
        step[a_k] = step.get(a_k, 0.0) + h_k
        step[s_k] = step.get(s_k, 0.0) - h_k
    edges = sorted(step)
    if len(edges) > 16:  # many pieces: one cumulative sum is cheaper
        full = np.zeros(n + 1)
        full[edges] = [step[e] for e in edges]
        rel += np.cumsum(full[:n])
        return
    level = 0.0
    for a, b in itertools.pairwise([*edges, n]):
        if a >= n:
            break
        level += step[a]
        if level != 0.0:
            rel[a:b] += level


def physical_current_trace(
    n_samples: int,
    geom: TraceGeometry,
    bias_mV: float,
    conductance_uA_per_V: float,
    tip: TipTraceParams,
    rng: np.random.Generator,
    *,
    sample_rate_Hz: float = 1000.0,
    tip_change_at: float | None = None,
    step_range: tuple[float, float] = DEFAULT_TRACE.step_range,
) -> np.ndarray:
    """Current (A) at ``n_samples`` points along the tip path of one drag (docs/TRACES.md).

    I(τ) = I₀·(1 + FB[Σ_adatoms contrast·exp(−r²/2σ²) + corrugation + instability spikes] + 1/f + white noise),
    low-passed by the preamplifier, times a permanent step after a tip change; FB is the z feedback's
    high-pass (it compensates slow changes over ``feedback_time_s``).
    r is the distance from the tip to each adatom at that sample: an adatom the tip passes over but does not
    take gives one bump (the main confounder); the one it pulls stays behind until it hops to the next site, so
    the current falls and jumps back at each hop — the pulling-mode sawtooth with the hop length as period; at
    high conductance it slides under the tip instead (a flat top with small teeth). A pure function of its
    arguments; all randomness from ``rng``.
    """
    n = int(n_samples)
    if n < 2:
        raise ValueError(f"n_samples must be >= 2, got {n_samples!r}")
    if not (math.isfinite(sample_rate_Hz) and sample_rate_Hz > 0):
        raise ValueError(f"sample_rate_Hz must be > 0, got {sample_rate_Hz!r}")
    i0 = abs(bias_mV) * 1e-3 * conductance_uA_per_V * 1e-6
    sx, sy = float(geom.start_nm[0]), float(geom.start_nm[1])
    dx, dy = float(geom.end_nm[0]) - sx, float(geom.end_nm[1]) - sy
    travel_nm = math.hypot(dx, dy)
    frac, nc, fc = _grid(n)
    ux, uy = (dx / travel_nm, dy / travel_nm) if travel_nm > 0 else (1.0, 0.0)
    rel = None
    for r2 in _adatom_r2(geom, tip, conductance_uA_per_V, n, frac, sx, sy, ux, uy, travel_nm, rng):
        r2 *= -0.5 / tip.width_nm**2
        np.exp(r2, out=r2)
        r2 *= tip.contrast
        if rel is None:
            r2 += 1.0
            rel = r2
        else:
            rel += r2
    if rel is None:
        rel = np.ones(n)
    # Slow parts on a grid of every 8th sample, interpolated: the lattice corrugation along the path (periods
    # ≥ 0.25 nm, 250 samples) and the 1/f noise (above ~60 Hz the white noise dominates it), which the
    # feedback does not remove (it is noise of the junction current itself).
    if tip.pink_rel > 0:
        slow = _pink(nc, rng)
        slow *= tip.pink_rel
    else:
        slow = np.zeros(nc)
    if geom.reciprocal_nm is not None and tip.corrugation_rel > 0:
        # what the feedback leaves of the corrugation (it follows the slow topography)
        ox, oy = float(geom.lattice_offset_nm[0]), float(geom.lattice_offset_nm[1])
        amp = tip.corrugation_rel / 3.0
        for gx, gy in np.asarray(geom.reciprocal_nm, dtype=float).tolist():
            wave = fc * (gx * dx + gy * dy)
            wave += gx * (sx - ox) + gy * (sy - oy)
            np.cos(wave, out=wave)
            wave *= amp
            slow += wave
    # Tip instabilities: the apex switches to another configuration and (mostly) back — a step in the current
    # of random sign and duration that the feedback then answers exactly as it answers a hop.
    _add_instabilities(rel, tip, travel_nm, rng)
    # the z feedback: the signal minus its low-passed self (a high-pass), settled at the start of the drag
    beta = 1.0 - math.exp(-1.0 / (tip.feedback_time_s * sample_rate_Hz))
    rel -= _one_pole(rel - 1.0, beta, overwrite=True)
    rel += np.interp(frac, fc, slow)
    if tip.white_rel > 0:
        w = rng.standard_normal(n)
        w *= tip.white_rel
        rel += w
    rel = _one_pole(rel, 1.0 - math.exp(-2 * math.pi * tip.bandwidth_Hz / sample_rate_Hz))
    if tip_change_at is not None:
        j = int(np.clip(tip_change_at, 0, 1) * (n - 1))
        rel[j:] *= rng.uniform(*step_range)
    rel *= i0
    return rel


def advance_like_idealised(rng: np.random.Generator, n_samples: int, n_hops: int, tip_change: bool) -> None:
    """Draw from ``rng`` exactly what :func:`synth_current_trace` draws, and discard it.

    The microscope once drew its trace from the physics generator; it draws it from a generator of its own
    now, and calls this so that the physics generator's stream — and so every adatom motion, scan and
    calibrated baseline number for a given seed — stays as it was.
    """
    # consecutive draws of one kind consume the stream as one longer draw does
    rng.random()
    for _ in range(3):  # as integers(1, 4, size=3) draws, and cheaper
        rng.integers(1, 4)
    rng.random(3)
    rng.standard_normal(3 + int(n_samples))
    k = 2 * int(n_hops) + bool(tip_change)
    if k:
        rng.random(k)
