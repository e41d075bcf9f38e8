"""Checkpoint files: one torch-loadable dict, written atomically, read with clear errors.

A checkpoint holds everything :class:`~atomlib.agent.train.Trainer` needs to continue a run exactly: the
networks, optimisers and log α, the replay buffer, every random state (the agent's numpy and torch generators,
torch's global generator, the env's ``np_random`` and, for a picklable backend such as the simulator, the whole
simulated microscope), the episode counter, the per-episode history and the re-exploration state (its start
episodes and whether one is on).

The container is read with ``torch.load(weights_only=True)`` (tensors, numbers, strings, bytes, lists, dicts),
so a damaged or foreign file cannot run code while it is being opened. The simulator's state inside it is a
pickle, read with :func:`atomlib.data.safeload.restricted_loads` (the simulator's own classes, numpy and plain
data only) after the container checked out. Only a regular file of at most :data:`CHECKPOINT_MAX_BYTES` is read.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import torch

from atomlib.data.safeload import UnsafeFileError, read_regular_file, restricted_loads
from atomlib.data.store import atomic_write_bytes
from atomlib.torch_state import state_to_arrays, state_to_tensors

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_MAX_BYTES",
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "arrays_to_tensors",
    "checkpoint_path",
    "load_checkpoint",
    "load_env_state",
    "save_checkpoint",
    "tensors_to_arrays",
]

CHECKPOINT_FORMAT = "atomlib.sac-checkpoint"
CHECKPOINT_VERSION = 1
CHECKPOINT_NAME = "checkpoint.pt"
CHECKPOINT_MAX_BYTES = 4 * 2**30
"""Largest checkpoint file read (bytes): a paper-size replay buffer is well below it."""
ENV_STATE_MODULES = ("atomlib.sim.", "atomlib.env", "atomlib.instrument", "atomlib.lattice", "gymnasium.spaces.",
                     "atomlib.scan_policy", "atomlib.classifier", "atomlib.classifier_context", "atomlib.landing",
                     "atomlib.traces")
"""Where the classes of a checkpoint's pickled env live (a name ending in "." admits that package): the
simulator, the env, their records, gymnasium's spaces and the scan policy with its classifier and landing model
(which pickle their networks as numpy arrays, :mod:`atomlib.torch_state`); a run adds its own env's module."""


class CheckpointError(ValueError):
    """A checkpoint is missing, damaged, of another format or version, or does not match the run."""


def checkpoint_path(path: str | os.PathLike) -> Path:
    """The checkpoint file for ``path``: the file itself, or ``<dir>/checkpoint.pt`` for a run folder."""
    p = Path(path)
    return p / CHECKPOINT_NAME if p.is_dir() or p.suffix == "" else p


def arrays_to_tensors(d: dict[str, Any]) -> dict[str, Any]:
    """numpy arrays → tensors sharing their memory, so that ``weights_only`` loading accepts them."""
    return state_to_tensors(d, copy=False)


def tensors_to_arrays(d: dict[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`arrays_to_tensors`, again without copying."""
    return state_to_arrays(d, copy=False)


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any], durable: bool = True) -> Path:
    """Write ``payload`` (plus format and version) to ``path`` atomically; returns the file written."""
    p = checkpoint_path(path)
    buf = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **payload}, buf)
    atomic_write_bytes(p, buf.getvalue(), durable)
    return p


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint file (or a run folder's ``checkpoint.pt``); ``CheckpointError`` says what is wrong."""
    p = checkpoint_path(path)
    if not p.exists():
        raise CheckpointError(f"no checkpoint at {p}")
    try:
        data = read_regular_file(p, CHECKPOINT_MAX_BYTES, "checkpoint")
    except (UnsafeFileError, OSError) as exc:
        raise CheckpointError(str(exc)) from None
    try:
        ck = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any failure to parse means the file is unusable
        raise CheckpointError(f"checkpoint {p} is corrupt or not an atomlib checkpoint "
                              f"({type(exc).__name__}: {str(exc)[:200]})") from None
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{p} is not an atomlib SAC checkpoint (format {ck.get('format') if isinstance(ck, dict) else type(ck).__name__!r})")
    if ck.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"checkpoint {p} has version {ck.get('version')!r}; this atomlib reads version {CHECKPOINT_VERSION}")
    for key in ("config", "agent", "episodes_done"):
        if key not in ck:
            raise CheckpointError(f"checkpoint {p} lacks '{key}'")
    if "history" in ck and not (isinstance(ck["history"], dict)
                                and all(isinstance(v, list) for v in ck["history"].values())):
        raise CheckpointError(f"checkpoint {p}: 'history' must be a dict of lists, got {type(ck['history']).__name__}")
    if type(ck["episodes_done"]) is not int or ck["episodes_done"] < 0:
        raise CheckpointError(f"checkpoint {p}: 'episodes_done' must be a non-negative integer")
    return ck


def load_env_state(ck: dict[str, Any], where: str, env_module: str | None = None) -> Any:
    """The env pickled into checkpoint ``ck`` (None when it holds none), unpickled admitting only the
    classes of :data:`ENV_STATE_MODULES` and of ``env_module`` (the running env's), numpy and plain data;
    ``CheckpointError`` naming ``where`` otherwise."""
    blob = ck.get("env_pickle")
    if blob is None:
        return None
    try:
        return restricted_loads(blob, f"checkpoint {where}: env_pickle",
                                ENV_STATE_MODULES + ((env_module,) if env_module else ()))
    except UnsafeFileError as exc:
        raise CheckpointError(str(exc)) from None
