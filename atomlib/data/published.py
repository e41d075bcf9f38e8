"""Reader of the paper's published training data (PUBLISHED_DATA.md), converted into the episode log.

The episodes are Python dicts saved with ``numpy.save`` (pickled object arrays). Unpickling runs code, so this
reader never calls ``numpy.load(allow_pickle=True)``: it parses the ``.npy`` header itself and unpickles the
payload with :func:`atomlib.data.safeload.restricted_loads`, which admits numpy arrays/scalars/dtypes of plain
dtypes and plain Python containers and scalars only, bounds nesting and size, and refuses anything else naming
it. Every value is checked on the way in (finite, in range, of the documented shape); a file that fails is
reported by name and skipped. It reads only from a folder the user names.

Action units of that data: a ∈ [−1, 1]⁶; tip start = a[0:2]·0.4 nm, tip end = a[2:4]·2 nm (relative to the
adatom), bias = a[4]·15 mV, conductance = a[5]·6 µA/V (current = a[5]·6000 pA/mV·bias).
"""

from __future__ import annotations

import io
import math
import re
import tokenize
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from atomlib.data.safeload import UnsafeFileError, read_regular_file, restricted_loads
from atomlib.data.schema import row_from_step
from atomlib.lattice import A_AG111_NM, success_threshold_nm

__all__ = [
    "EPISODE_MAX_BYTES",
    "ConversionReport",
    "PublishedDataError",
    "convert_published",
    "episode_to_rows",
    "find_episode_files",
    "load_episode_file",
]

_EPISODE_RE = re.compile(r"([0-9]{5})\.npy")
"""Episode file names: five ASCII digits (matched whole, so no trailing newline or non-ASCII digit)."""

EPISODE_MAX_BYTES = 64 * 2**20
"""Largest published episode file read (bytes); the paper's are well below 1 MiB."""
MAX_TRACE_SAMPLES = 10**6
"""Most samples in one published current trace."""
MAX_COORD_NM = 1e4
"""Largest |coordinate| accepted for a position (nm)."""
MAX_ABS_REWARD = 1e3
"""Largest |reward| accepted."""


class PublishedDataError(ValueError):
    """A published-data file could not be read safely or does not have the documented layout."""


def load_episode_file(path: str | Path) -> dict[str, Any]:
    """Read one ``NNNNN.npy`` episode safely; raises :class:`PublishedDataError` naming the file and the problem.

    Only a regular file of at most :data:`EPISODE_MAX_BYTES` is read; its payload is unpickled with
    :func:`atomlib.data.safeload.restricted_loads` (numpy arrays of plain dtypes, plain containers and scalars).
    """
    p = Path(path)
    try:
        raw = read_regular_file(p, EPISODE_MAX_BYTES, "published episode")
    except UnsafeFileError as exc:
        raise PublishedDataError(str(exc)) from None
    except OSError as exc:
        raise PublishedDataError(f"{p}: cannot read ({exc})") from None
    f = io.BytesIO(raw)
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            _shape, _fortran, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            _shape, _fortran, dtype = np.lib.format.read_array_header_2_0(f)
    except (ValueError, EOFError, SyntaxError, TypeError, OverflowError, MemoryError, RecursionError,
            tokenize.TokenError) as exc:  # numpy's fallback header parser tokenizes what it cannot read
        raise PublishedDataError(f"{p}: not a valid .npy file ({str(exc)[:200]})") from None
    if dtype != np.dtype(object):
        raise PublishedDataError(f"{p}: expected a pickled episode dict (object array), got dtype {dtype}")
    try:
        obj = restricted_loads(raw[f.tell():], str(p))
    except UnsafeFileError as exc:
        raise PublishedDataError(str(exc)) from None
    if isinstance(obj, np.ndarray) and obj.dtype == object and obj.size == 1:
        obj = obj.reshape(()).item()
    if not isinstance(obj, dict):
        raise PublishedDataError(f"{p}: expected an episode dict, got {type(obj).__name__}")
    for key in ("episode_start_info", "transitions"):
        if key not in obj:
            keys = sorted(str(k)[:40] for k in list(obj)[:20])
            raise PublishedDataError(f"{p}: episode dict lacks {key!r} (has {keys})")
    return obj


def find_episode_files(folder: str | Path) -> list[tuple[int, Path]]:
    """``(episode, path)`` for every ``NNNNN.npy`` in ``folder`` or ``folder/training_data``, sorted."""
    root = Path(folder)
    if not root.is_dir():
        raise PublishedDataError(f"published data folder {root} does not exist")
    base = root / "training_data" if (root / "training_data").is_dir() else root
    out = []
    for p in base.iterdir():
        m = _EPISODE_RE.fullmatch(p.name)
        if m:  # a FIFO, device or folder of that name is reported by load_episode_file, never opened blocking
            out.append((int(m.group(1)), p))
    return sorted(out)


def _short(x: Any) -> str:
    """A bounded description of a value for an error message (never the repr of a huge object)."""
    if isinstance(x, np.ndarray):
        return f"array of shape {x.shape} dtype {x.dtype}"
    text = repr(x) if isinstance(x, (int, float, str, bytes, bool, type(None))) else type(x).__name__
    return text if len(text) <= 80 else text[:77] + "..."


def _floats(x: Any, what: str) -> np.ndarray:
    if isinstance(x, (np.ndarray, np.generic, int, float, bool, list, tuple)) and not (
            isinstance(x, np.ndarray) and x.dtype == object and x.size > MAX_TRACE_SAMPLES):
        if isinstance(x, (complex, np.complexfloating)) or (isinstance(x, np.ndarray) and x.dtype.kind == "c") or (
                isinstance(x, (list, tuple)) and any(isinstance(e, (complex, np.complexfloating)) or (
                    isinstance(e, np.ndarray) and e.dtype.kind == "c") for e in x[:MAX_TRACE_SAMPLES])):
            raise PublishedDataError(f"{what} must be real numbers, got complex values")
        try:
            v = np.asarray(x, dtype=float)
        except (TypeError, ValueError, OverflowError) as exc:
            raise PublishedDataError(f"{what} is not numeric ({_short(x)}: {type(exc).__name__})") from None
        if v.size <= MAX_TRACE_SAMPLES:
            return v
    raise PublishedDataError(f"{what} must be numbers, got {_short(x)}")


def _vec(x: Any, what: str) -> np.ndarray:
    v = _floats(x, what).reshape(-1)
    if v.shape != (2,) or not np.all(np.isfinite(v)) or np.any(np.abs(v) > MAX_COORD_NM):
        raise PublishedDataError(f"{what} must be a finite 2-vector within ±{MAX_COORD_NM:g} nm, got {_short(x)}")
    return v


def episode_to_rows(episode: int, data: dict[str, Any], a_nm: float = A_AG111_NM) -> tuple[list[dict], list[np.ndarray]]:
    """Rows of the episode log (``atomlib.data.schema``) and the current traces of one published episode."""
    start = data["episode_start_info"]
    sinfo = start.get("info", {}) if isinstance(start, dict) else {}
    try:
        atom = _vec(sinfo["start_absolute_nm"], "episode_start_info.info.start_absolute_nm")
        target = _vec(sinfo["goal_absolute_nm"], "episode_start_info.info.goal_absolute_nm")
    except KeyError as exc:
        raise PublishedDataError(f"episode {episode}: episode_start_info.info lacks {exc}") from None
    tr = data["transitions"]
    try:
        actions, rewards, dones, infos = tr["action"], tr["reward"], tr["done"], tr["info"]
    except (KeyError, TypeError) as exc:
        raise PublishedDataError(f"episode {episode}: transitions lack {exc}") from None
    n = len(actions)
    if not (len(rewards) == len(dones) == len(infos) == n):
        raise PublishedDataError(f"episode {episode}: transitions have unequal lengths "
                                 f"(action {n}, reward {len(rewards)}, done {len(dones)}, info {len(infos)})")
    rows, traces = [], []
    threshold = success_threshold_nm(a_nm)
    for t in range(n):
        a = _floats(actions[t], f"episode {episode} step {t}: action").reshape(-1)
        if a.shape != (6,):
            raise PublishedDataError(f"episode {episode} step {t}: action must have 6 components, got {a.shape}")
        if not (np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1.0)):
            raise PublishedDataError(f"episode {episode} step {t}: action must be finite and within [-1, 1], got "
                                     f"{np.array2string(a, precision=3)}")
        r = _floats(rewards[t], f"episode {episode} step {t}: reward").reshape(-1)
        reward = float(r[0]) if r.size == 1 else math.nan
        if not (math.isfinite(reward) and abs(reward) <= MAX_ABS_REWARD):
            raise PublishedDataError(f"episode {episode} step {t}: reward must be one finite number within "
                                     f"±{MAX_ABS_REWARD:g}, got {_short(rewards[t])}")
        info = infos[t]
        if not isinstance(info, dict):
            raise PublishedDataError(f"episode {episode} step {t}: info must be a dict, got {type(info).__name__}")
        after = _vec(info["atom_absolute_nm"], f"episode {episode} step {t}: atom_absolute_nm")
        start_rel = _vec(info["start_nm"], f"episode {episode} step {t}: start_nm") if "start_nm" in info else a[0:2] * 0.4
        end_rel = _vec(info["end_nm"], f"episode {episode} step {t}: end_nm") if "end_nm" in info else a[2:4] * 2.0
        err = float(np.linalg.norm(after - target))
        last = t == n - 1
        success = err < threshold
        trace = _floats(info.get("current_series", np.zeros(0)), f"episode {episode} step {t}: current_series")
        if trace.ndim > 1 or not np.all(np.isfinite(trace)):
            raise PublishedDataError(f"episode {episode} step {t}: current_series must be a finite 1-D trace, "
                                     f"got {_short(trace) if trace.ndim > 1 else 'non-finite samples'}")
        trace = trace.astype(np.float64, copy=False).reshape(-1)
        traces.append(trace)
        rows.append(row_from_step(
            "published", int(episode), t, tip="unknown", target_nm=target, atom_before_nm=atom, atom_after_nm=after,
            tip_start_nm=atom + start_rel, tip_end_nm=atom + end_rel,
            bias_mV=float(a[4] * 15.0), conductance_uA_per_V=float(a[5] * 6.0), action=a,
            reward=reward, success=bool(success), error_nm=err,
            terminated=bool(success and (bool(dones[t]) or last)), truncated=bool(last and not success),
            # the published positions come from scans; whether a scan was skipped is not recorded
            scanned=True, n_scans=-1, trace_samples=int(trace.size)))
        atom = after
    return rows, traces


@dataclass
class ConversionReport:
    """What :func:`convert_published` did."""

    folder: str
    episodes_converted: int = 0
    rows: int = 0
    problems: list[tuple[str, str]] = field(default_factory=list)
    """(file, reason) for every file that was skipped."""


def convert_published(folder: str | Path, log, *, progress: bool = True) -> ConversionReport:
    """Convert every readable episode of the published data in ``folder`` into the episode log ``log``.

    Files that are truncated, corrupt, hold forbidden pickled objects or do not have the documented layout are
    skipped and listed in the report's ``problems``; the rest is converted. ``log`` is an
    :class:`atomlib.data.store.EpisodeLog` (episodes already in it are skipped, so a rerun resumes).
    """
    import sys

    from tqdm.auto import tqdm

    files = find_episode_files(folder)
    if not files:
        raise PublishedDataError(f"no NNNNN.npy episode files in {folder} (or its training_data/)")
    report = ConversionReport(folder=str(folder))
    have = set(log.episodes())
    for ep, path in tqdm(files, desc="ingest", file=sys.stderr, disable=not progress):
        if ep in have:
            continue
        try:
            rows, traces = episode_to_rows(ep, load_episode_file(path))
            if not rows:
                raise PublishedDataError(f"{path}: episode has no transitions")
            log.append_episode(rows, traces)
        except (PublishedDataError, KeyError, TypeError, ValueError, IndexError, AttributeError, OverflowError,
                MemoryError, RecursionError) as exc:
            # one bad file never stops the conversion of its neighbours: report it by name and go on
            msg = str(exc) if isinstance(exc, PublishedDataError) else f"{type(exc).__name__}: {str(exc)[:200]}"
            report.problems.append((str(path), msg if str(path) in msg else f"{path}: {msg}"))
            continue
        report.episodes_converted += 1
        report.rows += len(rows)
    return report
