"""Stopping a training run (a live view's Stop button) leaves a run that a resume continues, every episode once."""

import json

import pytest

from atomlib.agent import SACConfig, Trainer
from atomlib.cli import main
from atomlib.data import read_episode_log
from atomlib.env import AtomManipulationEnv
from atomlib.events import EpisodeEnded, ManipulationDone, RunEnded, StopToken
from tests.observers import StopAfter

SMALL = {"hidden_sizes": (32, 32)}
CK = 5


def _env(seed=0):
    return AtomManipulationEnv(tip="tip1", sim_seed=seed, fast=True)


def _trainer(out, **kw):
    return Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, seed=4, out_dir=out, durable=False, **kw)


def _log(path):
    df = read_episode_log(path)
    return df[[c for c in df.columns if c != "timestamp_s"]]


def _assert_each_episode_once(log, episodes):
    assert sorted(log["episode"].unique()) == list(range(episodes))
    assert log.groupby(["episode", "step"]).size().max() == 1


def _first_mid_episode_stop(full_steps):
    """A manipulation count that falls inside an episode (not at its end), after the first checkpoint."""
    done = 0
    for k, steps in enumerate(full_steps):
        if k >= CK + 1 and steps > 1:
            return done + 1  # the first manipulation of episode k, which has more
        done += steps
    raise AssertionError("no episode of more than one manipulation")


def test_stop_inside_an_episode_then_resume_logs_every_episode_once_and_repeats_the_uninterrupted_run(tmp_path):
    full = _trainer(tmp_path / "full")
    full.run(12, progress=False)
    n = _first_mid_episode_stop(full.history["steps"])
    stop = StopToken()
    rec = StopAfter(stop, n)
    part = _trainer(tmp_path / "part")
    out = part.run(12, progress=False, observer=rec, stop=stop)
    assert out["stopped"] and out["episodes"] < 12
    assert len(rec.of(ManipulationDone)) == n  # nothing after the one in flight
    ends = [e for e in rec.events if isinstance(e, EpisodeEnded)]
    assert [e.episode for e in ends] == list(range(out["episodes"]))
    assert rec.events[-1] == RunEnded("stopped", "train", out)
    # the episode cut short is neither logged nor learnt from
    assert len(_log(tmp_path / "part" / "log")) == sum(full.history["steps"][: out["episodes"]]) < n
    assert len(part.buffer) == sum(part.history["steps"])
    resumed = _trainer(tmp_path / "part", resume=True)
    assert resumed.resumed_from == out["episodes"]
    resumed.run(12, progress=False)
    log = _log(tmp_path / "part" / "log")
    _assert_each_episode_once(log, 12)
    assert not (tmp_path / "part" / "log" / "superseded").exists()  # nothing logged after the checkpoint
    assert resumed.history == full.history
    assert log.equals(_log(tmp_path / "full" / "log"))
    for p, q in zip(full.agent.actor.parameters(), resumed.agent.actor.parameters(), strict=True):
        assert (p == q).all()


def test_stop_between_episodes_checkpoints_there(tmp_path):
    stop = StopToken()
    part = _trainer(tmp_path / "run")
    out = part.run(10, progress=False, stop=stop, callback=lambda res: res.episode == 2 and stop.request())
    assert out["stopped"] and out["episodes"] == 3 and out["episodes_this_run"] == 3
    resumed = _trainer(tmp_path / "run", resume=True)
    assert resumed.episode == 3
    again = resumed.run(10, progress=False, stop=StopToken())
    assert not again["stopped"] and again["episodes"] == 10
    _assert_each_episode_once(_log(tmp_path / "run" / "log"), 10)


def test_a_stop_before_the_run_starts_runs_nothing_and_without_a_token_the_summary_is_unchanged(tmp_path):
    stop = StopToken()
    stop.request()
    tr = _trainer(tmp_path / "run")
    out = tr.run(4, progress=False, stop=stop)
    assert out["stopped"] and out["episodes"] == 0 and len(tr.buffer) == 0
    plain = _trainer(None).run(2, progress=False)
    assert "stopped" not in plain
    with pytest.raises(TypeError, match="StopToken"):
        _trainer(None).run(2, progress=False, stop=object())


def test_the_cli_resumes_a_run_stopped_inside_an_episode(tmp_path, capsys):
    args = ["train", "--tip", "tip1", "--seed", "2", "--fast", "--quiet", "--checkpoint-every", "3", "--no-fsync",
            "--hidden-sizes", "32,32"]
    out = tmp_path / "run"
    env = AtomManipulationEnv(species="ag", tip="tip1", sim_seed=2, fast=True)
    stop = StopToken()
    tr = Trainer(env, SACConfig.recommended(hidden_sizes=(32, 32)), seed=2, out_dir=out, run_info={"tip": "tip1"},
                 durable=False, checkpoint_every=3)
    first = tr.run(6, progress=False, observer=StopAfter(stop, 9), stop=stop)
    assert first["stopped"] and first["episodes"] < 6
    assert main([*args, "--episodes", "6", "--out", str(out), "--resume"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["episodes"] == 6 and s["resumed_from"] == first["episodes"]
    _assert_each_episode_once(_log(out / "log"), 6)
    assert main([*args, "--episodes", "6", "--out", str(tmp_path / "plain")]) == 0
    plain = json.loads(capsys.readouterr().out)
    assert s["rolling100_success"] == plain["rolling100_success"] and s["updates"] == plain["updates"]
    assert _log(out / "log").equals(_log(tmp_path / "plain" / "log"))
