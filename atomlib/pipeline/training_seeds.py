"""The train stage's further seeds: what it measures of one run, and more runs, one after another or on Ray.

:func:`training_metrics` is what the train stage reports of one run (the best 100 episodes, the nearest-site
probabilities, the tip-end fit, the scan fraction, the episodes to learn and to adapt); :func:`train_seed` trains
one more seed as the stage trains its first and measures it; :func:`train_seeds` runs several through
:func:`run_seeds`, in this process or side by side on Ray (one task of one CPU each).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from atomlib import analysis
from atomlib.agent import load_agent
from atomlib.data import read_episode_log
from atomlib.env import AtomManipulationEnv
from atomlib.pipeline.training import train_continued

__all__ = ["BACKENDS", "TRAIN_SEED_KEYS", "run_seeds", "train_seed", "train_seed_keys", "train_seeds",
           "training_metrics"]

BACKENDS = ("sequential", "ray")
"""How :func:`run_seeds` runs its calls: in this process in order, or one Ray task of one CPU each."""

WINDOW = 100
"""Episodes of the paper's windows (the best 100, the trailing 100 of the learning curve)."""

ACTION_SAMPLES = 1000
"""Random targets of the tip-end fit (Fig. S5)."""

TRAIN_SEED_KEYS = {
    "best100_success": "best100_success", "best100_mean_error_nm": "best100_mean_error_nm",
    "nearest_site_fcc": "nearest_site_probability.fcc", "nearest_site_fcc_hcp": "nearest_site_probability.fcc_hcp",
    **{f"end_fit_{a}_{p}": f"end_fit.{a}.{p}" for a in ("x", "y") for p in ("slope", "intercept")},
    "scans_per_manipulation": "scans_per_manipulation", "episodes_to_learn": "episodes_to_learn",
}
"""``per_seed`` key → dotted key of :func:`training_metrics` (the episodes to adapt are added per tip)."""


def training_metrics(episodes: pd.DataFrame, scanned: Sequence[bool], final_samples: pd.DataFrame, schedule: str,
                     window: int = WINDOW) -> dict[str, Any]:
    """What the train stage reports of one run.

    Parameters
    ----------
    episodes : :func:`atomlib.analysis.episode_table` of the run's episode log.
    scanned : the log's ``scanned`` column (one value per manipulation).
    final_samples : :func:`atomlib.analysis.agent_action_samples` of the agent at the end of the run.
    schedule : the run's tip schedule (``"0:tip1,50:tip2"``), for the episodes to adapt.
    """
    window = min(window, len(episodes))
    best = analysis.best_window(episodes, window)
    errors = best.loc[best["success"], "error_nm"].to_numpy(float)
    curve = pd.DataFrame({"episode": episodes["episode"],
                          "rolling_success": analysis.rolling_stats(episodes["success"].to_numpy(float), WINDOW)[0]})
    learning = analysis.learning_episodes(curve, schedule, window=WINDOW)
    return {"best100_success": float(best["success"].mean()),
            "best100_mean_error_nm": float(np.mean(errors)) if len(errors) else None,
            "nearest_site_probability": analysis.nearest_site_probabilities(errors) if len(errors) else {},
            "scans_per_manipulation": float(np.mean(np.asarray(scanned, float))),
            "end_fit": {a: analysis.fit_linear(final_samples[f"target_{a}_nm"], final_samples[f"mean_end_{a}_nm"])
                        for a in ("x", "y")},
            "episodes_to_learn": learning["episodes_to_learn"], "episodes_to_adapt": learning["episodes_to_adapt"]}


def train_seed(out_dir: str | Path, *, seed: int, tip_schedule: str, episodes: int,
               classifier_path: str | None, random_scan_prob: float) -> dict[str, Any]:
    """Train one more seed of the train stage into ``out_dir`` (as the stage's first seed, without figures) and
    return its :func:`training_metrics` with ``seed`` and ``wall_s``."""
    t0 = time.perf_counter()
    summary = train_continued(out_dir, tip_schedule=tip_schedule, episodes=episodes, seed=seed,
                              classifier_path=classifier_path, random_scan_prob=random_scan_prob, progress=False)
    log = read_episode_log(Path(out_dir) / "run" / "log")
    final_tip = summary["stretches"][-1]["tip"]
    agent, _ = load_agent(Path(out_dir) / f"agent_{final_tip}.pt")
    env = AtomManipulationEnv(tip=final_tip, sim_seed=seed, fast=True)
    try:
        samples = analysis.agent_action_samples(agent, env, n=ACTION_SAMPLES, seed=seed)
    finally:
        env.close()
    out = training_metrics(analysis.episode_table(log), log["scanned"], samples, tip_schedule)
    return {"seed": seed, **out, "wall_s": round(time.perf_counter() - t0, 3)}


def train_seed_keys(tips: Sequence[str]) -> dict[str, str]:
    """:data:`TRAIN_SEED_KEYS` with the episodes to adapt to each of ``tips`` (the schedule's tips after the first)."""
    return {**TRAIN_SEED_KEYS, **{f"episodes_to_adapt_{t}": f"episodes_to_adapt.{t}" for t in tips}}


def _call(func: Callable[..., Any], kwargs: Mapping[str, Any]) -> Any:
    """One call of :func:`run_seeds` (module level, so that a Ray worker can run it): torch on one thread with
    deterministic kernels, as a sweep's trial, so a seed gives the same run on either backend."""
    import torch

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    return func(**kwargs)


def run_seeds(func: Callable[..., Any], calls: Sequence[Mapping[str, Any]], backend: str = "sequential",
              workers: int | None = None) -> list[Any]:
    """``[func(**kw) for kw in calls]``, in order; ``backend`` ``ray`` runs each call as a task of one CPU on a
    local Ray instance of ``workers`` CPUs (default: the machine's), ``sequential`` in this process."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    if not calls:
        return []
    if backend == "sequential":
        import torch

        threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
        try:
            return [_call(func, kw) for kw in calls]
        finally:  # this process's torch as it was
            torch.set_num_threads(threads)
            torch.use_deterministic_algorithms(deterministic)
    import ray

    started_here = not ray.is_initialized()
    if started_here:
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(_call)
        return ray.get([task.remote(func, dict(kw)) for kw in calls])
    finally:
        if started_here:
            ray.shutdown()


def train_seeds(seeds: Sequence[int], out_root: str | Path, *, backend: str = "sequential",
                classifier_path: str | None = None, **train_kw: Any) -> list[dict[str, Any]]:
    """:func:`train_seed` for each of ``seeds`` into ``out_root/seed_<seed>`` (paths made absolute, as a Ray
    worker does not run in this folder); ``train_kw``: ``tip_schedule``, ``episodes``, ``random_scan_prob``."""
    root = Path(out_root).resolve()
    clf = None if classifier_path is None else str(Path(classifier_path).resolve())
    calls = [{"out_dir": str(root / f"seed_{s}"), "seed": int(s), "classifier_path": clf, **train_kw} for s in seeds]
    return run_seeds(train_seed, calls, backend=backend)
