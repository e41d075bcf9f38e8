"""The classifier stage (notebooks/02_classifier.ipynb) on the published dataset: with the paper's traces in
data/raw (published format, written here), the ingest stage labels them and the classifier stage trains and
tests on them, not on the simulator's."""

import json

import numpy as np

from atomlib.classifier import MovementClassifier
from atomlib.pipeline.ingest import ingest, load_trace_dataset
from tests.notebook_cells import run_notebook_code
from tests.published_writer import write_published


def test_classifier_stage_trains_on_the_published_traces(tmp_path, monkeypatch):
    flags = write_published(tmp_path / "data" / "raw", n_episodes=10, n_steps=4, seed=7)
    summary = ingest(tmp_path / "data" / "ingest", published_path=str(tmp_path / "data" / "raw"), progress=False)
    assert summary["source"] == "published"
    np.testing.assert_array_equal(load_trace_dataset(tmp_path / "data" / "ingest" / "traces.npz").labels, flags)
    monkeypatch.chdir(tmp_path)
    run_notebook_code("02_classifier", {"budget": "ci", "ci_scale": 0.01, "epochs": 1})
    m = json.loads((tmp_path / "metrics" / "classifier.json").read_text())
    assert m["source"] == "published" and m["n_traces"] == len(flags) == 40
    assert m["held_out"]["n"] == 4 and "per_tip" not in m  # the breakdown is a data file, not a metric
    per_tip = json.loads((tmp_path / "data" / "classifier" / "per_tip.json").read_text())
    assert set(per_tip) == {"unknown"}  # the published data names no tip
    # the saved classifier was trained on the 36 published traces of the training split (one epoch)
    assert MovementClassifier.load(tmp_path / "data" / "classifier" / "classifier.pt").n_trained == 36
    assert (tmp_path / "figures" / "figS3_current_traces.png").stat().st_size > 1000
