"""Torch state ↔ numpy arrays: exact in both directions, copying or sharing memory as asked."""

import pickle

import numpy as np
import pytest
import torch

from atomlib.agent.checkpoint import arrays_to_tensors, tensors_to_arrays
from atomlib.torch_state import state_to_arrays, state_to_tensors


def _state():
    g = torch.Generator().manual_seed(3)
    return {"w": torch.randn(4, 3, generator=g), "opt": {"step": 7, "moments": [torch.randn(2, generator=g),
                                                                                 (torch.arange(5), "tag")]}}


def test_round_trip_is_exact_through_nested_containers():
    s = _state()
    arrays = state_to_arrays(s)
    assert isinstance(arrays["w"], np.ndarray) and isinstance(arrays["opt"]["moments"][1], tuple)
    back = state_to_tensors(pickle.loads(pickle.dumps(arrays)))
    assert torch.equal(back["w"], s["w"]) and back["w"].dtype == s["w"].dtype
    assert torch.equal(back["opt"]["moments"][0], s["opt"]["moments"][0])
    assert torch.equal(back["opt"]["moments"][1][0], s["opt"]["moments"][1][0])
    assert back["opt"]["moments"][1][1] == "tag" and back["opt"]["step"] == 7


def test_copy_true_owns_its_memory():
    s = _state()
    arrays = state_to_arrays(s)
    s["w"][0, 0] = 99.0
    assert arrays["w"][0, 0] != 99.0
    t = state_to_tensors(arrays)
    arrays["w"][0, 1] = -99.0
    assert t["w"][0, 1] != -99.0


def test_copy_false_shares_memory_both_ways():
    s = _state()
    arrays = state_to_arrays(s, copy=False)
    s["w"][0, 0] = 99.0
    assert arrays["w"][0, 0] == 99.0
    t = state_to_tensors(arrays, copy=False)
    arrays["w"][0, 1] = -99.0
    assert t["w"][0, 1] == -99.0


@pytest.mark.parametrize("copy", [True, False])
def test_non_contiguous_arrays_become_tensors(copy):
    a = np.arange(12.0).reshape(3, 4)[:, ::2]
    t = state_to_tensors({"a": a}, copy=copy)["a"]
    assert t.tolist() == a.tolist()


def test_checkpoint_converters_are_the_sharing_ones():
    buf = {"obs": np.arange(6.0).reshape(2, 3), "size": 2, "dims": (3, 2, 2)}
    t = arrays_to_tensors(buf)
    assert isinstance(t["obs"], torch.Tensor) and t["size"] == 2 and t["dims"] == (3, 2, 2)
    buf["obs"][0, 0] = 42.0
    assert t["obs"][0, 0] == 42.0
    back = tensors_to_arrays(t)
    assert isinstance(back["obs"], np.ndarray) and back["obs"][0, 0] == 42.0
