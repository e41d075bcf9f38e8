"""bench_agent's comparison with the tuned policy: a seed whose deterministic policy never succeeded has no
error and no nearest-site rate, and must count as missing both bars instead of crashing the summary."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bench_agent


def test_no_worse_compares_and_fails_without_a_number():
    assert bench_agent._no_worse(0.08, 0.09) and not bench_agent._no_worse(0.10, 0.09)
    assert bench_agent._no_worse(0.80, 0.78, higher_is_better=True)
    assert not bench_agent._no_worse(0.70, 0.78, higher_is_better=True)
    assert not bench_agent._no_worse(None, 0.09) and not bench_agent._no_worse(0.08, None)


def test_spread_leaves_out_a_seed_without_successes_but_keeps_its_success_rate():
    evals = [{"success_rate": 1.0, "mean_error_nm": 0.08, "nearest_site_rate": 0.8, "mean_steps": 1.0},
             {"success_rate": 0.0, "mean_error_nm": None, "nearest_site_rate": None, "mean_steps": 5.0}]
    s = bench_agent.spread(evals)
    assert s["success_rate"]["mean"] == 0.5 and s["mean_error_nm"]["mean"] == 0.08
    assert bench_agent._mean(s["mean_error_nm"]) == 0.08 and bench_agent._mean(None) is None
