"""Labelled manipulations *with their context* for the context classifier (:mod:`atomlib.classifier_context`).

The paper's CNN sees the current trace alone. A real agent knows more about each manipulation: the commanded
tip path, where it last saw the adatom (so where along the path the tip crossed it), bias and conductance.
:class:`ContextDataset` keeps all of it per manipulation; :func:`simulate_context_traces` makes such a set on
the simulator (the only code of the context classifier that needs :mod:`atomlib.sim`), with the adatom
position an agent would have: the true one plus a vision-sized error.

:func:`prior_tips` draws tip conditions from the simulator's prior with a seeded generator, the held-out tips
of the benchmarks (tips never trained on).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from atomlib.sim.microscope import SimulatedMicroscope
from atomlib.sim.presets import TipCondition, get_species, random_tip
from atomlib.traces import MOVED_THRESHOLD_NM

__all__ = ["ACTION_KINDS", "ContextDataset", "prior_tips", "simulate_context_traces"]

ACTION_KINDS = ("aimed", "random", "passing")
"""How :func:`simulate_context_traces` draws a manipulation: ``aimed`` (tip from the adatom to a target with an
overshoot, like a tuned policy or a trained agent), ``random`` (uniform in the env's action box, like an
untrained agent), ``passing`` (the tip starts 0.2–0.4 nm before the adatom and drags over it: the traces where a
non-moving adatom still shows in the current)."""


def prior_tips(indices: Sequence[int], seed: int = 0) -> list[TipCondition]:
    """Tip conditions drawn from the simulator's prior (:func:`~atomlib.sim.presets.random_tip`), one seeded
    generator per index (``[seed, k]``), named ``prior{k}``: the same index always gives the same tip."""
    return [random_tip(np.random.default_rng([int(seed), int(k)]), name=f"prior{int(k)}") for k in indices]


@dataclass
class ContextDataset:
    """Labelled manipulations: trace, commanded tip path, the adatom position the agent had, bias, conductance."""

    traces: list[np.ndarray]
    """Current traces, A (variable length)."""
    start_nm: np.ndarray
    """Commanded tip start, (n, 2) nm (microscope frame)."""
    end_nm: np.ndarray
    """Commanded tip end, (n, 2) nm."""
    adatom_nm: np.ndarray
    """Where the agent believed the adatom to be before the manipulation (its last scan), (n, 2) nm."""
    labels: np.ndarray
    """True where the adatom moved (> 0.1 nm)."""
    bias_mV: np.ndarray | None = None
    conductance_uA_per_V: np.ndarray | None = None
    tips: np.ndarray | None = None
    """Tip condition of each manipulation (names)."""
    kinds: np.ndarray | None = None
    """Action kind of each manipulation (:data:`ACTION_KINDS`), simulated data only."""
    distances_nm: np.ndarray | None = None
    """True displacement of the adatom, nm (simulated data only)."""
    followed: np.ndarray | None = None
    """True where the tip took the adatom along to the end of its path (captured, no broken hop chain, no
    dimer, no pick-up: it settled near the aim point, the path's end less the lag), simulated data only."""
    after_nm: np.ndarray | None = None
    """True adatom position after the manipulation, (n, 2) nm (simulated data only)."""
    meta: dict[str, Any] = field(default_factory=dict)

    _ARRAYS = ("start_nm", "end_nm", "adatom_nm", "labels", "bias_mV", "conductance_uA_per_V", "tips", "kinds",
               "distances_nm", "followed", "after_nm")

    def __post_init__(self) -> None:
        n = len(self.traces)
        self.labels = np.asarray(self.labels, dtype=bool)
        for name in ("start_nm", "end_nm", "adatom_nm"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (n, 2):
                raise ValueError(f"ContextDataset.{name} must have shape ({n}, 2), got {v.shape}")
            setattr(self, name, v)
        for name in self._ARRAYS:
            v = getattr(self, name)
            if v is not None and len(v) != n:
                raise ValueError(f"ContextDataset.{name} has {len(v)} entries for {n} traces")

    def __len__(self) -> int:
        return len(self.traces)

    def subset(self, index: Any) -> ContextDataset:
        """The entries at ``index`` (a boolean mask or integer indices)."""
        idx = np.arange(len(self))[np.asarray(index)]
        vals = {k: None if getattr(self, k) is None else np.asarray(getattr(self, k))[idx] for k in self._ARRAYS}
        return ContextDataset([self.traces[i] for i in idx], meta=dict(self.meta), **vals)

    @staticmethod
    def concat(parts: Sequence[ContextDataset]) -> ContextDataset:
        """Join several datasets (a field missing in any part is dropped)."""
        def cat(name):
            vals = [getattr(p, name) for p in parts]
            return None if any(v is None for v in vals) else np.concatenate(vals)
        return ContextDataset([t for p in parts for t in p.traces], meta={"parts": [p.meta for p in parts]},
                              **{k: cat(k) for k in ContextDataset._ARRAYS})


def _draw_action(kind: str, a: np.ndarray, rng: np.random.Generator, a_nm: float) -> tuple[np.ndarray, np.ndarray]:
    """Tip start and end (nm) for one manipulation of ``kind`` around the believed adatom position ``a``."""
    th = rng.uniform(0, 2 * math.pi)
    u = np.array([math.cos(th), math.sin(th)])
    nrm = np.array([-u[1], u[0]])
    if kind == "aimed":
        d = rng.uniform(a_nm, 2.0)
        start = a + rng.normal(0.0, 0.03, 2)
        end = a + (1.02 * d + rng.uniform(0.0, 0.15)) * u
    elif kind == "random":
        start = a + rng.uniform(-0.4, 0.4, 2)
        end = a + rng.uniform(-2.0, 2.0, 2)
    else:  # passing: the tip reaches the adatom after 0.2–0.4 nm, slightly off its centre
        start = a - rng.uniform(0.2, 0.4) * u + rng.normal(0.0, 0.1) * nrm
        end = a + rng.uniform(0.3, 1.6) * u
    end = a + np.clip(end - a, -2.0, 2.0)  # the env's action box
    start = a + np.clip(start - a, -0.4, 0.4)
    if np.linalg.norm(end - start) < 0.05:
        end = start + 0.05 * u
    return start, end


def simulate_context_traces(
    n: int,
    *,
    tips: Sequence[Any] = ("tip1", "tip2", "tip3"),
    seed: int = 0,
    species: str = "ag",
    kind_weights: Sequence[float] = (0.45, 0.35, 0.2),
    position_noise_nm: float = 0.015,
    moved_threshold_nm: float = MOVED_THRESHOLD_NM,
) -> ContextDataset:
    """``n`` simulated manipulations spread evenly over ``tips``, each with its context and label.

    Each manipulation's kind is drawn from :data:`ACTION_KINDS` with ``kind_weights``; bias and conductance are
    uniform over the species' ranges. The adatom position recorded (and the action drawn around) is the true
    one plus Gaussian noise of ``position_noise_nm`` per axis (what a scan gives); the label comes from the true
    positions before and after (moved if > ``moved_threshold_nm``). Hazards are on (rare tip changes).

    Parameters
    ----------
    n : number of manipulations.
    tips : tip preset names or :class:`~atomlib.sim.presets.TipCondition` objects (e.g. :func:`prior_tips`).
    seed : seed of everything (the microscopes and the actions).
    """
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if not tips:
        raise ValueError("tips must name at least one tip condition")
    w = np.asarray(kind_weights, dtype=float)
    if w.shape != (len(ACTION_KINDS),) or np.any(w < 0) or not w.sum() > 0:
        raise ValueError(f"kind_weights must be {len(ACTION_KINDS)} non-negative weights for {ACTION_KINDS}, "
                         f"got {kind_weights!r}")
    if not (math.isfinite(position_noise_nm) and position_noise_nm >= 0):
        raise ValueError(f"position_noise_nm must be >= 0, got {position_noise_nm!r}")
    sp = get_species(species)
    (vlo, vhi), (glo, ghi) = sp.bias_mV, sp.conductance_uA_per_V
    counts = np.full(len(tips), n // len(tips))
    counts[: n % len(tips)] += 1
    rows: dict[str, list] = {k: [] for k in ("traces", "start", "end", "adatom", "bias", "cond", "label", "tip",
                                             "kind", "dist", "followed", "after")}
    for tip, k, child in zip(tips, counts, np.random.SeedSequence(seed).spawn(len(tips))):
        s_mic, s_act = child.spawn(2)
        mic = SimulatedMicroscope(species=sp, tip=tip, seed=int(s_mic.generate_state(1)[0]))
        rng = np.random.default_rng(s_act)
        name = tip if isinstance(tip, str) else tip.name
        goal = len(rows["label"]) + int(k)
        while len(rows["label"]) < goal:
            p = mic.true_adatom_positions_nm()
            if len(p) == 0 or np.linalg.norm(p[0]) > 3.0:  # re-centre, as an experiment does
                mic.place_adatoms([[0.0, 0.0]])
                p = mic.true_adatom_positions_nm()
            seen = p[0] + rng.normal(0.0, position_noise_nm, 2)
            kind = ACTION_KINDS[int(rng.choice(len(ACTION_KINDS), p=w / w.sum()))]
            start, end = _draw_action(kind, seen, rng, sp.a_nm)
            bias, cond = float(rng.uniform(vlo, vhi)), float(rng.uniform(glo, ghi))
            m = mic.lateral_manipulation(start, end, bias, cond)
            before, after = m.metadata["true_before_nm"], m.metadata["true_after_nm"]
            if len(after) != len(before):  # adatom gone: no label
                continue
            dist = float(np.max(np.linalg.norm(after - before, axis=1)))
            ev = m.metadata["events"]
            followed = m.metadata["moved_index"] is not None and not any(
                e_k in ev for e_k in ("chain_broken", "dimer", "picked_up"))
            for key, v in (("traces", m.current_A), ("start", start), ("end", end), ("adatom", seen),
                           ("bias", bias), ("cond", cond), ("tip", name), ("kind", kind), ("dist", dist),
                           ("label", dist > moved_threshold_nm), ("followed", followed), ("after", after[0])):
                rows[key].append(v)
    return ContextDataset(rows["traces"], np.array(rows["start"]), np.array(rows["end"]), np.array(rows["adatom"]),
                          np.array(rows["label"]), np.array(rows["bias"]), np.array(rows["cond"]),
                          np.array(rows["tip"]), np.array(rows["kind"]), np.array(rows["dist"]),
                          np.array(rows["followed"]), np.array(rows["after"]).reshape(-1, 2),
                          {"source": "simulated", "seed": seed, "species": sp.key,
                           "tips": [t if isinstance(t, str) else t.name for t in tips]})
