"""Tip conditions and species/regime presets of the simulated microscope (SIMULATOR.md).

A :class:`TipCondition` sets how a tip pulls adatoms (G₅₀, lag, piezo scale, direction dependence, landing
spread) and how it images (blur, contrast, noise). ``tip1``/``tip2``/``tip3`` are calibrated so that the
paper's baseline parameters reproduce its Fig. 2d,e success rates (92 / 100 / 68 %).
A :class:`SpeciesPreset` adds the drive physics to an adatom/surface/regime's instrument facts (action ranges,
SafetyLimits: :class:`atomlib.instrument.Species`). Adding a tip is one entry in :data:`TIP_PRESETS`, whose
keys are the allowed tip names everywhere (``tuple(TIP_PRESETS)``).
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from atomlib.instrument import SPECIES, Species
from atomlib.sim.scan import ImagingParams
from atomlib.sim.trace import DEFAULT_TIP_TRACE, TipTraceParams

__all__ = [
    "SPECIES_PRESETS",
    "TIP_PRESETS",
    "SpeciesPreset",
    "TipCondition",
    "check_tip_name",
    "get_species",
    "get_tip",
    "landing_prior",
    "prior_tip",
    "random_tip",
    "random_tip_excitation",
    "random_tip_trace",
]


def _positive(owner: str, name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{owner}.{name} must be a finite number > 0, got {value!r}")


def _in_range(owner: str, name: str, value: float, lo: float, hi: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= hi):
        raise ValueError(f"{owner}.{name} must be in [{lo}, {hi}], got {value!r}")


@dataclass(frozen=True)
class TipCondition:
    """One tip apex condition of the simulated microscope."""

    name: str = "custom"
    """Label of the condition (``tip1``, ``tip2``, ``tip3`` or a random draw)."""
    g50_uA_per_V: float = 2.0
    """Conductance at which a hop along the easy direction succeeds with probability 1/2 (at V_ref), µA/V."""
    lag_nm: float = 0.08
    """How far the adatom lags behind the tip end when released, nm."""
    piezo_scale: float = 1.02
    """Effective piezo scale k: the tip really travels 1/k of the commanded vector."""
    a_dir: float = 0.4
    """Penalty of the drive along the hard ⟨11-2⟩ direction (0 = isotropic)."""
    dir_axis_offset_rad: float = 0.0
    """Offset of the hard/easy axes from the lattice's close-packed rows, rad (0 for a symmetric apex)."""
    landing_sigma_nm: float = 0.05
    """Spread of the landing point around the aim point, nm."""
    w_hcp: float = 0.8
    """Relative landing weight of hcp sites (fcc = 1)."""
    side_jump: float = 0.01
    """Chance per hop of a jump to a side site (easy direction; 3× along the hard one)."""
    excitation_bias_mV: float = math.inf
    """Bias above which the tunnelling electrons excite the adatom held under the tip end into random hops, mV:
    the vibrational quantum of the tip–adatom bond over e (inelastic excitation, Stroscio & Celotta 2004), a
    property of the apex (docs/TIPS.md). ``inf``: no threshold within reach (tip1, tip3, most of the prior)."""
    excitation_hops_per_mV: float = 0.6
    """Mean number of those hops per mV above the threshold at G = 6 µA/V (∝ current: ∝ G at a given bias)."""
    imaging: ImagingParams = field(default_factory=ImagingParams)
    """How this tip images adatoms."""
    trace: TipTraceParams = DEFAULT_TIP_TRACE
    """How this tip shows up in the current trace of a drag (docs/TRACES.md)."""

    def __post_init__(self) -> None:
        o = "TipCondition"
        _positive(o, "g50_uA_per_V", self.g50_uA_per_V)
        _in_range(o, "lag_nm", self.lag_nm, 0.0, 0.5)
        _in_range(o, "piezo_scale", self.piezo_scale, 0.8, 1.25)
        _in_range(o, "a_dir", self.a_dir, 0.0, 3.0)
        _in_range(o, "dir_axis_offset_rad", self.dir_axis_offset_rad, -math.pi, math.pi)
        _positive(o, "landing_sigma_nm", self.landing_sigma_nm)
        _in_range(o, "w_hcp", self.w_hcp, 0.0, 10.0)
        _in_range(o, "side_jump", self.side_jump, 0.0, 0.3)
        if not (isinstance(self.excitation_bias_mV, (int, float)) and self.excitation_bias_mV > 0
                and not math.isnan(self.excitation_bias_mV)):
            raise ValueError(f"{o}.excitation_bias_mV must be a number > 0 (inf: none), got {self.excitation_bias_mV!r}")
        _in_range(o, "excitation_hops_per_mV", self.excitation_hops_per_mV, 0.0, 10.0)
        if not isinstance(self.trace, TipTraceParams):
            raise TypeError(f"{o}.trace must be a TipTraceParams, got {type(self.trace).__name__}")


TIP_PRESETS: dict[str, TipCondition] = {
    # G50 and A_dir calibrated against the paper's baseline success (Fig. 2d,e: 92 / 100 / 68 %) with
    # `python -m atomlib evaluate --policy baseline` (tests/sim/test_calibration.py holds it). Imaging: tip 1 ≈
    # the ImagingParams defaults, tip 2 sharper and quieter, tip 3 blunt and noisy; drift is zero here (the
    # simulator sets it per session, up to 1 nm/h in any direction).
    "tip1": TipCondition(
        name="tip1", g50_uA_per_V=3.2, lag_nm=0.08, piezo_scale=1.02, a_dir=0.5,
        imaging=ImagingParams(fwhm_nm=0.8, bump_height_nm=0.10, noise_nm=0.002),
        trace=TipTraceParams(contrast=0.36, width_nm=0.12, white_rel=0.075, pink_rel=0.035, bandwidth_Hz=600.0,
                             instability_per_nm=1.0, slide_conductance_uA_per_V=7.0, hop_back_prob=0.3,
                             feedback_time_s=0.05),
    ),
    # tip2 is the apex reshaped after a crash until the baseline (10 mV, 6 µA/V) worked again, as the paper's
    # Methods say: it pulls easily, but its tip–adatom bond has a vibrational quantum of ~11 meV, so above
    # 11 mV the adatom held under the tip end is excited into random hops (docs/TIPS.md). The baseline never
    # sees it; an agent that learned on tip1 to drive with the highest bias fails until it learns a lower one.
    "tip2": TipCondition(
        name="tip2", g50_uA_per_V=1.0, lag_nm=0.07, piezo_scale=1.01, a_dir=0.3, excitation_bias_mV=11.0,
        excitation_hops_per_mV=1.5,
        imaging=ImagingParams(fwhm_nm=0.7, bump_height_nm=0.11, noise_nm=0.0015),
        trace=TipTraceParams(contrast=0.48, width_nm=0.10, white_rel=0.06, pink_rel=0.025, bandwidth_Hz=800.0,
                             instability_per_nm=0.8, slide_conductance_uA_per_V=8.0, hop_back_prob=0.25,
                             feedback_time_s=0.08),
    ),
    "tip3": TipCondition(
        name="tip3", g50_uA_per_V=4.35, lag_nm=0.10, piezo_scale=1.03, a_dir=0.3,
        imaging=ImagingParams(fwhm_nm=1.0, bump_height_nm=0.08, noise_nm=0.003),
        trace=TipTraceParams(contrast=0.25, width_nm=0.16, white_rel=0.09, pink_rel=0.05, bandwidth_Hz=500.0,
                             instability_per_nm=1.4, slide_conductance_uA_per_V=6.5, hop_back_prob=0.35,
                             feedback_time_s=0.03),
    ),
}


def get_tip(name: str | TipCondition) -> TipCondition:
    """A tip preset by name (``tip1``, ``tip2``, ``tip3``) or the prior's ``prior:K`` (:func:`prior_tip`); a
    TipCondition passes through."""
    if isinstance(name, TipCondition):
        return name
    if isinstance(name, str) and name.startswith(PRIOR_PREFIX):
        return prior_tip(prior_index(name))
    try:
        return TIP_PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown tip {name!r}; allowed: {sorted(TIP_PRESETS)}, 'prior:K' (K >= 0), "
                         "or 'random' where a draw is meant") from None


PRIOR_LAG_NM = (0.05, 0.11)
"""Range of the prior's adatom lag ℓ behind the tip end, nm (uniform)."""
PRIOR_PIEZO_SCALE = (1.00, 1.04)
"""Range of the prior's piezo scale k, commanded over real tip travel (uniform)."""


def landing_prior() -> dict[str, tuple[float, float]]:
    """Mean and standard deviation of the prior's piezo scale k and lag ℓ (nm): what a landing model knows of a
    tip drawn from it before its first drag (:func:`atomlib.policies.fit_drag_geometry`'s ``prior``)."""
    def uniform(lo: float, hi: float) -> tuple[float, float]:
        return (lo + hi) / 2, (hi - lo) / math.sqrt(12)

    return {"piezo_scale": uniform(*PRIOR_PIEZO_SCALE), "lag_nm": uniform(*PRIOR_LAG_NM)}


def random_tip(rng: np.random.Generator, name: str = "random") -> TipCondition:
    """Draw a tip condition from the prior of SIMULATOR.md.

    G₅₀ log-uniform in 0.7–8 µA/V, lag 0.05–0.11 nm, piezo scale 1.00–1.04, A_dir 0–0.8, imaging FWHM
    0.65–1.1 nm, height 0.07–0.12 nm, noise 1–3 pm; then its current-trace parameters
    (:func:`random_tip_trace`) and its excitation threshold (:func:`random_tip_excitation`), each from a generator
    of its own seeded by those values, so the draws from ``rng`` — and every other parameter of a tip drawn before
    trace parameters or thresholds existed — are what they were.
    """
    tip = TipCondition(
        name=name,
        g50_uA_per_V=float(math.exp(rng.uniform(math.log(0.7), math.log(8.0)))),
        lag_nm=float(rng.uniform(*PRIOR_LAG_NM)),
        piezo_scale=float(rng.uniform(*PRIOR_PIEZO_SCALE)),
        a_dir=float(rng.uniform(0.0, 0.8)),
        dir_axis_offset_rad=float(rng.normal(0.0, 0.05)),
        landing_sigma_nm=float(rng.uniform(0.04, 0.07)),
        w_hcp=float(rng.uniform(0.6, 1.0)),
        side_jump=float(rng.uniform(0.0, 0.03)),
        imaging=ImagingParams(
            bump_height_nm=float(rng.uniform(0.07, 0.12)),
            fwhm_nm=float(rng.uniform(0.65, 1.1)),
            noise_nm=float(rng.uniform(0.001, 0.003)),
        ),
    )
    drawn = np.frombuffer(np.array([
        tip.g50_uA_per_V, tip.lag_nm, tip.piezo_scale, tip.a_dir, tip.dir_axis_offset_rad, tip.landing_sigma_nm,
        tip.w_hcp, tip.side_jump, tip.imaging.bump_height_nm, tip.imaging.fwhm_nm, tip.imaging.noise_nm,
    ]).tobytes(), dtype=np.uint32)
    trace_rng = np.random.default_rng(drawn)
    exc_rng = np.random.default_rng(np.random.SeedSequence(drawn, spawn_key=(1,)))
    v_exc, kappa = random_tip_excitation(exc_rng)
    return replace(tip, trace=random_tip_trace(trace_rng), excitation_bias_mV=v_exc, excitation_hops_per_mV=kappa)


EXCITATION_SHARE = 0.3
"""Share of the prior's apexes whose tip–adatom bond has a vibrational threshold near the manipulation range."""
EXCITATION_BIAS_RANGE_mV = (8.0, 20.0)
"""Range of those thresholds, mV (uniform); above the species' highest bias (Ag: 15 mV) one is out of reach."""
EXCITATION_HOPS_RANGE_PER_mV = (0.5, 2.0)
"""Range of their excitation rate κ, hops per mV above the threshold at 6 µA/V (log-uniform; tip2: 1.5)."""


def random_tip_excitation(rng: np.random.Generator) -> tuple[float, float]:
    """Draw an apex's inelastic-excitation threshold V_exc (mV) and rate κ (hops/mV) from the prior of docs/TIPS.md.

    With probability :data:`EXCITATION_SHARE` V_exc is uniform in :data:`EXCITATION_BIAS_RANGE_mV` and κ
    log-uniform in :data:`EXCITATION_HOPS_RANGE_PER_mV`; otherwise V_exc = ∞ (no threshold in reach) and κ the
    TipCondition default. Three draws either way, so the stream does not depend on the outcome.
    """
    u, v, k = rng.uniform(size=3)
    if u >= EXCITATION_SHARE:
        return math.inf, TipCondition.excitation_hops_per_mV
    lo, hi = EXCITATION_BIAS_RANGE_mV
    klo, khi = EXCITATION_HOPS_RANGE_PER_mV
    return float(lo + v * (hi - lo)), float(math.exp(math.log(klo) + k * (math.log(khi) - math.log(klo))))


def random_tip_trace(rng: np.random.Generator) -> TipTraceParams:
    """Draw a tip's current-trace parameters from the prior of docs/TRACES.md.

    Contrast log-uniform 0.2–0.6, profile σ 0.09–0.18 nm, white noise 4–10 %, 1/f noise 1–5 %, preamplifier
    bandwidth 400–1000 Hz, 0.3–1.5 instabilities per nm of up to 20–50 %, sliding from 6–9 µA/V,
    hop-and-back chance 10–40 %, corrugation 0.5–2 %, feedback time constant 20–100 ms.
    """
    return TipTraceParams(
        contrast=float(math.exp(rng.uniform(math.log(0.2), math.log(0.6)))),
        width_nm=float(rng.uniform(0.09, 0.18)),
        white_rel=float(rng.uniform(0.04, 0.1)),
        pink_rel=float(rng.uniform(0.01, 0.05)),
        bandwidth_Hz=float(rng.uniform(400.0, 1000.0)),
        instability_per_nm=float(rng.uniform(0.3, 1.5)),
        instability_rel=(0.05, float(rng.uniform(0.2, 0.5))),
        slide_conductance_uA_per_V=float(rng.uniform(6.0, 9.0)),
        hop_back_prob=float(rng.uniform(0.1, 0.4)),
        corrugation_rel=float(rng.uniform(0.005, 0.02)),
        feedback_time_s=float(rng.uniform(0.02, 0.1)),
    )


def perturb_tip(tip: TipCondition, rng: np.random.Generator, scale: float = 0.05) -> TipCondition:
    """A minor spontaneous tip change: a small jitter of the imaging contrast (the pulling stays the same, so
    long runs on one preset keep its calibration; major changes are explicit ``set_tip`` calls or crashes)."""
    img = tip.imaging
    return replace(
        tip,
        imaging=replace(img, bump_height_nm=float(np.clip(img.bump_height_nm * math.exp(rng.normal(0, scale)), 0.02, 0.5))),
    )


@dataclass(frozen=True, kw_only=True)
class SpeciesPreset(Species):
    """An adatom/surface/regime of the simulator: the instrument facts of :class:`~atomlib.instrument.Species`
    (action ranges, safety limits, …) and the drive physics."""

    drive: str
    """``pulling`` (tip-adatom force, Bartels/Meyer/Rieder) or ``electron`` (inelastic-electron hopping)."""
    v_ref_mV: float
    """Reference bias of the drive formula, mV."""
    gamma_bias: float
    """Weight γ of ln(V/V_ref) in the pulling drive."""
    v_threshold_mV: float = 2200.0
    """Electron-driven regime: bias above which the hopping rate rises steeply, mV."""
    v_width_mV: float = 150.0
    """Electron-driven regime: width of that rise, mV."""
    g50_scale: float = 1.0
    """Multiplies the tip's G₅₀ (species-specific binding)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.drive not in ("pulling", "electron"):
            raise ValueError(
                f"SpeciesPreset({self.key}).drive must be 'pulling' or 'electron', got {self.drive!r}"
            )


def _preset(key: str, **drive: Any) -> SpeciesPreset:
    """The instrument facts of :data:`atomlib.instrument.SPECIES` ``[key]`` with the drive physics."""
    facts = SPECIES[key]
    return SpeciesPreset(**{f.name: getattr(facts, f.name) for f in fields(Species)}, **drive)


SPECIES_PRESETS: dict[str, SpeciesPreset] = {
    "ag": _preset("ag", drive="pulling", v_ref_mV=10.0, gamma_bias=0.6),
    "co_close": _preset("co_close", drive="pulling", v_ref_mV=10.0, gamma_bias=0.5, g50_scale=1.2),
    "co_highbias": _preset("co_highbias", drive="electron", v_ref_mV=2200.0, gamma_bias=0.0),
}


def get_species(key: str | SpeciesPreset) -> SpeciesPreset:
    """A species/regime preset by key; a SpeciesPreset passes through."""
    if isinstance(key, SpeciesPreset):
        return key
    try:
        return SPECIES_PRESETS[key]
    except KeyError:
        raise ValueError(f"unknown species {key!r}; allowed: {sorted(SPECIES_PRESETS)}") from None


def parse_tip_schedule(text: str | Sequence[tuple[int, str]] | None, allowed: Sequence[str] | None = None) -> list[tuple[int, str]]:
    """Parse ``"0:tip1,800:tip2,1400:tip3"`` into [(0, 'tip1'), (800, 'tip2'), (1400, 'tip3')].

    Episodes are ≥ 0 and strictly increasing; with ``allowed``, every tip must be one of them.
    """
    if text is None or text == "":
        return []
    if isinstance(text, str):
        items = []
        for part in text.split(","):
            ep, sep, tip = part.strip().partition(":")
            if not sep or not tip.strip():
                raise ValueError(f"tip schedule entry {part.strip()!r} is not EPISODE:TIP (e.g. '800:tip2')")
            try:
                items.append((int(ep), tip.strip()))
            except ValueError:
                raise ValueError(f"tip schedule entry {part.strip()!r}: episode {ep!r} is not an integer") from None
    else:
        items = [(int(e), str(t)) for e, t in text]
    eps = [e for e, _ in items]
    if any(e < 0 for e in eps):
        raise ValueError(f"tip schedule episodes must be >= 0, got {eps}")
    if any(b <= a for a, b in itertools.pairwise(eps)):
        raise ValueError(f"tip schedule episodes must be strictly increasing, got {eps}")
    if allowed is not None:
        bad = [t for _, t in items if t not in allowed]
        if bad:
            raise ValueError(f"unknown tips {bad} in the tip schedule; allowed: {sorted(allowed)}")
    return items


# -- the tip prior's fixed sequence: ``prior:K`` ------------------------------------------------------------
PRIOR_PREFIX = "prior:"
"""Prefix of the names of the tip prior's fixed sequence (``prior:0``, ``prior:1``, …)."""
PRIOR_MASTER_SEED = 20_211_119
"""Master seed of that sequence (fixed for good: changing it changes every ``prior:K``)."""
MAX_PRIOR_INDEX = 2**63 - 1
"""Largest K of ``prior:K``."""
TIP_NAMES_HELP = (f"{', '.join(TIP_PRESETS)}, random (a draw from the seed), or prior:K with K an integer >= 0 "
                  "(the K-th condition of the tip prior's fixed sequence)")
"""What a tip name may be, for error messages and ``--help``."""
_PRIOR_INDEX = re.compile(r"[0-9]+")


def prior_tip(k: int) -> TipCondition:
    """The ``k``-th tip condition of the prior's fixed, seeded sequence, named ``prior:k``.

    A draw of :func:`random_tip` from ``SeedSequence(PRIOR_MASTER_SEED, spawn_key=(k,))``: the same for every
    ``k`` on every call, in any order and under any run seed, so several policies can meet the same unseen tip.
    """
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k <= MAX_PRIOR_INDEX:
        raise ValueError(f"prior tip index must be an integer in [0, {MAX_PRIOR_INDEX}], got {k!r}")
    rng = np.random.default_rng(np.random.SeedSequence(PRIOR_MASTER_SEED, spawn_key=(int(k),)))
    return random_tip(rng, name=f"{PRIOR_PREFIX}{int(k)}")


def prior_index(name: str) -> int:
    """K of a tip name ``prior:K``; ``ValueError`` naming the text and what is allowed otherwise."""
    if not (isinstance(name, str) and name.startswith(PRIOR_PREFIX)):
        raise ValueError(f"tip {name!r} is not of the form prior:K; allowed: {TIP_NAMES_HELP}")
    digits = name[len(PRIOR_PREFIX):]
    if len(digits) > 19 or not _PRIOR_INDEX.fullmatch(digits) or int(digits) > MAX_PRIOR_INDEX:
        raise ValueError(f"tip {name[:60]!r}: K of prior:K must be an integer >= 0 (at most 2**63 - 1), got "
                         f"{digits[:40]!r}; allowed: {TIP_NAMES_HELP}")
    return int(digits)


def check_tip_name(name: str) -> str:
    """``name`` in its canonical form if it names a tip (a preset, ``random`` or ``prior:K``; ``prior:007`` →
    ``prior:7``); ``ValueError`` naming it and what is allowed otherwise. For command lines and configs."""
    if isinstance(name, str) and (name in TIP_PRESETS or name == "random"):
        return name
    if isinstance(name, str) and name.startswith(PRIOR_PREFIX):
        return f"{PRIOR_PREFIX}{prior_index(name)}"
    raise ValueError(f"unknown tip {str(name)[:60]!r}; allowed: {TIP_NAMES_HELP}")
