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

__all__ = ["PhysicsConstants", "ManipulationOutcome", "drive", "hop_probability", "simulate_manipulation"]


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
    n_hops: int = 0
    chain_broken: bool = False
    dimer_with: int | None = None
    picked_up: bool = False
    tip_crash: bool = False
    tip_change: bool = False
    events: list[str] = field(default_factory=list)


def _neighbours(site: np.ndarray, kind: int, shift: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, int]:
    """The three honeycomb neighbours of a site (fcc → hcp at +shift rotated by 0/120/240°, hcp → fcc at −)."""
    sign = 1.0 if kind == FCC else -1.0
    vecs = sign * (rot @ shift)  # (3, 2)
    return site + vecs, (HCP if kind == FCC else FCC)


_ROT120 = np.array([[[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]] for t in (0.0, 2 * math.pi / 3, 4 * math.pi / 3)])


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
    s = np.asarray(start_nm, dtype=float)
    cmd = np.asarray(end_nm, dtype=float) - s
    travel = cmd / tip.piezo_scale  # the piezo really moves 1/k of the commanded vector
    e = s + travel
    length = float(np.hypot(*travel))
    out = ManipulationOutcome(positions_nm=pos.copy(), moved_index=None, hop_fractions=np.zeros(0))
    g = float(conductance_uA_per_V)
    current_A = abs(bias_mV) * 1e-3 * g * 1e-6

    # Hazards first: they do not depend on the adatom.
    if rng.random() < float(_sigmoid((g - constants.crash_conductance_uA_per_V) / constants.crash_width_uA_per_V)):
        out.tip_crash = True
        out.events.append("tip_crash")
    if rng.random() < min(1.0, constants.tip_change_rate * current_A / 60e-9):
        out.tip_change = True
        out.events.append("tip_change")
    if length < 1e-9 or len(pos) == 0:
        return out

    u = travel / length
    # Capture: the first adatom met along the path that the tip grabs.
    rel = pos - s
    t = np.clip(rel @ u, 0.0, length)
    d_min = np.linalg.norm(rel - t[:, None] * u, axis=1)
    p_cap = _sigmoid((constants.capture_radius_nm - d_min) / constants.capture_width_nm)
    captured = None
    for i in np.argsort(t, kind="stable"):
        if p_cap[i] > 1e-6 and rng.random() < p_cap[i]:
            captured = int(i)
            break
    if captured is None:
        return out
    out.moved_index = captured
    others = np.delete(np.arange(len(pos)), captured)

    theta = math.atan2(u[1], u[0])
    h = float(direction_hardness(theta, lattice, tip))
    p_f = float(hop_probability(bias_mV, g, theta, tip, species, lattice, constants))
    p_side = tip.side_jump * (1.0 + 2.0 * h)
    aim = e - tip.lag_nm * u
    site, kinds = lattice.nearest_site(pos[captured])
    kind = int(kinds)
    shift = lattice.hcp_shift_nm
    a = lattice.a_nm
    fracs: list[float] = []
    max_hops = int(4 * length / 0.125) + 10

    def blocked(p: np.ndarray) -> int | None:
        if len(others) == 0:
            return None
        dist = np.linalg.norm(pos[others] - p, axis=1)
        j = int(np.argmin(dist))
        return int(others[j]) if dist[j] < a - 1e-6 else None

    def frac_of(p: np.ndarray) -> float:
        return float(np.clip(((p - s) @ u + tip.lag_nm) / length, 0.0, 1.0))

    while len(fracs) < max_hops:
        nbrs, nkind = _neighbours(site, kind, shift, _ROT120)
        dist = np.linalg.norm(nbrs - aim, axis=1)
        best = int(np.argmin(dist))
        if dist[best] >= np.linalg.norm(site - aim) - 1e-9:
            break  # reached the aim point's neighbourhood: landing below
        if rng.random() >= p_f:
            out.chain_broken = True
            out.events.append("chain_broken")
            break
        if rng.random() < p_side:
            best = int(rng.choice([k for k in range(3) if k != best]))
            out.events.append("side_jump")
        site, kind = nbrs[best], nkind
        fracs.append(frac_of(site))
        j = blocked(site)
        if j is not None:
            out.dimer_with = j
            out.events.append("dimer")
            break

    if not out.chain_broken and out.dimer_with is None:
        # Landing: the adatom settles on a site near the aim point, fcc preferred.
        cand, ckind = lattice.sites_near(aim, constants.landing_radius_nm)
        if len(cand):
            w = np.exp(-np.sum((cand - aim) ** 2, axis=1) / (2 * tip.landing_sigma_nm**2))
            w = w * np.where(ckind == FCC, 1.0, tip.w_hcp)
            if w.sum() > 0:
                k = int(rng.choice(len(cand), p=w / w.sum()))
                if np.linalg.norm(cand[k] - site) > 1e-6:
                    site, kind = cand[k], int(ckind[k])
                    fracs.append(1.0)
                    j = blocked(site)
                    if j is not None:
                        out.dimer_with = j
                        out.events.append("dimer")

    # Pick-up: the adatom jumps to the tip and is released somewhere near the tip's end.
    if rng.random() < constants.pickup_rate * (g / 6.0) ** 4:
        out.picked_up = True
        out.events.append("picked_up")
        site, _ = lattice.nearest_site(e + rng.normal(0.0, 0.3, size=2))
    pos[captured] = site
    out.positions_nm = pos
    out.n_hops = len(fracs)
    out.hop_fractions = np.asarray(fracs, dtype=float)
    return out
