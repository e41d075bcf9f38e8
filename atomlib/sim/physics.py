"""Lateral-manipulation physics of the simulated STM (SIMULATOR.md), as pure functions.

One manipulation: capture → drive → hop chain → landing, plus hazards. Positions here are in the *surface*
frame (the microscope applies drift on top). All randomness comes from the ``rng`` argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from atomlib.lattice import FCC, HCP, Lattice
from atomlib.sim.presets import SpeciesPreset, TipCondition

__all__ = ["ManipulationOutcome", "PhysicsConstants", "drive", "hop_probability", "simulate_manipulation"]


@dataclass(frozen=True)
class PhysicsConstants:
    """Tip-independent constants of the manipulation model."""

    capture_radius_nm: float = 0.22
    """r_cap: distance from the tip path within which the adatom is captured (P = 1/2 there), nm."""
    capture_width_nm: float = 0.02
    """Width of the logistic capture edge, nm."""
    hop_width: float = 0.15
    """W: logistic width of the per-hop success probability σ(D/W)."""
    landing_radius_nm: float = 0.35
    """Sites farther than this from the aim point are never landing candidates, nm."""
    crash_conductance_uA_per_V: float = 40.0
    """Conductance at which a tip crash becomes likely (logistic centre), µA/V."""
    crash_width_uA_per_V: float = 2.0
    """Logistic width of the crash probability, µA/V."""
    pickup_rate: float = 1e-3
    """Chance of the adatom being picked up by the tip at G = 6 µA/V (∝ G⁴)."""
    tip_change_rate: float = 0.003
    """Chance of a spontaneous minor tip change per manipulation at 60 nA (∝ current)."""


DEFAULT_CONSTANTS = PhysicsConstants()


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def direction_hardness(theta_rad, lattice: Lattice, tip: TipCondition):
    """h(θ) = [1 − cos 6(θ − φ₀)]/2: 0 along the close-packed rows, 1 along ⟨11-2⟩."""
    if isinstance(theta_rad, float):
        return 0.5 * (1.0 - math.cos(6.0 * (theta_rad - lattice.orientation_rad - tip.dir_axis_offset_rad)))
    return 0.5 * (1.0 - np.cos(6.0 * (np.asarray(theta_rad) - lattice.orientation_rad - tip.dir_axis_offset_rad)))


def drive(bias_mV, conductance_uA_per_V, theta_rad, tip: TipCondition, species: SpeciesPreset, lattice: Lattice):
    """The drive D of one hop; the per-hop success probability is σ(D/W).

    pulling: D = ln(G/G₅₀) + γ·ln(|V|/V_ref) − A_dir·h(θ);
    electron: D = W·(|V| − V_th)/ΔV + 0.3·ln(G/16 nA/V) − A_dir·h(θ).
    """
    h = direction_hardness(theta_rad, lattice, tip)
    v = np.abs(np.asarray(bias_mV, dtype=float))
    g = np.asarray(conductance_uA_per_V, dtype=float)
    if species.drive == "pulling":
        d = np.log(g / (tip.g50_uA_per_V * species.g50_scale)) + species.gamma_bias * np.log(v / species.v_ref_mV)
    else:
        d = DEFAULT_CONSTANTS.hop_width * (v - species.v_threshold_mV) / species.v_width_mV + 0.3 * np.log(
            g / (0.016 * species.g50_scale * tip.g50_uA_per_V / 2.0)
        )
    return d - tip.a_dir * h


def hop_probability(bias_mV, conductance_uA_per_V, theta_rad, tip, species, lattice, constants=DEFAULT_CONSTANTS):
    """Per-hop success probability p_f = σ(D/W)."""
    return _sigmoid(drive(bias_mV, conductance_uA_per_V, theta_rad, tip, species, lattice) / constants.hop_width)


@dataclass
class ManipulationOutcome:
    """What one manipulation did (surface frame)."""

    positions_nm: np.ndarray
    """All adatom positions after the manipulation, (n, 2) nm."""
    moved_index: int | None
    """Index of the captured adatom, or None."""
    hop_fractions: np.ndarray
    """Fraction (0–1) of the tip path at which each hop happened (for the current trace)."""
    hop_sites_nm: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    """Site the captured adatom reached at each hop, (n_hops, 2) nm (for the current trace)."""
    path_end_nm: np.ndarray | None = None
    """Where the tip really stopped (the commanded end scaled by the piezo), nm (for the current trace)."""
    n_hops: int = 0
    chain_broken: bool = False
    dimer_with: int | None = None
    picked_up: bool = False
    tip_crash: bool = False
    tip_change: bool = False
    events: list[str] = field(default_factory=list)
    chain_end_nm: np.ndarray | None = None
    """Where the hop chain and landing left the captured adatom, before any pick-up moved it, nm."""


class _Geometry:
    """Per-lattice constants of the hop chain, as plain floats (the chain runs in pure Python for speed)."""

    def __init__(self, lattice: Lattice, landing_radius_nm: float) -> None:
        (ax, ay), (bx, by) = lattice.vectors_nm
        self.v1, self.v2 = (ax, ay), (bx, by)
        det = ax * by - ay * bx
        self.inv = (by / det, -bx / det, -ay / det, ax / det)  # rows of the inverse of [v1 v2] (columns)
        self.origin = lattice.offset_nm
        sx, sy = lattice.hcp_shift_nm
        self.nbrs = [(sx * math.cos(t) - sy * math.sin(t), sx * math.sin(t) + sy * math.cos(t))
                     for t in (0.0, 2 * math.pi / 3, 4 * math.pi / 3)]
        # Offsets of all fcc and hcp sites within reach of any point of the fcc cell nearest to a point.
        reach = landing_radius_nm + lattice.a_nm
        n = int(math.ceil(reach / lattice.a_nm)) + 1
        offs, kinds = [], []
        for i in range(-n, n + 1):
            for j in range(-n, n + 1):
                for k, (hx, hy) in ((FCC, (0.0, 0.0)), (HCP, (sx, sy))):
                    x, y = i * ax + j * bx + hx, i * ay + j * by + hy
                    if math.hypot(x, y) <= reach:
                        offs.append((x, y))
                        kinds.append(k)
        self.site_offsets = np.array(offs)
        self.site_kinds = np.array(kinds)

    def snap(self, x: float, y: float) -> tuple[float, float, int]:
        """The fcc or hcp site nearest to (x, y) and its kind (pure Python; 13 candidates)."""
        dx, dy = x - self.origin[0], y - self.origin[1]
        u = self.inv[0] * dx + self.inv[1] * dy
        v = self.inv[2] * dx + self.inv[3] * dy
        i0, j0 = math.floor(u), math.floor(v)
        best = (math.inf, 0.0, 0.0, FCC)
        (ax, ay), (bx, by) = self.v1, self.v2
        for fu, fv, kind in ([(i0 + di, j0 + dj, FCC) for di in (0, 1) for dj in (0, 1)]
                             + [(i0 + di + 1 / 3, j0 + dj + 1 / 3, HCP) for di in (-1, 0, 1) for dj in (-1, 0, 1)]):
            px = self.origin[0] + fu * ax + fv * bx
            py = self.origin[1] + fu * ay + fv * by
            d = (px - x) ** 2 + (py - y) ** 2
            if d < best[0]:
                best = (d, px, py, kind)
        return best[1], best[2], best[3]

    def nearest_fcc(self, x: float, y: float) -> tuple[float, float]:
        """An fcc site near (x, y) (rounding in lattice coordinates; within one lattice constant)."""
        dx, dy = x - self.origin[0], y - self.origin[1]
        i = round(self.inv[0] * dx + self.inv[1] * dy)
        j = round(self.inv[2] * dx + self.inv[3] * dy)
        return (self.origin[0] + i * self.v1[0] + j * self.v2[0], self.origin[1] + i * self.v1[1] + j * self.v2[1])


_GEOMETRY_CACHE: dict[tuple, _Geometry] = {}


def _geometry(lattice: Lattice, constants: PhysicsConstants) -> _Geometry:
    key = (lattice.a_nm, lattice.orientation_rad, lattice.offset_nm, constants.landing_radius_nm)
    g = _GEOMETRY_CACHE.get(key)
    if g is None:
        if len(_GEOMETRY_CACHE) > 64:
            _GEOMETRY_CACHE.clear()
        g = _GEOMETRY_CACHE[key] = _Geometry(lattice, constants.landing_radius_nm)
    return g


def _logistic(x: float) -> float:
    if x < -700:
        return 0.0
    return 1.0 / (1.0 + math.exp(-x))


def simulate_manipulation(
    positions_nm: np.ndarray,
    start_nm,
    end_nm,
    bias_mV: float,
    conductance_uA_per_V: float,
    tip: TipCondition,
    species: SpeciesPreset,
    lattice: Lattice,
    rng: np.random.Generator,
    constants: PhysicsConstants = DEFAULT_CONSTANTS,
) -> ManipulationOutcome:
    """Simulate one lateral manipulation (surface frame); returns the new positions and what happened."""
    pos = np.array(positions_nm, dtype=float).reshape(-1, 2)
    sx, sy = float(start_nm[0]), float(start_nm[1])
    k = tip.piezo_scale
    # the piezo really moves 1/k of the commanded vector
    tx, ty = (float(end_nm[0]) - sx) / k, (float(end_nm[1]) - sy) / k
    ex, ey = sx + tx, sy + ty
    length = math.hypot(tx, ty)
    out = ManipulationOutcome(positions_nm=pos.copy(), moved_index=None, hop_fractions=np.zeros(0),
                              path_end_nm=np.array([ex, ey]))
    g = float(conductance_uA_per_V)
    current_A = abs(bias_mV) * 1e-3 * g * 1e-6

    # Hazards first: they do not depend on the adatom.
    if rng.random() < _logistic((g - constants.crash_conductance_uA_per_V) / constants.crash_width_uA_per_V):
        out.tip_crash = True
        out.events.append("tip_crash")
    if rng.random() < min(1.0, constants.tip_change_rate * current_A / 60e-9):
        out.tip_change = True
        out.events.append("tip_change")
    if length < 1e-9 or len(pos) == 0:
        return out

    ux, uy = tx / length, ty / length
    # Capture: the first adatom met along the path that the tip grabs.
    rel = pos - (sx, sy)
    t = np.clip(rel[:, 0] * ux + rel[:, 1] * uy, 0.0, length)
    d_min = np.hypot(rel[:, 0] - t * ux, rel[:, 1] - t * uy)
    captured = None
    for i in np.argsort(t, kind="stable"):
        p_cap = _logistic((constants.capture_radius_nm - d_min[i]) / constants.capture_width_nm)
        if p_cap > 1e-6 and rng.random() < p_cap:
            captured = int(i)
            break
    if captured is None:
        return out
    out.moved_index = captured
    others = [tuple(pos[j]) for j in range(len(pos)) if j != captured]
    other_idx = [j for j in range(len(pos)) if j != captured]

    geo = _geometry(lattice, constants)
    theta = math.atan2(uy, ux)
    h = float(direction_hardness(theta, lattice, tip))
    p_f = float(hop_probability(bias_mV, g, theta, tip, species, lattice, constants))
    p_side = tip.side_jump * (1.0 + 2.0 * h)
    ax_, ay_ = ex - tip.lag_nm * ux, ey - tip.lag_nm * uy  # aim point: the adatom lags the tip end
    cx, cy, kind = geo.snap(float(pos[captured, 0]), float(pos[captured, 1]))
    a_dimer = lattice.a_nm - 1e-6
    fracs: list[float] = []
    sites: list[tuple[float, float]] = []
    max_hops = int(4 * length / 0.125) + 10
    lag = tip.lag_nm

    def blocked(x: float, y: float) -> int | None:
        for j, (ox, oy) in zip(other_idx, others):
            if math.hypot(ox - x, oy - y) < a_dimer:
                return j
        return None

    def frac_of(x: float, y: float) -> float:
        return min(1.0, max(0.0, ((x - sx) * ux + (y - sy) * uy + lag) / length))

    def arrive(x: float, y: float, frac: float) -> bool:
        """Record a hop to (x, y) at path fraction ``frac``; True when it makes a dimer."""
        fracs.append(frac)
        sites.append((x, y))
        j = blocked(x, y)
        if j is not None:
            out.dimer_with = j
            out.events.append("dimer")
        return j is not None

    while len(fracs) < max_hops:
        sign = 1.0 if kind == FCC else -1.0
        cands = [(cx + sign * vx, cy + sign * vy) for vx, vy in geo.nbrs]
        dist = [math.hypot(px - ax_, py - ay_) for px, py in cands]
        best = min(range(3), key=dist.__getitem__)
        if dist[best] >= math.hypot(cx - ax_, cy - ay_) - 1e-9:
            break  # reached the aim point's neighbourhood: landing below
        if rng.random() >= p_f:
            out.chain_broken = True
            out.events.append("chain_broken")
            break
        if rng.random() < p_side:
            best = [b for b in range(3) if b != best][int(rng.random() * 2)]
            out.events.append("side_jump")
        cx, cy = cands[best]
        kind = HCP if kind == FCC else FCC
        if arrive(cx, cy, frac_of(cx, cy)):
            break

    if not out.chain_broken and out.dimer_with is None:
        # Landing: the adatom settles on a site near the aim point, fcc preferred.
        bx, by = geo.nearest_fcc(ax_, ay_)
        cand = geo.site_offsets + (bx, by)
        d2 = (cand[:, 0] - ax_) ** 2 + (cand[:, 1] - ay_) ** 2
        near = d2 <= constants.landing_radius_nm**2
        if near.any():
            w = np.exp(-d2[near] / (2 * tip.landing_sigma_nm**2)) * np.where(geo.site_kinds[near] == FCC, 1.0, tip.w_hcp)
            total = float(w.sum())
            if total > 0:
                pick = int(np.searchsorted(np.cumsum(w), rng.random() * total, side="right"))
                pick = min(pick, len(w) - 1)
                nx, ny = cand[near][pick]
                if math.hypot(nx - cx, ny - cy) > 1e-6:
                    cx, cy, kind = float(nx), float(ny), int(geo.site_kinds[near][pick])
                    arrive(cx, cy, 1.0)

        if out.dimer_with is None and species.drive == "pulling" and abs(bias_mV) > tip.excitation_bias_mV:
            # The tip rests over the adatom at the end of the drag: above the apex's vibrational threshold,
            # inelastic tunnelling electrons kick it into random hops to neighbouring sites (a Poisson number,
            # ∝ current and the excess bias) before the tip retracts.
            lam = tip.excitation_hops_per_mV * (abs(bias_mV) - tip.excitation_bias_mV) * g / 6.0
            n_exc = int(rng.poisson(lam))
            if n_exc:
                out.events.append("excited_hops")
            for _ in range(n_exc):
                sign = 1.0 if kind == FCC else -1.0
                vx, vy = geo.nbrs[int(rng.random() * 3)]
                cx, cy = cx + sign * vx, cy + sign * vy
                kind = HCP if kind == FCC else FCC
                if arrive(cx, cy, 1.0):
                    break

    out.chain_end_nm = np.array([cx, cy])
    # Pick-up: the adatom jumps to the tip and is released somewhere near the tip's end.
    if rng.random() < constants.pickup_rate * (g / 6.0) ** 4:
        out.picked_up = True
        out.events.append("picked_up")
        jx, jy = rng.normal(0.0, 0.3, size=2)
        cx, cy, kind = geo.snap(ex + jx, ey + jy)
    pos[captured] = (cx, cy)
    out.positions_nm = pos
    out.n_hops = len(fracs)
    out.hop_fractions = np.asarray(fracs, dtype=float)
    out.hop_sites_nm = np.asarray(sites, dtype=float).reshape(-1, 2)
    return out
