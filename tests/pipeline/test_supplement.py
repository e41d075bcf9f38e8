"""The supplement's runs and metrics: seeds per budget, the specs, one run's metrics and their mean over seeds."""

import numpy as np
import pandas as pd
import pytest

from atomlib.pipeline.supplement import (
    RUNS,
    chance_worst,
    over_seeds,
    run_metrics,
    run_seeds,
    supplement_specs,
)


def test_seeds_per_budget():
    assert run_seeds(4, 3, "full") == [4, 5, 6]
    assert run_seeds(4, 3, "ci") == [4]
    with pytest.raises(ValueError, match="seeds"):
        run_seeds(0, 0, "full")


def test_every_run_gets_every_seed_in_its_own_folder():
    specs = supplement_specs(2000, 1500, "tip2", 0.5, [0, 1])
    assert list(specs) == list(RUNS)
    assert specs["co_highbias"][1] == {"species": "co_highbias", "episodes": 2000, "seed": 1,
                                       "out": "data/supplement/co_highbias/seed1"}
    assert specs["alt"][0] == {"tip": "tip2", "episodes": 1500, "directional_weight": 0.5, "seed": 0,
                               "out": "data/supplement/alt/seed0"}
    assert len({s["out"] for runs in specs.values() for s in runs}) == 8
    with pytest.raises(ValueError, match="distinct"):
        supplement_specs(10, 10, "tip1", 1.0, [1, 1])


def table(success, error_nm=0.1):
    return pd.DataFrame({"episode": range(len(success)), "success": success,
                         "error_nm": [error_nm if s else 0.5 for s in success]})


def test_a_run_that_fell_after_learning_reports_both_numbers():
    m = run_metrics(table([False] * 20 + [True] * 300 + [False] * 10 + [True] * 90))
    assert m["episodes"] == 420 and m["rolling100_success"] == pytest.approx(0.90)
    assert m["rolling100_mean_error_nm"] == pytest.approx(0.1)
    assert m["learnt"]["worst_after"] == pytest.approx(0.90) and m["learnt"]["reached_episode"] == 115


def test_over_seeds_means_and_lists():
    a = run_metrics(table([True] * 200))
    b = run_metrics(table([False] * 150 + [True] * 50))  # never learnt: no worst window after it
    out = over_seeds([a, b], [0, 1])
    assert out["seeds"] == [0, 1] and out["episodes"] == 200
    assert out["rolling100_success"] == pytest.approx(0.75)
    assert out["per_seed"]["worst100_after_learning"] == [1.0, None]
    assert out["worst100_after_learning"] is None  # not a mean over the seeds that learnt only


def test_chance_worst_tells_a_steady_rate_from_a_collapse():
    rng = np.random.default_rng(5)
    steady = np.concatenate([np.zeros(50, bool), np.ones(100, bool), rng.random(1500) < 0.94])
    ref = chance_worst(steady, draws=500)
    assert ref["rate"] == pytest.approx(0.94, abs=0.02) and ref["episodes"] == 1605  # from the first window at 95 % on
    assert ref["p10"] < ref["median"] < ref["p90"] < 0.94
    assert ref["p_value"] > 0.05  # its own dips are what chance gives
    fell = steady.copy()
    fell[1000:1100] = rng.random(100) < 0.6  # a real drop: 100 episodes at 60 %
    assert chance_worst(fell, draws=500)["p_value"] < 0.01
    assert chance_worst(np.zeros(300, bool)) is None  # never learnt


def test_run_metrics_put_the_worst_window_beside_chance():
    steady = run_metrics(table([False] * 20 + [True] * 600))
    assert steady["chance"]["rate"] == 1.0 and steady["chance"]["p_value"] == 1.0
    out = over_seeds([steady, run_metrics(table([False] * 200))], [0, 1])
    assert out["per_seed"]["worst100_chance_p_value"] == [1.0, None]
    assert "worst100_chance_p_value" not in out  # a p-value per seed, not a mean
