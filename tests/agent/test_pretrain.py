"""Pretraining across the tip prior: the context wrapper, the tip sequence, exact resume, fine-tuning from a
pretrained agent, and the command line's errors."""

import json

import numpy as np
import pytest

from atomlib.agent import CheckpointError, SACConfig, Trainer
from atomlib.agent.context import (
    ITEM_FEATURES,
    adapt_agent,
    context_item,
    context_width,
    push_item,
    with_context,
)
from atomlib.agent.pretrain import (
    SCHEDULE_TIPS,
    finetune,
    load_pretrained,
    make_context_env,
    pretrain,
    pretrain_config,
    pretrain_schedule,
    tips_seen,
)
from atomlib.cli import main
from atomlib.env import AtomManipulationEnv

TINY = pretrain_config(hidden_sizes=(16, 16))


# -- the context ----------------------------------------------------------------------------------------------
def test_context_item_is_in_the_frame_of_the_commanded_move():
    before = np.array([1.0, 1.0])
    # tip end 1 nm along +y, adatom moved 0.8 nm along and 0.1 nm to the left of it (−x)
    info = {"tip_start_nm": before + [0.0, 0.2], "tip_end_nm": before + [0.0, 1.0],
            "adatom_nm": before + [-0.1, 0.8], "is_success": True}
    item = context_item(info, np.array([0, 0, 0, 0, 0.5, -1.0]), before, start_range_nm=0.4, end_range_nm=2.0)
    np.testing.assert_allclose(item, [1, 0.5, 0.5, 0, 0.4, 0.05, 0.5, -1.0, 1], atol=1e-6)
    lost = context_item({**info, "adatom_lost": True}, np.zeros(6), before, 0.4, 2.0)
    assert lost[4] == lost[5] == 0.0


def test_wrapper_appends_the_last_k_newest_first_and_keeps_them_across_episodes():
    env = make_context_env("tip1", 3, 3)
    assert env.observation_space["observation"].shape == (context_width(3),) == (2 + 3 * ITEM_FEATURES,)
    obs, _ = env.reset(seed=3)
    assert obs["observation"].shape == (29,) and not obs["observation"][2:].any()
    assert env.max_steps == 5 and env.fast  # the env's attributes, for evaluation loops
    items = []
    for _ in range(4):
        a = np.zeros(6, np.float32)
        a[2] = 0.3
        obs, r, term, trunc, info = env.step(a)
        items.append(env.memory[0].copy())
        # the reward is the unwrapped env's, from the goals alone (HER relabels those)
        assert r == env.unwrapped.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)
        if term or trunc:
            obs, _ = env.reset()
    np.testing.assert_array_equal(env.memory, np.stack(items[::-1][:3]))
    np.testing.assert_array_equal(obs["observation"][2:], env.memory.ravel())
    assert env.memory[:, 0].all()


def test_an_agent_with_a_context_acts_and_learns_in_the_aligned_frame():
    env = make_context_env("tip1", 0, 2)
    tr = Trainer(env, TINY, seed=0, durable=False)
    with pytest.raises(ValueError, match="state_features='paper'"):
        adapt_agent(Trainer(AtomManipulationEnv(tip="tip1", sim_seed=0, fast=True),
                            SACConfig.recommended(hidden_sizes=(16, 16)), durable=False).agent)
    adapt_agent(tr.agent)
    res = [tr.run_episode() for _ in range(3)]
    assert tr.agent.n_updates > 0 and all(r.steps >= 1 for r in res)
    a = tr.agent.act(np.zeros(context_width(2), np.float32), np.array([1.0, 0.0], np.float32), deterministic=True)
    assert a.shape == (6,) and np.all(np.abs(a) <= 1)


# -- the tip sequence --------------------------------------------------------------------------------------
def test_pretrain_schedule_walks_the_prior_sequence():
    s = pretrain_schedule("prior:5", 7, 3)
    assert s[:3] == [(0, "prior:5"), (3, "prior:6"), (6, "prior:7")] and len(s) == SCHEDULE_TIPS
    assert tips_seen(s, 7) == ["prior:5", "prior:6", "prior:7"] and tips_seen(s, 6) == ["prior:5", "prior:6"]
    assert pretrain_schedule("random", 4, 2)[:2] == [(0, "random"), (2, "random")]
    with pytest.raises(ValueError, match="past the pretraining schedule"):
        pretrain_schedule("prior:0", SCHEDULE_TIPS * 2 + 1, 2)
    for bad, msg in (("tip1", "prior:K"), ("prior:-1", "prior:K"), ("prior:abc", "abc")):
        with pytest.raises(ValueError, match=msg):
            pretrain_schedule(bad, 4, 2)
    with pytest.raises(ValueError, match="tip_every"):
        pretrain_schedule("prior:0", 4, 0)


# -- runs ---------------------------------------------------------------------------------------------------
def _pretrain(out, episodes, resume=False):
    return pretrain(out, episodes=episodes, seed=1, tip_every=2, context=2, config=TINY, progress=False,
                    durable=False, checkpoint_every=2, resume=resume)


def test_pretraining_resumes_exactly_and_switches_tips(tmp_path):
    full = _pretrain(tmp_path / "full", 6)
    _pretrain(tmp_path / "part", 4)
    resumed = _pretrain(tmp_path / "part", 6, resume=True)
    for key in ("rolling100_success", "rolling100_mean_error_nm", "updates", "alpha"):
        assert resumed[key] == full[key], key
    assert full["tips_seen"] == ["prior:0", "prior:1", "prior:2"]
    run = json.loads((tmp_path / "full" / "run.json").read_text())
    assert run["context"]["k"] == 2 and run["tip_schedule"][1] == [2, "prior:1"]
    # the context is part of the checkpoint: the resumed trainer continues from the same memory
    agent, info = load_pretrained(tmp_path / "full")
    assert info["context_k"] == 2 and agent.obs_dim == context_width(2)


def test_finetune_starts_from_the_pretrained_agent_and_refuses_a_per_tip_one(tmp_path, capsys):
    before = _pretrain(tmp_path / "pre", 4)
    pre, _ = load_pretrained(tmp_path / "pre")
    out = finetune(tmp_path / "pre", tmp_path / "ft", tip="tip2", episodes=2, seed=0, progress=False, durable=False)
    assert out["episodes"] == 2 and out["init_episodes"] == 4 and out["context"] == 2
    # the pretraining's transitions stay in the buffer, the new tip's are added (or, without, only those)
    assert out["transitions"] > before["transitions"]
    fresh = finetune(tmp_path / "pre", None, tip="tip2", episodes=2, seed=0, progress=False, keep_replay=False)
    assert fresh["transitions"] < before["transitions"]
    ft, _ = load_pretrained(tmp_path / "ft")
    assert ft.n_updates > pre.n_updates  # it went on from the pretrained agent's updates
    # its landing model is the fine-tuning's posterior for tip2: evaluation's online fit starts from it
    from atomlib.agent.pretrain import pretrained_policy

    fitted = dict(ft.geometry)
    assert pretrained_policy(ft).landing.prior["piezo_scale"][0] == pytest.approx(fitted["piezo_scale"])
    assert ft.geometry["piezo_scale"] == pytest.approx(fitted["piezo_scale"])
    # a per-tip agent of `train`: other observation shapes, a clear error naming the path (exit 2)
    per_tip = tmp_path / "per_tip"
    assert main(["train", "--tip", "tip1", "--fast", "--quiet", "--no-fsync", "--hidden-sizes", "16,16",
                 "--episodes", "2", "--out", str(per_tip)]) == 0
    capsys.readouterr()
    assert main(["train", "--init", str(per_tip), "--tip", "tip1", "--fast", "--quiet", "--episodes", "2",
                 "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert str(per_tip) in err and "[2, 2, 6]" in err and "pretrain" in err
    with pytest.raises(CheckpointError, match="without a context"):
        finetune(per_tip, None, tip="tip1", episodes=1)


def test_the_pretrained_policy_refits_its_landing_model_on_the_tip_it_meets(tmp_path):
    from atomlib.agent.pretrain import make_context_env, pretrained_policy
    from atomlib.policies import evaluate_policy

    _pretrain(tmp_path / "pre", 4)
    agent, info = load_pretrained(tmp_path / "pre")
    fitted = agent.geometry  # None after so few drags: the offset from the target
    env = make_context_env("tip3", 0, info["context_k"])
    fixed = pretrained_policy(agent, online_landing=False)
    evaluate_policy(fixed, env, 2, 0, progress=False)
    assert agent.geometry == fitted  # the pretraining's model, untouched
    online = pretrained_policy(agent)
    assert agent.geometry["n_used"] == 0 and agent.geometry["piezo_scale"] == pytest.approx(1.02)  # the prior
    evaluate_policy(online, env, 3, 0, progress=False)
    assert online.landing.fits > 1 and len(online.landing.drags) >= 3
    assert agent.geometry["piezo_scale"] != pytest.approx(1.02, abs=1e-4)


def test_cli_pretrain_and_train_init(tmp_path, capsys):
    pre = tmp_path / "pre"
    assert main(["pretrain", "--out", str(pre), "--episodes", "3", "--tip-every", "2", "--context", "2",
                 "--quiet", "--no-fsync"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["episodes"] == 3 and s["context"] == 2 and s["tips_seen"] == ["prior:0", "prior:1"]
    assert main(["train", "--init", str(pre), "--tip", "prior:1000", "--fast", "--quiet", "--no-fsync",
                 "--episodes", "2", "--out", str(tmp_path / "ft")]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["episodes"] == 2 and s["init_episodes"] == 3
    # evaluate meets the pretrained agent with its context (a plain env's observation is narrower than it reads)
    assert main(["evaluate", "--policy", str(pre), "--tip", "prior:1001", "--fast", "--episodes", "2",
                 "--quiet"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["context"] == 2 and s["episodes"] == 2 and s["tip_drawn"]["name"] == "prior:1001"
    assert main(["train", "--init", str(pre), "--hidden-sizes", "8,8", "--tip", "tip1", "--episodes", "2",
                 "--out", str(tmp_path / "x")]) == 2
    assert "--hidden-sizes" in capsys.readouterr().err
    assert main(["train", "--init", str(tmp_path / "nowhere"), "--tip", "tip1", "--episodes", "2",
                 "--out", str(tmp_path / "y")]) == 2
    assert "nowhere" in capsys.readouterr().err
    for bad in ("tip1", "prior:-1", "prior:abc"):
        with pytest.raises(SystemExit):
            main(["pretrain", "--out", str(tmp_path / "z"), "--tip", bad])
        assert bad in capsys.readouterr().err


def test_push_item_shifts_the_memory_and_with_context_appends_it():
    mem = np.zeros((3, ITEM_FEATURES), np.float32)
    for v in (1.0, 2.0, 3.0, 4.0):
        push_item(mem, np.full(ITEM_FEATURES, v, np.float32))
    assert mem[:, 0].tolist() == [4.0, 3.0, 2.0]  # newest first, the oldest dropped
    one = np.zeros((1, ITEM_FEATURES), np.float32)
    push_item(one, np.full(ITEM_FEATURES, 7.0, np.float32))
    assert one[0, 0] == 7.0
    obs = {"observation": np.array([0.5, -0.5]), "desired_goal": np.array([1.0, 2.0])}
    out = with_context(obs, mem)
    assert out["observation"].shape == (2 + 3 * ITEM_FEATURES,) and out["observation"].dtype == np.float32
    assert out["observation"][:2].tolist() == [0.5, -0.5] and out["observation"][2] == 4.0
    assert out["desired_goal"] is obs["desired_goal"] and obs["observation"].shape == (2,)
