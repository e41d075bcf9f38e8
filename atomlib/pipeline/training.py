"""The train stage and the runs later stages make: continued training through tip changes, saved agents,
their evaluation, independent runs side by side, and the tip-change scans of Fig. S7."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from itertools import pairwise
from pathlib import Path
from typing import Any

from atomlib.agent import SACConfig, Trainer, load_agent
from atomlib.agent.checkpoint import save_checkpoint
from atomlib.agent.train import rolling_metrics
from atomlib.classifier import MovementClassifier
from atomlib.data.store import write_json
from atomlib.env import AtomManipulationEnv
from atomlib.instrument import ScanRegion
from atomlib.params import scaled
from atomlib.pipeline.outputs import fresh_dir
from atomlib.policies import evaluate_policy
from atomlib.scan_policy import ScanPolicy
from atomlib.sim.microscope import SimulatedMicroscope
from atomlib.sim.presets import parse_tip_schedule

__all__ = ["evaluate_agent", "save_agent_file", "scaled_schedule", "tip_change_scans", "train_continued", "train_many"]


def save_agent_file(trainer, path: str | os.PathLike) -> Path:
    """The trainer's current agent alone (networks, config, run parameters) as a checkpoint file that
    :func:`atomlib.agent.load_agent` and ``python -m atomlib evaluate --policy FILE`` read; a few MB, no replay."""

    payload = {"config": trainer.config.to_dict(), "agent": trainer.agent.state_dict(),
               "episodes_done": trainer.episode, "run": json.loads(json.dumps(trainer.run_info))}
    return save_checkpoint(Path(path), payload, durable=False)


def scaled_schedule(schedule: str, budget: str, ci_scale: float, minimum: int = 10) -> str:
    """The tip schedule for a budget: under ``ci`` each switch episode is scaled like the episode counts
    (:func:`atomlib.params.scaled`), keeping at least ``minimum`` episodes per stretch."""

    items = parse_tip_schedule(schedule)
    out, last = [], None
    for ep, tip in items:
        e = 0 if ep == 0 else scaled(ep, budget, ci_scale, minimum=minimum)
        if last is not None and e < last + minimum:
            e = last + minimum
        out.append(f"{e}:{tip}")
        last = e
    return ",".join(out)


def _segments(schedule: list[tuple[int, str]], episodes: int, tip: str) -> list[tuple[int, int, str]]:
    """(start, end, tip) of each constant-tip stretch of a run of ``episodes`` episodes."""
    sched = [(e, t) for e, t in schedule if e < episodes] or [(0, tip)]
    if sched[0][0] != 0:
        sched.insert(0, (0, tip))
    ends = [e for e, _ in sched[1:]] + [episodes]
    return [(s, e, t) for (s, t), e in zip(sched, ends) if e > s]


def train_continued(out_dir: str | os.PathLike, *, tip_schedule: str, episodes: int, seed: int = 0,
                    classifier_path: str | os.PathLike | None = None, random_scan_prob: float = 0.2,
                    fast: bool = False, progress: bool = True, config=None) -> dict[str, Any]:
    """The train stage: one agent trained continuously through the tip changes of ``tip_schedule``.

    The run (episode log, checkpoint) is in ``out_dir/run``; after each constant-tip stretch the agent is saved
    as ``out_dir/agent_<tip>.pt`` (the "continued RL" agent of Fig. 2d–f for that tip). With
    ``classifier_path`` the env scans by the paper's rule (:class:`~atomlib.scan_policy.ScanPolicy` with the
    pretrained CNN, the empirical formula and random scans), otherwise after every manipulation.
    Returns a summary with the rolling-100 success and error at the end of each stretch and its wall time
    (``wall_s``, left out of ``out_dir/train.json``, whose ``out`` names the run folder relative to it: ``run``).
    """

    out = fresh_dir(out_dir)
    schedule = parse_tip_schedule(tip_schedule)
    first = schedule[0][1] if schedule else "tip1"
    segs = _segments(schedule, int(episodes), first)
    scan_policy = None
    if classifier_path is not None:
        scan_policy = ScanPolicy(MovementClassifier.load(classifier_path), random_scan_prob=random_scan_prob,
                                 seed=seed, learn=True)
    env = AtomManipulationEnv(tip=segs[0][2], sim_seed=seed, fast=fast, scan_policy=scan_policy)
    trainer = Trainer(env, config or SACConfig.recommended(), seed=seed, out_dir=out / "run", tip_schedule=schedule,
                      run_info={"tip": segs[0][2], "scan_policy": classifier_path is not None}, durable=False)
    stretches = []
    for start, end, tip in segs:
        res = trainer.run(end, progress=progress)
        save_agent_file(trainer, out / f"agent_{tip}.pt")
        rate, err = rolling_metrics(trainer.history["success"], trainer.history["error_nm"])
        stretches.append({"tip": tip, "start": start, "end": end, "rolling100_success": float(rate[-1]),
                          "rolling100_mean_error_nm": None if math.isnan(err[-1]) else float(err[-1]),
                          "wall_s": res["wall_s"]})
    env.close()
    summary = {**trainer.summary(), "stretches": stretches, "agents": {s["tip"]: f"agent_{s['tip']}.pt" for s in stretches},
               "scan_policy": classifier_path is not None}
    # The file is a stage output, the same bytes wherever and whenever it runs: no clock readings (the returned
    # summary keeps each stretch's wall_s) and the run folder relative to the file's own folder.
    write_json(out / "train.json", {**summary, "out": "run",
                                    "stretches": [{k: v for k, v in s.items() if k != "wall_s"} for s in stretches]},
               indent=2, durable=False)
    return summary


def evaluate_agent(agent_path: str | os.PathLike, tip: str, episodes: int, seed: int = 0,
                   progress: bool = False) -> dict[str, Any]:
    """Success, error and episode length of a saved agent (deterministic action) on tip ``tip``, like
    ``python -m atomlib evaluate --policy FILE``."""

    agent, _ = load_agent(agent_path)
    env = AtomManipulationEnv(tip=tip, sim_seed=seed)
    res = evaluate_policy(agent.policy(deterministic=True), env, episodes, seed, progress=progress)
    env.close()
    return res


def _train_one(spec: dict[str, Any]) -> dict[str, Any]:
    """One training run of :func:`train_many` (module level so that a worker process can run it)."""

    spec = dict(spec)
    out, episodes, seed = spec.pop("out"), int(spec.pop("episodes")), int(spec.pop("seed", 0))
    env = AtomManipulationEnv(**{"sim_seed": seed, "fast": True, **spec})
    trainer = Trainer(env, SACConfig.recommended(), seed=seed, out_dir=fresh_dir(out), durable=False)
    summary = trainer.run(episodes, progress=False)
    env.close()
    return summary


def train_many(specs: Sequence[dict[str, Any]], workers: int | None = None, progress: bool = True) -> list[dict[str, Any]]:
    """Independent training runs side by side, one CPU core each (default: as many workers as cores, at most the
    number of runs). Each spec: ``out`` (run folder, emptied first), ``episodes``, ``seed``, optional
    ``directional_weight`` (train with the alternative reward, :mod:`atomlib.rewards`), the rest env keywords
    (``species``, ``tip``, ...; fast mode). Returns the runs' summaries in order; same seeds, same results,
    whatever the number of workers."""
    import multiprocessing
    import sys
    from concurrent.futures import ProcessPoolExecutor

    from tqdm.auto import tqdm

    specs = [dict(s) for s in specs]
    n = workers or min(len(specs), os.cpu_count() or 1)
    if n <= 1:
        return [_train_one(s) for s in tqdm(specs, desc="runs", file=sys.stderr, disable=not progress)]
    # spawn, not fork: a fresh interpreter per worker (no copied torch or kernel threads).
    with ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_train_one, s) for s in specs]
        return [f.result() for f in tqdm(futures, desc="runs", file=sys.stderr, disable=not progress)]


# -- Fig. S7 --------------------------------------------------------------------------------------------------
def tip_change_scans(schedule: str, seed: int = 0, size_nm: float = 4.0, pixels: int = 96) -> list[tuple[str, Any, Any]]:
    """Scans of the same adatom before and after each tip change of ``schedule`` (the paper's Fig. S7): the
    tip's imaging (apex height and contrast) changes, the adatom does not."""

    sched = parse_tip_schedule(schedule)
    if len(sched) < 2:
        return []
    mic = SimulatedMicroscope(tip=sched[0][1], seed=seed)
    mic.place_adatoms([[0.0, 0.0]])
    region = ScanRegion(center_nm=(0.0, 0.0), size_nm=size_nm, pixels=pixels)
    pairs = []
    for (_, old), (_, new) in pairwise(sched):
        mic.set_tip(old)
        before = mic.scan(region)
        mic.set_tip(new)
        pairs.append((f"{old} → {new}", before, mic.scan(region)))
    return pairs
