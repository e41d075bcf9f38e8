"""The pretrain stage: its tips, the comparison on one tip at a tiny budget, and the metrics of the rows."""

import pytest

from atomlib.agent.pretrain import load_pretrained
from atomlib.pipeline.pretraining import (
    LEARNERS,
    METHODS,
    compare_on_tip,
    curve_points,
    run_seed,
    stage_metrics,
    stage_timings,
    stage_tips,
    summarise,
    tables,
)


def test_stage_tips_are_unseen_prior_tips_then_presets_scaled_for_the_budget():
    kw = {"pretrain_episodes": 3000, "tip_every": 20}
    assert stage_tips(1000, 3, "tip1,tip3", **kw) == ["prior:1000", "prior:1001", "prior:1002", "tip1", "tip3"]
    assert stage_tips(1000, 20, "tip1,tip2,tip3", budget="ci", ci_scale=0.05, **kw) == ["prior:1000", "tip1"]
    assert stage_tips(150, 1, "tip2", **kw) == ["prior:150", "tip2"]  # 3000 / 20 = 150 tips seen: 0 ... 149


def test_each_seeds_block_of_unseen_tips_is_its_own():
    kw = {"pretrain_episodes": 100, "tip_every": 20}
    blocks = [stage_tips(1000, 3, "tip2", block=k, **kw) for k in range(3)]
    assert blocks[1] == ["prior:1003", "prior:1004", "prior:1005", "tip2"]
    unseen = [t for b in blocks for t in b if t.startswith("prior:")]
    assert len(set(unseen)) == 9 and all(b[-1] == "tip2" for b in blocks)
    with pytest.raises(ValueError, match="block must be a non-negative integer, got -1"):
        stage_tips(1000, 3, "tip2", block=-1, **kw)


def test_stage_tips_refuse_a_tip_pretraining_meets_naming_the_value():
    with pytest.raises(ValueError, match=r"pretrain.unseen_from=149: prior:149 is among the tips pretraining meets"):
        stage_tips(149, 1, "tip1", pretrain_episodes=3000, tip_every=20)
    with pytest.raises(ValueError, match="pretrain.tips='tip1,prior:4' must name presets"):
        stage_tips(1000, 1, "tip1,prior:4", pretrain_episodes=100, tip_every=20)
    with pytest.raises(ValueError, match="unknown tip 'tipX'"):
        stage_tips(1000, 1, "tipX", pretrain_episodes=100, tip_every=20)
    with pytest.raises(ValueError, match="pretrain.unseen_tips must be a positive integer, got 0"):
        stage_tips(1000, 0, "tip1", pretrain_episodes=100, tip_every=20)


def test_curve_points():
    assert curve_points(50) == [0, 10, 25, 50]
    assert curve_points(2) == [0, 1, 2]
    with pytest.raises(ValueError, match="finetune_episodes must be a positive integer, got 0"):
        curve_points(0)


def _final(tuned, zero, ft, err=0.08):
    def m(s, e):
        return {"success_rate": s, "mean_error_nm": e, "nearest_site_rate": 0.7}
    return {"tuned": m(tuned, 0.08), "zero_shot": m(zero, err + 0.01), "finetuned": m(ft, err),
            "scratch": m(0.5, 0.2), "sb3": m(0.0, None)}


def _row(tip, *args):
    return {"tip": tip, "final": _final(*args), "curve": [{"method": "finetuned", "episodes": 50}]}


def test_summarise_gaps_worst_tip_and_bars():
    rows = [_row("prior:1000", 1.0, 0.99, 1.0), _row("prior:1001", 0.95, 0.80, 0.95, 0.081), _row("tip1", 1.0, 0.98, 0.97)]
    out = summarise(rows)
    s = out["summary"]
    assert s["unseen"]["tips"] == 2 and s["presets"]["tips"] == 1
    assert s["unseen"]["zero_shot_gap"]["success"] == pytest.approx((-0.01 - 0.15) / 2)
    assert s["unseen"]["finetuned_gap"]["error_nm"] == pytest.approx(0.0005)
    assert s["unseen"]["sb3"]["error_nm"] is None  # SB3 never succeeded: no error to average
    assert s["worst_zero_shot"]["tip"] == "prior:1001" and s["worst_finetuned"]["tip"] == "tip1"
    assert s["worst_zero_shot_text"].startswith("worst tip prior:1001: -15.0 pts")
    assert s["worst_finetuned_text"].startswith("after 50 online episodes; worst tip tip1: -3.0 pts")
    assert s["bars"]["zero_shot_success"] == {"limit": -0.03, "met": False, "missed_on": ["prior:1001"]}
    assert s["bars"]["finetuned_success"]["missed_on"] == ["tip1"]
    assert s["bars"]["finetuned_error_nm"]["met"]
    assert out["per_tip"]["tip1"]["finetuned_gap"]["success"] == pytest.approx(-0.03)
    with pytest.raises(ValueError, match="no tips"):
        summarise([])


def test_compare_on_tip_and_one_seed_at_a_tiny_budget(tmp_path):
    """The whole stage's work for one seed, tiny: a pretrained agent in a run folder load_pretrained reads, every
    method measured on each tip, the curves' points, the metrics and the timings apart."""
    res = run_seed(tmp_path / "agent", seed=3, tips=["prior:1000"], episodes=6, tip_every=3, context=2,
                   eval_episodes=3, tune_episodes=10, finetune_episodes=2, progress=False)
    _, run = load_pretrained(tmp_path / "agent")
    assert run["context_k"] == 2 and run["episodes_done"] == 6
    assert res["pretrain"]["tips_seen"] == ["prior:0", "prior:1"]
    assert [r["tip"] for r in res["rows"]] == ["prior:1000"]
    row = res["rows"][0]
    assert set(row["final"]) == set(METHODS)
    assert all(0.0 <= row["final"][m]["success_rate"] <= 1.0 for m in METHODS)
    curve, final = tables(res["rows"])
    assert sorted(set(curve["method"])) == sorted(LEARNERS)
    assert curve.groupby("method")["episodes"].apply(list).to_dict() == {
        "finetuned": [0, 1, 2], "scratch": [0, 1, 2], "sb3": [0, 1, 2]}
    # the fine-tuned curve starts at the zero-shot evaluation; the final evaluation is the curve's last point
    first = curve[(curve["method"] == "finetuned") & (curve["episodes"] == 0) & (curve["tip"] == "prior:1000")]
    assert first["success_rate"].item() == row["final"]["zero_shot"]["success_rate"]
    assert len(final) == len(METHODS)
    metrics = stage_metrics([res], {"budget": "ci"})
    assert metrics["seeds"] == [3] and set(metrics["per_tip"]) == {"prior:1000"}
    assert len(metrics["per_seed"]["zero_shot_gap"]) == 1
    assert "wall_s" not in str(metrics)  # timings go to their own file
    times = stage_timings([res])["3"]
    assert set(times["tips"]) == set(METHODS) and times["pretrain"]["cpu_s"] > 0


def test_a_further_seed_measures_the_pretrained_agent_alone_and_the_seeds_pool_their_unseen_tips(tmp_path):
    from atomlib.pipeline.pretraining import over_seeds

    kw = {"episodes": 6, "tip_every": 3, "context": 2, "eval_episodes": 3, "tune_episodes": 10,
          "finetune_episodes": 2, "progress": False}
    first = run_seed(tmp_path / "a", seed=3, tips=["prior:1000", "tip1"], **kw)
    more = run_seed(tmp_path / "b", seed=4, tips=["prior:1001", "tip1"], peers=False, **kw)
    row = more["rows"][0]
    assert {c["method"] for c in row["curve"]} == {"finetuned"}
    assert row["final"]["sb3"] == {k: None for k in row["final"]["sb3"]} and set(row["final"]) == set(METHODS)
    assert "sb3" not in row["timings"] and "scratch" not in row["timings"]
    assert more["summary"]["unseen"]["sb3"]["success"] is None  # nothing to average, not a zero
    pooled = over_seeds([first, more])
    assert pooled["unseen_tips"] == 2 and pooled["worst_zero_shot"]["tip"] in ("prior:1000", "prior:1001")
    gaps = [r["per_tip"][t]["zero_shot_gap"]["success"] for r, t in ((first, "prior:1000"), (more, "prior:1001"))]
    assert pooled["zero_shot_gap_success"] == pytest.approx(sum(gaps) / 2)
    assert 0 <= pooled["bars_met_on"]["zero_shot_success"] <= 2
    metrics = stage_metrics([first, more], {"budget": "ci"})
    assert metrics["over_seeds"] == pooled and len(metrics["per_seed"]["zero_shot_gap"]) == 2


def test_compare_on_tip_refuses_a_per_tip_agent(tmp_path):
    from atomlib.agent import Trainer
    from atomlib.agent.checkpoint import CheckpointError
    from atomlib.env import AtomManipulationEnv

    Trainer(AtomManipulationEnv(tip="tip1", fast=True), seed=0, out_dir=tmp_path / "per_tip", durable=False).run(
        1, progress=False)
    with pytest.raises(CheckpointError, match="without a context"):
        compare_on_tip(tmp_path / "per_tip", "tip1", seed=0, eval_episodes=2, tune_episodes=10, finetune_episodes=1)


def test_the_sb3_peer_leaves_no_log_folders_in_the_temporary_directory(tmp_path, monkeypatch):
    import tempfile

    from atomlib.agent.sac import SACConfig
    from atomlib.pipeline.sb3_peer import SB3Peer

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    peer = SB3Peer("tip1", 0, SACConfig(hidden_sizes=(16, 16)))
    peer.train_to(2)
    assert peer.episodes >= 2 and not list(tmp_path.glob("SB3-*"))


def test_the_sb3_peer_trained_in_stretches_is_the_peer_trained_in_one_go():
    import torch

    from atomlib.agent.sac import SACConfig
    from atomlib.pipeline.sb3_peer import SB3Peer

    cfg = SACConfig(hidden_sizes=(16, 16), updates_per_step=2)
    # one after the other: SB3 seeds torch's global generator when it builds a model, and samples from it
    one = SB3Peer("tip2", 1, cfg)
    one.train_to(5)
    parts = SB3Peer("tip2", 1, cfg)
    for n in (1, 3, 5):
        parts.train_to(n)
    parts.train_to(4)  # fewer than done: nothing
    for peer in (one, parts):
        h = peer.history
        assert len(h["steps"]) == len(h["success"]) == peer.episodes == 5
        assert all(1 <= s <= peer.env.unwrapped.max_steps for s in h["steps"])
        # every manipulation stored, two gradient steps for each, run at its episode's end
        assert peer.model.replay_buffer.size() == sum(h["steps"]) and peer.updates == 2 * sum(h["steps"])
    assert one.history == parts.history
    for a, b in zip(one.model.policy.parameters(), parts.model.policy.parameters(), strict=True):
        assert torch.equal(a, b)
    one.close(), parts.close()
