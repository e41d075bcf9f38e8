"""The work of the pipeline stages (dvc.yaml), kept out of the notebooks so that they stay thin and testable.

Each stage notebook reads its parameters, calls the functions here, draws its figures with
:mod:`atomlib.figures` and writes its metrics. Stage outputs live under ``data/<stage>/``; every file is written
to a temporary name and renamed, so an interrupted stage leaves either the old file or the new one.

Sources: the ingest stage uses the paper's published dataset when the folder named in ``params.yaml``
(``ingest.published_path``, default ``data/raw``) holds it, the calibrated simulator otherwise, and records which
in ``data/ingest/ingest.json``; later stages draw the figures that the paper drew from its training data (Fig.
2a–c, 3a, S3, S6) from that source.
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
from collections.abc import Sequence
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "evaluate_agent",
    "ingest",
    "load_trace_dataset",
    "published_folder",
    "read_ingest",
    "save_agent_file",
    "save_trace_dataset",
    "scaled_schedule",
    "tip_change_scans",
    "train_many",
    "traces_from_log",
    "train_continued",
]


def _fresh_dir(path: str | os.PathLike) -> Path:
    """An empty folder at ``path`` (a stage's own output folder: whatever a previous run left is removed)."""
    p = Path(path)
    if p.exists():
        shutil.rmtree(p)
    p.mkdir(parents=True)
    return p


def _write_atomic(path: Path, data: bytes) -> None:
    from atomlib.data.store import atomic_write_bytes

    atomic_write_bytes(path, data, durable=False)


# -- labelled current traces on disk ------------------------------------------------------------------------
def save_trace_dataset(ds, path: str | os.PathLike) -> Path:
    """Write a :class:`~atomlib.classifier_data.TraceDataset` as one compressed ``.npz`` (atomically)."""
    lengths = np.array([len(t) for t in ds.traces], dtype=np.int64)
    flat = np.concatenate([np.asarray(t, dtype=np.float64) for t in ds.traces]) if len(ds) else np.zeros(0)
    arrays = {"lengths": lengths, "flat": flat, "labels": np.asarray(ds.labels, dtype=bool),
              "meta": np.frombuffer(json.dumps(ds.meta, default=str).encode(), dtype=np.uint8)}
    for name in ("distances_nm", "tips", "n_hops"):
        v = getattr(ds, name)
        if v is not None:
            arrays[name] = np.asarray(v).astype(str) if name == "tips" else np.asarray(v)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    p = Path(path)
    _write_atomic(p, buf.getvalue())
    return p


def load_trace_dataset(path: str | os.PathLike):
    """Read a file written by :func:`save_trace_dataset`; ``ValueError`` naming the file when it is not one."""
    from atomlib.classifier_data import TraceDataset

    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            lengths, flat = z["lengths"], z["flat"]
            if lengths.sum() != len(flat):
                raise ValueError(f"lengths sum to {int(lengths.sum())} samples, the file holds {len(flat)}")
            traces = np.split(flat, np.cumsum(lengths)[:-1]) if len(lengths) else []
            opt = {k: (z[k] if k in z.files else None) for k in ("distances_nm", "tips", "n_hops")}
            meta = json.loads(bytes(z["meta"]).decode())
            labels = z["labels"]
    except FileNotFoundError:
        raise FileNotFoundError(f"no labelled traces at {p} (run the ingest stage first)") from None
    except (KeyError, ValueError, OSError) as exc:
        raise ValueError(f"{p} is not a labelled-trace file: {exc}") from None
    return TraceDataset(list(traces), labels, opt["distances_nm"], opt["tips"], opt["n_hops"], meta)


# -- ingest -------------------------------------------------------------------------------------------------
def published_folder(path: str | os.PathLike | None) -> Path | None:
    """``path`` when it holds the published dataset's episode files (``training_data/NNNNN.npy``), else None."""
    from atomlib.data.published import PublishedDataError, find_episode_files

    if not path:
        return None
    p = Path(path)
    if not p.is_dir():
        return None
    try:
        return p if find_episode_files(p) else None
    except PublishedDataError:
        return None


def traces_from_log(log_df, traces_by_row: Sequence[np.ndarray | None], moved_threshold_nm: float = 0.1):
    """Labelled traces from an episode log (e.g. the converted published data): every manipulation with a
    current trace and scanned positions before and after; moved when the adatom went more than
    ``moved_threshold_nm`` (the paper's 0.1 nm)."""
    from atomlib.classifier_data import TraceDataset
    from atomlib.traces import validate_trace

    before = log_df[["atom_before_x_nm", "atom_before_y_nm"]].to_numpy(float)
    after = log_df[["atom_after_x_nm", "atom_after_y_nm"]].to_numpy(float)
    d = np.linalg.norm(after - before, axis=1)
    keep, traces = [], []
    for i, tr in enumerate(traces_by_row):
        if tr is None or not np.isfinite(d[i]):
            continue
        try:
            traces.append(validate_trace(tr))
        except ValueError:
            continue
        keep.append(i)
    keep = np.asarray(keep, dtype=int)
    tips = log_df["tip"].to_numpy(str)[keep] if "tip" in log_df else None
    return TraceDataset(traces, d[keep] > moved_threshold_nm, d[keep], tips, None, {"source": "published"})


def ingest(out_dir: str | os.PathLike, *, published_path: str | None = "data/raw", n_traces: int = 10_000,
           tips: Sequence[str] = ("tip1", "tip2", "tip3"), seed: int = 0, progress: bool = True) -> dict[str, Any]:
    """The ingest stage: labelled current traces (and, from the published data, the episode log) in ``out_dir``.

    With the published dataset under ``published_path`` it is converted into the episode log
    (``out_dir/episodes``) and the traces with scans before and after become the labelled set; otherwise
    ``n_traces`` manipulations of a simulated "earlier experiment" over ``tips`` are (see
    :func:`atomlib.classifier_data.simulate_labelled_traces`). Writes ``traces.npz`` and ``ingest.json`` (the summary
    returned, whose ``source`` says which).
    """
    from atomlib.classifier_data import simulate_labelled_traces

    out = _fresh_dir(out_dir)
    folder = published_folder(published_path)
    summary: dict[str, Any] = {"published_path": None if published_path is None else str(published_path)}
    if folder is not None:
        from atomlib.data.published import convert_published
        from atomlib.data.store import EpisodeLog

        log = EpisodeLog(out / "episodes", durable=False)
        rep = convert_published(folder, log, progress=progress)
        df = log.read()
        rows = []
        for ep in log.episodes():
            tr = log.traces(ep)
            rows.extend(tr.get(int(s)) for s in df.loc[df["episode"] == ep, "step"])
        ds = traces_from_log(df, rows)
        summary.update({"source": "published", "episodes": rep.episodes_converted, "rows": rep.rows,
                        "problems": [list(p) for p in rep.problems]})
    else:
        ds = simulate_labelled_traces(int(n_traces), tips=list(tips), seed=int(seed))
        summary.update({"source": "simulator", "tips": list(tips), "seed": int(seed)})
    save_trace_dataset(ds, out / "traces.npz")
    summary.update({"n_traces": len(ds), "moved_fraction": float(np.mean(ds.labels)) if len(ds) else math.nan})
    if ds.tips is not None:
        summary["traces_per_tip"] = {str(t): int(np.sum(ds.tips == t)) for t in np.unique(ds.tips)}
    _write_atomic(out / "ingest.json", json.dumps(summary, indent=2).encode())
    return summary


def read_ingest(ingest_dir: str | os.PathLike = "data/ingest") -> dict[str, Any]:
    """The ingest stage's summary (``ingest.json``)."""
    p = Path(ingest_dir) / "ingest.json"
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"no {p}: run the ingest stage first (dvc repro ingest)") from None


# -- training -----------------------------------------------------------------------------------------------
def save_agent_file(trainer, path: str | os.PathLike) -> Path:
    """The trainer's current agent alone (networks, config, run parameters) as a checkpoint file that
    :func:`atomlib.agent.load_agent` and ``python -m atomlib evaluate --policy FILE`` read; a few MB, no replay."""
    from atomlib.agent.checkpoint import save_checkpoint

    payload = {"config": trainer.config.to_dict(), "agent": trainer.agent.state_dict(),
               "episodes_done": trainer.episode, "run": json.loads(json.dumps(trainer.run_info))}
    return save_checkpoint(Path(path), payload, durable=False)


def scaled_schedule(schedule: str, budget: str, ci_scale: float, minimum: int = 10) -> str:
    """The tip schedule for a budget: under ``ci`` each switch episode is scaled like the episode counts
    (:func:`atomlib.params.scaled`), keeping at least ``minimum`` episodes per stretch."""
    from atomlib.agent.train import parse_tip_schedule
    from atomlib.params import scaled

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
    Returns a summary with the rolling-100 success and error at the end of each stretch.
    """
    from atomlib.agent import SACConfig, Trainer
    from atomlib.agent.train import parse_tip_schedule, rolling_metrics
    from atomlib.env import AtomManipulationEnv

    out = _fresh_dir(out_dir)
    schedule = parse_tip_schedule(tip_schedule)
    first = schedule[0][1] if schedule else "tip1"
    segs = _segments(schedule, int(episodes), first)
    scan_policy = None
    if classifier_path is not None:
        from atomlib.classifier import MovementClassifier
        from atomlib.scan_policy import ScanPolicy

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
    _write_atomic(out / "train.json", json.dumps(summary, indent=2, default=str).encode())
    return summary


def evaluate_agent(agent_path: str | os.PathLike, tip: str, episodes: int, seed: int = 0,
                   progress: bool = False) -> dict[str, Any]:
    """Success, error and episode length of a saved agent (deterministic action) on tip ``tip``, like
    ``python -m atomlib evaluate --policy FILE``."""
    from atomlib.agent import load_agent
    from atomlib.env import AtomManipulationEnv
    from atomlib.policies import evaluate_policy

    agent, _ = load_agent(agent_path)
    env = AtomManipulationEnv(tip=tip, sim_seed=seed)
    res = evaluate_policy(agent.policy(deterministic=True), env, episodes, seed, progress=progress)
    env.close()
    return res


def _train_one(spec: dict[str, Any]) -> dict[str, Any]:
    """One training run of :func:`train_many` (module level so that a worker process can run it)."""
    from atomlib.agent import SACConfig, Trainer
    from atomlib.env import AtomManipulationEnv
    from atomlib.rewards import DirectionalRewardEnv

    spec = dict(spec)
    out, episodes, seed = spec.pop("out"), int(spec.pop("episodes")), int(spec.pop("seed", 0))
    weight = spec.pop("directional_weight", None)
    kw = {"sim_seed": seed, "fast": True, **spec}
    env = DirectionalRewardEnv(weight=weight, **kw) if weight is not None else AtomManipulationEnv(**kw)
    trainer = Trainer(env, SACConfig.recommended(), seed=seed, out_dir=_fresh_dir(out), durable=False)
    summary = trainer.run(episodes, progress=False)
    env.close()
    return summary


def train_many(specs: Sequence[dict[str, Any]], workers: int | None = None, progress: bool = True) -> list[dict[str, Any]]:
    """Independent training runs side by side, one CPU core each (default: as many workers as cores, at most the
    number of runs). Each spec: ``out`` (run folder, emptied first), ``episodes``, ``seed``, optional
    ``directional_weight`` (train with :class:`~atomlib.rewards.DirectionalRewardEnv`), the rest env keywords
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
    from atomlib.agent.train import parse_tip_schedule
    from atomlib.drivers.base import ScanRegion
    from atomlib.sim.microscope import SimulatedMicroscope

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
