"""Torch state as numpy arrays, for pickles that come out byte for byte the same.

A pickled torch tensor carries a storage key that differs from one process to the next, so two identical runs
would write different bytes wherever a network is pickled (a checkpoint's env holds the scan policy's
classifier). Numpy arrays pickle by value, and unpickling them needs no torch class, so
:func:`atomlib.data.safeload.restricted_loads` can read them back. The conversion is exact (same dtype, same
bits).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = ["state_to_arrays", "state_to_tensors"]


def state_to_arrays(state: Any) -> Any:
    """A state dict (nested dicts, lists, tuples) with every tensor replaced by a numpy copy of it."""
    if isinstance(state, torch.Tensor):
        return state.detach().cpu().numpy().copy()
    if isinstance(state, dict):
        return {k: state_to_arrays(v) for k, v in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(state_to_arrays(v) for v in state)
    return state


def state_to_tensors(state: Any) -> Any:
    """Inverse of :func:`state_to_arrays`: every numpy array back to a tensor (its own memory)."""
    if isinstance(state, np.ndarray):
        return torch.from_numpy(state.copy())
    if isinstance(state, dict):
        return {k: state_to_tensors(v) for k, v in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(state_to_tensors(v) for v in state)
    return state
