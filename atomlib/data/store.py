"""The episode log on disk: append-only, crash-safe, one Parquet row file and one trace file per episode.

Layout of a log folder::

    rows/ep-00000042.parquet    the episode's rows (schema: atomlib.data.schema), the file that commits it
    traces/ep-00000042.npz      its current traces, compressed, one array per step (key "s<step>"), float32 A
    superseded/<k>/...          episodes moved aside by :meth:`EpisodeLog.supersede` (kept, never read by default)

Every file is written to a temporary name in the same folder, flushed (and fsync'ed when ``durable``) and then
renamed over its final name with ``os.replace``, which is atomic: a reader or a crash sees the whole file or none
of it. The trace file is written first, the row file last, so an episode is in the log exactly when its row file
exists, and a process killed at any moment loses at most the episode in flight.
"""

from __future__ import annotations

import io
import json
import os
import re
import threading
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from atomlib.data.safeload import UnsafeFileError, read_regular_file
from atomlib.data.schema import column_names, episode_log_schema, validate_rows

__all__ = ["EpisodeLog", "atomic_write", "atomic_write_bytes", "read_episode_log", "read_trace_file", "strict_json",
           "to_jsonable", "write_json"]

_ROW_RE = re.compile(r"^ep-(\d{8})\.parquet$")


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None], durable: bool = True) -> None:
    """Write ``path`` atomically: ``write(f)`` fills a temporary file in the same folder, which is flushed,
    fsynced (``durable``) and renamed over ``path``. On any error the temporary file is removed and ``path`` keeps
    its previous content, so a reader never sees a half-written file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if durable:
        _fsync_dir(path.parent)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, durable: bool = True) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`)."""
    atomic_write(path, lambda f: f.write(data), durable)


def to_jsonable(o: Any) -> Any:
    """``json.dump`` default for what atomlib writes: numpy scalars and arrays, paths."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def strict_json(o: Any, _path: str = "", _nulls: dict[str, str] | None = None) -> Any:
    """``o`` with every NaN/±inf float replaced by null, and at the top level a ``"non_finite"`` entry saying which
    keys were and what they held, so that the output is strict JSON."""
    top = _nulls is None
    nulls: dict[str, str] = {} if top else _nulls
    if isinstance(o, (float, np.floating)) and not np.isfinite(o):
        nulls[_path or "."] = f"{float(o)} (not a finite number)"
        out: Any = None
    elif isinstance(o, dict):
        out = {k: strict_json(v, f"{_path}.{k}" if _path else str(k), nulls) for k, v in o.items()}
    elif isinstance(o, (list, tuple)):
        out = [strict_json(v, f"{_path}[{i}]", nulls) for i, v in enumerate(o)]
    elif isinstance(o, np.ndarray):
        out = strict_json(o.tolist(), _path, nulls)
    else:
        out = o
    if top and nulls and isinstance(out, dict):
        out["non_finite"] = nulls
    return out


def write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 2, sort_keys: bool = False,
               durable: bool = True) -> None:
    """Write ``obj`` as strict JSON (with a final newline) to ``path`` atomically, creating the folder. A NaN or
    ±inf becomes null and is named in a top-level ``"non_finite"`` entry (:func:`strict_json`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(strict_json(obj), indent=indent, sort_keys=sort_keys, default=to_jsonable,
                      allow_nan=False) + "\n"
    atomic_write_bytes(path, text.encode(), durable)


class EpisodeLog:
    """An episode log folder (created if missing).

    Parameters
    ----------
    root : the folder.
    durable : fsync each file and its folder before and after the rename, so that a power cut (not only a killed
        process) loses at most the episode in flight. Costs a few ms per episode on most disks.
    """

    def __init__(self, root: str | os.PathLike, *, durable: bool = True) -> None:
        self.root = Path(root)
        self.durable = bool(durable)
        self.rows_dir = self.root / "rows"
        self.traces_dir = self.root / "traces"
        self.rows_dir.mkdir(parents=True, exist_ok=True)
        self.traces_dir.mkdir(parents=True, exist_ok=True)
        # Temporary files of a killed writer are incomplete by construction: remove them.
        for d in (self.rows_dir, self.traces_dir):
            for p in d.glob(".*.tmp-*"):
                p.unlink(missing_ok=True)
        self._episodes = set(self._scan_episodes())

    @staticmethod
    def _name(episode: int) -> str:
        return f"ep-{int(episode):08d}"

    def _scan_episodes(self) -> list[int]:
        out = []
        for p in self.rows_dir.iterdir():
            m = _ROW_RE.match(p.name)
            if m:
                out.append(int(m.group(1)))
        return sorted(out)

    # -- writing ----------------------------------------------------------------------------------------
    def append_episode(self, rows: Sequence[Mapping[str, Any]], traces: Sequence[np.ndarray | None] | None = None) -> None:
        """Append one episode: its rows (one per manipulation, all with the same ``episode``) and their traces.

        ``traces[i]`` is the current trace of ``rows[i]`` (A), or None. Raises ``ValueError`` if the rows are not
        one episode, do not fit the schema, or the episode is already in the log (the log is append-only).
        """
        if not rows:
            raise ValueError("an episode needs at least one row")
        eps = {int(r["episode"]) for r in rows}
        if len(eps) != 1:
            raise ValueError(f"rows of one episode expected, got episodes {sorted(eps)}")
        episode = eps.pop()
        if episode in self._episodes:
            raise ValueError(f"episode {episode} is already in the log at {self.rows_dir}; the log is append-only")
        traces = list(traces) if traces is not None else [None] * len(rows)
        if len(traces) != len(rows):
            raise ValueError(f"{len(rows)} rows but {len(traces)} traces")
        rows = [dict(r) for r in rows]
        arrays: dict[str, np.ndarray] = {}
        for r, tr in zip(rows, traces):
            a = None if tr is None else np.asarray(tr, dtype=np.float32).reshape(-1)
            if a is None or a.size == 0:  # no trace (e.g. a drag the driver skipped): nothing stored
                r["trace_samples"] = 0
                continue
            arrays[f"s{int(r['step'])}"] = a
            r["trace_samples"] = len(a)
        table = validate_rows(rows)
        name = self._name(episode)
        if arrays:
            buf = io.BytesIO()
            np.savez_compressed(buf, **arrays)
            atomic_write_bytes(self.traces_dir / f"{name}.npz", buf.getvalue(), self.durable)
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink, compression="zstd")
        # The row file last: it is what makes the episode part of the log.
        atomic_write_bytes(self.rows_dir / f"{name}.parquet", sink.getvalue().to_pybytes(), self.durable)
        self._episodes.add(episode)

    def supersede(self, from_episode: int) -> list[int]:
        """Move episodes ≥ ``from_episode`` (rows and traces) to ``superseded/<k>/`` and return their numbers.

        A resumed run continues from its last checkpoint and repeats the episodes after it; their first record is
        kept aside (nothing is deleted) so that the log holds every episode exactly once.
        """
        moved = sorted(e for e in self._episodes if e >= from_episode)
        if not moved:
            return []
        base = self.root / "superseded"
        base.mkdir(exist_ok=True)
        k = 0
        while (base / str(k)).exists():
            k += 1
        dest = base / str(k)
        (dest / "rows").mkdir(parents=True)
        (dest / "traces").mkdir()
        for e in moved:
            name = self._name(e)
            tr = self.traces_dir / f"{name}.npz"
            # Rows first: once the row file is gone the episode is out of the log, whatever happens next.
            os.replace(self.rows_dir / f"{name}.parquet", dest / "rows" / f"{name}.parquet")
            if tr.exists():
                os.replace(tr, dest / "traces" / f"{name}.npz")
            self._episodes.discard(e)
        if self.durable:
            _fsync_dir(self.rows_dir)
        return moved

    # -- reading ----------------------------------------------------------------------------------------
    def episodes(self) -> list[int]:
        """The episode numbers in the log, sorted."""
        return sorted(self._episodes)

    def __len__(self) -> int:
        return len(self._episodes)

    def read(self, columns: Iterable[str] | None = None) -> pd.DataFrame:
        """All rows as a DataFrame sorted by (episode, step), in schema column order."""
        return read_episode_log(self.root, columns=columns)

    def traces(self, episode: int) -> dict[int, np.ndarray]:
        """The current traces of one episode, {step: trace in A}; empty when the episode stored none."""
        if int(episode) not in self._episodes:
            raise KeyError(f"episode {episode} is not in the log at {self.root}")
        p = self.traces_dir / f"{self._name(episode)}.npz"
        if not p.exists():
            return {}
        return read_trace_file(p)

    def trace(self, episode: int, step: int) -> np.ndarray:
        """The current trace of one manipulation, A; ``KeyError`` when there is none."""
        tr = self.traces(episode)
        if int(step) not in tr:
            raise KeyError(f"no current trace for episode {episode} step {step}")
        return tr[int(step)]


TRACE_FILE_MAX_BYTES = 256 * 2**20
"""Largest trace file of one episode read (bytes, on disk and decompressed alike)."""
_TRACE_KEY = re.compile(r"s([0-9]{1,6})\.npy")


def read_trace_file(path: str | os.PathLike) -> dict[int, np.ndarray]:
    """The traces of one episode's trace file, {step: trace}; ``ValueError`` naming the file when it is not a
    regular file of at most :data:`TRACE_FILE_MAX_BYTES` (decompressed too) holding finite 1-D float traces."""
    p = Path(path)
    data = read_regular_file(p, TRACE_FILE_MAX_BYTES, "trace file")
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            infos = zf.infolist()
        if sum(i.file_size for i in infos) > TRACE_FILE_MAX_BYTES:
            raise ValueError(f"decompresses to more than {TRACE_FILE_MAX_BYTES} bytes")
        bad = [i.filename[:40] for i in infos if not _TRACE_KEY.fullmatch(i.filename)]
        if bad:
            raise ValueError(f"unexpected members {bad[:5]} (expected s<step>.npy)")
        out = {}
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            for k in z.files:
                a = z[k]
                if a.ndim != 1 or a.dtype.kind != "f":
                    raise ValueError(f"trace {k} must be a 1-D float array, got shape {a.shape} dtype {a.dtype}")
                if a.size == 0:
                    raise ValueError(f"trace {k} (step {int(k[1:])}) has zero length (a step without a trace "
                                     "is left out of the file, not stored empty)")
                bad = ~np.isfinite(a)
                if bad.any():
                    raise ValueError(f"trace {k} (step {int(k[1:])}) has {int(bad.sum())} non-finite samples "
                                     f"(NaN or inf), first at sample {int(np.argmax(bad))}")
                out[int(k[1:])] = a
        return out
    except (ValueError, OSError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        if isinstance(exc, UnsafeFileError):
            raise
        raise ValueError(f"trace file {p} is unreadable: {str(exc)[:300]}") from None


def read_episode_log(root: str | os.PathLike, columns: Iterable[str] | None = None) -> pd.DataFrame:
    """Read an episode log folder into a DataFrame sorted by (episode, step).

    Raises ``FileNotFoundError`` when ``root`` holds no log, ``ValueError`` when a row file does not match the
    schema (the message names the file).
    """
    rows_dir = Path(root) / "rows"
    if not rows_dir.is_dir():
        raise FileNotFoundError(f"no episode log at {root} (expected a 'rows' folder)")
    files = sorted(str(p) for p in rows_dir.iterdir() if _ROW_RE.match(p.name))
    schema = episode_log_schema()
    cols = list(columns) if columns is not None else column_names()
    unknown = sorted(set(cols) - set(column_names()))
    if unknown:
        raise ValueError(f"unknown episode-log columns {unknown}")
    if not files:
        return schema.empty_table().select(cols).to_pandas()
    try:
        table = pads.dataset(files, schema=schema, format="parquet").to_table(columns=cols)
    except (pa.ArrowInvalid, pa.ArrowTypeError, OSError) as exc:
        bad = _first_bad_file(files, schema)
        raise ValueError(f"episode log at {root}: {bad or 'a row file'} is unreadable or off-schema: {exc}") from None
    df = table.to_pandas()
    return df.sort_values(["episode", "step"], kind="stable").reset_index(drop=True) if {"episode", "step"} <= set(cols) else df


def _first_bad_file(files: list[str], schema: pa.Schema) -> str | None:
    for f in files:
        try:
            if not pq.read_schema(f).equals(schema, check_metadata=False):
                return f
        except Exception:  # noqa: BLE001 - any failure to read marks the file
            return f
    return None

