"""The simulated STM: a Microscope backend with the physics of SIMULATOR.md.

It keeps the true adatom sites on a hidden Ag(111) lattice (random orientation per sample), the tip
condition, the clock and the sample drift. Callers see only what a real microscope returns: scans and
manipulation records. :meth:`true_adatom_positions_nm` and :meth:`true_nearest_site_nm` exist for
evaluation (the :class:`~atomlib.instrument.GroundTruth` protocol) and are never used by the agent.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from atomlib.instrument import Manipulation, SafetyLimits, Scan, ScanRegion
from atomlib.lattice import Lattice
from atomlib.sim.physics import DEFAULT_CONSTANTS, PhysicsConstants, simulate_manipulation
from atomlib.sim.presets import SpeciesPreset, TipCondition, get_species, get_tip, perturb_tip, random_tip
from atomlib.sim.scan import render_scan
from atomlib.sim.trace import (
    DEFAULT_TRACE,
    TraceGeometry,
    TraceParams,
    advance_like_idealised,
    physical_current_trace,
    samples_for_travel,
)

__all__ = ["SimulatedMicroscope", "trace_generator"]

_TRACE_STREAM = 0x7472  # spawn key of the current traces' generator ("tr")


def trace_generator(seed) -> np.random.Generator:
    """The current traces' own generator, derived from the microscope's ``seed`` (an int, a SeedSequence or
    None for fresh entropy): drawing the traces from it leaves the physics generator's stream alone."""
    if isinstance(seed, np.random.SeedSequence):
        ss = np.random.SeedSequence(seed.entropy, spawn_key=(*seed.spawn_key, _TRACE_STREAM))
    elif seed is None or isinstance(seed, (int, np.integer)):
        ss = np.random.SeedSequence(None if seed is None else int(seed), spawn_key=(_TRACE_STREAM,))
    else:
        raise TypeError(f"seed must be an int, a SeedSequence or None, got {type(seed).__name__}")
    return np.random.default_rng(ss)


def _reciprocal_nm(lattice: Lattice) -> np.ndarray:
    """The three shortest reciprocal-lattice vectors (rows, rad/nm) of the surface lattice."""
    b = 2 * math.pi * np.linalg.inv(np.asarray(lattice.vectors_nm, dtype=float)).T
    third = min((b[0] + b[1], b[0] - b[1]), key=lambda v: float(np.hypot(*v)))
    return np.vstack([b, third[None]])


class SimulatedMicroscope:
    """A simulated low-temperature STM with adatoms on an fcc(111) surface.

    Parameters
    ----------
    species : species/regime preset key (``ag``, ``co_close``, ``co_highbias``) or a SpeciesPreset.
    tip : tip preset name (``tip1``, ``tip2``, ``tip3``), ``random`` (a draw from the prior), ``prior:K`` (the K-th
        condition of the prior's fixed sequence, :func:`~atomlib.sim.presets.prior_tip`), or a TipCondition.
    seed : seed of the microscope's random generators (physics, scans, hidden lattice; the current traces draw
        from a generator of their own derived from it, :func:`trace_generator`).
    lattice : the hidden surface lattice; default: random orientation and offset drawn from ``seed``.
    adatoms_nm : initial adatom positions (snapped to the nearest sites); default: one adatom near (0, 0).
    drift_nm_per_h : sample drift speed; default: random 0.1–1 nm/h in a random direction.
    limits : SafetyLimits; default: the species preset's.
    tip_speed_nm_per_s : lateral tip speed during manipulation, nm/s.
    hazards : simulate tip crashes, pick-ups and spontaneous tip changes.
    """

    def __init__(
        self,
        species: str | SpeciesPreset = "ag",
        tip: str | TipCondition = "tip1",
        *,
        seed: int | None = None,
        lattice: Lattice | None = None,
        adatoms_nm=None,
        drift_nm_per_h: float | None = None,
        limits: SafetyLimits | None = None,
        tip_speed_nm_per_s: float = 1.0,
        hazards: bool = True,
        constants: PhysicsConstants = DEFAULT_CONSTANTS,
        trace: TraceParams = DEFAULT_TRACE,
    ) -> None:
        self.species = get_species(species)
        self.limits = limits if limits is not None else self.species.limits
        self.rng = np.random.default_rng(seed)
        self.trace_rng = trace_generator(seed)
        self.constants = constants
        self.trace_params = trace
        self.hazards = bool(hazards)
        if not (math.isfinite(tip_speed_nm_per_s) and tip_speed_nm_per_s > 0):
            raise ValueError(f"tip_speed_nm_per_s must be > 0, got {tip_speed_nm_per_s!r}")
        self.tip_speed_nm_per_s = float(tip_speed_nm_per_s)
        self.tip = random_tip(self.rng) if tip == "random" else get_tip(tip)
        self.lattice = lattice if lattice is not None else Lattice(
            a_nm=self.species.a_nm,
            orientation_rad=float(self.rng.uniform(0, math.pi / 3)),
            offset_nm=tuple(self.rng.uniform(-0.5, 0.5, size=2)),
        )
        self._reciprocal = _reciprocal_nm(self.lattice)
        if drift_nm_per_h is None:
            drift_nm_per_h = float(self.rng.uniform(0.1, 1.0))
        ang = self.rng.uniform(0, 2 * math.pi)
        self.drift_nm_per_s = drift_nm_per_h / 3600.0 * np.array([math.cos(ang), math.sin(ang)])
        self.time_s = 0.0
        self.tip_history: list[tuple[float, str]] = [(0.0, self.tip.name)]
        self.n_manipulations = 0
        self.n_scans = 0
        self._closed = False
        self._positions = np.zeros((0, 2))
        self.place_adatoms(np.zeros((1, 2)) if adatoms_nm is None else adatoms_nm)
        self._initial = (self.tip, self._positions.copy())

    # -- frames -------------------------------------------------------------------------------------------
    @property
    def drift_offset_nm(self) -> np.ndarray:
        """Where the surface origin appears in the instrument frame now, nm."""
        return self.drift_nm_per_s * self.time_s

    def _to_surface(self, p_nm) -> np.ndarray:
        return np.asarray(p_nm, dtype=float) - self.drift_offset_nm

    # -- sim-only controls ------------------------------------------------------------------------------
    def seed(self, seed: int | None) -> None:
        """Re-seed the microscope's random generators (the env does this on ``reset(seed=...)``)."""
        self.rng = np.random.default_rng(seed)
        self.trace_rng = trace_generator(seed)

    def restart(self, seed: int | None) -> None:
        """Back to the state after construction (same sample, lattice, drift, first tip and adatoms), re-seeded.

        The env calls this on ``reset(seed=...)`` of a simulator it owns, so the same seed gives the same episode.
        A closed microscope stays closed.
        """
        self._check_open()
        self.rng = np.random.default_rng(seed)
        self.trace_rng = trace_generator(seed)
        self.tip, positions = self._initial
        self._positions = positions.copy()
        self.time_s = 0.0
        self.tip_history = [(0.0, self.tip.name)]
        self.n_manipulations = 0
        self.n_scans = 0

    def set_tip(self, tip: str | TipCondition) -> None:
        """Change the tip condition mid-experiment (the paper's tip changes)."""
        self.tip = random_tip(self.rng) if tip == "random" else get_tip(tip)
        self.tip_history.append((self.time_s, self.tip.name))

    def place_adatoms(self, positions_nm, snap: bool = True) -> None:
        """Replace all adatoms by new ones at ``positions_nm`` (instrument frame, snapped onto sites)."""
        p = np.asarray(positions_nm, dtype=float).reshape(-1, 2)
        if not np.all(np.isfinite(p)):
            raise ValueError("adatom positions must be finite")
        p = self._to_surface(p)
        if snap:
            p, _ = self.lattice.nearest_site(p)
        self._positions = np.array(p, dtype=float).reshape(-1, 2)

    def deposit_random(self, n: int, low_nm, high_nm, min_distance_nm: float | None = None) -> np.ndarray:
        """Deposit ``n`` adatoms uniformly in the box [low, high] (instrument frame) without dimers."""
        lo, hi = np.asarray(low_nm, float), np.asarray(high_nm, float)
        dmin = self.lattice.a_nm * 1.5 if min_distance_nm is None else float(min_distance_nm)
        pts: list[np.ndarray] = []
        tries = 0
        while len(pts) < n:
            tries += 1
            if tries > 1000 * max(n, 1):
                raise ValueError(f"cannot place {n} adatoms {dmin} nm apart in the box {lo}–{hi} nm")
            p, _ = self.lattice.nearest_site(self._to_surface(self.rng.uniform(lo, hi)))
            if all(np.linalg.norm(p - q) >= dmin for q in pts):
                pts.append(p)
        self._positions = np.array(pts).reshape(-1, 2)
        return self.true_adatom_positions_nm()

    # -- GroundTruth ------------------------------------------------------------------------------------
    def true_adatom_positions_nm(self) -> np.ndarray:
        """True adatom positions in the instrument frame now, (n, 2) nm. Evaluation only."""
        return self._positions + self.drift_offset_nm

    def true_nearest_site_nm(self, point_nm) -> np.ndarray:
        """The adsorption site nearest to ``point_nm`` (instrument frame, nm). Evaluation only."""
        site, _ = self.lattice.nearest_site(self._to_surface(point_nm))
        return site + self.drift_offset_nm

    # -- Microscope protocol ----------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("this SimulatedMicroscope is closed")

    def scan(self, region: ScanRegion, bias_mV: float | None = None) -> Scan:
        """Render forward and backward topography of ``region`` (instrument frame, nm)."""
        self._check_open()
        bias = self.species.scan_bias_mV if bias_mV is None else float(bias_mV)
        self.limits.check_scan(region, bias)
        imaging = replace(self.tip.imaging, drift_nm_per_s=tuple(self.drift_nm_per_s))
        t0 = self.time_s
        fwd, bwd = render_scan(self.true_adatom_positions_nm(), region, imaging, self.rng, time_s=t0)
        self.time_s += imaging.scan_time_s
        self.n_scans += 1
        return Scan(forward_nm=fwd, backward_nm=bwd, region=region, bias_mV=bias, time_s=t0,
                    metadata={"backend": "sim", "tip": self.tip.name, "scan_time_s": imaging.scan_time_s})

    def lateral_manipulation(self, start_nm, end_nm, bias_mV: float, conductance_uA_per_V: float) -> Manipulation:
        """Drag the tip from ``start_nm`` to ``end_nm`` (instrument frame, nm) at the given bias and conductance."""
        self._check_open()
        self.limits.check_manipulation(start_nm, end_nm, bias_mV, conductance_uA_per_V)
        s = np.asarray(start_nm, dtype=float)
        e = np.asarray(end_nm, dtype=float)
        before = self.true_adatom_positions_nm()
        s_surf = self._to_surface(s)
        positions_before = self._positions.copy()
        out = simulate_manipulation(
            self._positions, s_surf, self._to_surface(e), float(bias_mV), float(conductance_uA_per_V),
            self.tip, self.species, self.lattice, self.rng, self.constants,
        )
        travel = float(np.linalg.norm(e - s))
        n = samples_for_travel(travel, self.trace_params)
        tip_change_at = None
        if self.hazards and (out.tip_change or out.tip_crash):
            tip_change_at = float(self.rng.uniform(0, 1))
        advance_like_idealised(self.rng, n, out.n_hops, tip_change_at is not None)
        geom = TraceGeometry(
            start_nm=s_surf, end_nm=out.path_end_nm, adatoms_nm=positions_before, captured=out.moved_index,
            hop_sites_nm=out.hop_sites_nm, hop_fractions=out.hop_fractions,
            reciprocal_nm=self._reciprocal, lattice_offset_nm=np.asarray(self.lattice.offset_nm, dtype=float),
        )
        current = physical_current_trace(
            n, geom, bias_mV, conductance_uA_per_V, self.tip.trace, self.trace_rng,
            sample_rate_Hz=self.trace_params.samples_per_nm * self.tip_speed_nm_per_s,
            tip_change_at=tip_change_at, step_range=self.trace_params.step_range,
        )
        frac = np.linspace(0.0, 1.0, n)
        duration = travel / self.tip_speed_nm_per_s
        if self.hazards:
            self._positions = out.positions_nm
            if out.tip_crash:
                self.set_tip("random")
            elif out.tip_change:
                self.tip = perturb_tip(self.tip, self.rng)
        else:
            # Without hazards a pick-up is undone: the adatom stays where the chain left it.
            if out.picked_up and out.moved_index is not None:
                out.events.append("picked_up_ignored")
                out.positions_nm[out.moved_index] = out.chain_end_nm
            self._positions = out.positions_nm
        self.time_s += duration + 1.0
        self.n_manipulations += 1
        return Manipulation(
            start_nm=s, end_nm=e, bias_mV=float(bias_mV), conductance_uA_per_V=float(conductance_uA_per_V),
            current_A=current, tip_x_nm=s[0] + frac * (e[0] - s[0]), tip_y_nm=s[1] + frac * (e[1] - s[1]),
            tip_z_nm=np.zeros(n), time_s=frac * duration,
            metadata={
                "backend": "sim", "tip": self.tip.name, "n_hops": out.n_hops, "moved_index": out.moved_index,
                "events": list(out.events), "true_before_nm": before, "true_after_nm": self.true_adatom_positions_nm(),
                "dimer_with": out.dimer_with,
            },
        )

    def close(self) -> None:
        """Mark closed; further commands raise. Idempotent."""
        self._closed = True

    def __repr__(self) -> str:
        return (f"SimulatedMicroscope(species={self.species.key!r}, tip={self.tip.name!r}, "
                f"adatoms={len(self._positions)}, t={self.time_s:.0f} s)")
