"""Reference policies (the paper's baseline, a tuned fixed-parameter policy, random) and their evaluation.

A policy is a callable ``policy(obs) -> action`` on the env's Dict observation returning the normalised 6-D
action. ``tune_fixed_policy`` searches bias, conductance and tip overshoot on the simulator for one tip: the
best any fixed parameters can do, which the learning agent is held against.
"""

from __future__ import annotations

import itertools
import math
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from atomlib import events
from atomlib.env import AtomManipulationEnv

__all__ = [
    "HELD_OUT_SEED_OFFSET",
    "FixedPolicy",
    "RandomPolicy",
    "baseline_policy",
    "check_landing_prior",
    "drags_along_path",
    "evaluate_policy",
    "fit_drag_geometry",
    "fit_landing_model",
    "fit_overshoot",
    "fit_tip_geometry",
    "held_out_env",
    "tune_fixed_policy",
    "tuned_policy",
]

HELD_OUT_SEED_OFFSET = 10_000
"""Tuning and held-out evaluations run on the seed stream ``seed + HELD_OUT_SEED_OFFSET``, so that their episodes
are not the evaluation's (which use ``seed`` itself)."""

Policy = Callable[[dict[str, np.ndarray]], np.ndarray]


@dataclass(frozen=True)
class FixedPolicy:
    """Fixed manipulation parameters: tip from the adatom to ``scale``·target + ``overshoot_nm`` along it.

    The paper's baseline is ``FixedPolicy(bias_mV=10, conductance_uA_per_V=6, scale=1, overshoot_nm=0.1)``.
    """

    bias_mV: float = 10.0
    """Manipulation bias, mV."""
    conductance_uA_per_V: float = 6.0
    """Manipulation conductance, µA/V."""
    scale: float = 1.0
    """Tip end = scale × (target − adatom) + overshoot."""
    overshoot_nm: float = 0.1
    """Extra tip travel beyond the (scaled) target, along the target direction, nm."""

    def tip_end_rel_nm(self, target_rel_nm: np.ndarray) -> np.ndarray:
        """Tip end relative to the adatom for a target relative to the adatom, nm."""
        d = float(np.linalg.norm(target_rel_nm))
        u = target_rel_nm / d if d > 1e-12 else np.zeros(2)
        return self.scale * target_rel_nm + self.overshoot_nm * u

    def action(self, env: AtomManipulationEnv, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The normalised action for ``env`` (components clipped to the action box)."""
        v = np.asarray(obs["desired_goal"], float) - np.asarray(obs["achieved_goal"], float)
        end = np.clip(self.tip_end_rel_nm(v), -env.end_range_nm, env.end_range_nm)
        (vlo, vhi), (glo, ghi) = env.species.bias_mV, env.species.conductance_uA_per_V
        bias = float(np.clip(self.bias_mV, vlo, vhi))
        cond = float(np.clip(self.conductance_uA_per_V, glo, ghi))
        return env.physical_to_action(np.zeros(2), end, bias, cond)


def baseline_policy() -> FixedPolicy:
    """The paper's baseline: 10 mV, 6 µA/V, tip from the adatom to the target extended by 0.1 nm."""
    return FixedPolicy(10.0, 6.0, 1.0, 0.1)


class RandomPolicy:
    """Uniformly random actions from a seeded generator."""

    def __init__(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)

    def action(self, env: AtomManipulationEnv, obs) -> np.ndarray:
        return self.rng.uniform(-1, 1, size=6).astype(np.float32)


def evaluate_policy(
    policy: Any,
    env: AtomManipulationEnv,
    episodes: int,
    seed: int | None = 0,
    *,
    progress: bool = True,
    record: bool = False,
    observer: events.RunObserver | tuple[events.RunObserver, ...] | None = None,
    stop: events.StopToken | None = None,
) -> dict[str, Any]:
    """Run ``episodes`` episodes and summarise them.

    ``policy`` has ``.action(env, obs)`` (reference policies) or is a callable ``obs -> action``.
    Returns ``success_rate``, ``mean_error_nm`` (observed, successful episodes), ``mean_steps``,
    ``nearest_site_rate`` (truth: fraction of successes on the site nearest the target), ``true_mean_error_nm``,
    ``scans_per_manipulation`` (share of the manipulations after which the env looked at the surface: every one
    without a scan policy, those its scan policy chose with one) and ``episodes``; with ``record=True`` also
    ``records`` (one dict per manipulation).

    ``observer``: callables given the :mod:`atomlib.events` of the evaluation (the env's, each episode's end).
    ``stop``: a :class:`~atomlib.events.StopToken` that ends the evaluation after the manipulation in flight;
    the summary then covers the episodes that ended before it (``episodes`` says how many; an episode cut short
    is left out) and says ``stopped``.
    """
    if int(episodes) != episodes or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    observers, stop = events.observers_of(observer), events.check_stop(stop)
    with events.attached(getattr(env, "unwrapped", env), observers):
        out = _evaluate(policy, env, int(episodes), seed, progress, record, observers, stop)
    events.emit(observers, events.RunEnded("stopped" if out.get("stopped") else "finished", "evaluate", out))
    return out


def _evaluate(policy, env, episodes, seed, progress, record, observers, stop) -> dict[str, Any]:
    act = policy.action if hasattr(policy, "action") else (lambda _env, o: policy(o))
    succ, errs, steps, nearest, true_errs = [], [], [], [], []
    looked = 0
    records: list[dict[str, Any]] = []
    bar = tqdm(range(int(episodes)), desc="evaluate", file=sys.stderr, disable=not progress or episodes < 50,
               mininterval=1.0)
    stopped = False
    for ep in bar:
        if stop is not None and stop.requested:
            stopped = True
            break
        obs, info = env.reset(seed=seed if ep == 0 else None)
        scans, looked_now = int(info.get("scans", 0)), 0
        for t in range(env.max_steps):
            a = act(env, obs)
            obs, r, term, trunc, info = env.step(a)
            scans += int(info.get("scans", 0))
            looked_now += bool(info["scanned"])  # fast mode looks without a frame (its info "scans" is 0)
            if record:
                records.append({"episode": ep, "step": t, "action": np.asarray(a, float),
                                "target_rel_nm": obs["desired_goal"] - (info["prev_achieved_goal"]),
                                "reward": r, "error_nm": info["error_nm"], "success": info["is_success"]})
            if term or trunc:
                break
            if stop is not None and stop.requested:
                stopped = True
                break
        if stopped:  # cut short: not an episode of the evaluation
            records = [rec for rec in records if rec["episode"] != ep]
            break
        looked += looked_now
        ok = bool(info.get("is_success", False))
        events.emit(observers, events.EpisodeEnded(ep, ok, float(info.get("error_nm", math.nan)), t + 1, scans))
        succ.append(ok)
        steps.append(t + 1)
        if ok:
            errs.append(info["error_nm"])
            if "true_on_nearest_site" in info:
                nearest.append(info["true_on_nearest_site"])
            if "true_error_nm" in info:
                true_errs.append(info["true_error_nm"])
    bar.close()
    episodes = len(succ)
    rate = float(np.mean(succ)) if succ else math.nan
    out = {
        "episodes": episodes,
        "success_rate": rate,
        "success_stderr": float(np.sqrt(rate * (1 - rate) / episodes)) if succ else math.nan,
        "mean_error_nm": float(np.mean(errs)) if errs else None,
        "mean_steps": float(np.mean(steps)) if steps else math.nan,
        "nearest_site_rate": float(np.mean(nearest)) if nearest else None,
        "true_mean_error_nm": float(np.mean(true_errs)) if true_errs else None,
        "scans_per_manipulation": looked / int(np.sum(steps)) if steps else math.nan,
    }
    if record:
        out["records"] = records
    if stop is not None:
        out["stopped"] = stopped
    return out


def fit_overshoot(policy: FixedPolicy, env: AtomManipulationEnv, n: int = 1000, seed: int = 0) -> dict[str, float]:
    """Fit |tip end| = slope·|target| + intercept over random targets (the paper's Fig. S5 fit)."""
    rng = np.random.default_rng(seed)
    d = rng.uniform(env.min_target_nm, env.max_target_nm, n)
    th = rng.uniform(0, 2 * math.pi, n)
    targets = d[:, None] * np.stack([np.cos(th), np.sin(th)], 1)
    ends = np.array([np.linalg.norm(np.clip(policy.tip_end_rel_nm(t), -env.end_range_nm, env.end_range_nm)) for t in targets])
    keep = d < env.end_range_nm - 0.2  # away from the action box's clipping
    slope, intercept = np.polyfit(d[keep], ends[keep], 1)
    return {"slope": float(slope), "intercept_nm": float(intercept)}


def fit_tip_geometry(
    env: AtomManipulationEnv, bias_mV: float, conductance_uA_per_V: float, n: int = 400, seed: int = 0
) -> dict[str, float]:
    """Measure the piezo scale k and the adatom lag ℓ from observed manipulations.

    Drags the adatom (tip start on it) by a random 0.5–1.8 nm in a random direction ``n`` times and fits the
    observed displacement along the path, d = travel/k − ℓ, on the manipulations where the adatom followed the
    tip to its end (|d − travel| < 0.3 nm; broken hop chains are left out). The best fixed tip end is then
    k·(target + ℓ·û).
    """
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    travel, disp = [], []
    for _ in range(int(n)):
        d = rng.uniform(0.5, 1.8)
        th = rng.uniform(0, 2 * math.pi)
        u = np.array([math.cos(th), math.sin(th)])
        before = np.asarray(obs["achieved_goal"], float)
        a = env.physical_to_action(np.zeros(2), d * u, bias_mV, conductance_uA_per_V)
        obs, _, term, trunc, _info = env.step(a)
        moved = float((np.asarray(obs["achieved_goal"]) - before) @ u)
        if abs(moved - d) < 0.3:
            travel.append(d)
            disp.append(moved)
        if term or trunc:
            obs, _ = env.reset()
    if len(travel) < 20:
        raise RuntimeError(f"only {len(travel)} of {n} manipulations moved the adatom with the tip; cannot fit")
    return fit_drag_geometry(np.asarray(travel), np.asarray(disp))


LANDING_NOISE_NM = 0.08
"""Spread of a followed drag's landing along the tip path about the landing model, nm: the adatom settles on a
lattice site near the aim point, not on the aim point (measured about the true model on the drags of 40
fine-tunings: 0.06 nm standard deviation within ±0.12 nm, with wider tails from side jumps and hops after the
landing; 0.08 counts those). The weight of a drag against a prior in :func:`fit_drag_geometry`."""


def fit_drag_geometry(travel_nm: np.ndarray, moved_nm: np.ndarray, *, keep_nm: float | None = None,
                      refine_nm: float | None = None, min_used: int = 20,
                      prior: dict[str, tuple[float, float]] | None = None,
                      noise_nm: float = LANDING_NOISE_NM) -> dict[str, float] | None:
    """Fit the piezo scale k and the adatom lag ℓ to drags: moved = travel/k − ℓ, by least squares.

    ``travel_nm``: commanded tip travel of each drag; ``moved_nm``: the adatom's displacement along the path, from
    the tip start. With ``keep_nm``, only the drags with |moved − travel| < keep_nm are used (the adatom followed
    the tip to its end; a broken hop chain stops short); with ``refine_nm``, the fit is repeated on the drags
    within ``refine_nm`` of that first fit (chains that broke shortly before the end lie inside the first window
    and pull ℓ up; long drags of a tip with a large k or ℓ lie outside it). None when fewer than ``min_used``
    drags are left or the slope is not positive.

    ``prior``: ``{"piezo_scale": (mean, sd), "lag_nm": (mean, sd)}``, what is known of k and ℓ before any drag
    (the range of the tips met so far, :func:`atomlib.sim.presets.landing_prior` for the simulator's). The fit is
    then the posterior mean (a Gaussian prior on 1/k and −ℓ, each drag weighted by ``noise_nm``), the first
    window centred on the prior's prediction instead of moved = travel, and no minimum count: with a few drags
    it is the prior's guess moved by them. On the 50 episodes of a fine-tuning the data alone leave k and ℓ
    traded off against each other (their drags span ~0.8–2.4 nm), and chains one hop short (~0.17 nm) sit
    inside a window centred on moved = travel: measured over 46 fine-tunings of the pretrained agent (23 tips,
    two seeds; ``benchmarks/measure_landing_fit.py``) the fitted model's landing at 0.6–1.8 nm was 41.7 pm RMS off
    the truth (median 22) from the drags alone, 19.1 (median 10.5) with the prior, 24.1 from the prior alone
    (docs/investigations/finetune_precision.md).
    """
    x, y = np.asarray(travel_nm, float), np.asarray(moved_nm, float)
    if prior is not None:
        return _fit_drag_geometry_map(x, y, keep_nm, refine_nm, prior, noise_nm)
    use = np.ones(len(x), bool) if keep_nm is None else np.abs(y - x) < keep_nm
    for again in range(1 if refine_nm is None else 2):
        if again:
            use = np.abs(y - (slope * x + intercept)) < refine_nm
        if int(use.sum()) < min_used:
            return None
        slope, intercept = np.polyfit(x[use], y[use], 1)
    if not slope > 0:
        return None
    return {"piezo_scale": float(1 / slope), "lag_nm": float(-intercept), "n_used": int(use.sum())}


DRAG_WINDOWS_NM = (0.3, 0.15)
"""The windows of a landing model fitted to drags alone (:func:`fit_landing_model`), nm: first ±0.3 about moved =
travel, then ±0.15 about that fit (measured on tip1 after 200–400 episodes: k, ℓ = 1.017–1.022, 0.080–0.083 nm,
true 1.02, 0.08; the first window alone gives 0.996–1.006, 0.12–0.14 nm)."""

DRAG_WINDOWS_PRIOR_NM = (0.15, 0.12)
"""The windows with a prior, nm: the first is centred on the prior's prediction, so it can be as narrow as the
refined one without cutting a tip with a large k or ℓ; ±0.15 keeps chains one hop (~0.17 nm) short mostly out
(chosen on 40 guarded fine-tunings; docs/investigations/finetune_precision.md)."""

MIN_DRAG_NM = 0.2
"""Drags shorter than this are left out of a landing fit: their direction is noise-dominated."""


def drags_along_path(start_nm: np.ndarray, end_nm: np.ndarray,
                     displacement_nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(travel, moved) of the drags whose tip path is longer than :data:`MIN_DRAG_NM` and whose displacement is
    known: ``start_nm``/``end_nm`` the commanded tip path relative to the adatom before it (n × 2),
    ``displacement_nm`` the adatom's observed displacement (n × 2, NaN where unknown); travel = |end − start|,
    moved = (displacement − start)·û along the path û, the data :func:`fit_landing_model` fits."""
    s, e, d = (np.asarray(v, float).reshape(-1, 2) for v in (start_nm, end_nm, displacement_nm))
    v = e - s
    travel = np.linalg.norm(v, axis=1)
    ok = np.isfinite(travel) & np.isfinite(d).all(1) & (travel > MIN_DRAG_NM)
    u = v[ok] / travel[ok, None]
    return travel[ok], ((d[ok] - s[ok]) * u).sum(1)


def fit_landing_model(travel_nm: np.ndarray, moved_nm: np.ndarray,
                      prior: dict[str, tuple[float, float]] | None = None) -> dict[str, float] | None:
    """:func:`fit_drag_geometry` with the windows an agent's landing model uses: :data:`DRAG_WINDOWS_NM`
    without ``prior``, :data:`DRAG_WINDOWS_PRIOR_NM` with one."""
    keep, refine = DRAG_WINDOWS_NM if prior is None else DRAG_WINDOWS_PRIOR_NM
    return fit_drag_geometry(travel_nm, moved_nm, keep_nm=keep, refine_nm=refine, prior=prior)


def check_landing_prior(prior: Any, name: str = "prior") -> dict[str, tuple[float, float]]:
    """``prior`` as ``{"piezo_scale": (mean, sd), "lag_nm": (mean, sd)}`` of floats (mean k > 0, sd > 0), or
    ValueError naming ``name``, the value and what is allowed."""
    allowed = '{"piezo_scale": [mean, sd], "lag_nm": [mean, sd]} with piezo_scale mean > 0 and both sd > 0'
    try:
        out = {key: (float(prior[key][0]), float(prior[key][1])) for key in ("piezo_scale", "lag_nm")}
        ok = (isinstance(prior, dict) and set(prior) == {"piezo_scale", "lag_nm"}
              and all(isinstance(prior[key], (list, tuple)) and len(prior[key]) == 2 for key in prior)
              and all(math.isfinite(v) for m in out.values() for v in m)
              and out["piezo_scale"][0] > 0 and out["piezo_scale"][1] > 0 and out["lag_nm"][1] > 0)
    except (TypeError, KeyError, IndexError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"{name} must be {allowed}, got {prior!r}")
    return out


def _fit_drag_geometry_map(x: np.ndarray, y: np.ndarray, keep_nm: float | None, refine_nm: float | None,
                           prior: dict[str, tuple[float, float]], noise_nm: float) -> dict[str, float] | None:
    """:func:`fit_drag_geometry` with a prior: the posterior mean of (1/k, −ℓ) on the windowed drags."""
    prior = check_landing_prior(prior)
    (k0, k_sd), (l0, l_sd) = prior["piezo_scale"], prior["lag_nm"]
    mean = np.array([1.0 / k0, -l0])
    precision = np.diag([(k0**2 / k_sd) ** 2, 1.0 / l_sd**2])  # sd of 1/k: sd(k)/k²
    slope, intercept = mean
    use = np.ones(len(x), bool)
    # one refining window, not windows until the fit settles: on a hard tip the chains one hop short are nearly
    # as many as the followed ones, and refining again and again walks the fit onto them (measured on 46
    # fine-tunings: 24.7 pm RMS iterated, 17.8 with one refinement)
    for width in (keep_nm, refine_nm):
        if width is not None:
            use = np.abs(y - (slope * x + intercept)) < width
        X = np.stack([x[use], np.ones(int(use.sum()))], 1)
        h = X.T @ X / noise_nm**2 + precision
        slope, intercept = np.linalg.solve(h, X.T @ y[use] / noise_nm**2 + precision @ mean)
    if not slope > 0:
        return None
    return {"piezo_scale": float(1 / slope), "lag_nm": float(-intercept), "n_used": int(use.sum())}


def tune_fixed_policy(
    make_env: Callable[[], AtomManipulationEnv],
    *,
    episodes: int = 300,
    seed: int = 0,
    bias_grid: tuple[float, ...] | None = None,
    conductance_grid: tuple[float, ...] | None = None,
    overshoot_steps_nm: tuple[float, ...] = (0.0,),
    progress: bool = True,
) -> tuple[FixedPolicy, dict[str, Any]]:
    """Search fixed parameters on the simulator for one tip.

    1. bias × conductance grid (the preset's range, 3 × 3 by default) with the paper's geometry;
    2. tip geometry: fit the piezo scale k and adatom lag ℓ from observed manipulations at the best bias and
       conductance (:func:`fit_tip_geometry`), giving tip end = k·target + k·ℓ along the target;
    3. optionally, a check of overshoots around k·ℓ (``overshoot_steps_nm``; by default only k·ℓ itself: on
       the simulator the differences of ±0.02 nm are below the episode noise).

    Each candidate runs ``episodes`` episodes on a fresh env from ``make_env`` with the same seed (common random
    numbers). Score: success rate − 0.5·mean error (nm) − 0.02·mean steps, i.e. success first, then precision
    and fewer manipulations. Returns the best policy and the search record.
    """
    probe = make_env()
    (vlo, vhi), (glo, ghi) = probe.species.bias_mV, probe.species.conductance_uA_per_V
    probe.close()
    bias_grid = bias_grid or tuple(float(v) for v in np.linspace(vlo, vhi, 3))
    conductance_grid = conductance_grid or tuple(float(g) for g in np.linspace(glo, ghi, 3))
    table: list[dict[str, Any]] = []

    def score(p: FixedPolicy) -> float:
        env = make_env()
        res = evaluate_policy(p, env, episodes, seed, progress=False)
        env.close()
        s = res["success_rate"] - 0.5 * (res["mean_error_nm"] or 1.0) - 0.02 * res["mean_steps"]
        table.append({**asdict(p), **{k: res[k] for k in ("success_rate", "mean_error_nm", "mean_steps")}, "score": s})
        return s

    cands = [FixedPolicy(v, g, 1.0, 0.1) for v, g in itertools.product(bias_grid, conductance_grid)]
    bar = tqdm(total=len(cands) + 1 + len(overshoot_steps_nm), desc="tune", file=sys.stderr, disable=not progress)
    best = None
    for p in cands:
        s = score(p)
        bar.update()
        if best is None or s > best[0]:
            best = (s, p)
    v, g = best[1].bias_mV, best[1].conductance_uA_per_V
    env = make_env()
    geom = fit_tip_geometry(env, v, g, seed=seed)
    env.close()
    bar.update()
    k, lag = geom["piezo_scale"], geom["lag_nm"]
    best = None
    for step in overshoot_steps_nm:
        p = FixedPolicy(v, g, round(k, 4), round(max(k * lag + step, 0.0), 4))
        s = score(p)
        bar.update()
        if best is None or s > best[0]:
            best = (s, p)
    bar.close()
    return best[1], {"table": table, "geometry_fit": geom, "best": asdict(best[1])}


def held_out_env(tip: str = "tip1", seed: int = 0, species: str = "ag") -> AtomManipulationEnv:
    """A fast simulated env (true position + 10 pm noise, no scans) on the held-out seed stream of ``seed``
    (``seed + HELD_OUT_SEED_OFFSET``): where fixed parameters are tuned and where an agent's deterministic
    policy is checked, apart from the evaluation's episodes."""
    return AtomManipulationEnv(species=species, tip=tip, sim_seed=seed + HELD_OUT_SEED_OFFSET, fast=True)


def tuned_policy(tip: str = "tip1", seed: int = 0, episodes: int = 300, *, species: str = "ag",
                 progress: bool = True) -> tuple[FixedPolicy, dict[str, Any]]:
    """The ``tuned`` reference policy for one tip: :func:`tune_fixed_policy` on :func:`held_out_env` (``episodes``
    per candidate, seeded ``seed + HELD_OUT_SEED_OFFSET``). Returns the policy and the search record."""
    return tune_fixed_policy(lambda: held_out_env(tip, seed, species), episodes=episodes,
                             seed=seed + HELD_OUT_SEED_OFFSET, progress=progress)
