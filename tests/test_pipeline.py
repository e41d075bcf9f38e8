"""The pipeline's stage helpers (atomlib.pipeline) and the stage params."""

import json

import numpy as np
import pandas as pd
import pytest
import yaml

from atomlib.classifier_data import TraceDataset
from atomlib.params import ParamsError, validate
from atomlib.pipeline import ingest as ingest_stage
from atomlib.pipeline import training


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


def test_scaled_schedule_and_segments():
    assert training.scaled_schedule("0:tip1,1000:tip2,1600:tip3", "full", 0.05) == "0:tip1,1000:tip2,1600:tip3"
    assert training.scaled_schedule("0:tip1,1000:tip2,1600:tip3", "ci", 0.05) == "0:tip1,50:tip2,80:tip3"
    # every stretch keeps the minimum length
    assert training.scaled_schedule("0:tip1,100:tip2,120:tip3", "ci", 0.01, minimum=10) == "0:tip1,10:tip2,20:tip3"
    assert training._segments([(0, "tip1"), (50, "tip2")], 80, "tip1") == [(0, 50, "tip1"), (50, 80, "tip2")]
    assert training._segments([(20, "tip2")], 30, "tip1") == [(0, 20, "tip1"), (20, 30, "tip2")]
    assert training._segments([(0, "tip1"), (50, "tip2")], 40, "tip1") == [(0, 40, "tip1")]


def test_train_continued_saves_an_agent_per_tip(tmp_path):
    from atomlib.agent import SACConfig, load_agent

    cfg = SACConfig.recommended(hidden_sizes=(16,), updates_per_step=1)
    out = training.train_continued(tmp_path / "train", tip_schedule="0:tip1,3:tip2", episodes=5, seed=0, fast=True,
                                   progress=False, config=cfg)
    assert [(s["tip"], s["start"], s["end"]) for s in out["stretches"]] == [("tip1", 0, 3), ("tip2", 3, 5)]
    _, info = load_agent(tmp_path / "train" / "agent_tip1.pt")
    assert info["episodes_done"] == 3
    assert load_agent(tmp_path / "train" / "agent_tip2.pt")[1]["episodes_done"] == 5
    assert (tmp_path / "train" / "run" / "log" / "rows").is_dir()
    res = training.evaluate_agent(tmp_path / "train" / "agent_tip2.pt", "tip2", 3, seed=0)
    assert res["episodes"] == 3


def test_tip_change_scans_pair_each_change():
    pairs = training.tip_change_scans("0:tip1,5:tip2,9:tip3", seed=0, pixels=32)
    assert [p[0] for p in pairs] == ["tip1 → tip2", "tip2 → tip3"]
    assert pairs[0][1].forward_nm.shape == (32, 32)
    assert not np.array_equal(pairs[0][1].forward_nm, pairs[0][2].forward_nm)
    assert training.tip_change_scans("0:tip1") == []


# -- the stage sections of params.yaml ------------------------------------------------------------------------
@pytest.mark.parametrize("section,key,value,match", [
    ("train", "tip_schedule", "0:tip1,10:tip9", "train.tip_schedule.*unknown tips"),
    ("train", "tip_schedule", "0:tip1,5", "train.tip_schedule.*EPISODE:TIP"),
    ("train", "scan_policy", "sometimes", "train.scan_policy='sometimes' is not one of"),
    ("ingest", "tips", "tip1,tipX", "ingest.tips='tip1,tipX' must list tips"),
    ("kagome", "agent_tip", "tip7", "kagome.agent_tip='tip7' is not one of"),
    ("classifier", "test_fraction", 0.95, r"classifier.test_fraction=0.95 is outside"),
])
def test_stage_params_are_checked(section, key, value, match):
    from pathlib import Path

    p = yaml.safe_load((Path(__file__).resolve().parents[1] / "params.yaml").read_text())
    p[section][key] = value
    with pytest.raises(ParamsError, match=match):
        validate(p)


def test_train_many_runs_side_by_side_with_the_same_results(tmp_path):
    specs = [{"tip": "tip1", "episodes": 3, "seed": 0, "out": str(tmp_path / "a")},
             {"tip": "tip1", "episodes": 3, "seed": 0, "out": str(tmp_path / "b"), "directional_weight": 1.0}]
    par = training.train_many(specs, workers=2, progress=False)
    ser = training.train_many([{**s, "out": s["out"] + "_serial"} for s in specs], workers=1, progress=False)
    strip = lambda d: {k: v for k, v in d.items() if k not in ("out", "wall_s")}
    assert [strip(s) for s in par] == [strip(s) for s in ser]
    assert all(s["episodes"] == 3 for s in par)
    from atomlib.data import read_episode_log
    ra, rb = (read_episode_log(tmp_path / x / "log")["reward"].to_numpy() for x in ("a", "b"))
    assert not np.array_equal(ra, rb)  # the directional term changed the rewards
