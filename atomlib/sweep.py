"""Sweeps: many training runs, each a normal run folder, one after another or in parallel on Ray.

A :class:`Trial` names one run of :func:`atomlib.agent.train.train` (tip, seed, episodes, SACConfig preset and
overrides); :func:`grid` spans trials over values of any of these; :func:`run_sweep` runs them and writes
``sweep.json`` (one summary row per trial) beside their run folders ``OUT/<trial name>/`` (run.json,
checkpoint.pt, log/, as ``python -m atomlib train --out`` writes them, so ``evaluate --policy OUT/<name>``
reads any of them). On Ray each trial is a task of one CPU: ``ray.init()`` starts a local instance by default,
``address=`` joins a running cluster (whose workers must see ``OUT``, e.g. on a shared file system).
Each trial runs torch on one thread with deterministic kernels, so a trial gives the same run wherever it
runs, sequentially or on Ray.
"""

from __future__ import annotations

import itertools
import json
import re
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from atomlib.agent.sac import SACConfig
from atomlib.agent.train import train
from atomlib.data.store import atomic_write_bytes, strict_json, to_jsonable
from atomlib.env import AtomManipulationEnv
from atomlib.sim.presets import check_tip_name

__all__ = ["SWEEP_FILE", "Trial", "grid", "run_sweep", "run_trial"]

SWEEP_FILE = "sweep.json"
BACKENDS = ("ray", "sequential")
_NAME = re.compile(r"[A-Za-z0-9_.=,:+-]{1,120}")


@dataclass(frozen=True)
class Trial:
    """One training run of a sweep."""

    name: str
    """Folder of the run below the sweep's folder (letters, digits and ``_.=,:+-``)."""
    tip: str = "tip1"
    """Simulated tip: a preset, ``random`` or ``prior:K``."""
    seed: int = 0
    """Seed of the run (agent, env, simulator)."""
    episodes: int = 100
    """Episodes to train."""
    config: str = "recommended"
    """SACConfig preset: ``recommended`` or ``paper``."""
    overrides: Mapping[str, Any] = field(default_factory=dict)
    """SACConfig fields changed from the preset."""
    species: str = "ag"
    """Species/regime preset."""
    fast: bool = True
    """Fast mode: true position + noise instead of scans and vision."""

    def __post_init__(self) -> None:
        if not (isinstance(self.name, str) and _NAME.fullmatch(self.name)) or self.name in (".", ".."):
            raise ValueError(f"trial name {self.name!r} must be 1–120 of letters, digits and _.=,:+- (a folder name)")
        object.__setattr__(self, "tip", check_tip_name(self.tip))
        if isinstance(self.episodes, bool) or not isinstance(self.episodes, int) or self.episodes < 1:
            raise ValueError(f"trial {self.name}: episodes must be a positive integer, got {self.episodes!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"trial {self.name}: seed must be an integer >= 0, got {self.seed!r}")
        if self.config not in ("recommended", "paper"):
            raise ValueError(f"trial {self.name}: config must be 'recommended' or 'paper', got {self.config!r}")
        allowed = {f.name for f in fields(SACConfig)}
        unknown = sorted(set(self.overrides) - allowed)
        if unknown:
            raise ValueError(f"trial {self.name}: unknown SACConfig fields {unknown}; allowed: {sorted(allowed)}")

    def sac_config(self) -> SACConfig:
        """The trial's SACConfig (the preset with the overrides)."""
        make = SACConfig.paper if self.config == "paper" else SACConfig.recommended
        return make(**dict(self.overrides))


def grid(base: Mapping[str, Any] | None = None, **axes: Sequence[Any]) -> list[Trial]:
    """Trials over every combination of the ``axes`` values, the rest from ``base``.

    An axis is a Trial field (``tip``, ``seed``, ``episodes``, ``config``, ``species``) or a SACConfig field
    (it goes into ``overrides``). Names join the axis values: ``tip=tip1,seed=0,learning_rate=0.001``, a list
    value's items with ``+`` (``hidden_sizes=64+64``).

    >>> [t.name for t in grid(tip=["tip1", "prior:3"], seed=[0, 1])][:2]
    ['tip=tip1,seed=0', 'tip=tip1,seed=1']
    """
    base = dict(base or {})
    trial_fields = {f.name for f in fields(Trial)} - {"name", "overrides"}
    keys = list(axes)
    for k, values in axes.items():
        if isinstance(values, (str, bytes)) or not isinstance(values, Iterable) or not list(values):
            raise ValueError(f"grid axis {k!r} needs a non-empty list of values, got {values!r}")
    out = []
    for combo in itertools.product(*(list(axes[k]) for k in keys)):
        kw = {k: v for k, v in base.items() if k != "overrides"}
        overrides = dict(base.get("overrides", {}))
        for k, v in zip(keys, combo, strict=True):
            if k in trial_fields:
                kw[k] = v
            else:
                overrides[k] = v
        name = ",".join(f"{k}={_label(v)}" for k, v in zip(keys, combo, strict=True)) or "trial"
        out.append(Trial(name=name, overrides=overrides, **kw))
    names = [t.name for t in out]
    if len(set(names)) != len(names):
        raise ValueError("grid gives two trials the same name (an axis value repeats)")
    return out


def _label(value: Any) -> str:
    """A grid value in a trial name: lists joined by ``+`` (``hidden_sizes=64+64``)."""
    if isinstance(value, (list, tuple)):
        return "+".join(_label(v) for v in value)
    return str(value)


def run_trial(trial: Trial, out_dir: str | Path, *, durable: bool = True) -> dict[str, Any]:
    """Train one trial into ``out_dir/<trial.name>`` (resuming a run that is there) and return its summary
    (train's, with the trial's fields and ``wall_s``)."""
    import torch

    # one thread and deterministic kernels, as `python -m atomlib train`: the same trial gives the same run
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    run_dir = Path(out_dir) / trial.name
    resume = (run_dir / "checkpoint.pt").is_file()
    t0 = time.perf_counter()
    env = AtomManipulationEnv(species=trial.species, tip=trial.tip, sim_seed=trial.seed, fast=trial.fast)
    try:
        summary = train(env, trial.sac_config(), episodes=trial.episodes, seed=trial.seed, out_dir=run_dir,
                        resume=resume, progress=False, run_info={"tip": trial.tip, "trial": trial.name},
                        durable=durable)
    finally:
        env.close()
    return {"trial": asdict(trial), **summary, "trial_wall_s": round(time.perf_counter() - t0, 3)}


def run_sweep(trials: Sequence[Trial], out_dir: str | Path, *, backend: str = "ray", workers: int | None = None,
              address: str | None = None, durable: bool = True) -> dict[str, Any]:
    """Run ``trials`` into ``out_dir`` and write ``out_dir/sweep.json``; returns its content.

    Parameters
    ----------
    backend : ``ray`` (one task of one CPU per trial) or ``sequential`` (in this process, in order).
    workers : Ray: CPUs of the local instance (default: all of the machine's); ignored when joining a cluster.
    address : Ray: the cluster to join (``"auto"``, ``"ray://host:10001"``, …); None: a local instance.
    durable : fsync logs and checkpoints (as ``train``).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
    if not trials:
        raise ValueError("a sweep needs at least one trial")
    names = [t.name for t in trials]
    if len(set(names)) != len(names):
        raise ValueError(f"trial names must differ (each is a folder), got {names}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if backend == "sequential":
        rows = [run_trial(t, out, durable=durable) for t in trials]
    else:
        rows = _run_on_ray(trials, out, workers=workers, address=address, durable=durable)
    result = {"backend": backend, "workers": workers, "address": address, "out": str(out),
              "wall_s": round(time.perf_counter() - t0, 3), "trials": rows}
    atomic_write_bytes(out / SWEEP_FILE, json.dumps(strict_json(result), default=to_jsonable, indent=1).encode())
    return result


def _run_on_ray(trials: Sequence[Trial], out: Path, *, workers: int | None, address: str | None,
                durable: bool) -> list[dict[str, Any]]:
    import ray

    started_here = not ray.is_initialized()
    if started_here:
        kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address is None:
            kw["num_cpus"] = workers
        ray.init(address=address, **kw)
    try:
        task = ray.remote(num_cpus=1)(run_trial)
        return ray.get([task.remote(t, str(out.resolve()), durable=durable) for t in trials])
    finally:
        if started_here:
            ray.shutdown()
