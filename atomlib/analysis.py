"""Pure analysis of episode logs and trained agents, for the figures (Fig. 2a-c, S4-S8, S10).

Everything here takes data (an episode log in the schema of :mod:`atomlib.data.schema`, an agent, arrays) and
returns numbers or tables; nothing reads or writes files. Positions are nm, biases mV, conductances µA/V.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np
import pandas as pd

from atomlib.lattice import integrated_p_nearest
from atomlib.sim.presets import parse_tip_schedule

__all__ = [
    "ACTION_FIELDS",
    "agent_action_samples",
    "best_window",
    "episode_table",
    "fit_linear",
    "learning_episodes",
    "nearest_site_probabilities",
    "overshoot_along_target",
    "require_columns",
    "rolling_stats",
    "tip_changes",
    "tip_end_overshoot",
]


def require_columns(df: pd.DataFrame, columns: Iterable[str], what: str) -> None:
    """Raise ``ValueError`` naming the columns of ``columns`` that the table ``df`` (called ``what``) lacks."""
    if not isinstance(df, pd.DataFrame):
        raise TypeError(f"{what} must be a pandas DataFrame, got {type(df).__name__}")
    missing = sorted(set(columns) - set(df.columns))
    if missing:
        raise ValueError(f"{what} lacks columns {missing}; has {sorted(df.columns)}")


def episode_table(log: pd.DataFrame) -> pd.DataFrame:
    """One row per episode from an episode log (one row per manipulation).

    Returns columns ``episode``, ``tip`` (of its first step), ``return`` (sum of rewards), ``success`` (any step
    succeeded), ``error_nm`` (after the last step), ``length`` (steps), ``bias_mV`` and ``conductance_uA_per_V``
    (means over the episode's manipulations), sorted by episode.
    """
    require_columns(log, ("episode", "step", "tip", "reward", "success", "error_nm", "bias_mV", "conductance_uA_per_V"),
             "episode log")
    g = log.sort_values(["episode", "step"], kind="stable").groupby("episode", sort=True)
    out = pd.DataFrame({
        "tip": g["tip"].first(),
        "return": g["reward"].sum(),
        "success": g["success"].any(),
        "error_nm": g["error_nm"].last(),
        "length": g["step"].size(),
        "bias_mV": g["bias_mV"].mean(),
        "conductance_uA_per_V": g["conductance_uA_per_V"].mean(),
    })
    return out.reset_index()


def rolling_stats(values, window: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Trailing rolling mean and standard deviation over ``window`` values (min_periods 1).

    The std is the population std (ddof 0), so the first point, a window of one, has std 0 rather than NaN.
    """
    if int(window) != window or window < 1:
        raise ValueError(f"window must be a positive integer, got {window!r}")
    s = pd.Series(np.asarray(values, dtype=float).ravel())
    r = s.rolling(int(window), min_periods=1)
    return r.mean().to_numpy(), r.std(ddof=0).to_numpy()


def tip_changes(episodes: pd.DataFrame) -> list[tuple[int, str]]:
    """The episodes at which the tip label changes, the first episode included: ``[(0, 'tip1'), (800, 'tip2')]``."""
    require_columns(episodes, ("episode", "tip"), "episodes")
    e = episodes.sort_values("episode", kind="stable")
    tips = e["tip"].astype(str).to_numpy()
    eps = e["episode"].to_numpy()
    change = np.ones(len(tips), dtype=bool)
    change[1:] = tips[1:] != tips[:-1]
    return [(int(eps[i]), str(tips[i])) for i in np.flatnonzero(change)]


def best_window(episodes: pd.DataFrame, window: int = 100, by: str = "success") -> pd.DataFrame:
    """The best ``window`` consecutive episodes (the paper's "100 consecutive successful episodes", Fig. 2c).

    Best = highest mean of ``by``; ties are broken by the lowest mean ``error_nm`` of the window's successful
    episodes (a window without a success ranks last among its ties), then by the earliest window.
    Raises ``ValueError`` when there are fewer episodes than ``window`` (no fallback: a shorter window would not
    be the statistic the paper reports).
    """
    require_columns(episodes, ("episode", by, "success", "error_nm"), "episodes")
    if int(window) != window or window < 1:
        raise ValueError(f"window must be a positive integer, got {window!r}")
    window = int(window)
    e = episodes.sort_values("episode", kind="stable")
    if len(e) < window:
        raise ValueError(f"best_window needs at least window={window} episodes, got {len(e)}")
    score = pd.Series(e[by].astype(float).to_numpy()).rolling(window).mean().to_numpy()[window - 1:]
    ok = e["success"].astype(bool).to_numpy()
    err = np.where(ok, e["error_nm"].astype(float).to_numpy(), 0.0)
    n_ok = pd.Series(ok.astype(float)).rolling(window).sum().to_numpy()[window - 1:]
    err_sum = pd.Series(err).rolling(window).sum().to_numpy()[window - 1:]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_err = np.where(n_ok > 0, err_sum / np.maximum(n_ok, 1), np.inf)
    # lexsort: last key is primary; the sort is stable, so the earliest window wins remaining ties.
    start = int(np.lexsort((mean_err, -np.round(score, 12)))[0])
    return e.iloc[start:start + window]


def nearest_site_probabilities(errors_nm) -> dict[str, float]:
    """The paper's Eq. 2 for both site geometries: ``fcc`` and ``fcc_hcp`` (fractions), ``mean_error_nm``, ``n``."""
    e = np.asarray(errors_nm, dtype=float).ravel()
    if e.size == 0 or not np.all(np.isfinite(e)):
        raise ValueError(f"errors_nm must be a non-empty array of finite errors, got {e.size} values "
                         f"({int(np.sum(~np.isfinite(e)))} non-finite)")
    return {"fcc": integrated_p_nearest(e, "fcc"), "fcc_hcp": integrated_p_nearest(e, "fcc+hcp"),
            "mean_error_nm": float(e.mean()), "n": int(e.size)}


ACTION_FIELDS = ("start_x_nm", "start_y_nm", "end_x_nm", "end_y_nm", "bias_mV", "conductance_uA_per_V")
"""The physical action columns of :func:`agent_action_samples`, each with prefix ``mean_`` and ``sto_``."""


def _physical_row(env: Any, action: np.ndarray) -> list[float]:
    p = env.action_to_physical(np.asarray(action, dtype=float))
    return [*map(float, p["start_rel_nm"]), *map(float, p["end_rel_nm"]), p["bias_mV"], p["conductance_uA_per_V"]]


def agent_action_samples(agent: Any, env: Any, n: int = 1000, seed: int = 0, radius_nm=None) -> pd.DataFrame:
    """The agent's mean and stochastic actions for ``n`` random targets, adatom at (0, 0) (Fig. S5, S8).

    Targets are drawn as the env draws them at reset: distance uniform in ``radius_nm`` = (lo, hi) nm (default
    ``(env.min_target_nm, env.max_target_nm)``) and direction uniform, from ``np.random.default_rng(seed)``.
    The stochastic actions use a generator seeded from ``seed`` too (the agent's own generator is restored
    afterwards), so the table depends only on the agent's weights and ``seed``.

    Returns columns ``target_x_nm``, ``target_y_nm`` and, with prefixes ``mean_`` (deterministic action) and
    ``sto_`` (sampled action), ``start_x_nm``, ``start_y_nm``, ``end_x_nm``, ``end_y_nm`` (tip positions
    relative to the adatom), ``bias_mV``, ``conductance_uA_per_V``.
    """
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    env = getattr(env, "unwrapped", env)  # a gymnasium.make wrapper does not forward the env's attributes
    lo, hi = (env.min_target_nm, env.max_target_nm) if radius_nm is None else (float(r) for r in radius_nm)
    if not (0 <= lo < hi):
        raise ValueError(f"radius_nm must be (lo, hi) with 0 <= lo < hi, got {(lo, hi)}")
    seq = np.random.SeedSequence(seed)
    target_seq, noise_seq = seq.spawn(2)
    rng = np.random.default_rng(target_seq)
    d = rng.uniform(lo, hi, int(n))
    th = rng.uniform(0, 2 * math.pi, int(n))
    targets = np.stack([d * np.cos(th), d * np.sin(th)], axis=1)
    origin = np.zeros(2)
    saved_rng, agent.rng = agent.rng, np.random.default_rng(noise_seq)
    try:
        rows = [_physical_row(env, agent.act(origin, t, deterministic=True))
                + _physical_row(env, agent.act(origin, t, deterministic=False)) for t in targets]
    finally:
        agent.rng = saved_rng
    cols = [f"{p}{f}" for p in ("mean_", "sto_") for f in ACTION_FIELDS]
    out = pd.DataFrame(rows, columns=cols)
    out.insert(0, "target_y_nm", targets[:, 1])
    out.insert(0, "target_x_nm", targets[:, 0])
    return out


def fit_linear(x, y) -> dict[str, float]:
    """Least-squares line y = slope·x + intercept (``numpy.polyfit``), e.g. x_end vs x_target (paper: 1.02x + 0.08)."""
    x, y = np.asarray(x, dtype=float).ravel(), np.asarray(y, dtype=float).ravel()
    if x.shape != y.shape:
        raise ValueError(f"x and y must have the same length, got {x.size} and {y.size}")
    keep = np.isfinite(x) & np.isfinite(y)
    if keep.sum() < 2 or np.ptp(x[keep]) == 0:
        raise ValueError(f"fit_linear needs at least 2 finite points with distinct x, got {int(keep.sum())}")
    slope, intercept = np.polyfit(x[keep], y[keep], 1)
    return {"slope": float(slope), "intercept": float(intercept)}


def _projected_overshoot(displacement: np.ndarray, target: np.ndarray) -> np.ndarray:
    """displacement · û − |target| per row, û = target/|target| (NaN where the target is at the origin), nm."""
    dist = np.linalg.norm(target, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        proj = np.einsum("ij,ij->i", displacement, target) / dist
    return np.where(dist > 1e-12, proj - dist, np.nan)


def overshoot_along_target(log: pd.DataFrame) -> np.ndarray:
    """Per manipulation: the adatom's displacement along the direction to the target minus the target distance.

    Both measured from the adatom before the manipulation, nm; > 0 means the adatom went past the target
    (Fig. S10), < 0 that it stopped short; NaN where the adatom already sat on the target.
    """
    require_columns(log, ("target_x_nm", "target_y_nm", "atom_before_x_nm", "atom_before_y_nm", "atom_after_x_nm",
                   "atom_after_y_nm"), "episode log")
    before = log[["atom_before_x_nm", "atom_before_y_nm"]].to_numpy(float)
    after = log[["atom_after_x_nm", "atom_after_y_nm"]].to_numpy(float)
    target = log[["target_x_nm", "target_y_nm"]].to_numpy(float)
    return _projected_overshoot(after - before, target - before)


def tip_end_overshoot(samples: pd.DataFrame, prefix: str = "mean_") -> np.ndarray:
    """For :func:`agent_action_samples` rows: the tip end along the target direction minus the target distance, nm
    (the baseline's is +0.1 nm everywhere)."""
    require_columns(samples, ("target_x_nm", "target_y_nm", f"{prefix}end_x_nm", f"{prefix}end_y_nm"), "samples")
    return _projected_overshoot(samples[[f"{prefix}end_x_nm", f"{prefix}end_y_nm"]].to_numpy(float),
                                samples[["target_x_nm", "target_y_nm"]].to_numpy(float))


def learning_episodes(curve: Any, schedule: str, learn_success: float = 1.0, adapt_success: float = 0.95,
                      window: int = 100) -> dict[str, Any]:
    """Episodes to learn and to adapt, from the training curve (``plots/train_curve.csv``).

    ``episodes_to_learn``: episodes until the trailing ``window``-episode success first reaches ``learn_success``
    (with a full window); ``episodes_to_adapt[tip]``: episodes after the change to ``tip`` until the trailing
    success, over a window wholly on the new tip, first reaches ``adapt_success``. None where never reached.
    """
    ep = np.asarray(curve["episode"], int)
    rolling = np.asarray(curve["rolling_success"], float)
    changes = parse_tip_schedule(schedule)

    def first(start: int, end: int, level: float) -> int | None:
        ok = np.nonzero((ep >= start + window - 1) & (ep < end) & (rolling >= level - 1e-12))[0]
        return None if not len(ok) else int(ep[ok[0]] - start + 1)

    ends = [c[0] for c in changes[1:]] + [int(ep.max()) + 1 if len(ep) else 0]
    out: dict[str, Any] = {"episodes_to_learn": first(0, ends[0], learn_success) if len(ep) else None,
                           "episodes_to_adapt": {}, "window": window}
    for (start, tip), end in zip(changes[1:], ends[1:]):
        out["episodes_to_adapt"][str(tip)] = first(int(start), end, adapt_success)
    return out
