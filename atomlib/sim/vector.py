"""Many simulated microscopes at once: the manipulation physics of :mod:`atomlib.sim.physics`, batched in numpy.

:class:`SimulatedMicroscopeBatch` holds ``n`` independent samples, each with one adatom, its own hidden lattice
(random orientation and offset), its own sample drift and its own :class:`~atomlib.sim.presets.TipCondition`
(named, ``prior:K`` or drawn from the prior), and drags all their tips in one call of
:func:`simulate_manipulations`. The model is the single simulator's, step for step (capture → drive → hop chain →
landing → hazards, SIMULATOR.md); the drive formula is :func:`~atomlib.sim.physics.drive` itself, fed arrays.
What is left out, because the fast mode it serves never looks at it: the current trace, scans and imaging (so a
spontaneous tip change, which only alters the imaging contrast, has no effect here), dimers (one adatom per
sample).

All randomness comes from one generator for the whole batch, so a batch is reproducible for a given seed and
size, and sample i of a batch agrees with a :class:`~atomlib.sim.microscope.SimulatedMicroscope` in distribution,
not draw for draw.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

from atomlib.instrument import SafetyError, SafetyLimits
from atomlib.lattice import FCC, HCP, Lattice
from atomlib.sim.physics import DEFAULT_CONSTANTS, PhysicsConstants, direction_hardness, hop_probability
from atomlib.sim.presets import SpeciesPreset, TipCondition, get_species, get_tip, random_tip

__all__ = ["BatchOutcome", "LatticeBatch", "SimulatedMicroscopeBatch", "TipBatch", "simulate_manipulations"]

# The 13 candidates of the nearest site, in lattice coordinates from the floor of a point's: the four fcc
# corners of its cell and the nine hcp sites around (the same candidates as the single simulator's snap).
_SNAP_FRAC = np.array([(di, dj) for di in (0, 1) for dj in (0, 1)]
                      + [(di + 1 / 3, dj + 1 / 3) for di in (-1, 0, 1) for dj in (-1, 0, 1)])
_SNAP_KIND = np.array([FCC] * 4 + [HCP] * 9)


@dataclass
class TipBatch:
    """The pulling parameters of one tip condition per sample, (n,) arrays named as :class:`TipCondition`'s
    fields, so :func:`~atomlib.sim.physics.drive` reads them as it reads one tip's."""

    g50_uA_per_V: np.ndarray
    lag_nm: np.ndarray
    piezo_scale: np.ndarray
    a_dir: np.ndarray
    dir_axis_offset_rad: np.ndarray
    landing_sigma_nm: np.ndarray
    w_hcp: np.ndarray
    side_jump: np.ndarray

    @classmethod
    def of(cls, tips: Sequence[TipCondition]) -> TipBatch:
        """The arrays of ``tips`` (one per sample)."""
        return cls(**{f.name: np.array([getattr(t, f.name) for t in tips], dtype=float) for f in fields(cls)})

    def set(self, i: int, tip: TipCondition) -> None:
        """Sample ``i`` gets ``tip``."""
        for f in fields(self):
            getattr(self, f.name)[i] = getattr(tip, f.name)

    def take(self, idx: np.ndarray) -> TipBatch:
        """The samples ``idx`` (copies)."""
        return TipBatch(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})


class LatticeBatch:
    """One hidden fcc(111) lattice per sample (one lattice constant, orientations and offsets of their own),
    with the vectorised site look-ups the hop chain needs."""

    def __init__(self, a_nm: float, orientation_rad, offset_nm, landing_radius_nm: float) -> None:
        self.a_nm = float(a_nm)
        self.orientation_rad = np.asarray(orientation_rad, dtype=float).reshape(-1)
        self.origin = np.asarray(offset_nm, dtype=float).reshape(-1, 2)
        p = self.orientation_rad
        self.v1 = self.a_nm * np.stack([np.cos(p), np.sin(p)], axis=1)
        self.v2 = self.a_nm * np.stack([np.cos(p + math.pi / 3), np.sin(p + math.pi / 3)], axis=1)
        det = self.v1[:, 0] * self.v2[:, 1] - self.v1[:, 1] * self.v2[:, 0]
        # rows of the inverse of [v1 v2] (columns): lattice coordinates u = inv @ (x − origin)
        self.inv = np.stack([np.stack([self.v2[:, 1], -self.v2[:, 0]], 1),
                             np.stack([-self.v1[:, 1], self.v1[:, 0]], 1)], axis=1) / det[:, None, None]
        self.hcp_shift = (self.v1 + self.v2) / 3
        # the three hcp neighbours of an fcc site (an hcp site's fcc neighbours are their negatives)
        rot = [np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]]) for t in (0, 2 * math.pi / 3,
                                                                                              4 * math.pi / 3)]
        self.nbrs = np.stack([self.hcp_shift @ r.T for r in rot], axis=1)  # (n, 3, 2)
        # Landing candidates: every fcc and hcp site within reach of any point of the fcc cell nearest to the aim
        # point, as (i, j, kind) offsets; their lengths do not depend on the orientation, so one set serves all.
        reach = landing_radius_nm + self.a_nm
        m = math.ceil(reach / self.a_nm) + 1
        ijk = np.array([(i, j, k) for i in range(-m, m + 1) for j in range(-m, m + 1) for k in (FCC, HCP)], float)
        e1, e2 = np.array([1.0, 0.0]), np.array([0.5, math.sqrt(3) / 2])
        flat = self.a_nm * (ijk[:, :1] * e1 + ijk[:, 1:2] * e2 + ijk[:, 2:3] * (e1 + e2) / 3)
        ijk = ijk[np.hypot(flat[:, 0], flat[:, 1]) <= reach]
        self.site_kinds = ijk[:, 2].astype(int)
        self._site_ijk = ijk

    @classmethod
    def of(cls, lattices: Sequence[Lattice], landing_radius_nm: float) -> LatticeBatch:
        """The batch of ``lattices`` (one lattice constant for all)."""
        a = {lat.a_nm for lat in lattices}
        if len(a) != 1:
            raise ValueError(f"a LatticeBatch has one lattice constant, got {sorted(a)} nm")
        return cls(a.pop(), [lat.orientation_rad for lat in lattices], [lat.offset_nm for lat in lattices],
                   landing_radius_nm)

    def site_offsets(self, idx: np.ndarray) -> np.ndarray:
        """Landing candidate offsets of the samples ``idx`` from an fcc site, (m, M, 2) nm."""
        i, j, k = (self._site_ijk[None, :, c:c + 1] for c in range(3))
        return i * self.v1[idx, None] + j * self.v2[idx, None] + k * self.hcp_shift[idx, None]

    def _frac(self, idx: np.ndarray, p: np.ndarray) -> np.ndarray:
        return np.einsum("mij,mj->mi", self.inv[idx], p - self.origin[idx])

    def _point(self, idx: np.ndarray, frac: np.ndarray) -> np.ndarray:
        """Positions of lattice coordinates ``frac`` (m, ..., 2) of the samples ``idx``, nm."""
        shape = (len(idx),) + (1,) * (frac.ndim - 2) + (2,)
        o, v1, v2 = (x[idx].reshape(shape) for x in (self.origin, self.v1, self.v2))
        return o + frac[..., :1] * v1 + frac[..., 1:] * v2

    def snap(self, idx: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The fcc or hcp site nearest to each point ``p`` (m, 2) of the samples ``idx``, and its kind."""
        cand = self._point(idx, np.floor(self._frac(idx, p))[:, None, :] + _SNAP_FRAC)
        best = np.argmin(((cand - p[:, None, :]) ** 2).sum(axis=2), axis=1)
        return cand[np.arange(len(idx)), best], _SNAP_KIND[best]

    def nearest_fcc(self, idx: np.ndarray, p: np.ndarray) -> np.ndarray:
        """An fcc site near each point (rounding in lattice coordinates; within one lattice constant), nm."""
        return self._point(idx, np.round(self._frac(idx, p)))


@dataclass
class BatchOutcome:
    """What one batch of manipulations did, per sample (surface frame)."""

    positions_nm: np.ndarray
    """Adatom positions after the manipulation, (n, 2) nm."""
    captured: np.ndarray
    """The tip captured the adatom, (n,) bool."""
    n_hops: np.ndarray
    """Hops the adatom made (the landing counts one where it moved the adatom), (n,) int."""
    chain_broken: np.ndarray
    """A hop failed and dropped the adatom on the way, (n,) bool."""
    picked_up: np.ndarray
    """The tip picked the adatom up and released it near its end, (n,) bool."""
    tip_crash: np.ndarray
    """The tip crashed (the microscope then draws a new tip from the prior), (n,) bool."""
    tip_change: np.ndarray
    """A spontaneous minor tip change (imaging only), (n,) bool."""


def _logistic(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(x, -700.0, 700.0)))


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt((v * v).sum(axis=-1))


def simulate_manipulations(
    positions_nm: np.ndarray,
    start_nm: np.ndarray,
    end_nm: np.ndarray,
    bias_mV: np.ndarray,
    conductance_uA_per_V: np.ndarray,
    tips: TipBatch,
    species: SpeciesPreset,
    lattices: LatticeBatch,
    rng: np.random.Generator,
    constants: PhysicsConstants = DEFAULT_CONSTANTS,
    hazards: bool = True,
) -> BatchOutcome:
    """One lateral manipulation in each of n samples (surface frame): :func:`~atomlib.sim.physics.
    simulate_manipulation`'s model for one adatom per sample, batched. Arrays: (n, 2) nm, (n,) mV and µA/V.

    Without ``hazards`` nothing is picked up and no tip crashes or changes (the single simulator's
    ``hazards=False`` undoes those effects the same way).
    """
    pos = np.array(positions_nm, dtype=float).reshape(-1, 2)
    n = len(pos)
    s = np.asarray(start_nm, dtype=float).reshape(n, 2)
    g = np.asarray(conductance_uA_per_V, dtype=float).reshape(n)
    bias = np.asarray(bias_mV, dtype=float).reshape(n)
    t = (np.asarray(end_nm, dtype=float).reshape(n, 2) - s) / tips.piezo_scale[:, None]  # the piezo's true travel
    e = s + t
    length = _norm(t)
    zeros = np.zeros(n, dtype=bool)
    out = BatchOutcome(positions_nm=pos, captured=zeros.copy(), n_hops=np.zeros(n, dtype=int),
                       chain_broken=zeros.copy(), picked_up=zeros.copy(), tip_crash=zeros.copy(),
                       tip_change=zeros.copy())
    if hazards:
        current_A = np.abs(bias) * 1e-3 * g * 1e-6
        out.tip_crash = rng.random(n) < _logistic((g - constants.crash_conductance_uA_per_V)
                                                  / constants.crash_width_uA_per_V)
        out.tip_change = rng.random(n) < np.minimum(1.0, constants.tip_change_rate * current_A / 60e-9)
    moving = length >= 1e-9
    u = np.divide(t, length[:, None], out=np.zeros_like(t), where=moving[:, None])
    # Capture: the distance of the adatom from the tip path.
    rel = pos - s
    along = np.clip((rel * u).sum(axis=1), 0.0, length)
    d_min = _norm(rel - along[:, None] * u)
    p_cap = _logistic((constants.capture_radius_nm - d_min) / constants.capture_width_nm)
    captured = moving & (p_cap > 1e-6) & (rng.random(n) < p_cap)
    out.captured = captured
    idx = np.flatnonzero(captured)
    if idx.size == 0:
        return out

    u_c = u[idx]
    theta = np.arctan2(u_c[:, 1], u_c[:, 0])
    tips_c = tips.take(idx)
    lat_view = _OrientationView(lattices.orientation_rad[idx])
    h = direction_hardness(theta, lat_view, tips_c)
    p_f = hop_probability(bias[idx], g[idx], theta, tips_c, species, lat_view, constants)
    p_side = tips_c.side_jump * (1.0 + 2.0 * h)
    aim = e[idx] - tips_c.lag_nm[:, None] * u_c  # the adatom lags the tip end
    c, kind = lattices.snap(idx, pos[idx])
    max_hops = (4 * length[idx] / 0.125).astype(int) + 10
    nbrs = lattices.nbrs[idx]
    m = len(idx)
    n_hops = np.zeros(m, dtype=int)
    broken = np.zeros(m, dtype=bool)
    act = np.arange(m)
    # The hop chain, one hop of every still-moving adatom per pass: to the neighbour nearest the aim point,
    # while that brings it closer; each hop succeeds with p_f, else the chain breaks where it is.
    while act.size:
        sign = (1 - 2 * kind[act]).astype(float)  # fcc → hcp along +nbrs, hcp → fcc along −nbrs
        cands = c[act, None, :] + sign[:, None, None] * nbrs[act]
        dist = _norm(cands - aim[act, None, :])
        best = np.argmin(dist, axis=1)
        closer = dist[np.arange(act.size), best] < _norm(c[act] - aim[act]) - 1e-9
        act, best, cands = act[closer], best[closer], cands[closer]
        fail = rng.random(act.size) >= p_f[act]
        broken[act[fail]] = True
        act, best, cands = act[~fail], best[~fail], cands[~fail]
        side = rng.random(act.size) < p_side[act]
        if side.any():  # one of the two other neighbours, equally likely
            best[side] = (best[side] + 1 + (rng.random(int(side.sum())) * 2).astype(int)) % 3
        c[act] = cands[np.arange(act.size), best]
        kind[act] ^= 1
        n_hops[act] += 1
        act = act[n_hops[act] < max_hops[act]]

    # Landing: the adatom settles on a site near the aim point, weight exp(−d²/2σ²) × (1 fcc, w_hcp hcp).
    land = np.flatnonzero(~broken)
    if land.size:
        li = idx[land]
        a_l = aim[land]
        cand = lattices.site_offsets(li) + lattices.nearest_fcc(li, a_l)[:, None, :]
        d2 = ((cand - a_l[:, None, :]) ** 2).sum(axis=2)
        sigma = tips_c.landing_sigma_nm[land, None]
        w = np.exp(-d2 / (2 * sigma**2)) * np.where(lattices.site_kinds == FCC, 1.0, tips_c.w_hcp[land, None])
        w = np.where(d2 <= constants.landing_radius_nm**2, w, 0.0)
        cum = np.cumsum(w, axis=1)
        total = cum[:, -1]
        pick = (cum <= (rng.random(land.size) * total)[:, None]).sum(axis=1)
        last = w.shape[1] - 1 - np.argmax(w[:, ::-1] > 0, axis=1)  # rounding at the top end: the last candidate
        pick = np.minimum(pick, last)
        r = np.arange(land.size)
        new = cand[r, pick]
        moved = (total > 0) & (_norm(new - c[land]) > 1e-6)
        c[land[moved]] = new[moved]
        kind[land[moved]] = lattices.site_kinds[pick[moved]]
        n_hops[land[moved]] += 1

    if hazards:
        # Pick-up: the adatom jumps to the tip and is released somewhere near the tip's end.
        up = rng.random(m) < constants.pickup_rate * (g[idx] / 6.0) ** 4
        if up.any():
            j = np.flatnonzero(up)
            c[j], kind[j] = lattices.snap(idx[j], e[idx[j]] + rng.normal(0.0, 0.3, size=(j.size, 2)))
            out.picked_up[idx[j]] = True
    pos[idx] = c
    out.n_hops[idx] = n_hops
    out.chain_broken[idx] = broken
    return out


@dataclass(frozen=True)
class _OrientationView:
    """What :func:`~atomlib.sim.physics.direction_hardness` reads of a lattice, for a batch."""

    orientation_rad: np.ndarray


def check_manipulations(limits: SafetyLimits, start_nm, end_nm, bias_mV, conductance_uA_per_V) -> None:
    """:meth:`SafetyLimits.check_manipulation` for a batch (raises :class:`SafetyError` naming the first sample
    that breaks a limit; nothing is sent then)."""
    s, e = np.asarray(start_nm, float), np.asarray(end_nm, float)
    v, g = np.asarray(bias_mV, float), np.asarray(conductance_uA_per_V, float)
    centre = np.asarray(limits.frame_center_nm, float)
    ok = (np.isfinite(s).all(1) & np.isfinite(e).all(1) & np.isfinite(v) & np.isfinite(g)
          & (np.abs(s - centre).max(1) <= limits.frame_half_width_nm)
          & (np.abs(e - centre).max(1) <= limits.frame_half_width_nm)
          & (limits.bias_mV[0] <= np.abs(v)) & (np.abs(v) <= limits.bias_mV[1])
          & (limits.conductance_uA_per_V[0] <= g) & (g <= limits.conductance_uA_per_V[1])
          & (np.abs(v) * 1e-3 * g * 1e-6 <= limits.max_current_A)
          & ~((np.abs(v) >= limits.damage_bias_mV) & (g >= limits.damage_conductance_uA_per_V))
          & (_norm(e - s) <= limits.max_travel_nm))
    if not ok.all():
        i = int(np.flatnonzero(~ok)[0])
        try:
            limits.check_manipulation(s[i], e[i], float(v[i]), float(g[i]))
        except SafetyError as exc:
            raise SafetyError(f"sample {i}: {exc}") from None
        raise SafetyError(f"sample {i}: the manipulation breaks the SafetyLimits")  # pragma: no cover


TipSpec = str | TipCondition


class SimulatedMicroscopeBatch:
    """``n`` simulated microscopes with one adatom each, manipulated together (fast mode: no scans, no traces).

    Parameters
    ----------
    n : number of samples.
    species : species/regime preset key or a SpeciesPreset (one for all samples).
    tip : one tip for all samples or a sequence of ``n``: a preset name, ``prior:K``, a TipCondition, or
        ``random`` (each such sample draws its own from the prior).
    seed : seed of the batch's sample (lattices, drifts, random tips) and of its first random stream.
    hazards : simulate tip crashes, pick-ups and spontaneous tip changes (as the single simulator).
    limits : SafetyLimits; default the species preset's.
    tip_speed_nm_per_s : lateral tip speed during manipulation, nm/s (the clock, hence the drift, runs with it).
    """

    def __init__(self, n: int, species: str | SpeciesPreset = "ag", tip: TipSpec | Sequence[TipSpec] = "tip1", *,
                 seed: int | None = None, hazards: bool = True, limits: SafetyLimits | None = None,
                 tip_speed_nm_per_s: float = 1.0, constants: PhysicsConstants = DEFAULT_CONSTANTS) -> None:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n (the number of samples) must be a positive integer, got {n!r}")
        if not (math.isfinite(tip_speed_nm_per_s) and tip_speed_nm_per_s > 0):
            raise ValueError(f"tip_speed_nm_per_s must be > 0, got {tip_speed_nm_per_s!r}")
        self.n = int(n)
        self.species = get_species(species)
        self.limits = limits if limits is not None else self.species.limits
        self.hazards = bool(hazards)
        self.constants = constants
        self.tip_speed_nm_per_s = float(tip_speed_nm_per_s)
        specs = [tip] * self.n if isinstance(tip, (str, TipCondition)) else list(tip)
        if len(specs) != self.n:
            raise ValueError(f"tip must be one tip or a sequence of n={self.n} tips, got {len(specs)}")
        named = [None if t == "random" else get_tip(t) for t in specs]  # bad names raise here, before any draw
        self.rng = np.random.default_rng(seed)
        tips = [random_tip(self.rng) if t is None else t for t in named]
        self.lattices = LatticeBatch(self.species.a_nm, self.rng.uniform(0, math.pi / 3, self.n),
                                     self.rng.uniform(-0.5, 0.5, (self.n, 2)), constants.landing_radius_nm)
        speed = self.rng.uniform(0.1, 1.0, self.n) / 3600.0
        ang = self.rng.uniform(0, 2 * math.pi, self.n)
        self.drift_nm_per_s = speed[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        start, _ = self.lattices.snap(np.arange(self.n), np.zeros((self.n, 2)))
        self._initial = (tips, start)
        self.restart(None, reseed=False)

    def restart(self, seed: int | None, *, reseed: bool = True) -> None:
        """Back to the state after construction (same samples, first tips, adatoms on their first sites), with
        the random stream re-seeded from ``seed``."""
        if reseed:
            self.rng = np.random.default_rng(seed)
        tips, start = self._initial
        self.tip_names = [t.name for t in tips]
        self.tips = TipBatch.of(tips)
        self._positions = start.copy()
        self.time_s = np.zeros(self.n)
        self.n_manipulations = np.zeros(self.n, dtype=int)

    def tip(self, i: int) -> TipCondition:
        """Sample ``i``'s current tip condition (pulling parameters; the imaging of its first tip)."""
        first = self._initial[0][i]
        return TipCondition(name=self.tip_names[i], imaging=first.imaging,
                            **{f.name: float(getattr(self.tips, f.name)[i]) for f in fields(TipBatch)})

    def drift_offset_nm(self, idx: np.ndarray | None = None) -> np.ndarray:
        """Where each surface origin appears in the instrument frame now, (n, 2) nm (or the samples ``idx``)."""
        sel = slice(None) if idx is None else idx
        return self.drift_nm_per_s[sel] * self.time_s[sel, None]

    def true_adatom_positions_nm(self, idx: np.ndarray | None = None) -> np.ndarray:
        """True adatom positions in the instrument frame, (n, 2) nm (or the samples ``idx``). Evaluation only."""
        sel = slice(None) if idx is None else idx
        return self._positions[sel] + self.drift_offset_nm(idx)

    def true_nearest_site_nm(self, idx: np.ndarray, points_nm: np.ndarray) -> np.ndarray:
        """The adsorption site nearest to each point of the samples ``idx`` (instrument frame), nm."""
        off = self.drift_offset_nm(idx)
        site, _ = self.lattices.snap(idx, np.asarray(points_nm, float) - off)
        return site + off

    def lateral_manipulations(self, idx: np.ndarray, start_nm, end_nm, bias_mV, conductance_uA_per_V) -> BatchOutcome:
        """Drag the tips of the samples ``idx`` from ``start_nm`` to ``end_nm`` ((m, 2) each, instrument frame)
        at the given biases and conductances ((m,) mV, µA/V). Returns the outcome of those samples."""
        idx = np.asarray(idx, dtype=int)
        s, e = np.asarray(start_nm, float).reshape(-1, 2), np.asarray(end_nm, float).reshape(-1, 2)
        check_manipulations(self.limits, s, e, bias_mV, conductance_uA_per_V)
        off = self.drift_offset_nm(idx)
        full = idx.size == self.n and np.array_equal(idx, np.arange(self.n))
        tips = self.tips if full else self.tips.take(idx)
        lattices = self.lattices if full else _LatticeSubset(self.lattices, idx)
        out = simulate_manipulations(self._positions[idx], s - off, e - off, bias_mV, conductance_uA_per_V, tips,
                                     self.species, lattices, self.rng, self.constants, self.hazards)
        self._positions[idx] = out.positions_nm
        for i in np.flatnonzero(out.tip_crash):  # a crashed tip is a new one, drawn from the prior
            self.tips.set(int(idx[i]), random_tip(self.rng))
            self.tip_names[int(idx[i])] = "random"
        self.time_s[idx] += _norm(e - s) / self.tip_speed_nm_per_s + 1.0
        self.n_manipulations[idx] += 1
        return out


class _LatticeSubset:
    """The samples ``idx`` of a LatticeBatch, indexed 0…m−1 (what simulate_manipulations reads of it)."""

    def __init__(self, lattices: LatticeBatch, idx: np.ndarray) -> None:
        self._lat, self._idx = lattices, idx
        self.orientation_rad = lattices.orientation_rad[idx]
        self.nbrs = lattices.nbrs[idx]
        self.site_kinds = lattices.site_kinds

    def snap(self, i, p):
        return self._lat.snap(self._idx[i], p)

    def nearest_fcc(self, i, p):
        return self._lat.nearest_fcc(self._idx[i], p)

    def site_offsets(self, i):
        return self._lat.site_offsets(self._idx[i])
