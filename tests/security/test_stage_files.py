"""The files one stage hands the next (labelled traces, the ingest summary, the classifier) are read like any
untrusted file: regular files only (a FIFO is refused at once, never waited on), a size cap stated in the error,
damaged content named."""

import json
import os

import pytest

from atomlib import classifier as classifier_mod
from atomlib.classifier import ClassifierConfig, MovementClassifier
from atomlib.data.safeload import UnsafeFileError
from atomlib.pipeline import ingest as ingest_stage


def _fifo(path):
    os.mkfifo(path)
    return path


def test_a_fifo_in_place_of_a_stage_file_is_refused_without_waiting(tmp_path):
    with pytest.raises(UnsafeFileError, match="not a regular file"):
        ingest_stage.load_trace_dataset(_fifo(tmp_path / "traces.npz"))
    (tmp_path / "ingest").mkdir()
    _fifo(tmp_path / "ingest" / "ingest.json")
    with pytest.raises(UnsafeFileError, match="not a regular file"):
        ingest_stage.read_ingest(tmp_path / "ingest")
    with pytest.raises(UnsafeFileError, match="not a regular file"):
        MovementClassifier.load(_fifo(tmp_path / "classifier.pt"))


def test_size_caps_are_stated(tmp_path, monkeypatch):
    ds_path = tmp_path / "traces.npz"
    ingest_stage.save_trace_dataset(ingest_stage.TraceDataset([[1e-9] * 300], [True]), ds_path)
    monkeypatch.setattr(ingest_stage, "LABELLED_TRACES_MAX_BYTES", 100)
    with pytest.raises(UnsafeFileError, match="more than the 100-byte limit"):
        ingest_stage.load_trace_dataset(ds_path)
    clf_path = tmp_path / "c.pt"
    MovementClassifier(ClassifierConfig(channels=1), seed=0).save(clf_path)
    assert MovementClassifier.load(clf_path).n_trained == 0
    monkeypatch.setattr(classifier_mod, "CLASSIFIER_MAX_BYTES", 100)
    with pytest.raises(UnsafeFileError, match="more than the 100-byte limit"):
        MovementClassifier.load(clf_path)


def test_a_summary_that_is_not_an_object_is_named(tmp_path):
    (tmp_path / "ingest.json").write_text(json.dumps([1, 2]))
    with pytest.raises(ValueError, match="ingest.json must hold a JSON object"):
        ingest_stage.read_ingest(tmp_path)
    (tmp_path / "ingest.json").write_bytes(b"\xff{")
    with pytest.raises(ValueError, match="is not an ingest summary"):
        ingest_stage.read_ingest(tmp_path)
