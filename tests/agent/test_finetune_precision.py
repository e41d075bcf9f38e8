"""The current tip's window: a batch share from it (recent_share) and a landing model fitted to it
(landing_window="tip"), in pretraining and in few-shot fine-tuning."""

import numpy as np
import pytest

from atomlib.agent import SACConfig, Trainer
from atomlib.agent.pretrain import (
    PRETRAIN_LANDING,
    PRETRAIN_LEARNT_END,
    finetune,
    load_pretrained,
    pretrain,
    pretrain_config,
)
from atomlib.agent.replay import ReplayBuffer
from atomlib.env import AtomManipulationEnv

SMALL = {"hidden_sizes": (16, 16)}


def test_a_recent_share_of_the_batch_comes_from_the_newest_transitions():
    buf = ReplayBuffer(100, 1, 2, 6)
    for i in range(10):  # ten episodes of five, observation = the transition's index
        o = np.arange(5 * i, 5 * i + 5, dtype=np.float32)[:, None]
        buf.add_episode(o, np.zeros((5, 2)), np.zeros((5, 2)), np.zeros((5, 6)), np.zeros(5), o,
                        np.zeros((5, 2)), np.zeros(5))
    b = buf.sample(40, np.random.default_rng(0), recent=(10, 5))
    assert len(b.observation) == 40
    assert (b.observation[30:, 0] >= 45).all()  # the last 10 rows: the 5 newest transitions
    assert (b.observation[:30, 0] < 45).any()  # the rest from the whole buffer
    plain = buf.sample(40, np.random.default_rng(0))
    assert np.array_equal(plain.observation, buf.sample(40, np.random.default_rng(0), recent=None).observation)


def test_config_checks_the_new_fields():
    with pytest.raises(ValueError, match="landing_window"):
        SACConfig(landing_window="all")
    with pytest.raises(ValueError, match="recent_share"):
        SACConfig(recent_share=1.0)
    c = SACConfig.recommended(landing_window="tip", recent_share=0.5)
    assert SACConfig.from_dict(c.to_dict()) == c


def _env(tip="tip1"):
    return AtomManipulationEnv(tip=tip, sim_seed=0, fast=True)


def test_the_tip_window_is_the_trailing_episodes_on_the_tip_in_use():
    cfg = SACConfig.recommended(recent_share=0.25, **SMALL)
    tr = Trainer(_env(), cfg, seed=0, tip_schedule="0:tip2,3:tip3")
    tr.run(5, progress=False)
    assert tr.history["tip"] == ["tip2"] * 3 + ["tip3"] * 2
    assert tr._tip_window(4) == sum(tr.history["steps"][3:]) + 4 < len(tr.buffer)
    seen = []
    sample = tr.buffer.sample
    tr.buffer.sample = lambda *a, recent, **kw: seen.append(recent) or sample(*a, recent=recent, **kw)
    tr._learn(4)
    assert set(seen) == {(cfg.batch_size // 4, sum(tr.history["steps"][3:]) + 4)}


def _drags(rng, n, k, lag):
    """n drag transitions (action, displacement) of a tip with piezo scale k and lag ``lag`` nm."""
    s = rng.uniform(-0.3, 0.3, (n, 2))
    ang = rng.uniform(0, 2 * np.pi, n)
    d = rng.uniform(0.5, 1.5, n)
    u = np.stack([np.cos(ang), np.sin(ang)], 1)
    e = s + d[:, None] * u
    disp = s + (d / k - lag)[:, None] * u
    return s, e, disp


def test_the_landing_model_fits_the_tip_in_use_not_the_whole_buffer():
    fits = {}
    for window in ("replay", "tip"):
        cfg = SACConfig.recommended(landing_model=True, landing_window=window, **SMALL)
        tr = Trainer(_env("tip1"), cfg, seed=0)
        rng = np.random.default_rng(1)
        ag = tr.agent
        for tip, k, lag, n_ep in (("old", 1.00, 0.05, 40), ("tip1", 1.04, 0.11, 10)):
            for _ in range(n_ep):
                s, e, disp = _drags(rng, 5, k, lag)
                act = np.zeros((5, 6))
                act[:, 0:2], act[:, 2:4] = s / ag.start_range_nm, e / ag.end_range_nm
                obs = np.zeros((5, ag.obs_dim))
                tr.buffer.add_episode(obs, np.zeros((5, 2)), np.zeros((5, 2)), act, np.zeros(5), obs, disp,
                                      np.zeros(5))
                tr.history["tip"].append(tip)
                tr.history["steps"].append(5)
        tr.history["tip"].pop(), tr.history["steps"].pop()  # the last episode is the current one
        fits[window] = tr._fit_landing_model(5)
    assert fits["tip"]["piezo_scale"] == pytest.approx(1.04, abs=0.005)
    assert fits["tip"]["lag_nm"] == pytest.approx(0.11, abs=0.005)
    assert abs(fits["replay"]["lag_nm"] - 0.11) > 0.03  # the old tip's drags dominate the whole buffer


def test_finetuning_fits_the_landing_model_to_the_new_tip_only(tmp_path):
    cfg = pretrain_config(landing_model=True, landing_window="replay", **SMALL)  # fitted to the whole buffer
    assert cfg.landing_window == "replay"
    pretrain(tmp_path / "pre", episodes=2, tip_every=1, context=2, config=cfg, progress=False, durable=False)
    finetune(tmp_path / "pre", tmp_path / "ft", tip="tip1", episodes=1, progress=False, durable=False)
    ft, _ = load_pretrained(tmp_path / "ft")
    assert ft.config.landing_window == "tip" and ft.config.landing_model


def test_finetuning_with_the_tip_window_resumes_exactly(tmp_path):
    cfg = pretrain_config(**SMALL)  # the default pretraining: PRETRAIN_LANDING
    assert cfg.landing_model and cfg.landing_window == "tip" and cfg.end_residual_nm == 0.005
    pretrain(tmp_path / "pre", episodes=6, tip_every=3, context=2, config=cfg, progress=False, durable=False)
    kw = {"tip": "tip1", "seed": 1, "progress": False, "durable": False, "checkpoint_every": 2,
          "config_overrides": {"recent_share": 0.5}}
    full = finetune(tmp_path / "pre", tmp_path / "full", episodes=6, **kw)
    finetune(tmp_path / "pre", tmp_path / "part", episodes=4, **kw)
    resumed = finetune(tmp_path / "pre", tmp_path / "part", episodes=6, resume=True, **kw)
    for key in ("rolling100_success", "rolling100_mean_error_nm", "updates", "alpha"):
        assert resumed[key] == full[key], key
    a, _ = load_pretrained(tmp_path / "full")
    b, _ = load_pretrained(tmp_path / "part")
    assert a.config.recent_share == 0.5 and a.geometry == b.geometry
    for p, q in zip(a.actor.parameters(), b.actor.parameters()):
        assert (p == q).all()


def test_the_default_pretraining_aims_by_the_landing_model_and_the_learnt_end_is_one_override_away():
    default = pretrain_config()
    for field, value in PRETRAIN_LANDING.items():
        assert getattr(default, field) == value, field
    learnt = pretrain_config(**PRETRAIN_LEARNT_END)
    assert not learnt.landing_model and learnt.landing_window == "replay" and learnt.end_residual_nm == 0.5
    # everything else is the per-tip recommendation's, as for the default
    assert learnt.end_residual_nm == SACConfig.recommended().end_residual_nm
