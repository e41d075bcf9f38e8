"""The ingest stage: the published dataset converted into the episode log, or a simulated "earlier experiment";
labelled current traces on disk for the classifier stage."""

from __future__ import annotations

import io
import json
import math
import os
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from atomlib.classifier_data import TraceDataset, simulate_labelled_traces
from atomlib.data.published import PublishedDataError, convert_published, find_episode_files
from atomlib.data.safeload import UnsafeFileError, read_regular_file
from atomlib.data.store import EpisodeLog, atomic_write_bytes, write_json
from atomlib.pipeline.outputs import fresh_dir
from atomlib.traces import validate_trace

LABELLED_TRACES_MAX_BYTES = 2 * 2**30
"""Largest labelled-trace file read, on disk and decompressed (10 000 traces of the paper's scale are ~0.2 GB)."""
SUMMARY_MAX_BYTES = 2**20
"""Largest ingest summary (``ingest.json``) read."""

__all__ = ["ingest", "load_trace_dataset", "published_folder", "read_ingest", "save_trace_dataset", "traces_from_log"]


# -- labelled current traces on disk ------------------------------------------------------------------------
def save_trace_dataset(ds, path: str | os.PathLike) -> Path:
    """Write a :class:`~atomlib.classifier_data.TraceDataset` as one compressed ``.npz`` (atomically)."""
    lengths = np.array([len(t) for t in ds.traces], dtype=np.int64)
    flat = np.concatenate([np.asarray(t, dtype=np.float64) for t in ds.traces]) if len(ds) else np.zeros(0)
    arrays = {"lengths": lengths, "flat": flat, "labels": np.asarray(ds.labels, dtype=bool),
              "meta": np.frombuffer(json.dumps(ds.meta, default=str).encode(), dtype=np.uint8)}
    for name in ("distances_nm", "tips", "n_hops"):
        v = getattr(ds, name)
        if v is not None:
            arrays[name] = np.asarray(v).astype(str) if name == "tips" else np.asarray(v)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    p = Path(path)
    atomic_write_bytes(p, buf.getvalue(), durable=False)
    return p


def _check_records(traces, labels, optional) -> None:
    """ValueError naming the first bad record of a labelled-trace file: one label (and distance, tip, hop count)
    per trace, no empty trace, no NaN or inf sample."""
    n = len(traces)
    for name, v in (("labels", labels), *optional.items()):
        if v is not None and len(v) != n:
            raise ValueError(f"{name} has {len(v)} entries for {n} traces (one per trace needed)")
    for i, tr in enumerate(traces):
        if len(tr) == 0:
            raise ValueError(f"record {i} has a zero-length trace")
        bad = ~np.isfinite(tr)
        if bad.any():
            raise ValueError(f"record {i} has {int(bad.sum())} non-finite samples (NaN or inf), "
                             f"first at sample {int(np.argmax(bad))}")


def load_trace_dataset(path: str | os.PathLike):
    """Read a file written by :func:`save_trace_dataset`; ``ValueError`` naming the file when it is not one."""

    p = Path(path)
    try:
        data = read_regular_file(p, LABELLED_TRACES_MAX_BYTES, "labelled-trace file")
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            if sum(i.file_size for i in zf.infolist()) > LABELLED_TRACES_MAX_BYTES:
                raise ValueError(f"decompresses to more than {LABELLED_TRACES_MAX_BYTES} bytes")
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            lengths, flat = z["lengths"], z["flat"]
            if lengths.sum() != len(flat):
                raise ValueError(f"lengths sum to {int(lengths.sum())} samples, the file holds {len(flat)}")
            traces = np.split(flat, np.cumsum(lengths)[:-1]) if len(lengths) else []
            opt = {k: (z[k] if k in z.files else None) for k in ("distances_nm", "tips", "n_hops")}
            meta = json.loads(bytes(z["meta"]).decode())
            labels = z["labels"]
            _check_records(traces, labels, opt)
    except FileNotFoundError:
        raise FileNotFoundError(f"no labelled traces at {p} (run the ingest stage first)") from None
    except UnsafeFileError:
        raise
    except (KeyError, ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(f"{p} is not a labelled-trace file: {str(exc)[:300]}") from None
    return TraceDataset(list(traces), labels, opt["distances_nm"], opt["tips"], opt["n_hops"], meta)


# -- ingest -------------------------------------------------------------------------------------------------
def published_folder(path: str | os.PathLike | None) -> Path | None:
    """``path`` when it holds the published dataset's episode files (``training_data/NNNNN.npy``), else None."""

    if not path:
        return None
    p = Path(path)
    if not p.is_dir():
        return None
    try:
        return p if find_episode_files(p) else None
    except PublishedDataError:
        return None


def traces_from_log(log_df, traces_by_row: Sequence[np.ndarray | None], moved_threshold_nm: float = 0.1):
    """Labelled traces from an episode log (e.g. the converted published data): every manipulation with a
    current trace and scanned positions before and after; moved when the adatom went more than
    ``moved_threshold_nm`` (the paper's 0.1 nm)."""

    before = log_df[["atom_before_x_nm", "atom_before_y_nm"]].to_numpy(float)
    after = log_df[["atom_after_x_nm", "atom_after_y_nm"]].to_numpy(float)
    d = np.linalg.norm(after - before, axis=1)
    keep, traces = [], []
    for i, tr in enumerate(traces_by_row):
        if tr is None or not np.isfinite(d[i]):
            continue
        try:
            traces.append(validate_trace(tr))
        except ValueError:
            continue
        keep.append(i)
    keep = np.asarray(keep, dtype=int)
    tips = log_df["tip"].to_numpy(str)[keep] if "tip" in log_df else None
    return TraceDataset(traces, d[keep] > moved_threshold_nm, d[keep], tips, None, {"source": "published"})


def ingest(out_dir: str | os.PathLike, *, published_path: str | None = "data/raw", n_traces: int = 10_000,
           tips: Sequence[str] = ("tip1", "tip2", "tip3"), seed: int = 0, progress: bool = True) -> dict[str, Any]:
    """The ingest stage: labelled current traces (and, from the published data, the episode log) in ``out_dir``.

    With the published dataset under ``published_path`` it is converted into the episode log
    (``out_dir/episodes``) and the traces with scans before and after become the labelled set; otherwise
    ``n_traces`` manipulations of a simulated "earlier experiment" over ``tips`` are (see
    :func:`atomlib.classifier_data.simulate_labelled_traces`). Writes ``traces.npz`` and ``ingest.json`` (the summary
    returned, whose ``source`` says which).
    """

    out = fresh_dir(out_dir)
    folder = published_folder(published_path)
    summary: dict[str, Any] = {"published_path": None if published_path is None else str(published_path)}
    if folder is not None:
        log = EpisodeLog(out / "episodes", durable=False)
        rep = convert_published(folder, log, progress=progress)
        if rep.episodes_converted == 0:
            shown = "; ".join(f"{name}: {why}" for name, why in rep.problems[:3])
            raise PublishedDataError(f"{folder}: none of its {len(rep.problems)} episode files could be converted "
                                     f"(first: {shown}); nothing was ingested")
        df = log.read()
        rows = []
        for ep in log.episodes():
            tr = log.traces(ep)
            rows.extend(tr.get(int(s)) for s in df.loc[df["episode"] == ep, "step"])
        ds = traces_from_log(df, rows)
        summary.update({"source": "published", "episodes": rep.episodes_converted, "rows": rep.rows,
                        "problems": [list(p) for p in rep.problems]})
    else:
        ds = simulate_labelled_traces(int(n_traces), tips=list(tips), seed=int(seed))
        summary.update({"source": "simulator", "tips": list(tips), "seed": int(seed)})
    save_trace_dataset(ds, out / "traces.npz")
    summary.update({"n_traces": len(ds), "moved_fraction": float(np.mean(ds.labels)) if len(ds) else math.nan})
    if ds.tips is not None:
        summary["traces_per_tip"] = {str(t): int(np.sum(ds.tips == t)) for t in np.unique(ds.tips)}
    write_json(out / "ingest.json", summary, indent=2, durable=False)
    return summary


def read_ingest(ingest_dir: str | os.PathLike = "data/ingest") -> dict[str, Any]:
    """The ingest stage's summary (``ingest.json``)."""
    p = Path(ingest_dir) / "ingest.json"
    try:
        summary = json.loads(read_regular_file(p, SUMMARY_MAX_BYTES, "ingest summary").decode())
    except FileNotFoundError:
        raise FileNotFoundError(f"no {p}: run the ingest stage first (dvc repro ingest)") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p} is not an ingest summary: {str(exc)[:200]}") from None
    if not isinstance(summary, dict):
        raise ValueError(f"{p} must hold a JSON object, got {type(summary).__name__}")  # noqa: TRY004
    return summary
