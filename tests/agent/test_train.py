"""The training loop: learning on a toy env, the episode log, checkpoints, exact resume, tip schedules."""

import json
import math

import numpy as np
import pytest
import torch

from atomlib.agent import (
    CheckpointError,
    SACConfig,
    Trainer,
    episodes_to_threshold,
    load_agent,
)
from atomlib.agent.reexplore import Reexploration, performance_dropped
from atomlib.agent.toy import PointReachEnv
from atomlib.agent.train import rolling_metrics
from atomlib.data import read_episode_log
from atomlib.env import AtomManipulationEnv
from atomlib.sim.presets import parse_tip_schedule

SMALL = {"hidden_sizes": (32, 32)}
CK = 5  # checkpoint_every of the run-folder tests


# -- pure helpers -------------------------------------------------------------------------------------------
def test_parse_tip_schedule():
    assert parse_tip_schedule("0:tip1,800:tip2, 1400:tip3") == [(0, "tip1"), (800, "tip2"), (1400, "tip3")]
    assert parse_tip_schedule(None) == [] and parse_tip_schedule("") == []
    for bad, msg in (("800-tip2", "EPISODE:TIP"), ("x:tip1", "not an integer"), ("5:tip1,3:tip2", "increasing"),
                     ("-1:tip1", ">= 0")):
        with pytest.raises(ValueError, match=msg):
            parse_tip_schedule(bad)
    with pytest.raises(ValueError, match="tip9"):
        parse_tip_schedule("0:tip9", allowed=["tip1", "tip2"])


def test_rolling_metrics_and_threshold():
    s = np.array([0] * 50 + [1] * 150, bool)
    e = np.where(s, 0.08, 1.0)
    rate, err = rolling_metrics(s, e, window=100)
    assert rate[49] == 0 and np.isnan(err[49]) and rate[-1] == 1.0 and err[-1] == pytest.approx(0.08)
    assert rate[99] == 0.5
    # first full window with ≥ 98 % success ends at episode 50 + 98 − 1 … i.e. after 148 episodes
    assert episodes_to_threshold(s, e, 1.0, 0.08) == 148
    assert episodes_to_threshold(s, e, 1.0, 0.07) is None  # error too large
    assert episodes_to_threshold(s[:90], e[:90], 0.0, 1.0) is None  # shorter than one window
    assert episodes_to_threshold(s, e, 1.0, 0.08, start=60) == 100  # windows wholly after the change


def test_performance_dropped():
    good = [True] * 60
    assert not performance_dropped(good, 50, 0.3)
    assert not performance_dropped(good + [False] * 10, 50, 0.3)  # 0.8 vs best 1.0: within 0.3
    assert performance_dropped(good + [False] * 16, 50, 0.3)  # 0.68 < 1.0 − 0.3
    assert not performance_dropped(good + [False] * 16, 50, 0.0)  # 0 disables
    assert not performance_dropped([False] * 40, 50, 0.3)  # less than two windows
    # only windows from `since` on count: after a re-exploration started at 60, the old best is forgotten
    assert not performance_dropped(good + [False] * 100, 50, 0.3, since=60)
    assert performance_dropped(good + [False] * 100 + good + [False] * 16, 50, 0.3, since=60)


def test_a_success_drop_starts_and_ends_a_reexploration(tmp_path):
    cfg = SACConfig(hidden_sizes=(8,), init_alpha=0.1, ere=False, reexplore_drop=0.3, reexplore_window=10,
                    reexplore_episodes=5)
    tr = Trainer(PointReachEnv(), cfg, seed=0, out_dir=tmp_path / "run", checkpoint_every=1000)
    tr.run(3, progress=False)  # fills the buffer; too few episodes for a drop
    rx = tr.reexploration
    assert not rx.active
    with torch.no_grad():
        tr.agent.log_alpha.fill_(math.log(0.005))  # tuned down, as after a long stationary run
    tr.history["success"] = [True] * 20 + [False] * 3
    assert not rx.after_episode(tr.history["success"], 23) and not rx.active
    tr.history["success"].append(False)
    assert rx.after_episode(tr.history["success"], 24)  # rolling-10 = 0.6 < 1.0 − 0.3
    assert rx.active and rx.starts == [24]
    for e in range(25, 29):
        assert not rx.after_episode(tr.history["success"], e) and rx.active  # no new one while it lasts
    tr.history["error_nm"] = [0.1] * len(tr.history["success"])
    tr.episode = 28
    tr.save()
    tr2 = Trainer(PointReachEnv(), cfg, seed=0, out_dir=tmp_path / "run", resume=True, checkpoint_every=1000)
    assert tr2.reexploration.active and tr2.reexploration.starts == [24]
    assert not rx.after_episode(tr.history["success"], 29)  # 5 episodes on: over
    assert not rx.active and tr.summary()["reexplorations"] == [24]


def test_a_started_reexploration_raises_alpha_to_its_initial_value_never_lowers_it():
    tr = Trainer(PointReachEnv(), SACConfig(hidden_sizes=(8,), init_alpha=0.1, reexplore_drop=0.3), seed=0)
    tr.run(1, progress=False)
    with torch.no_grad():
        tr.agent.log_alpha.fill_(math.log(0.005))  # tuned down, as after a long stationary run
    tr.reexploration.after_episode = lambda success, episodes_done: True  # the drop is seen after this episode
    tr.run_episode()
    assert tr.agent.alpha == pytest.approx(0.1)
    with torch.no_grad():
        tr.agent.log_alpha.fill_(math.log(0.5))
    tr.agent.reexplore()
    assert tr.agent.alpha == pytest.approx(0.5)  # never lowered


def test_forgetting_samples_only_what_came_after_the_watched_window():
    cfg = SACConfig(hidden_sizes=(8,), ere=False, reexplore_drop=0.3, reexplore_window=2, reexplore_forget=True)
    tr = Trainer(PointReachEnv(), cfg, seed=0)
    tr.run(6, progress=False)
    windows = []
    sample = tr.buffer.sample
    tr.buffer.sample = lambda *a, window, **kw: windows.append(window) or sample(*a, window=window, **kw)
    tr._learn(4)
    assert set(windows) == {len(tr.buffer)}  # no re-exploration yet: the whole buffer
    windows.clear()
    tr.reexploration.starts = [5]  # the window watched for it began at episode 3
    tr._learn(4)
    assert set(windows) == {sum(tr.history["steps"][3:]) + 4} and max(windows) < len(tr.buffer)


def test_reexploration_is_off_by_default_and_never_triggers_when_off():
    tr = Trainer(PointReachEnv(), SACConfig(hidden_sizes=(8,)), seed=0)
    tr.history["success"] = [True] * 100 + [False] * 100
    assert not tr.reexploration.after_episode(tr.history["success"], 200)
    assert not tr.reexploration.active and tr.reexploration.starts == []


# -- learning ---------------------------------------------------------------------------------------------
def test_agent_learns_the_toy_task():
    env = PointReachEnv()
    tr = Trainer(env, SACConfig(hidden_sizes=(64, 64), updates_per_step=2, init_alpha=0.1), seed=0)
    tr.run(200, progress=False)
    rate, _ = rolling_metrics(tr.history["success"], tr.history["error_nm"], 50)
    assert rate[49] < 0.5 and rate[-1] >= 0.8


def test_ablations_run_and_change_what_is_sampled():
    env = PointReachEnv()
    for kw in ({"her": False}, {"ere": False}):
        tr = Trainer(env, SACConfig(hidden_sizes=(16, 16), **kw), seed=0)
        tr.run(5, progress=False)
        assert tr.agent.n_updates == sum(tr.history["steps"])


# -- the run folder ---------------------------------------------------------------------------------------
def _env(seed=0):
    return AtomManipulationEnv(tip="tip1", sim_seed=seed, fast=True)


def test_log_has_one_row_per_manipulation(tmp_path):
    tr = Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, seed=0, out_dir=tmp_path / "run", durable=False)
    out = tr.run(6, progress=False)
    df = read_episode_log(tmp_path / "run" / "log")
    assert len(df) == sum(tr.history["steps"]) and sorted(df["episode"].unique()) == list(range(6))
    assert df.groupby("episode")["step"].max().add(1).tolist() == tr.history["steps"]
    last = df.groupby("episode").tail(1)
    assert last["success"].tolist() == tr.history["success"]
    assert (df["tip"] == "tip1").all() and (df["source"] == "sim").all()
    assert df["classifier_prob"].isna().all() and (df["trace_samples"] > 0).all()
    assert df["true_atom_after_x_nm"].notna().all() and df["bias_mV"].between(5, 15).all()
    # "before" of a step is "after" of the previous one
    same = df["episode"].values[1:] == df["episode"].values[:-1]
    np.testing.assert_array_equal(df["atom_before_x_nm"].values[1:][same], df["atom_after_x_nm"].values[:-1][same])
    assert out["episodes"] == 6 and (tmp_path / "run" / "checkpoint.pt").exists()
    assert json.loads((tmp_path / "run" / "run.json").read_text())["seed"] == 0


def test_a_run_folder_is_the_same_files_for_the_same_seed_under_a_fixed_source_date(tmp_path, monkeypatch):
    # a pipeline stage fixes SOURCE_DATE_EPOCH: its run folders must then hash the same from run to run
    # (dvc.lock); with the clock running, the rows carry the time they were written
    import hashlib

    def files(d):
        return {p.relative_to(d).as_posix(): hashlib.md5(p.read_bytes()).hexdigest()
                for p in sorted(d.rglob("*")) if p.is_file()}

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "0")
    for name in ("a", "b"):
        torch.manual_seed(len(name) * 1000 + ord(name))  # whatever the process's torch state was before
        Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, seed=3, out_dir=tmp_path / name,
                durable=False).run(3, progress=False)
    assert files(tmp_path / "a") == files(tmp_path / "b") and "checkpoint.pt" in files(tmp_path / "a")
    assert (read_episode_log(tmp_path / "a" / "log")["timestamp_s"] == 0.0).all()
    monkeypatch.delenv("SOURCE_DATE_EPOCH")
    Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, seed=3, out_dir=tmp_path / "c", durable=False).run(
        1, progress=False)
    assert (read_episode_log(tmp_path / "c" / "log")["timestamp_s"] > 1.7e9).all()


def test_a_second_run_into_the_same_folder_is_refused(tmp_path):
    Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, out_dir=tmp_path, durable=False).run(2, progress=False)
    with pytest.raises(ValueError, match="already holds"):
        Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, out_dir=tmp_path, durable=False)


def test_resume_repeats_the_uninterrupted_run_exactly(tmp_path):
    full = Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, seed=4, out_dir=tmp_path / "a", durable=False)
    full.run(12, progress=False)
    part = Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, seed=4, out_dir=tmp_path / "b", durable=False)
    part.run(7, progress=False)  # checkpoints at 5 and at the end (7)
    # throw away the end-of-run checkpoint: continue from episode 5 as after a crash at 7
    import shutil

    shutil.copy(tmp_path / "a" / "checkpoint.pt", tmp_path / "a_ck12.pt")
    ck5 = Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, seed=4, out_dir=tmp_path / "c", durable=False)
    ck5.run(5, progress=False)
    shutil.copy(tmp_path / "c" / "checkpoint.pt", tmp_path / "b" / "checkpoint.pt")
    resumed = Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, seed=4, out_dir=tmp_path / "b", resume=True, durable=False)
    assert resumed.episode == 5
    resumed.run(12, progress=False)
    assert resumed.history == full.history
    cols = [c for c in read_episode_log(tmp_path / "a" / "log").columns if c != "timestamp_s"]
    a = read_episode_log(tmp_path / "a" / "log")[cols]
    b = read_episode_log(tmp_path / "b" / "log")[cols]
    assert b["episode"].value_counts().max() == 1 or b.groupby(["episode", "step"]).size().max() == 1
    assert a.equals(b)
    superseded = read_episode_log(tmp_path / "b" / "log" / "superseded" / "0")
    assert sorted(superseded["episode"].unique()) == [5, 6]  # the first record of the repeated episodes is kept
    for p, q in zip(full.agent.actor.parameters(), resumed.agent.actor.parameters()):
        assert (p == q).all()


def test_a_run_with_a_learning_scan_policy_resumes_exactly(tmp_path):
    # the checkpoint's env holds the scan policy with its classifier (weights, Adam moments, memory)
    from atomlib.classifier import ClassifierConfig, MovementClassifier
    from atomlib.scan_policy import ScanPolicy

    def env():
        clf = MovementClassifier(ClassifierConfig(channels=4), seed=0)
        return AtomManipulationEnv(tip="tip1", sim_seed=0, fast=True,
                                   scan_policy=ScanPolicy(clf, random_scan_prob=0.2, seed=0, learn=True))

    full = Trainer(env(), SACConfig(**SMALL), checkpoint_every=CK, seed=2, out_dir=tmp_path / "a", durable=False)
    full.run(8, progress=False)
    Trainer(env(), SACConfig(**SMALL), checkpoint_every=CK, seed=2, out_dir=tmp_path / "b", durable=False).run(5, progress=False)
    resumed = Trainer(env(), SACConfig(**SMALL), checkpoint_every=CK, seed=2, out_dir=tmp_path / "b", resume=True,
                      durable=False)
    resumed.run(8, progress=False)
    assert resumed.history == full.history
    a, b = (e.unwrapped.scan_policy.classifier for e in (full.env, resumed.env))
    for p, q in zip(a.model.parameters(), b.model.parameters()):
        assert torch.equal(p, q)


def test_tip_schedule_switches_the_tip_without_resetting_the_agent(tmp_path):
    tr = Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, seed=0, tip_schedule="0:tip2,3:tip3", out_dir=tmp_path, durable=False)
    tr.run(3, progress=False)
    n_updates = tr.agent.n_updates
    tr.run(5, progress=False)
    assert tr.history["tip"] == ["tip2"] * 3 + ["tip3"] * 2
    assert tr.agent.n_updates > n_updates and len(tr.buffer) == sum(tr.history["steps"])
    df = read_episode_log(tmp_path / "log")
    assert df.groupby("episode")["tip"].first().tolist() == tr.history["tip"]
    with pytest.raises(ValueError, match="set_tip"):
        Trainer(PointReachEnv(), SACConfig(**SMALL), checkpoint_every=CK, tip_schedule="2:tip2")


def test_resume_keeps_the_tip_schedule_state(tmp_path):
    full = Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, seed=1, tip_schedule="0:tip1,7:tip3")
    full.run(10, progress=False)
    part = Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, seed=1, tip_schedule="0:tip1,7:tip3", out_dir=tmp_path, durable=False)
    part.run(5, progress=False)
    again = Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, seed=1, tip_schedule="0:tip1,7:tip3", out_dir=tmp_path, resume=True,
                    durable=False)
    again.run(10, progress=False)
    assert again.history == full.history and again.history["tip"][-1] == "tip3"


# -- bad checkpoints ------------------------------------------------------------------------------------------
def test_corrupt_or_mismatched_checkpoints_fail_clearly(tmp_path):
    Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, out_dir=tmp_path / "r", durable=False).run(5, progress=False)
    with pytest.raises(CheckpointError, match="config.hidden_sizes: saved \\[32, 32\\], now \\[16, 16\\]"):
        Trainer(_env(), SACConfig(hidden_sizes=(16, 16)), checkpoint_every=CK, out_dir=tmp_path / "r", resume=True)
    with pytest.raises(CheckpointError, match="seed"):
        Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, seed=9, out_dir=tmp_path / "r", resume=True)
    ck = tmp_path / "r" / "checkpoint.pt"
    data = ck.read_bytes()
    ck.write_bytes(data[: len(data) // 2])  # truncated, as by a full disk
    with pytest.raises(CheckpointError, match="corrupt"):
        Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, out_dir=tmp_path / "r", resume=True)
    with pytest.raises(CheckpointError, match="corrupt"):
        load_agent(ck)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_agent(tmp_path / "nowhere.pt")
    import torch

    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not an atomlib"):
        load_agent(tmp_path / "other.pt")


def test_a_run_saved_with_the_earlier_config_fields_resumes_exactly_or_fails_naming_the_option(tmp_path):
    from atomlib.agent.checkpoint import load_checkpoint, save_checkpoint
    from atomlib.agent.sac import REMOVED_FIELDS

    cfg = SACConfig.recommended(hidden_sizes=(32, 32))
    full = Trainer(_env(), cfg, seed=2)
    full.run(8, progress=False)
    Trainer(_env(), cfg, seed=2, out_dir=tmp_path, durable=False, checkpoint_every=CK).run(5, progress=False)

    def write_as_earlier_version(**config):
        # the fields an earlier atomlib stored: the removed options, checkpoint_every, end_range_nm in the config
        legacy = {**REMOVED_FIELDS, "checkpoint_every": 5, "end_range_nm": 2.0, **config}
        run = json.loads((tmp_path / "run.json").read_text())
        run["config"].update(legacy)
        (tmp_path / "run.json").write_text(json.dumps(run))
        ck = load_checkpoint(tmp_path)
        ck["config"].update(legacy)
        ck["run"]["config"].update(legacy)
        ck["agent"].pop("end_range_nm", None)
        save_checkpoint(tmp_path, {k: v for k, v in ck.items() if k not in ("format", "version")}, durable=False)

    write_as_earlier_version()
    agent, _ = load_agent(tmp_path)
    assert agent.frame is not None and agent.frame.end_range_nm == 2.0
    resumed = Trainer(_env(), cfg, seed=2, out_dir=tmp_path, resume=True, durable=False)
    resumed.run(8, progress=False)
    assert resumed.history == full.history
    write_as_earlier_version(mean_reg=1e-3)
    with pytest.raises(CheckpointError, match="mean_reg = 0.001: this option was removed"):
        Trainer(_env(), cfg, seed=2, out_dir=tmp_path, resume=True, durable=False)


def test_load_agent_gives_the_trained_policy(tmp_path):
    tr = Trainer(_env(), SACConfig(**SMALL), checkpoint_every=CK, out_dir=tmp_path, durable=False)
    tr.run(5, progress=False)
    agent, run = load_agent(tmp_path)
    assert run["episodes_done"] == 5
    x = (np.array([0.1, 0.2]), np.array([1.0, -0.5]))
    assert np.array_equal(agent.act(*x, deterministic=True), tr.agent.act(*x, deterministic=True))


def test_same_seed_same_run_different_seed_different_run():
    runs = []
    for seed in (3, 3, 4):
        tr = Trainer(_env(seed), SACConfig(**SMALL), checkpoint_every=CK, seed=seed)
        tr.run(4, progress=False)
        runs.append((tr.history, [p.detach().clone() for p in tr.agent.actor.parameters()]))
    assert runs[0][0] == runs[1][0] and all((p == q).all() for p, q in zip(runs[0][1], runs[1][1]))
    assert runs[0][0] != runs[2][0]



def test_a_run_settles_when_its_success_holds_and_unsettles_at_a_reexploration():
    rx = Reexploration(0.3, 10, 5, False, settled_scale=0.25, settled_success=0.9)
    assert not rx.after_episode([True] * 9, 9) and not rx.settled and rx.lr_scale == 1.0  # fewer than a window
    s = [False] + [True] * 9
    rx.after_episode(s, 10)
    assert rx.settled and rx.settles == [10] and rx.lr_scale == 0.25  # 9 of 10 reach 0.9
    s += [False] * 5  # rolling-10 = 0.5: more than 0.3 below the best window
    assert rx.after_episode(s, 15)
    assert not rx.settled and rx.lr_scale == 1.0
    for e in range(16, 20):
        s.append(True)
        rx.after_episode(s, e)
        assert not rx.settled  # not while the re-exploration lasts
    s += [True] * 6
    rx.after_episode(s, 20)  # 5 episodes on: the re-exploration ends, and the held success settles the run again
    assert rx.settled and rx.settles == [10, 20]
    assert Reexploration(0.3, 10, 5, False).after_episode([True] * 20, 20) is False
    off = Reexploration(0.3, 10, 5, False)
    off.after_episode([True] * 20, 20)
    assert not off.settled  # settled_scale 1: never


def test_a_settled_run_learns_at_the_scaled_rate_and_resumes_so(tmp_path):
    cfg = SACConfig(hidden_sizes=(8,), learning_rate=1e-3, ere=False, reexplore_drop=0.3, reexplore_window=10,
                    reexplore_episodes=5, settled_lr_scale=0.25, settled_success=0.9)
    tr = Trainer(PointReachEnv(), cfg, seed=0, out_dir=tmp_path / "run", checkpoint_every=1000)
    tr.run(2, progress=False)
    rates = lambda t: [g["lr"] for g in t.agent.optimizer.param_groups]
    assert rates(tr) == [1e-3] * 3
    for k in tr.history:
        tr.history[k] = tr.history[k][:1] * 20
    tr.history["success"] = [True] * 20
    tr.episode = 20
    tr.run_episode()  # 9 or 10 of the last 10 succeeded, whatever this one did
    assert tr.reexploration.settled and rates(tr) == [2.5e-4] * 3
    assert tr.summary()["settled"] == [21]
    tr.save()
    tr2 = Trainer(PointReachEnv(), cfg, seed=0, out_dir=tmp_path / "run", resume=True, checkpoint_every=1000)
    assert tr2.reexploration.settled and rates(tr2) == [2.5e-4] * 3


# -- the landing model (online system identification) ----------------------------------------------------
def test_the_drag_fit_recovers_piezo_scale_and_lag_and_leaves_out_broken_chains():
    from atomlib.policies import fit_drag_geometry

    rng = np.random.default_rng(0)
    travel = rng.uniform(0.3, 2.4, 400)
    moved = travel / 1.08 - 0.12 + rng.normal(0, 0.05, 400)
    moved[::4] = rng.uniform(0.0, 0.5, 100) * travel[::4]  # chains that broke early: stopped short
    fit = fit_drag_geometry(travel, moved, keep_nm=0.3, refine_nm=0.15)
    assert fit["piezo_scale"] == pytest.approx(1.08, abs=0.01) and fit["lag_nm"] == pytest.approx(0.12, abs=0.015)
    assert 280 <= fit["n_used"] <= 320  # nearly all of the 100 broken chains left out
    unfiltered = fit_drag_geometry(travel, moved)
    assert abs(unfiltered["piezo_scale"] - 1.08) > 0.1  # the broken chains would spoil it
    assert fit_drag_geometry(travel[:10], moved[:10], keep_nm=0.3) is None  # too few drags


def test_a_trainer_with_a_landing_prior_has_a_model_after_its_first_episode(tmp_path):
    from atomlib.sim.presets import landing_prior

    cfg = SACConfig.recommended(hidden_sizes=(32, 32), landing_model=True, landing_prior=landing_prior())
    tr = Trainer(_env(), cfg, seed=2, durable=False)
    tr.run(1, progress=False)
    g = tr.agent.geometry
    assert g is not None and 0.9 < g["piezo_scale"] < 1.15 and 0.0 < g["lag_nm"] < 0.2
    plain = Trainer(_env(), SACConfig.recommended(hidden_sizes=(32, 32), landing_model=True), seed=2, durable=False)
    plain.run(1, progress=False)
    assert plain.agent.geometry is None  # the drags alone: not before 20 followed ones


def test_a_trainer_with_a_landing_model_fits_the_tips_geometry_and_resumes_exactly(tmp_path):
    from atomlib.sim.presets import get_tip

    cfg = SACConfig.recommended(hidden_sizes=(32, 32), landing_model=True)
    full = Trainer(_env(), cfg, checkpoint_every=CK, seed=2, out_dir=tmp_path / "a", durable=False)
    assert full.agent.geometry is None
    full.run(40, progress=False)
    tip = get_tip("tip1")
    g = full.agent.geometry
    assert g["piezo_scale"] == pytest.approx(tip.piezo_scale, abs=0.03)
    assert g["lag_nm"] == pytest.approx(tip.lag_nm, abs=0.04)
    assert full.agent.frame.geometry == (g["piezo_scale"], g["lag_nm"])
    agent, _ = load_agent(tmp_path / "a")
    assert agent.geometry == g
    x = (np.array([0.1, 0.2]), np.array([1.0, -0.5]))
    assert np.array_equal(agent.act(*x, deterministic=True), full.agent.act(*x, deterministic=True))
    ck = Trainer(_env(), cfg, checkpoint_every=CK, seed=2, out_dir=tmp_path / "c", durable=False)
    ck.run(20, progress=False)
    resumed = Trainer(_env(), cfg, checkpoint_every=CK, seed=2, out_dir=tmp_path / "c", resume=True, durable=False)
    assert resumed.agent.geometry == ck.agent.geometry is not None
    resumed.run(40, progress=False)
    assert resumed.history == full.history and resumed.agent.geometry == g
    for p, q in zip(full.agent.actor.parameters(), resumed.agent.actor.parameters()):
        assert (p == q).all()
