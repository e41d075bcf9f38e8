"""Torch state as numpy arrays, for pickles that come out byte for byte the same.

A pickled torch tensor carries a storage key that differs from one process to the next, so two identical runs
would write different bytes wherever a network is pickled (a checkpoint's env holds the scan policy's
classifier). Numpy arrays pickle by value, and unpickling them needs no torch class, so
:func:`atomlib.data.safeload.restricted_loads` can read them back. The conversion is exact (same dtype, same
bits).

``copy=False`` shares memory instead (``Tensor.numpy`` / ``torch.from_numpy``): the checkpoint uses it for the
replay buffer, whose arrays are large and are copied once more when the buffer loads them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = ["state_to_arrays", "state_to_tensors"]


def state_to_arrays(state: Any, copy: bool = True) -> Any:
    """A state dict (nested dicts, lists, tuples) with every tensor replaced by a numpy array of it: a copy,
    or with ``copy=False`` a view of the tensor's memory (CPU tensors only)."""
    if isinstance(state, torch.Tensor):
        arr = state.detach().cpu().numpy()
        return arr.copy() if copy else arr
    if isinstance(state, dict):
        return {k: state_to_arrays(v, copy) for k, v in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(state_to_arrays(v, copy) for v in state)
    return state


def state_to_tensors(state: Any, copy: bool = True) -> Any:
    """Inverse of :func:`state_to_arrays`: every numpy array back to a tensor, with its own memory, or with
    ``copy=False`` sharing the array's (a non-contiguous array is made contiguous first)."""
    if isinstance(state, np.ndarray):
        return torch.from_numpy(state.copy() if copy else np.ascontiguousarray(state))
    if isinstance(state, dict):
        return {k: state_to_tensors(v, copy) for k, v in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(state_to_tensors(v, copy) for v in state)
    return state
