"""The stability tools of benchmarks/: measure_collapse's per-episode table has what measure_dips reads, and
measure_dips finds a dip and says which episodes failed how; measure_ceiling prints each policy's success."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


def _script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_dip_of_never_moved_episodes_is_told_from_the_episodes_before(tmp_path):
    out = tmp_path / "run.csv"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "measure_collapse.py"), "--species", "co_close",
                    "--episodes", "2", "--out", str(out)], cwd=ROOT, env=ENV, capture_output=True, check=True,
                   timeout=600)
    row = pd.read_csv(out).iloc[0]
    n = 600
    df = pd.DataFrame([row] * n).reset_index(drop=True)
    df["episode"] = np.arange(n)
    rng = np.random.default_rng(0)
    df["success"] = np.r_[np.zeros(50, bool), np.ones(n - 50, bool)]
    df["hops"], df["lost"], df["target_hardness"] = 6, False, rng.random(n)
    dip = np.arange(450, 470)
    df.loc[dip, "success"], df.loc[dip, "hops"] = False, 0  # 20 episodes in which the adatom never moved
    res = _script("measure_dips").analyse(df, window=100, reach=0.95, before=300)
    assert res["worst_after"] == 0.8 and res["worst_after_episode"] == 470
    assert res["dip"]["failures"]["never_moved"] == 20 and res["before_dip"]["failures"]["never_moved"] == 0
    assert res["chance"]["p_value"] == 0.0  # at a run's rate of 0.96 no stationary policy dips to 0.8


def test_ceiling_prints_straight_and_two_leg_policies():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "measure_ceiling.py"), "--species", "ag",
                          "--episodes", "20", "--overshoots", "0.1", "--only",
                          "max_drive_overshoot_0.1,two_leg_overshoot_0.1"], cwd=ROOT, env=ENV, capture_output=True,
                         text=True, check=True, timeout=600).stdout
    res = json.loads(out)
    assert [p["policy"] for p in res["policies"]] == ["max_drive_overshoot_0.1", "two_leg_overshoot_0.1"]
    for p in res["policies"]:
        assert 0.0 <= p["success_rate"] <= 1.0 and set(p["failures"]) == {"lost", "short", "past", "beside"}
    hop = res["strongest_drive"]["per_hop_probability"]
    assert hop["h=0.0"] > hop["h=0.5"] > hop["h=1.0"]  # harder directions, weaker drive
