"""Several seeds of a stage: the spread of its metrics (the report's 95 % interval of the mean).

A stage runs ``seeds`` seeds, ``seed, seed + 1, …`` (:func:`seed_list`); the first draws the figures, as a
one-seed run did, the others only feed the spreads. :func:`per_seed` gathers the values of every seed into the
lists a metrics file keeps under ``per_seed`` (read by the ``seeds`` of :data:`atomlib.report.CLAIMS`). The train
stage's seeds: :mod:`atomlib.pipeline.training_seeds`.
"""

from __future__ import annotations

import functools
import operator
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["per_seed", "seed_list"]


def seed_list(seed: int, seeds: int) -> list[int]:
    """The seeds of a stage with ``seeds`` seeds from ``seed``: ``[seed, seed + 1, …]``."""
    for name, v, low in (("seed", seed, 0), ("seeds", seeds, 1)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
    return list(range(int(seed), int(seed) + int(seeds)))


def _get(record: Mapping[str, Any], dotted: str) -> Any:
    try:
        return functools.reduce(operator.getitem, dotted.split("."), record)
    except (KeyError, TypeError, IndexError):
        return None


def per_seed(records: Sequence[Mapping[str, Any]], keys: Mapping[str, str]) -> dict[str, list]:
    """``{name: [value of seed 0, seed 1, …]}`` for each ``name: dotted key`` of ``keys`` (None where a record
    lacks it, as the report skips such a seed)."""
    return {name: [_get(r, dotted) for r in records] for name, dotted in keys.items()}
