"""python -m atomlib: JSON on stdout, clear errors."""

import json
import subprocess
import sys

import pytest

from atomlib.cli import main


def test_evaluate_prints_one_json_object(capsys):
    assert main(["evaluate", "--policy", "baseline", "--tip", "tip2", "--episodes", "20", "--seed", "3", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("success_rate", "mean_error_nm", "mean_steps", "nearest_site_rate", "episodes"):
        assert key in out
    assert out["episodes"] == 20 and 0.0 <= out["success_rate"] <= 1.0
    assert out["success_rate"] > 0.8  # tip2 is the paper's perfect tip


def test_evaluate_is_deterministic(capsys):
    args = ["evaluate", "--policy", "random", "--tip", "random", "--episodes", "10", "--seed", "5", "--quiet", "--fast"]
    main(args)
    a = json.loads(capsys.readouterr().out)
    main(args)
    b = json.loads(capsys.readouterr().out)
    a.pop("wall_s"), b.pop("wall_s")
    assert a == b


def test_unknown_policy_and_tip_fail_clearly(capsys):
    with pytest.raises(SystemExit):
        main(["evaluate", "--policy", "genius", "--episodes", "2"])
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--policy", "baseline", "--tip", "tip7"])
    assert exc.value.code == 2
    assert "tip7" in capsys.readouterr().err


def test_bad_episode_count_is_refused(capsys):
    with pytest.raises(SystemExit):
        main(["evaluate", "--policy", "baseline", "--episodes", "0"])
    assert "positive integer" in capsys.readouterr().err


def test_module_entry_point_runs():
    r = subprocess.run([sys.executable, "-m", "atomlib", "evaluate", "--policy", "baseline", "--tip", "tip1",
                        "--episodes", "5", "--quiet", "--fast"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["episodes"] == 5
