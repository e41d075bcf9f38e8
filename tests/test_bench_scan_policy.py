"""benchmarks/bench_scan_policy.py --quick runs end to end and prints every number the benchmark promises."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_quick_run_prints_classifiers_and_scan_policies_per_tip():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_scan_policy.py"), "--quick"], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=600, check=True).stdout
    res = json.loads(out)
    held = res["classifiers"]["held_out_prior_tips"]
    for name in ("paper_cnn", "ours", "formula"):
        assert {"balanced_accuracy", "tpr", "tnr", "per_tip"} <= set(held[name])
        assert set(held[name]["per_tip"]) == set(res["test_tips"])
    assert not set(res["test_tips"]) & set(res["train"]["tips"])  # held-out tips were never trained on
    assert set(res["scan_policies"]) == {f"{p}/{t}" for p in ("tuned", "agent")
                                         for t in ("tip1", "tip2", "tip3", res["test_tips"][0])}
    for row in res["scan_policies"].values():
        assert row["always"]["scans_per_manipulation"] == 1.0
        for arm in ("paper", "formula", "paper_predicted", "ours", "ours_no_predictor", "ours_end_landing",
                    "ours_follow", "ours_follow_audit", "ours_follow_audit_wide", "ours_follow_audit_wide_stay",
                    "ours_follow_audit_wide_c60", "oracle", "oracle_end"):
            assert 0.0 <= row[arm]["scans_per_manipulation"] <= 1.0
            assert {"true_success", "success_diff_points", "paired_stderr_points", "within_1_point"} <= set(row[arm])
            assert {"unscanned", "false_predicted_success", "unscanned_move"} <= set(row[arm]["skipped"])
        assert "ours_follow_goal_met" in row and "ours_follow_audit_goal_met" in row
        audit = row["ours_follow_audit"]["audit"]
        assert {"pooled_threshold", "class_thresholds", "labels", "misses", "levels"} <= set(audit)
        assert audit["labels"] >= audit["misses"] >= 0
        assert "stay_audit" in row["ours_follow_audit_wide_stay"] and "stay_audit" not in row["ours_follow_audit"]
        for arm in ("always", "ours_follow_audit", "oracle"):  # scans by what each manipulation did in truth
            kinds = row[arm]["by_truth"]
            assert sum(v["manipulations"] for v in kinds.values()) == round(
                row[arm]["manipulations_per_episode"] * res["config"]["episodes"])
            assert all(0 <= v["scanned"] <= v["manipulations"] for v in kinds.values())
        assert row["oracle"]["scans_per_manipulation"] <= row["oracle_end"]["scans_per_manipulation"]
    for arm in ("ours", "ours_end_landing", "ours_follow"):
        assert set(res["summary"]["scans_per_manipulation"][arm]) == set(res["scan_policies"])
    follow = res["follow_classifier"]["held_out_prior_tips"]
    assert {"balanced_accuracy", "per_tip", "at_threshold"} <= set(follow)


def test_oracle_scans_only_moves_off_target_and_end_scan_adds_failed_last_steps():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_scan_policy as b

    from atomlib.policies import baseline_policy

    act = baseline_policy().action
    base = b.run_arm(act, "tip1", 15, 0)
    strict, end = b.OracleScanPolicy(), b.OracleScanPolicy(end_scan=True)
    rs = b.run_arm(act, "tip1", 15, 0, strict)
    re_ = b.run_arm(act, "tip1", 15, 0, end)
    kinds = rs["by_truth"]
    assert kinds["stayed"]["scanned"] == 0 and kinds["landed_on_target"]["scanned"] == 0
    off = kinds["off_target_at_end"]["manipulations"] + kinds["off_target_chain_broke"]["manipulations"]
    assert off > 0 and kinds["off_target_at_end"]["scanned"] + kinds["off_target_chain_broke"]["scanned"] == off
    assert strict.counts["scans"] == off and strict.counts["episode_end"] == 0
    assert end.counts["scans"] >= strict.counts["scans"]
    # knowing the truth loses no success against scanning always (declared successes are real ones)
    assert rs["true_success"] == base["true_success"] == re_["true_success"]
    assert rs["scans_per_manipulation"] < base["scans_per_manipulation"] == 1.0
