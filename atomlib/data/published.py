"""Reader of the paper's published training data (PUBLISHED_DATA.md), converted into the episode log.

The episodes are Python dicts saved with ``numpy.save`` (pickled object arrays). Unpickling runs code, so this
reader never calls ``numpy.load(allow_pickle=True)``: it parses the ``.npy`` header itself and unpickles the
payload with :class:`RestrictedUnpickler`, which admits numpy arrays/scalars/dtypes and plain Python
containers and scalars only, and refuses anything else naming it. It reads only from a folder the user names.

Action units of that data: a ∈ [−1, 1]⁶; tip start = a[0:2]·0.4 nm, tip end = a[2:4]·2 nm (relative to the
adatom), bias = a[4]·15 mV, conductance = a[5]·6 µA/V (current = a[5]·6000 pA/mV·bias).
"""

from __future__ import annotations

import io
import pickle
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from atomlib.data.schema import row_from_step
from atomlib.lattice import A_AG111_NM, success_threshold_nm

__all__ = [
    "ConversionReport",
    "PublishedDataError",
    "RestrictedUnpickler",
    "convert_published",
    "episode_to_rows",
    "find_episode_files",
    "load_episode_file",
]

_EPISODE_RE = re.compile(r"^(\d{5})\.npy$")

# (module, name) pairs a numpy.save'd dict of arrays and scalars needs, under numpy 1.x and 2.x names.
_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("builtins", "dict"), ("builtins", "list"), ("builtins", "tuple"), ("builtins", "set"),
    ("builtins", "frozenset"), ("builtins", "int"), ("builtins", "float"), ("builtins", "bool"),
    ("builtins", "str"), ("builtins", "bytes"), ("builtins", "complex"), ("builtins", "bytearray"),
    ("collections", "OrderedDict"),
}
# numpy scalar types are reached as dtype classes (numpy.float64, ...), allowed by name below.
_NUMPY_SCALARS = {"float16", "float32", "float64", "longdouble", "int8", "int16", "int32", "int64", "uint8",
                  "uint16", "uint32", "uint64", "bool_", "complex64", "complex128", "str_", "bytes_"}


class PublishedDataError(ValueError):
    """A published-data file could not be read safely or does not have the documented layout."""


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that admits only numpy arrays/scalars/dtypes and plain containers and scalars."""

    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED or (module == "numpy" and name in _NUMPY_SCALARS):
            return super().find_class(module, name)
        raise PublishedDataError(
            f"refusing to unpickle {module}.{name}: only numpy arrays and plain Python containers/scalars are allowed"
        )


def load_episode_file(path: str | Path) -> dict[str, Any]:
    """Read one ``NNNNN.npy`` episode safely; raises :class:`PublishedDataError` naming the file and the problem."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            try:
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    _shape, _fortran, dtype = np.lib.format.read_array_header_1_0(f)
                else:
                    _shape, _fortran, dtype = np.lib.format.read_array_header_2_0(f)
            except (ValueError, EOFError, SyntaxError) as exc:
                raise PublishedDataError(f"{p}: not a valid .npy file ({exc})") from None
            if dtype != np.dtype(object):
                raise PublishedDataError(f"{p}: expected a pickled episode dict (object array), got dtype {dtype}")
            try:
                obj = RestrictedUnpickler(io.BytesIO(f.read())).load()
            except PublishedDataError as exc:
                raise PublishedDataError(f"{p}: {exc}") from None
            except (EOFError, pickle.UnpicklingError, ValueError, TypeError, AttributeError, IndexError) as exc:
                raise PublishedDataError(f"{p}: truncated or corrupt pickle ({type(exc).__name__}: {exc})") from None
    except OSError as exc:
        raise PublishedDataError(f"{p}: cannot read ({exc})") from None
    if isinstance(obj, np.ndarray) and obj.dtype == object and obj.size == 1:
        obj = obj.reshape(()).item()
    if not isinstance(obj, dict):
        raise PublishedDataError(f"{p}: expected an episode dict, got {type(obj).__name__}")
    for key in ("episode_start_info", "transitions"):
        if key not in obj:
            raise PublishedDataError(f"{p}: episode dict lacks {key!r} (has {sorted(obj)})")
    return obj


def find_episode_files(folder: str | Path) -> list[tuple[int, Path]]:
    """``(episode, path)`` for every ``NNNNN.npy`` in ``folder`` or ``folder/training_data``, sorted."""
    root = Path(folder)
    if not root.is_dir():
        raise PublishedDataError(f"published data folder {root} does not exist")
    base = root / "training_data" if (root / "training_data").is_dir() else root
    out = []
    for p in base.iterdir():
        m = _EPISODE_RE.match(p.name)
        if m and p.is_file():
            out.append((int(m.group(1)), p))
    return sorted(out)


def _vec(x: Any, what: str) -> np.ndarray:
    v = np.asarray(x, dtype=float).reshape(-1)
    if v.shape != (2,) or not np.all(np.isfinite(v)):
        raise PublishedDataError(f"{what} must be a finite 2-vector, got {x!r}")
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
        a = np.asarray(actions[t], dtype=float).reshape(-1)
        if a.shape != (6,):
            raise PublishedDataError(f"episode {episode} step {t}: action must have 6 components, got {a.shape}")
        info = infos[t]
        after = _vec(info["atom_absolute_nm"], f"episode {episode} step {t}: atom_absolute_nm")
        start_rel = _vec(info["start_nm"], f"episode {episode} step {t}: start_nm") if "start_nm" in info else a[0:2] * 0.4
        end_rel = _vec(info["end_nm"], f"episode {episode} step {t}: end_nm") if "end_nm" in info else a[2:4] * 2.0
        err = float(np.linalg.norm(after - target))
        last = t == n - 1
        success = err < threshold
        trace = np.asarray(info.get("current_series", np.zeros(0)), dtype=np.float64).reshape(-1)
        traces.append(trace)
        rows.append(row_from_step(
            "published", int(episode), t, tip="unknown", target_nm=target, atom_before_nm=atom, atom_after_nm=after,
            tip_start_nm=atom + start_rel, tip_end_nm=atom + end_rel,
            bias_mV=float(a[4] * 15.0), conductance_uA_per_V=float(a[5] * 6.0), action=a,
            reward=float(rewards[t]), success=bool(success), error_nm=err,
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
        except (PublishedDataError, KeyError, TypeError, ValueError) as exc:
            report.problems.append((str(path), str(exc)))
            continue
        report.episodes_converted += 1
        report.rows += len(rows)
    return report
