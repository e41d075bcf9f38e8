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


def test_evaluate_on_a_random_tip_reports_the_tip_it_drew(capsys):
    import numpy as np

    from atomlib.sim.presets import random_tip

    base = ["evaluate", "--policy", "baseline", "--episodes", "1", "--quiet", "--fast"]
    main(base + ["--tip", "random", "--seed", "5"])
    drawn = json.loads(capsys.readouterr().out)["tip_drawn"]
    assert drawn["g50_uA_per_V"] == random_tip(np.random.default_rng(5)).g50_uA_per_V  # the simulator's first draw
    main(base + ["--tip", "random", "--seed", "6"])
    assert json.loads(capsys.readouterr().out)["tip_drawn"] != drawn
    main(base + ["--tip", "tip1", "--seed", "5"])
    assert "tip_drawn" not in json.loads(capsys.readouterr().out)  # a preset is named by "tip"
    main(base + ["--tip", "prior:3", "--seed", "5"])
    assert set(json.loads(capsys.readouterr().out)["tip_drawn"]) == set(drawn)  # a prior draw is spelled out too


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


@pytest.mark.parametrize("backend", ["nanonis-emulator", "createc-emulator"])
def test_evaluate_through_a_driver_and_its_emulator(backend, capsys):
    assert main(["evaluate", "--policy", "baseline", "--tip", "tip2", "--episodes", "5", "--seed", "2",
                 "--backend", backend, "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episodes"] == 5 and out["success_rate"] >= 0.6


def test_backend_errors_are_clear(capsys):
    assert main(["evaluate", "--policy", "baseline", "--backend", "nanonis", "--episodes", "2", "--quiet"]) == 2
    assert "give --record PATH" in capsys.readouterr().err  # live hardware is armed only by a commissioning record
    assert main(["evaluate", "--policy", "baseline", "--backend", "nanonis", "--record", "rec.json",
                 "--episodes", "2", "--quiet"]) == 2
    assert "host" in capsys.readouterr().err
    for extra in (["--backend", "sim"], ["--backend", "createc", "--dry-run"]):
        assert main(["evaluate", "--policy", "baseline", "--record", "rec.json", "--episodes", "2", *extra]) == 2
        assert "--record arms a hardware backend" in capsys.readouterr().err
    assert main(["evaluate", "--policy", "baseline", "--backend", "nanonis-emulator", "--fast", "--episodes", "2"]) == 2
    assert "--fast" in capsys.readouterr().err


def test_build_subcommand_prints_the_build_summary(tmp_path, capsys):
    assert main(["build", "--design", "kagome_unit", "--policy", "baseline", "--tip", "tip2", "--seed", "3",
                 "--out", str(tmp_path / "b")]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("atoms", "manipulations", "scans", "dimers_formed", "placed_fraction", "mean_site_error_nm",
                "on_design_site_fraction", "planning_s"):
        assert key in out
    assert out["dimers_formed"] == 0 and out["atoms"] == 8


def test_ingest_command_prints_its_source(tmp_path, capsys):
    from atomlib.cli import main

    assert main(["ingest", "--out", str(tmp_path / "ing"), "--n-traces", "20", "--tips", "tip2", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["source"] == "simulator" and out["n_traces"] == 20 and out["traces_per_tip"] == {"tip2": 20}
    assert (tmp_path / "ing" / "traces.npz").is_file()
    assert main(["ingest", "--out", str(tmp_path / "x"), "--tips", "tip9"]) == 2
    assert "--tips 'tip9'" in capsys.readouterr().err
    assert main(["ingest", "--out", str(tmp_path / "x"), "--published", str(tmp_path / "nope")]) == 2
    assert "is not a folder" in capsys.readouterr().err
