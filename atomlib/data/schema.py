"""The episode log (DESIGN.md seam 3): one row per manipulation, whatever the source.

Training on the simulator, a session at a real microscope and the paper's published dataset are all written in
this schema, and every figure is drawn from it. Positions are in the instrument frame, nm. Quantities a source
cannot know are missing values: NaN for floats (true positions on real hardware, the classifier probability
before the classifier exists), −1 for counts, ``"unknown"`` for labels.

The current trace of each manipulation is stored beside the rows (see :mod:`atomlib.data.store`), keyed by
(``episode``, ``step``); ``trace_samples`` says how long it is (0: none).

:data:`COLUMNS` is the one definition of the schema: name, Arrow type, unit and meaning.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

__all__ = ["COLUMNS", "SCHEMA_VERSION", "Column", "column_names", "episode_log_schema", "make_row", "row_from_step",
           "validate_rows"]

SCHEMA_VERSION = 1


@dataclass(frozen=True)
class Column:
    """One column of the episode log."""

    name: str
    """Column name; physical units are in the name (``_nm``, ``_mV``, ``_uA_per_V``, ``_s``)."""
    type: pa.DataType
    """Arrow type in the Parquet files."""
    missing: Any
    """The value written when the source cannot know it (``None``: the column is required)."""
    doc: str
    """Meaning and unit."""


def _f(name: str, doc: str, missing: Any = None) -> Column:
    return Column(name, pa.float64(), missing, doc)


COLUMNS: tuple[Column, ...] = (
    Column("source", pa.string(), None, "Where the row comes from: 'sim', 'createc', 'nanonis', 'published', ..."),
    Column("episode", pa.int64(), None, "Episode number, from 0, unique within a log."),
    Column("step", pa.int64(), None, "Manipulation number within the episode, from 0."),
    Column("tip", pa.string(), "unknown", "Tip condition label (simulator: the preset's name)."),
    _f("target_x_nm", "Target position x, nm."),
    _f("target_y_nm", "Target position y, nm."),
    _f("atom_before_x_nm", "Adatom position x seen before the manipulation, nm."),
    _f("atom_before_y_nm", "Adatom position y seen before the manipulation, nm."),
    _f("atom_after_x_nm", "Adatom position x seen after the manipulation, nm."),
    _f("atom_after_y_nm", "Adatom position y seen after the manipulation, nm."),
    _f("true_atom_before_x_nm", "True adatom position x before (simulator only; NaN elsewhere), nm.", math.nan),
    _f("true_atom_before_y_nm", "True adatom position y before (simulator only), nm.", math.nan),
    _f("true_atom_after_x_nm", "True adatom position x after (simulator only), nm.", math.nan),
    _f("true_atom_after_y_nm", "True adatom position y after (simulator only), nm.", math.nan),
    _f("tip_start_x_nm", "Tip start x of the manipulation, nm."),
    _f("tip_start_y_nm", "Tip start y, nm."),
    _f("tip_end_x_nm", "Tip end x, nm."),
    _f("tip_end_y_nm", "Tip end y, nm."),
    _f("bias_mV", "Manipulation bias, mV."),
    _f("conductance_uA_per_V", "Manipulation tunnelling conductance (current / bias), µA/V."),
    *(_f(f"action_{i}", f"Normalised action component {i} in [-1, 1] (NaN when not from an agent).", math.nan)
      for i in range(6)),
    _f("reward", "Reward of the step (Eq. 1; −2 when the adatom was lost)."),
    Column("success", pa.bool_(), None, "The episode succeeded with this step (error < a/√3)."),
    _f("error_nm", "Distance adatom–target seen after the step, nm."),
    _f("true_error_nm", "True distance adatom–target after the step (simulator only), nm.", math.nan),
    Column("terminated", pa.bool_(), None, "The episode ended with this step in success."),
    Column("truncated", pa.bool_(), None, "The episode ended with this step without success (step limit, lost)."),
    Column("adatom_lost", pa.bool_(), False, "The adatom could not be found after the step."),
    Column("scanned", pa.bool_(), None, "A scan was taken after the manipulation."),
    Column("n_scans", pa.int64(), -1, "Scans taken after the manipulation (−1: unknown)."),
    _f("classifier_prob", "Atom-movement classifier's probability that the adatom moved (NaN: no classifier).", math.nan),
    Column("true_n_hops", pa.int64(), -1, "Hops the adatom made (simulator only; −1 elsewhere)."),
    Column("trace_samples", pa.int64(), 0, "Samples of the current trace stored beside the rows (0: none)."),
    _f("timestamp_s", "Wall-clock time the row was recorded, Unix seconds (SOURCE_DATE_EPOCH where set: "
                     "see wall_clock_s).", math.nan),
)

_BY_NAME = {c.name: c for c in COLUMNS}


def wall_clock_s() -> float:
    """Now, in Unix seconds, for a log row's ``timestamp_s``; ``SOURCE_DATE_EPOCH`` instead where it is set.

    That variable is the reproducible-builds convention for "the time these outputs are of" (matplotlib reads
    it for PDF dates too). The pipeline's stages set it (:func:`atomlib.stage.run_stage`), so a stage's run
    folders are the same files for the same code and seeds and their hashes in dvc.lock do not move from run
    to run; at the microscope it is unset and each row carries the time it was recorded.
    """
    if not clock_is_fixed():
        return time.time()
    fixed = os.environ["SOURCE_DATE_EPOCH"]
    try:
        return float(int(fixed))
    except ValueError:
        raise ValueError(f"SOURCE_DATE_EPOCH={fixed!r}: must be an integer (Unix seconds)") from None


def clock_is_fixed() -> bool:
    """Whether ``SOURCE_DATE_EPOCH`` is set (as the pipeline's stages set it): outputs should then hold no
    clock reading at all, neither times of day nor durations, so the same code and seeds write the same files."""
    return bool(os.environ.get("SOURCE_DATE_EPOCH"))


def column_names() -> list[str]:
    """The column names in schema order."""
    return [c.name for c in COLUMNS]


def episode_log_schema() -> pa.Schema:
    """The Arrow schema of the episode log's row files (with the schema version in its metadata)."""
    return pa.schema([pa.field(c.name, c.type, nullable=False) for c in COLUMNS],
                     metadata={"atomlib.episode_log.version": str(SCHEMA_VERSION)})


def make_row(values: Mapping[str, Any]) -> dict[str, Any]:
    """A complete row from ``values``: missing optional columns get their missing value; unknown or missing
    required columns raise ``ValueError`` naming them."""
    unknown = sorted(set(values) - set(_BY_NAME))
    if unknown:
        raise ValueError(f"unknown episode-log columns {unknown}; allowed: {column_names()}")
    row: dict[str, Any] = {}
    absent = []
    for c in COLUMNS:
        if c.name in values and values[c.name] is not None:
            v = values[c.name]
        elif c.missing is not None:
            v = c.missing
        else:
            absent.append(c.name)
            continue
        if pa.types.is_floating(c.type):
            v = float(v)
        elif pa.types.is_integer(c.type):
            v = int(v)
        elif pa.types.is_boolean(c.type):
            v = bool(v)
        else:
            v = str(v)
        row[c.name] = v
    if absent:
        raise ValueError(f"episode-log row lacks required columns {absent}")
    return row


def _xy(v: Any) -> tuple[float, float]:
    if v is None:
        return math.nan, math.nan
    a = np.asarray(v, dtype=float).reshape(2)
    return float(a[0]), float(a[1])


def row_from_step(source: str, episode: int, step: int, *, target_nm: Any, atom_before_nm: Any, atom_after_nm: Any,
                  tip_start_nm: Any, tip_end_nm: Any, bias_mV: float, conductance_uA_per_V: float, reward: float,
                  success: bool, error_nm: float, terminated: bool, truncated: bool, action: Any = None,
                  tip: str | None = None, true_atom_before_nm: Any = None, true_atom_after_nm: Any = None,
                  true_error_nm: float | None = None, adatom_lost: bool | None = None, scanned: bool | None = None,
                  n_scans: int | None = None, classifier_prob: float | None = None, true_n_hops: int | None = None,
                  trace_samples: int | None = None, timestamp_s: float | None = None) -> dict[str, Any]:
    """One manipulation as an episode-log row (the columns' names, units and meaning are in :data:`COLUMNS`).

    Positions are ``(x, y)`` pairs in the instrument frame, nm, split here into the ``_x_nm``/``_y_nm`` columns
    (None: NaN, unknown); ``action`` is the normalised 6-D action (columns ``action_0`` … ``action_5``). An
    optional argument left None is left out of the row, so the log writes its missing value
    (:func:`make_row`); the trace's length (``trace_samples``) is set by the log when it stores the trace.
    """
    tx, ty = _xy(target_nm)
    bx, by = _xy(atom_before_nm)
    ax, ay = _xy(atom_after_nm)
    sx, sy = _xy(tip_start_nm)
    ex, ey = _xy(tip_end_nm)
    row: dict[str, Any] = {
        "source": source, "episode": episode, "step": step, "tip": tip,
        "target_x_nm": tx, "target_y_nm": ty, "atom_before_x_nm": bx, "atom_before_y_nm": by,
        "atom_after_x_nm": ax, "atom_after_y_nm": ay,
        "tip_start_x_nm": sx, "tip_start_y_nm": sy, "tip_end_x_nm": ex, "tip_end_y_nm": ey,
        "bias_mV": bias_mV, "conductance_uA_per_V": conductance_uA_per_V,
        "reward": reward, "success": success, "error_nm": error_nm, "true_error_nm": true_error_nm,
        "terminated": terminated, "truncated": truncated, "adatom_lost": adatom_lost, "scanned": scanned,
        "n_scans": n_scans, "classifier_prob": classifier_prob, "true_n_hops": true_n_hops,
        "trace_samples": trace_samples, "timestamp_s": timestamp_s,
    }
    if true_atom_before_nm is not None or true_atom_after_nm is not None:
        row["true_atom_before_x_nm"], row["true_atom_before_y_nm"] = _xy(true_atom_before_nm)
        row["true_atom_after_x_nm"], row["true_atom_after_y_nm"] = _xy(true_atom_after_nm)
    if action is not None:
        row.update({f"action_{i}": float(v) for i, v in enumerate(np.asarray(action, float).reshape(6))})
    return {k: v for k, v in row.items() if v is not None}


def validate_rows(rows: Iterable[Mapping[str, Any]]) -> pa.Table:
    """Check rows against the schema and return them as an Arrow table (raises ``ValueError`` on a mismatch)."""
    rows = [make_row(r) for r in rows]
    if not rows:
        return episode_log_schema().empty_table()
    ep = {r["episode"] for r in rows}
    steps = [(r["episode"], r["step"]) for r in rows]
    if len(set(steps)) != len(steps):
        raise ValueError(f"duplicate (episode, step) rows in episodes {sorted(ep)}")
    if any(r["step"] < 0 or r["episode"] < 0 for r in rows):
        raise ValueError("episode and step must be >= 0")
    cols = {c.name: [r[c.name] for r in rows] for c in COLUMNS}
    return pa.Table.from_pydict(cols, schema=episode_log_schema())

