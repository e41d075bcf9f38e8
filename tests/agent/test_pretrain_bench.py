"""benchmarks/bench_pretrain.py --quick: a tiny pretraining run and the per-tip comparison with the tuned policy,
end to end, its JSON complete (a smoke test of the script, not a measurement)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from atomlib.agent.pretrain import make_context_env

ROOT = Path(__file__).resolve().parents[2]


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
        assert r["zero_shot_gap"]["success_pts"] == pytest.approx(
            100 * (r["zero_shot"]["success_rate"] - r["tuned"]["success_rate"]), abs=0.01)
    assert out["worst_zero_shot"]["tip"] in ("prior:1000", "tip1")
    assert set(out["bars"]) == {"zero_shot_within_3pts", "finetuned_within_1pt", "finetuned_error_within_2pm",
                                "finetuned_nearest_within_2pts"}
