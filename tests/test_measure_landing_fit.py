"""benchmarks/measure_landing_fit.py: the drags it reads back from an episode log are what the trainer's landing
model is fitted to, and the scores it prints measure the landing against the truth."""

import importlib.util
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("measure_landing_fit", ROOT / "benchmarks" / "measure_landing_fit.py")
mlf = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mlf)


def _log(rows):
    cols = ["atom_before_x_nm", "atom_before_y_nm", "atom_after_x_nm", "atom_after_y_nm", "tip_start_x_nm",
            "tip_start_y_nm", "tip_end_x_nm", "tip_end_y_nm"]
    return pd.DataFrame(rows, columns=cols)


def test_drags_are_the_travel_and_the_displacement_along_the_path_from_the_tip_start():
    log = _log([
        # adatom at (10, 5), tip from 0.1 nm behind it to 1.5 nm ahead along x; it ends 1.3 nm ahead (0.1 off the path)
        [10.0, 5.0, 11.3, 5.1, 9.9, 5.0, 11.5, 5.0],
        # along y, from on the adatom, 1.0 nm; it stayed
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        # a 0.1 nm tip path: too short for a direction, left out
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.0],
        # no observed position after: left out
        [0.0, 0.0, np.nan, np.nan, 0.0, 0.0, 1.0, 0.0],
    ])
    travel, moved = mlf.drags_from_log(log)
    np.testing.assert_allclose(travel, [1.6, 1.0])
    np.testing.assert_allclose(moved, [1.4, 0.0])  # from the tip start: 1.3 + 0.1; the stay: 0 − 0


def test_scores_are_zero_for_the_true_model_and_grow_with_its_error():
    assert mlf.landing_error_pm({"piezo_scale": 1.03, "lag_nm": 0.09}, 1.03, 0.09) == 0.0
    assert mlf.landing_error_pm({"piezo_scale": 1.03, "lag_nm": 0.10}, 1.03, 0.09) == pytest.approx(10.0)
    assert mlf.landing_error_pm(None, 1.03, 0.09) is None
    rng = np.random.default_rng(0)
    travel = rng.uniform(0.8, 2.4, 200)
    moved = travel / 1.03 - 0.09 + rng.normal(0, 0.03, 200)
    s = mlf.score_drags(travel, moved, 1.03, 0.09)
    assert s["with_prior"]["landing_rms_pm"] < 8 and s["drags_alone"]["landing_rms_pm"] < 8
    assert s["prior_only"]["landing_rms_pm"] > s["with_prior"]["landing_rms_pm"]
    rows = [{"tip": "tip1", **s}, {"tip": "prior:1003", **mlf.score_drags(travel[:10], moved[:10], 1.03, 0.09)}]
    out = mlf.summary(rows)
    assert out["drags_alone"]["all"]["no_fit"] == 1 and out["with_prior"]["all"]["runs"] == 2
    assert out["with_prior"]["truth_not_the_prior_mean"]["runs"] == 1


def test_merging_two_outputs_concatenates_their_runs_and_summarises_all(tmp_path):
    import json

    run = {"tip": "prior:1003", "with_prior": {"landing_rms_pm": 3.0}, "drags_alone": {"landing_rms_pm": None},
           "prior_only": {"landing_rms_pm": 4.0}}
    head = {"agent": "a", "episodes": 50, "seeds": [1], "finetune_landing_prior": True, "travels_nm": [0.6],
            "cpus": 2, "python": "3.11"}
    paths = []
    for i, rms in enumerate((3.0, 4.0)):
        paths.append(tmp_path / f"{i}.json")
        paths[-1].write_text(json.dumps({**head, "runs": [{**run, "with_prior": {"landing_rms_pm": rms}}],
                                         "wall_s": 10.0 + i}))
    out = mlf.merge([str(p) for p in paths])
    assert len(out["runs"]) == 2 and out["wall_s"] == [10.0, 11.0]
    assert out["summary"]["with_prior"]["all"] == {"rms_pm": 3.5, "runs": 2, "no_fit": 0}
    assert out["summary"]["drags_alone"]["all"]["no_fit"] == 2
    paths[1].write_text(json.dumps({**head, "episodes": 30, "runs": [run], "wall_s": 1.0}))
    with pytest.raises(SystemExit, match="episodes differs"):
        mlf.merge([str(p) for p in paths])
