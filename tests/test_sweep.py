"""atomlib.sweep and `python -m atomlib sweep`: a grid of training runs, each a normal run folder."""

import json

import pytest

from atomlib.agent.train import load_agent
from atomlib.cli import main
from atomlib.sweep import SWEEP_FILE, Trial, grid, run_sweep

SMALL = {"episodes": 3, "overrides": {"hidden_sizes": [8, 8]}}


def test_grid_spans_trial_and_config_fields():
    trials = grid(SMALL, tip=["tip1", "prior:3"], seed=[0, 1], learning_rate=[1e-3, 3e-4])
    assert len(trials) == 8
    t = trials[-1]
    assert (t.tip, t.seed, t.episodes) == ("prior:3", 1, 3)
    assert t.overrides == {"hidden_sizes": [8, 8], "learning_rate": 3e-4}
    assert t.name == "tip=prior:3,seed=1,learning_rate=0.0003"
    assert t.sac_config().learning_rate == 3e-4 and t.sac_config().hidden_sizes == (8, 8)
    assert grid(None, hidden_sizes=[[16, 16]])[0].name == "hidden_sizes=16+16"


@pytest.mark.parametrize("kw, match", [
    ({"name": "../x"}, "trial name"), ({"name": "a", "tip": "prior:-1"}, "prior:K"),
    ({"name": "a", "episodes": 0}, "episodes"), ({"name": "a", "overrides": {"lr": 1}}, "unknown SACConfig"),
    ({"name": "a", "config": "best"}, "config"),
])
def test_bad_trials_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        Trial(**kw)


def test_bad_sweeps_are_refused(tmp_path):
    with pytest.raises(ValueError, match="backend"):
        run_sweep([Trial("a", **SMALL)], tmp_path, backend="dask")
    with pytest.raises(ValueError, match="differ"):
        run_sweep([Trial("a", **SMALL), Trial("a", **SMALL)], tmp_path, backend="sequential")
    with pytest.raises(ValueError, match="axis"):
        grid(SMALL, tip="tip1")


def test_sequential_sweep_writes_run_folders_and_a_summary(tmp_path):
    trials = grid(SMALL, tip=["tip2", "prior:4"], seed=[1])
    res = run_sweep(trials, tmp_path, backend="sequential", durable=False)
    saved = json.loads((tmp_path / SWEEP_FILE).read_text())
    assert saved["backend"] == "sequential" and len(saved["trials"]) == 2
    for t, row in zip(trials, res["trials"], strict=True):
        run = tmp_path / t.name
        assert (run / "checkpoint.pt").is_file() and (run / "run.json").is_file()
        _, info = load_agent(run)
        assert info["episodes_done"] == 3 and row["trial"]["name"] == t.name and row["tip"] == t.tip
    # a second sweep into the same folder resumes: nothing is trained again
    again = run_sweep(trials, tmp_path, backend="sequential", durable=False)
    assert [r["episodes_this_run"] for r in again["trials"]] == [0, 0]


def test_cli_sweep(tmp_path, capsys):
    args = ["sweep", "--out", str(tmp_path), "--tips", "tip2", "--seeds", "0,1", "--episodes", "2",
            "--grid", "hidden_sizes=[[8,8]]", "--backend", "sequential", "--no-fsync"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert [t["trial"]["name"] for t in out["trials"]] == ["tip=tip2,seed=0,hidden_sizes=8+8",
                                                         "tip=tip2,seed=1,hidden_sizes=8+8"]
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "--out", str(tmp_path), "--episodes", "2", "--grid", "learning_rate=0.1"])
    assert exc.value.code == 2 and "FIELD=[JSON values]" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["sweep", "--out", str(tmp_path), "--episodes", "2", "--tips", "tip1,prior:x"])
    assert "prior:K" in capsys.readouterr().err


@pytest.mark.slow
def test_ray_sweep_gives_the_sequential_runs(tmp_path):
    pytest.importorskip("ray")
    trials = grid(SMALL, tip=["tip2", "tip3"], seed=[0])
    seq = run_sweep(trials, tmp_path / "seq", backend="sequential", durable=False)
    ray = run_sweep(trials, tmp_path / "ray", backend="ray", workers=2, durable=False)
    for a, b in zip(seq["trials"], ray["trials"], strict=True):
        assert (a["rolling100_success"], a["alpha"]) == (b["rolling100_success"], b["alpha"])
        assert (tmp_path / "ray" / a["trial"]["name"] / "checkpoint.pt").is_file()
