"""The ingest stage (atomlib.pipeline.ingest): labelled traces on disk, the published-data folder, the simulated
earlier experiment."""

import json

import numpy as np
import pandas as pd
import pytest

from atomlib.classifier_data import TraceDataset
from atomlib.data.published import PublishedDataError
from atomlib.pipeline import ingest as ingest_stage


def _dataset():
    rng = np.random.default_rng(0)
    traces = [rng.normal(1e-9, 1e-11, n) for n in (50, 3000, 700)]
    return TraceDataset(traces, np.array([True, False, True]), np.array([0.3, 0.0, 0.17]),
                        np.array(["tip1", "tip2", "tip1"]), np.array([2, 0, 1]), {"source": "test", "seed": 3})


def test_trace_dataset_round_trip(tmp_path):
    ds = _dataset()
    p = ingest_stage.save_trace_dataset(ds, tmp_path / "t.npz")
    back = ingest_stage.load_trace_dataset(p)
    assert [len(t) for t in back.traces] == [50, 3000, 700]
    assert all(np.array_equal(a, b) for a, b in zip(ds.traces, back.traces))
    assert back.labels.tolist() == [True, False, True] and back.tips.tolist() == ["tip1", "tip2", "tip1"]
    assert back.n_hops.tolist() == [2, 0, 1] and back.meta == {"source": "test", "seed": 3}
    assert not list(tmp_path.glob(".*tmp*"))


def test_trace_dataset_bad_files_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="run the ingest stage"):
        ingest_stage.load_trace_dataset(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    np.savez(bad, lengths=np.array([5, 5]), flat=np.zeros(7), labels=np.zeros(2, bool),
             meta=np.frombuffer(b"{}", dtype=np.uint8))
    with pytest.raises(ValueError, match="bad.npz.*sum to 10"):
        ingest_stage.load_trace_dataset(bad)


def test_published_folder_needs_episode_files(tmp_path):
    assert ingest_stage.published_folder(tmp_path) is None
    assert ingest_stage.published_folder(tmp_path / "nowhere") is None
    assert ingest_stage.published_folder(None) is None
    (tmp_path / "training_data").mkdir()
    np.save(tmp_path / "training_data" / "00001.npy", np.array({"x": 1}, dtype=object), allow_pickle=True)
    assert ingest_stage.published_folder(tmp_path) == tmp_path


def test_ingest_simulated_writes_traces_and_says_so(tmp_path):
    out = ingest_stage.ingest(tmp_path / "ingest", published_path=str(tmp_path / "raw"), n_traces=30, tips=["tip1", "tip3"],
                          seed=1, progress=False)
    assert out["source"] == "simulator" and out["n_traces"] == 30
    assert out["traces_per_tip"] == {"tip1": 15, "tip3": 15}
    assert json.loads((tmp_path / "ingest" / "ingest.json").read_text()) == out
    ds = ingest_stage.load_trace_dataset(tmp_path / "ingest" / "traces.npz")
    assert len(ds) == 30 and 0 < ds.labels.mean() < 1
    again = ingest_stage.ingest(tmp_path / "ingest", published_path=None, n_traces=30, tips=["tip1", "tip3"], seed=1,
                            progress=False)
    # the same seed gives the same data
    assert np.array_equal(ingest_stage.load_trace_dataset(tmp_path / "ingest" / "traces.npz").labels, ds.labels)
    assert again["n_traces"] == 30


def test_traces_from_log_labels_by_scanned_distance():
    log = pd.DataFrame({"atom_before_x_nm": [0.0, 0.0, 0.0, 0.0], "atom_before_y_nm": [0.0] * 4,
                        "atom_after_x_nm": [0.3, 0.05, np.nan, 0.2], "atom_after_y_nm": [0.0] * 4,
                        "tip": ["t"] * 4})
    tr = [np.full(40, 1e-9) + np.arange(40) * 1e-12, np.full(40, 1e-9) + np.arange(40) * 1e-12, np.ones(40), None]
    ds = ingest_stage.traces_from_log(log, tr)
    assert ds.labels.tolist() == [True, False]  # NaN position and missing trace left out
    assert ds.distances_nm.tolist() == pytest.approx([0.3, 0.05])


def test_a_published_folder_of_only_bad_files_is_an_error_not_an_empty_dataset(tmp_path):
    raw = tmp_path / "raw" / "training_data"
    raw.mkdir(parents=True)
    (raw / "00000.npy").write_bytes(b"not a numpy file")
    with pytest.raises(PublishedDataError, match="none of its 1 episode files could be converted.*00000.npy"):
        ingest_stage.ingest(tmp_path / "ingest", published_path=str(tmp_path / "raw"), progress=False)
