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

__all__ = ["BatchOutcome", "LatticeBatch", "SimulatedMicroscopeBatch", "TipBatch", "check_manipulations",
           "simulate_manipulations"]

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
    excitation_bias_mV: np.ndarray
    excitation_hops_per_mV: np.ndarray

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
        # Components, for the look-ups: at these sizes a reduction over a length-2 axis costs more than the
        # arithmetic, so x and y stay apart. Offsets (n, 13) of the nearest-site candidates from the corner of a
        # point's cell, and (n, M) of the landing candidates from an fcc site.
        (v1x, v1y), (v2x, v2y) = self.v1.T, self.v2.T
        hx, hy = self.hcp_shift.T
        self._o = (self.origin[:, 0].copy(), self.origin[:, 1].copy())
        self._v = (v1x, v1y, v2x, v2y)
        self._inv = (self.inv[:, 0, 0], self.inv[:, 0, 1], self.inv[:, 1, 0], self.inv[:, 1, 1])
        f, g = _SNAP_FRAC[None, :, 0], _SNAP_FRAC[None, :, 1]
        self._snap_d = (f * v1x[:, None] + g * v2x[:, None], f * v1y[:, None] + g * v2y[:, None])
        i, j, k = (ijk[None, :, c] for c in range(3))
        self._site_d = (i * v1x[:, None] + j * v2x[:, None] + k * hx[:, None],
                        i * v1y[:, None] + j * v2y[:, None] + k * hy[:, None])

    @classmethod
    def of(cls, lattices: Sequence[Lattice], landing_radius_nm: float) -> LatticeBatch:
        """The batch of ``lattices`` (one lattice constant for all)."""
        a = {lat.a_nm for lat in lattices}
        if len(a) != 1:
            raise ValueError(f"a LatticeBatch has one lattice constant, got {sorted(a)} nm")
        return cls(a.pop(), [lat.orientation_rad for lat in lattices], [lat.offset_nm for lat in lattices],
                   landing_radius_nm)

    # In the look-ups ``idx`` (m,) picks the samples the points belong to; None: all, in order.
    def _frac(self, idx, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i00, i01, i10, i11 = _pick(idx, *self._inv)
        ox, oy = _pick(idx, *self._o)
        dx, dy = p[:, 0] - ox, p[:, 1] - oy
        return i00 * dx + i01 * dy, i10 * dx + i11 * dy

    def _at(self, idx, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v1x, v1y, v2x, v2y = _pick(idx, *self._v)
        ox, oy = _pick(idx, *self._o)
        return ox + u * v1x + v * v2x, oy + u * v1y + v * v2y

    def snap(self, idx, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The fcc or hcp site nearest to each point ``p`` (m, 2) nm, and its kind (the 13 candidates of the
        single simulator's snap)."""
        bx, by = self._at(idx, *(np.floor(c) for c in self._frac(idx, p)))
        sdx, sdy = _pick(idx, *self._snap_d)
        cx, cy = bx[:, None] + sdx, by[:, None] + sdy
        dx, dy = cx - p[:, :1], cy - p[:, 1:]
        best = np.argmin(dx * dx + dy * dy, axis=1)
        r = np.arange(len(p))
        return np.stack([cx[r, best], cy[r, best]], axis=1), _SNAP_KIND[best]

    def nearest_fcc(self, idx, p: np.ndarray) -> np.ndarray:
        """An fcc site near each point (rounding in lattice coordinates; within one lattice constant), nm."""
        return np.stack(self._at(idx, *(np.round(c) for c in self._frac(idx, p))), axis=1)

    def landing_candidates(self, idx, aim_nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x and y (m, M) of the landing candidates around each aim point: the sites near its nearest fcc site."""
        fx, fy = self._at(idx, *(np.round(c) for c in self._frac(idx, aim_nm)))
        sdx, sdy = _pick(idx, *self._site_d)
        return fx[:, None] + sdx, fy[:, None] + sdy

    def site_offsets(self, idx) -> np.ndarray:
        """Landing candidate offsets of the samples ``idx`` from an fcc site, (m, M, 2) nm."""
        return np.stack(_pick(idx, *self._site_d), axis=2)


def _pick(idx, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """The rows ``idx`` of each array (all of them for None)."""
    return arrays if idx is None else tuple(a[idx] for a in arrays)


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
    """Lengths of (..., 2) vectors."""
    return np.hypot(v[..., 0], v[..., 1])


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
    along = np.clip(rel[:, 0] * u[:, 0] + rel[:, 1] * u[:, 1], 0.0, length)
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
    whole = idx.size == n  # every sample captured: the look-ups need no gather
    c, kind = lattices.snap(None if whole else idx, pos[idx])
    max_hops = (4 * length[idx] / 0.125).astype(int) + 10  # the single simulator's cap on a chain
    m = len(idx)
    c, kind, n_hops, broken = _hop_chain(c, kind, aim, lattices.nbrs[idx], p_f, p_side, max_hops, rng)

    # Landing: the adatom settles on a site near the aim point, weight exp(−d²/2σ²) × (1 fcc, w_hcp hcp).
    land = np.flatnonzero(~broken)
    if land.size:
        li = None if whole and land.size == n else idx[land]
        cx, cy = lattices.landing_candidates(li, aim[land])
        dx, dy = cx - aim[land, :1], cy - aim[land, 1:]
        d2 = dx * dx + dy * dy
        sigma = tips_c.landing_sigma_nm[land, None]
        w = np.exp(-d2 / (2 * sigma**2)) * np.where(lattices.site_kinds == FCC, 1.0, tips_c.w_hcp[land, None])
        w = np.where(d2 <= constants.landing_radius_nm**2, w, 0.0)
        cum = np.cumsum(w, axis=1)
        total = cum[:, -1]
        pick = (cum <= (rng.random(land.size) * total)[:, None]).sum(axis=1)
        last = w.shape[1] - 1 - np.argmax(w[:, ::-1] > 0, axis=1)  # rounding at the top end: the last candidate
        pick = np.minimum(pick, last)
        r = np.arange(land.size)
        new = np.stack([cx[r, pick], cy[r, pick]], axis=1)
        moved = (total > 0) & (_norm(new - c[land]) > 1e-6)
        c[land[moved]] = new[moved]
        kind[land[moved]] = lattices.site_kinds[pick[moved]]
        n_hops[land[moved]] += 1

    # Inelastic excitation at the tip end (the single simulator's model): above the apex's vibrational threshold
    # the adatom under the tip makes a Poisson number of random hops to neighbouring sites. No draw when no
    # sample is above its threshold, so tips without one keep their stream.
    excited = (land[(np.abs(bias[idx[land]]) > tips_c.excitation_bias_mV[land])] if species.drive == "pulling"
               else land[:0])
    if excited.size:
        lam = (tips_c.excitation_hops_per_mV[excited] * (np.abs(bias[idx[excited]])
               - tips_c.excitation_bias_mV[excited]) * g[idx[excited]] / 6.0)
        left = rng.poisson(lam)
        nb = lattices.nbrs[idx[excited]]
        while (left > 0).any():
            go = np.flatnonzero(left > 0)
            pick = (rng.random(go.size) * 3).astype(int)
            sign = (1 - 2 * kind[excited[go]])[:, None]
            c[excited[go]] += sign * nb[go, pick]
            kind[excited[go]] ^= 1
            n_hops[excited[go]] += 1
            left[go] -= 1

    if hazards:
        # Pick-up: the adatom jumps to the tip and is released somewhere near the tip's end.
        up = rng.random(m) < constants.pickup_rate * (g[idx] / 6.0) ** 4
        if up.any():
            j = np.flatnonzero(up)
            # released within ~0.3 nm of the tip end, as in the single simulator
            c[j], kind[j] = lattices.snap(idx[j], e[idx[j]] + rng.normal(0.0, 0.3, size=(j.size, 2)))
            out.picked_up[idx[j]] = True
    pos[idx] = c
    out.n_hops[idx] = n_hops
    out.chain_broken[idx] = broken
    return out


def _hop_chain(c, kind, aim, nbrs, p_f, p_side, max_hops, rng):
    """The hop chain of m captured adatoms: one hop of every still-moving adatom per pass, to the neighbour
    nearest the aim point while that brings it closer; each hop succeeds with p_f, else the chain breaks where
    it is; a side jump (p_side) takes one of the two other neighbours. Returns the sites reached (m, 2), their
    kinds, the hops made and which chains broke.

    Coordinates are kept as separate x and y arrays (reductions over a length-2 axis cost more than the
    arithmetic at these sizes), and the pass runs on masks over a working set that is compacted to the moving
    adatoms whenever they are fewer than half of it.
    """
    m = len(c)
    x, y, kind = c[:, 0].copy(), c[:, 1].copy(), kind.copy()
    n_hops = np.zeros(m, dtype=int)
    broken = np.zeros(m, dtype=bool)
    w = np.arange(m)  # the working set, indices into the m adatoms
    wx, wy, wk, wn = x, y, kind, n_hops
    ax, ay, nbx, nby = aim[:, 0], aim[:, 1], nbrs[..., 0], nbrs[..., 1]
    pf, ps, mh = p_f, p_side, max_hops
    wd = np.hypot(wx - ax, wy - ay)  # distance to the aim point
    alive = np.ones(m, dtype=bool)  # still hopping (a broken or finished chain stays in the set until compacted)
    rows = np.arange(m)
    while True:
        sign = (1 - 2 * wk)[:, None]  # fcc → hcp along +nbrs, hcp → fcc along −nbrs
        px = wx[:, None] + sign * nbx
        py = wy[:, None] + sign * nby
        dx, dy = px - ax[:, None], py - ay[:, None]
        d2 = dx * dx + dy * dy
        best = np.argmin(d2, axis=1)
        bd = np.sqrt(d2[rows, best])
        moving = alive & (bd < wd - 1e-9)
        draw = rng.random((2, wx.size))  # hop success, side jump
        fail = moving & (draw[0] >= pf)
        if fail.any():
            broken[w[fail]] = True
            moving &= ~fail
        side = moving & (draw[1] < ps)
        if side.any():
            best = np.where(side, (best + 1 + (rng.random(wx.size) * 2).astype(int)) % 3, best)
            bd = np.where(side, np.sqrt(d2[rows, best]), bd)
        wx = np.where(moving, px[rows, best], wx)
        wy = np.where(moving, py[rows, best], wy)
        wd = np.where(moving, bd, wd)
        wk = wk ^ moving
        wn = wn + moving
        alive = moving & (wn < mh)
        k = int(np.count_nonzero(alive))
        if k == 0 or 2 * k < wx.size:
            x[w], y[w], kind[w], n_hops[w] = wx, wy, wk, wn
            if k == 0:
                break
            w, wx, wy, wk, wn, wd = w[alive], wx[alive], wy[alive], wk[alive], wn[alive], wd[alive]
            ax, ay, nbx, nby = ax[alive], ay[alive], nbx[alive], nby[alive]
            pf, ps, mh, alive = pf[alive], ps[alive], mh[alive], alive[alive]
            rows = np.arange(k)
    return np.stack([x, y], axis=1), kind, n_hops, broken


@dataclass(frozen=True)
class _OrientationView:
    """What :func:`~atomlib.sim.physics.direction_hardness` reads of a lattice, for a batch."""

    orientation_rad: np.ndarray


def check_manipulations(limits: SafetyLimits, start_nm, end_nm, bias_mV, conductance_uA_per_V) -> None:
    """:meth:`SafetyLimits.check_manipulation` for a batch (raises :class:`SafetyError` naming the first sample
    that breaks a limit; nothing is sent then)."""
    s, e = np.asarray(start_nm, float), np.asarray(end_nm, float)
    v, g = np.abs(np.asarray(bias_mV, float)), np.asarray(conductance_uA_per_V, float)
    centre = np.asarray(limits.frame_center_nm, float)
    # whole-batch tests first (one reduction each); the per-sample search only when one fails
    with np.errstate(invalid="ignore"):
        fine = (np.isfinite(s).all() and np.isfinite(e).all() and np.isfinite(v).all() and np.isfinite(g).all()
                and np.abs(s - centre).max() <= limits.frame_half_width_nm
                and np.abs(e - centre).max() <= limits.frame_half_width_nm
                and limits.bias_mV[0] <= v.min() and v.max() <= limits.bias_mV[1]
                and limits.conductance_uA_per_V[0] <= g.min() and g.max() <= limits.conductance_uA_per_V[1]
                and (v * g).max() * 1e-9 <= limits.max_current_A
                and not ((v >= limits.damage_bias_mV) & (g >= limits.damage_conductance_uA_per_V)).any()
                and _norm(e - s).max() <= limits.max_travel_nm)
    if fine:
        return
    for i in range(len(s)):
        try:
            limits.check_manipulation(s[i], e[i], float(v[i]), float(g[i]))
        except SafetyError as exc:
            raise SafetyError(f"sample {i}: {exc}") from None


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
        """Sample ``i``'s current tip condition: its pulling parameters, with the imaging and current-trace
        parameters of its first tip (the fast vector mode renders neither)."""
        first = self._initial[0][i]
        return TipCondition(name=self.tip_names[i], imaging=first.imaging, trace=first.trace,
                            **{f.name: float(getattr(self.tips, f.name)[i]) for f in fields(TipBatch)})

    def drift_offset_nm(self, idx: np.ndarray | None = None) -> np.ndarray:
        """Where each surface origin appears in the instrument frame now, (n, 2) nm (or the samples ``idx``)."""
        sel = slice(None) if idx is None else idx
        return self.drift_nm_per_s[sel] * self.time_s[sel, None]

    def true_adatom_positions_nm(self, idx: np.ndarray | None = None) -> np.ndarray:
        """True adatom positions in the instrument frame, (n, 2) nm (or the samples ``idx``). Evaluation only."""
        sel = slice(None) if idx is None else idx
        return self._positions[sel] + self.drift_offset_nm(idx)

    def true_nearest_site_nm(self, idx: np.ndarray | None, points_nm: np.ndarray) -> np.ndarray:
        """The adsorption site nearest to each point of the samples ``idx`` (None: all; instrument frame), nm."""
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
        return self._lat.snap(self._idx if i is None else self._idx[i], p)

    def landing_candidates(self, i, aim_nm):
        return self._lat.landing_candidates(self._idx if i is None else self._idx[i], aim_nm)
