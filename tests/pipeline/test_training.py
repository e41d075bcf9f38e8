"""The train stage and the runs later stages make (atomlib.pipeline.training)."""

import numpy as np

from atomlib.pipeline import training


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


_TRAIN_STAGE = """
import sys
from atomlib.agent import SACConfig
from atomlib.pipeline import training
training.train_continued(sys.argv[1], tip_schedule="0:tip1,2:tip2", episodes=3, seed=0, classifier_path=sys.argv[2],
                         fast=True, progress=False, config=SACConfig.recommended(hidden_sizes=(16,), updates_per_step=1))
"""


def test_two_processes_running_the_train_stage_write_the_same_bytes(tmp_path):
    # what dvc.lock hashes: the run summary (no wall times), the agents, the run folder with its checkpoint,
    # whose env holds the scan policy's classifier
    import hashlib
    import json
    import os
    import subprocess
    import sys

    from atomlib.classifier import ClassifierConfig, MovementClassifier

    clf = MovementClassifier(ClassifierConfig(channels=4), seed=0).save(tmp_path / "clf.pt")
    env = {**os.environ, "SOURCE_DATE_EPOCH": "0"}  # as the pipeline's stages run: no clock in the episode log

    def digests(out):  # two checkouts in different places: the stage's more seeds run with absolute paths
        subprocess.run([sys.executable, "-c", _TRAIN_STAGE, str(out), str(clf)], check=True, env=env,
                       capture_output=True)
        return {str(p.relative_to(out)): hashlib.md5(p.read_bytes()).hexdigest()
                for p in sorted(out.rglob("*")) if p.is_file()}

    first, second = digests(tmp_path / "one" / "train"), digests(tmp_path / "two" / "train")
    assert "run/checkpoint.pt" in first and "agent_tip2.pt" in first
    assert first == second
    summary = json.loads((tmp_path / "one" / "train" / "train.json").read_text())
    assert summary["out"] == "run"
    assert [s["tip"] for s in summary["stretches"]] == ["tip1", "tip2"]
    assert "wall_s" not in json.dumps(summary)
