"""Several seeds of a stage (atomlib.pipeline.seeds, atomlib.pipeline.training_seeds): the seeds, the per-seed
lists the report reads, what the train stage measures of a run, and more runs on either backend."""

import numpy as np
import pandas as pd
import pytest

from atomlib.pipeline.seeds import per_seed, seed_list
from atomlib.pipeline.training_seeds import (
    TRAIN_SEED_KEYS,
    run_seeds,
    train_seed_keys,
    train_seeds,
    training_metrics,
)


def test_seed_list_counts_from_the_base_seed():
    assert seed_list(0, 3) == [0, 1, 2]
    assert seed_list(7, 1) == [7]
    for bad in ((0, 0), (-1, 2), (0, True), (0, 2.0)):
        with pytest.raises(ValueError, match="must be an integer"):
            seed_list(*bad)


def test_per_seed_gathers_dotted_keys_and_marks_a_missing_one():
    records = [{"a": {"b": 1.0}, "c": 3}, {"a": {"b": 2.0}}]
    assert per_seed(records, {"ab": "a.b", "c": "c"}) == {"ab": [1.0, 2.0], "c": [3, None]}


def _run(n=300, learned_at=150, change=200):
    """An episode table that fails until ``learned_at``, then succeeds with an error growing with the episode
    (the best 100 are the first 100 successes), with a tip change at ``change``."""
    ep = np.arange(n)
    success = ep >= learned_at
    return pd.DataFrame({"episode": ep, "tip": np.where(ep < change, "tip1", "tip2"), "success": success,
                         "error_nm": np.where(success, 0.01 + 1e-4 * ep, 0.5)})


def test_training_metrics_of_a_run():
    episodes = _run()
    x = np.linspace(-1, 1, 50)
    samples = pd.DataFrame({"target_x_nm": x, "mean_end_x_nm": 1.5 * x + 0.2,
                            "target_y_nm": -x, "mean_end_y_nm": -0.5 * x})
    m = training_metrics(episodes, [True, False, False, True], samples, "0:tip1,200:tip2")
    assert m["best100_success"] == 1.0
    best = episodes[episodes["episode"] >= 150].head(100)
    assert m["best100_mean_error_nm"] == pytest.approx(best["error_nm"].mean())
    assert m["nearest_site_probability"]["n"] == 100
    assert m["scans_per_manipulation"] == 0.5
    assert m["end_fit"]["x"] == pytest.approx({"slope": 1.5, "intercept": 0.2})
    assert m["end_fit"]["y"] == pytest.approx({"slope": 0.5, "intercept": 0.0}, abs=1e-12)
    # 100 % over the trailing 100 first at episode 249 (while on tip1 only 150..199 succeed: never on tip1)
    assert m["episodes_to_learn"] is None
    assert m["episodes_to_adapt"] == {"tip2": 100}
    keys = train_seed_keys(list(m["episodes_to_adapt"]))
    assert set(keys) == set(TRAIN_SEED_KEYS) | {"episodes_to_adapt_tip2"}
    assert per_seed([m, m], keys)["end_fit_x_slope"] == pytest.approx([1.5, 1.5])


def test_run_seeds_refuses_an_unknown_backend():
    with pytest.raises(ValueError, match="backend must be one of"):
        run_seeds(seed_list, [{"seed": 0, "seeds": 1}], backend="threads")


@pytest.mark.slow
def test_a_further_seed_is_the_same_run_on_ray_as_in_this_process(tmp_path):
    kw = {"tip_schedule": "0:tip1,8:tip2", "episodes": 16, "random_scan_prob": 0.2}
    here = train_seeds([1], tmp_path / "here", backend="sequential", **kw)
    on_ray = train_seeds([1], tmp_path / "ray", backend="ray", **kw)
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in (*here, *on_ray)]
    assert strip[0] == strip[1]
    assert strip[0]["seed"] == 1 and (tmp_path / "ray" / "seed_1" / "agent_tip2.pt").is_file()
