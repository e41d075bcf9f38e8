"""Bad trace files get a clear error naming the file and the record: NaNs, zero length, mismatched labels."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from atomlib.classifier_data import TraceDataset
from atomlib.data.store import EpisodeLog, read_trace_file
from atomlib.pipeline.ingest import load_trace_dataset, save_trace_dataset


def _npz(path, **arrays):
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    path.write_bytes(buf.getvalue())
    return path


def test_episode_trace_file_with_nan_names_file_and_step(tmp_path):
    p = _npz(tmp_path / "ep-00000003.npz", s0=np.ones(10), s4=np.r_[np.ones(5), np.nan, 1.0])
    with pytest.raises(ValueError, match=r"ep-00000003\.npz.*step 4.*non-finite.*sample 5"):
        read_trace_file(p)


def test_episode_trace_file_with_an_empty_trace_names_file_and_step(tmp_path):
    p = _npz(tmp_path / "ep-00000001.npz", s0=np.ones(10), s2=np.zeros(0))
    with pytest.raises(ValueError, match=r"ep-00000001\.npz.*step 2.*zero length"):
        read_trace_file(p)


def test_the_log_does_not_store_an_empty_trace(tmp_path):
    log = EpisodeLog(tmp_path / "log", durable=False)
    rows = [_row(0, s) for s in range(2)]
    log.append_episode(rows, [np.ones(50) * 1e-9, np.zeros(0)])  # e.g. a drag the driver skipped
    assert set(log.traces(0)) == {0}
    assert log.read()["trace_samples"].tolist() == [50, 0]


def _row(episode, step):
    return {"source": "sim", "episode": episode, "step": step, "tip": "tip1", "target_x_nm": 1.0,
            "target_y_nm": 0.5, "atom_before_x_nm": 0.0, "atom_before_y_nm": 0.0, "atom_after_x_nm": 0.9,
            "atom_after_y_nm": 0.4, "tip_start_x_nm": 0.0, "tip_start_y_nm": 0.0, "tip_end_x_nm": 1.1,
            "tip_end_y_nm": 0.55, "bias_mV": 15.0, "conductance_uA_per_V": 6.0, "reward": 0.5,
            "success": step == 1, "error_nm": 0.1, "terminated": step == 1, "truncated": False, "scanned": True}


def _labelled(tmp_path, **override):
    ds = TraceDataset([np.linspace(1, 2, 40) * 1e-9, np.linspace(2, 1, 50) * 1e-9], np.array([True, False]),
                      np.array([0.3, 0.0]), np.array(["tip1", "tip2"]), np.array([2, 0]), {"source": "test"})
    p = save_trace_dataset(ds, tmp_path / "traces.npz")
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(override)
    return _npz(p, **arrays)


def test_labelled_file_round_trips(tmp_path):
    ds = load_trace_dataset(_labelled(tmp_path))
    assert len(ds) == 2 and ds.labels.tolist() == [True, False]


@pytest.mark.parametrize("override, match", [
    ({"labels": np.array([True, False, True])}, r"labels has 3 entries for 2 traces"),
    ({"tips": np.array(["tip1"])}, r"tips has 1 entries for 2 traces"),
    ({"flat": np.r_[np.ones(40), np.nan, np.ones(49)]}, r"record 1 has 1 non-finite samples.*sample 0"),
    ({"lengths": np.array([90, 0]), "flat": np.ones(90)}, r"record 1 has a zero-length trace"),
])
def test_bad_labelled_file_names_file_and_record(tmp_path, override, match):
    p = _labelled(tmp_path, **override)
    with pytest.raises(ValueError, match=match) as exc:
        load_trace_dataset(p)
    assert str(p) in str(exc.value)


def test_meta_is_still_read(tmp_path):
    p = _labelled(tmp_path, meta=np.frombuffer(json.dumps({"source": "x"}).encode(), dtype=np.uint8))
    assert load_trace_dataset(p).meta == {"source": "x"}
