"""``prior:K``: the K-th tip condition of the prior's fixed, seeded sequence, wherever a tip name is accepted."""

import json

import numpy as np
import pytest

from atomlib.cli import main
from atomlib.env import AtomManipulationEnv
from atomlib.sim.microscope import SimulatedMicroscope
from atomlib.sim.presets import (
    PRIOR_MASTER_SEED,
    check_tip_name,
    get_tip,
    prior_index,
    prior_tip,
    random_tip,
)


def test_prior_tip_is_a_fixed_draw_of_the_prior_independent_of_call_order():
    forward = [prior_tip(k) for k in range(6)]
    np.random.seed(123)  # global state plays no part
    backward = [prior_tip(k) for k in reversed(range(6))][::-1]
    assert forward == backward
    assert [t.name for t in forward] == [f"prior:{k}" for k in range(6)]
    assert len({t.g50_uA_per_V for t in forward}) == 6
    k = 4
    own = random_tip(np.random.default_rng(np.random.SeedSequence(PRIOR_MASTER_SEED, spawn_key=(k,))), f"prior:{k}")
    assert prior_tip(k) == own


def test_the_sequence_is_pinned():
    # changing the master seed or the prior's first draws would silently give every prior:K another tip
    assert prior_tip(17).g50_uA_per_V == pytest.approx(3.417860552417694, rel=1e-12)
    assert prior_tip(17).lag_nm == pytest.approx(0.09189873820746272, rel=1e-12)


def test_prior_tips_lie_in_the_prior():
    tips = [prior_tip(k) for k in range(200)]
    g50 = np.array([t.g50_uA_per_V for t in tips])
    assert g50.min() >= 0.7 and g50.max() <= 8.0
    assert all(0.05 <= t.lag_nm <= 0.11 and 1.0 <= t.piezo_scale <= 1.04 and 0 <= t.a_dir <= 0.8 for t in tips)
    # log-uniform: about half below the geometric middle √(0.7·8)
    assert 0.4 < np.mean(g50 < np.sqrt(0.7 * 8.0)) < 0.6


def test_names_parse_and_canonicalise():
    assert get_tip("prior:17") == prior_tip(17)
    assert check_tip_name("prior:007") == "prior:7" and prior_index("prior:007") == 7
    for ok in ("tip1", "tip2", "tip3", "random", "prior:0"):
        assert check_tip_name(ok) == ok


@pytest.mark.parametrize("bad", ["prior:-1", "prior:abc", "prior:", "prior: 3", "prior:+3", "prior:1e3", "prior:3.0",
                                 "prior:" + "9" * 30, "tip7", "PRIOR:3"])
def test_bad_names_name_the_value_and_what_is_allowed(bad):
    with pytest.raises(ValueError) as info:
        check_tip_name(bad)
    msg = str(info.value)
    assert repr(bad[:60]) in msg
    for allowed in ("tip1", "tip2", "tip3", "random", "prior:K", ">= 0"):
        assert allowed in msg
    with pytest.raises(ValueError):
        get_tip(bad)


@pytest.mark.parametrize("bad", [-1, True, 1.5, "3", 2**63])
def test_prior_tip_refuses_bad_indices(bad):
    with pytest.raises(ValueError, match="prior tip index"):
        prior_tip(bad)


def test_microscope_and_env_take_prior_names_whatever_the_seed():
    a = SimulatedMicroscope(tip="prior:3", seed=1)
    b = SimulatedMicroscope(tip="prior:3", seed=2)
    assert a.tip == b.tip == prior_tip(3)
    assert a.lattice != b.lattice  # the seed still draws the sample
    a.set_tip("prior:4")
    assert a.tip == prior_tip(4) and a.tip_history[-1][1] == "prior:4"
    env = AtomManipulationEnv(tip="prior:5", fast=True)
    for seed in (5, 6):
        env.reset(seed=seed)
        assert env.backend.tip == prior_tip(5)


def test_evaluate_on_a_prior_tip(capsys):
    args = ["evaluate", "--policy", "baseline", "--tip", "prior:007", "--episodes", "4", "--fast", "--quiet"]
    assert main([*args, "--seed", "1"]) == 0
    one = json.loads(capsys.readouterr().out)
    assert one["tip"] == "prior:7" and one["episodes"] == 4


@pytest.mark.parametrize("command", [["evaluate", "--policy", "baseline"], ["train", "--episodes", "1", "--out", "x"],
                                     ["build"]])
@pytest.mark.parametrize("bad", ["prior:-1", "prior:abc", "prior:"])
def test_cli_refuses_bad_prior_names(command, bad, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*command, "--tip", bad])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and repr(bad) in err and "tip1" in err and "prior:K" in err


def test_train_on_a_prior_tip_with_a_prior_tip_schedule(tmp_path, capsys):
    base = ["train", "--seed", "2", "--fast", "--quiet", "--no-fsync", "--hidden-sizes", "8,8", "--episodes", "3"]
    assert main([*base, "--tip", "prior:2", "--tip-schedule", "2:prior:9", "--out", str(tmp_path / "a")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["tip_schedule"] == [[2, "prior:9"]] and out["tip"] == "prior:9"  # the tip after the switch
    assert main([*base, "--tip-schedule", "0:tip1,2:prior:x", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "'prior:x'" in err and "prior:K" in err
