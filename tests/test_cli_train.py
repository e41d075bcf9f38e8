"""`python -m atomlib train` / `evaluate --policy DIR`, and nothing lost when a training process is killed."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from atomlib.cli import main
from atomlib.data import read_episode_log

TRAIN = ["train", "--tip", "tip1", "--seed", "2", "--fast", "--quiet", "--checkpoint-every", "5", "--no-fsync",
         "--hidden-sizes", "32,32"]


def test_train_prints_a_json_summary_and_evaluate_reads_the_checkpoint(tmp_path, capsys):
    out = tmp_path / "run"
    assert main([*TRAIN, "--episodes", "6", "--out", str(out)]) == 0
    s = json.loads(capsys.readouterr().out)
    for key in ("episodes", "rolling100_success", "rolling100_mean_error_nm", "wall_s"):
        assert key in s
    assert s["episodes"] == 6 and 0 <= s["rolling100_success"] <= 1
    assert s["config"] == "recommended" and s["her"] and not s["ere"] and s["updates_per_step"] == 4
    assert main(["evaluate", "--policy", str(out), "--tip", "tip1", "--episodes", "5", "--fast", "--quiet"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["episodes"] == 5 and ev["checkpoint_episodes"] == 6 and ev["policy"] == str(out)
    # deterministic action: the same evaluation twice gives the same numbers
    main(["evaluate", "--policy", str(out / "checkpoint.pt"), "--tip", "tip1", "--episodes", "5", "--fast", "--quiet"])
    ev2 = json.loads(capsys.readouterr().out)
    assert ev2["success_rate"] == ev["success_rate"] and ev2["mean_steps"] == ev["mean_steps"]


def test_train_resume_extends_a_run_and_ablation_flags_are_recorded(tmp_path, capsys):
    out = tmp_path / "run"
    assert main([*TRAIN, "--episodes", "5", "--out", str(out), "--paper", "--no-her", "--no-ere"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert not s["her"] and not s["ere"] and s["config"] == "paper" and s["updates_per_step"] == 1
    assert main([*TRAIN, "--episodes", "8", "--out", str(out), "--paper", "--no-her", "--no-ere", "--resume"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["episodes"] == 8 and s["episodes_this_run"] == 3 and s["resumed_from"] == 5
    # resuming with other options is refused, naming what differs
    assert main([*TRAIN, "--episodes", "9", "--out", str(out), "--paper", "--resume"]) == 2
    assert "config.her" in capsys.readouterr().err


def test_train_refuses_bad_input(tmp_path, capsys):
    assert main([*TRAIN, "--episodes", "3", "--out", str(tmp_path / "a"), "--tip-schedule", "0:tip1,2:tip9"]) == 2
    assert "tip9" in capsys.readouterr().err
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "checkpoint.pt").write_bytes(b"garbage")
    assert main([*TRAIN, "--episodes", "3", "--out", str(tmp_path / "b"), "--resume"]) == 2
    assert "corrupt" in capsys.readouterr().err
    assert main(["evaluate", "--policy", str(tmp_path / "b"), "--episodes", "2", "--quiet"]) == 2
    assert "corrupt" in capsys.readouterr().err


def _run_cli(args, **kw):
    return subprocess.Popen([sys.executable, "-m", "atomlib", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, **kw)


@pytest.mark.slow  # three training subprocesses (~5 s of imports each on a loaded machine)
def test_sigkill_mid_episode_loses_nothing_and_resume_repeats_the_run(tmp_path):
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    args = [*TRAIN, "--episodes", "30"]
    p = _run_cli([*args, "--out", str(killed)])
    rows = killed / "log" / "rows"
    t0 = time.time()
    # Kill once the run is past its second checkpoint (episode 10) and into the episodes after it.
    while time.time() - t0 < 120:
        if rows.is_dir() and len(list(rows.glob("ep-*.parquet"))) >= 13:
            break
        if p.poll() is not None:
            pytest.fail(f"training ended before it could be killed: {p.stderr.read()}")
        time.sleep(0.005)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    logged = sorted(int(f.name[3:11]) for f in rows.glob("ep-*.parquet"))
    assert logged == list(range(len(logged))) and len(logged) >= 13  # every completed episode is there
    ck_eps = (len(logged) // 5) * 5  # the last checkpoint written before the kill (every 5 episodes)

    r = _run_cli([*args, "--out", str(killed), "--resume"])
    out, err = r.communicate(timeout=300)
    assert r.returncode == 0, err
    s = json.loads(out)
    assert s["episodes"] == 30 and s["resumed_from"] in (ck_eps, ck_eps - 5)  # a checkpoint write may be cut off
    df = read_episode_log(killed / "log")
    per_ep = df.groupby("episode")["step"].agg(["count", "max"])
    assert list(per_ep.index) == list(range(30))
    assert (per_ep["count"] == per_ep["max"] + 1).all()  # each episode exactly once, steps complete

    c = _run_cli([*args, "--out", str(clean)])
    out_c, err_c = c.communicate(timeout=300)
    assert c.returncode == 0, err_c
    sc = json.loads(out_c)
    ref = read_episode_log(clean / "log")
    cols = [col for col in ref.columns if col != "timestamp_s"]
    assert df[cols].equals(ref[cols])  # the resumed run repeats the uninterrupted one exactly
    assert s["rolling100_success"] == sc["rolling100_success"]
    assert s["rolling100_mean_error_nm"] == sc["rolling100_mean_error_nm"]
    superseded = list(Path(killed / "log" / "superseded").rglob("ep-*.parquet"))
    assert len(superseded) == len(logged) - s["resumed_from"]


def test_train_set_overrides_any_config_field_and_names_bad_ones(tmp_path, capsys):
    from atomlib.cli import main

    out = tmp_path / "run"
    assert main(["train", "--episodes", "2", "--fast", "--quiet", "--out", str(out), "--hidden-sizes", "8",
                 "--set", "reexplore_drop=0.3", "--set", "ere=true"]) == 0
    cfg = json.loads((out / "run.json").read_text())["config"]
    assert cfg["reexplore_drop"] == 0.3 and cfg["ere"] is True
    capsys.readouterr()
    assert main(["train", "--episodes", "2", "--out", str(tmp_path / "b"), "--set", "lernrate=1"]) == 2
    assert "unknown SACConfig fields ['lernrate']" in capsys.readouterr().err
    assert main(["train", "--episodes", "2", "--out", str(tmp_path / "c"), "--set", "reexplore_drop=-1"]) == 2
    assert "reexplore_drop" in capsys.readouterr().err
    assert main(["train", "--episodes", "2", "--out", str(tmp_path / "d"), "--set", "ere"]) == 2
    assert "FIELD=VALUE" in capsys.readouterr().err


def test_field_values_parses_json_and_names_the_flag_on_bad_items():
    from atomlib.cli_args import field_values

    assert field_values(["reexplore_drop=0.3", " ere =true", "hidden_sizes=[16,16]"]) == {
        "reexplore_drop": 0.3, "ere": True, "hidden_sizes": [16, 16]}
    assert field_values(None) == {}
    with pytest.raises(ValueError, match="--finetune-set 'ere': expected FIELD=VALUE"):
        field_values(["ere"], "--finetune-set")
    with pytest.raises(ValueError, match="--set 'ere=yes': VALUE must be JSON"):
        field_values(["ere=yes"])
