"""The kagome stage's numbers: the agent it loads, instrument time per placed atom, the per-seed metrics."""

import math

import pytest

from atomlib.pipeline.kagome import (
    AGENTS,
    PER_SEED,
    build_record,
    instrument_minutes,
    kagome_agent,
    kagome_metrics,
    split_times,
)


def _summary(seed=0, manipulations=50, scans=52, placed=1.0, strays=0):
    return {"seed": seed, "status": "complete", "atoms": 42, "manipulations": manipulations, "scans": scans,
            "placed_fraction": placed, "on_design_site_fraction": 1.0, "moves_lower_bound": 44,
            "parking_lower_bound": 2, "atoms_to_move": 41, "one_move_lower_bound": 40, "park_manipulations": 3,
            "stray_adatoms_near_footprint": strays, "nearest_stray_nm": 1.2, "dimers_formed": 0,
            "mean_site_error_nm": 0.001, "planning_s": 1.0, "wall_s": 5.0}


def test_minutes_per_placed_atom_book_every_manipulation_and_every_scan():
    r = build_record(_summary(manipulations=50, scans=52, placed=40 / 42), manipulation_min=0.1, scan_min=0.9)
    assert r["instrument_minutes"] == pytest.approx(50 * 0.1 + 52 * 0.9)
    assert r["atoms_placed"] == 40 and r["minutes_per_placed_atom"] == pytest.approx((5 + 46.8) / 40)
    assert r["straight_line_manipulations"] == 46
    assert r["manipulations_over_lower_bound"] == pytest.approx(50 / 40)
    assert r["manipulations_over_straight_line"] == pytest.approx(50 / 46)
    assert build_record(_summary(placed=0.0), 0.1, 0.9)["minutes_per_placed_atom"] is None


@pytest.mark.parametrize("name,kw", [("manipulation_min", {"manipulation_min": -1.0, "scan_min": 0.9}),
                                     ("scan_min", {"manipulation_min": 0.1, "scan_min": math.nan}),
                                     ("scan_min", {"manipulation_min": 0.1, "scan_min": "1"})])
def test_bad_minutes_are_refused_naming_the_value(name, kw):
    with pytest.raises(ValueError, match=f"kagome.{name} must be a finite number of minutes >= 0, got"):
        instrument_minutes(10, 12, **kw)


def test_metrics_keep_every_seed_and_the_mean():
    builds = [build_record(_summary(seed=s, manipulations=m, strays=k), 0.1, 0.9)
              for s, m, k in ((0, 48, 0), (1, 52, 1), (2, 50, 0))]
    m = kagome_metrics(builds, budget="full", design="kagome42", agent="data/train/agent_tip2.pt",
                       agent_choice="train", manipulation_min=0.1, scan_min=0.9)
    assert set(m["per_seed"]) == set(PER_SEED)
    assert m["per_seed"]["manipulations"] == [48, 52, 50] and m["manipulations"] == pytest.approx(50.0)
    assert m["per_seed"]["stray_adatoms_near_footprint"] == [0, 1, 0]
    assert m["stray_adatoms_near_footprint"] == pytest.approx(1 / 3)
    assert m["seeds"] == [0, 1, 2] and m["atoms"] == 42 and m["manipulations_median"] == 50.0
    assert not any(k.endswith("_s") for k in m) and not any(k.endswith("_s") for k in m["per_seed"])
    with pytest.raises(ValueError, match="at least one build"):
        kagome_metrics([], budget="full", design="kagome42", agent="a", agent_choice="train", manipulation_min=0.1,
                       scan_min=0.9)


def test_the_agent_is_a_choice_with_its_own_path(tmp_path):
    (tmp_path / "data" / "train").mkdir(parents=True)
    (tmp_path / "data" / "train" / "agent_tip2.pt").write_bytes(b"x")
    assert kagome_agent("train", "tip2", tmp_path) == "data/train/agent_tip2.pt"
    with pytest.raises(FileNotFoundError, match="no agent at data/pretrain/agent .*pretrain stage"):
        kagome_agent("pretrain", "tip2", tmp_path)
    (tmp_path / AGENTS["pretrain"]).mkdir(parents=True)
    assert kagome_agent("pretrain", "tip2", tmp_path) == "data/pretrain/agent"
    with pytest.raises(ValueError, match="kagome.agent must be one of .*got 'scratch'"):
        kagome_agent("scratch", "tip2", tmp_path)
    with pytest.raises(ValueError, match="kagome.agent_tip must be a tip name.*got ''"):
        kagome_agent("train", "", tmp_path)


def test_the_times_of_a_build_go_apart_from_its_results():
    rec = build_record(_summary(seed=4), manipulation_min=0.1, scan_min=0.9)
    results, times = split_times([rec])
    assert "planning_s" not in results[0] and "wall_s" not in results[0] and results[0]["seed"] == 4
    assert times == [{"seed": 4, "planning_s": 1.0, "wall_s": 5.0}]
    assert {k for k in rec} == set(results[0]) | {"planning_s", "wall_s"}


def test_a_builds_misses_and_corrections_come_from_its_breakdown():
    b = {"misses": 7, "after_miss": 6, "misses_by_cause": {"excited_hops": 4, "landing": 3}, "intermediate_legs": 2}
    r = build_record({**_summary(), "breakdown": b}, 0.1, 0.9)
    assert (r["misses"], r["corrections_after_miss"], r["misses_excited"], r["intermediate_legs"]) == (7, 6, 4, 2)
    bare = build_record(_summary(), 0.1, 0.9)
    assert bare["misses"] is None and bare["corrections_after_miss"] is None
    m = kagome_metrics([r, build_record({**_summary(seed=1), "breakdown": {**b, "misses": 9}}, 0.1, 0.9)],
                       budget="full", design="kagome42", agent="a", agent_choice="train", manipulation_min=0.1,
                       scan_min=0.9)
    assert m["per_seed"]["misses"] == [7, 9] and m["misses"] == 8.0
