"""benchmarks/bench_pretrain.py --quick: a tiny pretraining run and the per-tip comparison with the tuned policy,
end to end, its JSON complete (a smoke test of the script, not a measurement)."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from atomlib.agent.pretrain import make_context_env

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("bench_pretrain", ROOT / "benchmarks" / "bench_pretrain.py")
bench_pretrain = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_pretrain)


def test_the_bars_name_the_tips_that_miss_each_one():
    def row(tip, zero, ft, err, near):
        return {"tip": tip, "zero_shot_gap": {"success_pts": zero},
                "finetuned_gap": {"success_pts": ft, "error_nm": err, "nearest_pts": near}}

    rows = [row("a", -2.9, -0.5, 0.002, -2.0), row("b", -3.1, -1.1, 0.0021, -2.1), row("c", 0.0, 0.0, None, None)]
    bars = bench_pretrain._bars(rows, 50)
    assert bars["zero_shot_within_3pts"] == {"met": False, "missed_on": ["b"]}
    assert bars["finetuned_within_1pt"]["missed_on"] == ["b"]
    assert bars["finetuned_error_within_2pm"]["missed_on"] == ["b", "c"]  # no successes: no error to judge
    assert bars["finetuned_nearest_within_2pts"]["missed_on"] == ["b", "c"]
    assert set(bench_pretrain._bars(rows, 0)) == {"zero_shot_within_3pts"}


def test_the_aim_is_measured_against_the_tips_true_landing():
    from atomlib.env import AtomManipulationEnv

    env = AtomManipulationEnv(tip="tip1", sim_seed=0, fast=True)
    tip = env.backend.tip

    def aiming(beyond_nm):  # tip start on the adatom, tip end where the true model lands it beyond_nm past the target
        def act(o):
            w = np.asarray(o["desired_goal"], float) - np.asarray(o["achieved_goal"], float)
            d = np.linalg.norm(w)
            end = tip.piezo_scale * (d + tip.lag_nm + beyond_nm) * w / d
            return np.array([0, 0, *(end / env.end_range_nm), 0.5, 0.5], np.float32)
        return act

    exact = bench_pretrain.aim_stats(aiming(0.0), env, 5, 0)
    assert exact["manipulations"] > 0 and exact["rms_nm"] < 1e-6
    far = bench_pretrain.aim_stats(aiming(0.05), env, 5, 0)
    assert far["along_mean_nm"] == pytest.approx(0.05, abs=1e-4) and abs(far["across_mean_nm"]) < 1e-4
    assert far["along_sd_nm"] < 1e-4


def test_a_blind_context_stays_empty():
    env = make_context_env("tip1", 0, 2, blind=True)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        obs, *_ = env.step(np.zeros(6, np.float32))
    assert not obs["observation"][2:].any() and not env.memory.any()


@pytest.mark.slow  # a pretraining, two tuned searches and six evaluations (~30-50 s on a loaded machine)
def test_bench_pretrain_quick_prints_every_tip_and_the_bars():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_pretrain.py"), "--quick"], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=600, check=True)
    out = json.loads(res.stdout)
    assert [r["tip"] for r in out["per_tip"]] == ["prior:1000", "tip1"]
    assert out["eval_tips_seen_in_pretraining"] == [] and out["pretraining_tips"] == 4
    for r in out["per_tip"]:
        for key in ("tuned", "zero_shot", "zero_shot_blind", "finetuned"):
            assert 0.0 <= r[key]["success_rate"] <= 1.0
        for key in ("aim_tuned", "aim_zero_shot", "aim_finetuned"):
            assert r[key]["manipulations"] > 0 and r[key]["rms_nm"] >= 0
        assert r["zero_shot_gap"]["success_pts"] == pytest.approx(
            100 * (r["zero_shot"]["success_rate"] - r["tuned"]["success_rate"]), abs=0.01)
    assert out["worst_zero_shot"]["tip"] in ("prior:1000", "tip1")
    assert set(out["bars"]) == {"zero_shot_within_3pts", "finetuned_within_1pt", "finetuned_error_within_2pm",
                                "finetuned_nearest_within_2pts"}
