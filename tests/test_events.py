"""The run events seam: what the env and evaluate_policy tell observers, the stop token, and no change of numbers."""

import pickle

import numpy as np
import pytest

from atomlib.env import AtomManipulationEnv
from atomlib.events import (
    EpisodeEnded,
    ManipulationDone,
    RunEnded,
    ScanTaken,
    StopToken,
    TargetSet,
    attached,
    check_stop,
    observers_of,
)
from atomlib.policies import baseline_policy, evaluate_policy
from tests.observers import Recorder, StopAfter


def _env(**kw):
    return AtomManipulationEnv(tip="tip1", sim_seed=3, scan_pixels=64, **kw)


def test_the_env_reports_scans_targets_and_manipulations_in_order():
    rec = Recorder()
    env = _env(observers=rec)
    obs, info = env.reset(seed=1)
    assert [type(e) for e in rec.events] == [ScanTaken] * info["scans"] + [TargetSet]
    scan_event, target = rec.events[0], rec.events[-1]
    assert scan_event.source == "env" and scan_event.scan is env._last_scan
    np.testing.assert_allclose(scan_event.adatoms_nm, [info["adatom_nm"]])
    np.testing.assert_allclose(target.target_nm, info["target_nm"])
    rec.events.clear()
    _, _, _, _, info = env.step(baseline_policy().action(env, obs))
    assert isinstance(rec.events[0], ManipulationDone) and rec.events[0].step == 0
    np.testing.assert_allclose(rec.events[0].manipulation.current_A, info["current_A"])
    assert len(rec.of(ScanTaken)) == info["scans"] >= 1
    np.testing.assert_allclose(rec.of(ScanTaken)[-1].adatoms_nm, [info["adatom_nm"]])


def test_observers_change_no_number_and_stay_out_of_a_pickle():
    def run(env):
        out = []
        obs, info = env.reset(seed=5)
        for _ in range(4):
            obs, r, term, trunc, info = env.step(baseline_policy().action(env, obs))
            out.append((r, info["error_nm"], info["adatom_nm"].tolist(), info["current_A"].sum()))
            if term or trunc:
                obs, info = env.reset()
        return out, env.np_random.random()

    rec = Recorder()
    watched = _env(observers=[rec])
    assert run(watched) == run(_env())
    assert rec.events
    restored = pickle.loads(pickle.dumps(watched))
    assert restored.observers == () and watched.observers == (rec,)


def test_attached_adds_observers_for_a_block_only():
    env, a, b = _env(), Recorder(), Recorder()
    env.observers = (a,)
    with attached(env, (b, a)):
        assert env.observers == (a, b)
    assert env.observers == (a,)
    with attached(env, ()):
        assert env.observers == (a,)


def test_bad_observers_and_stop_tokens_are_refused_naming_the_value():
    with pytest.raises(TypeError, match="callable"):
        observers_of([print, 3])
    with pytest.raises(TypeError, match="StopToken"):
        check_stop(True)
    with pytest.raises(TypeError, match="callable"):
        _env(observers=["not callable"])
    assert observers_of(None) == () and observers_of(print) == (print,)


def test_evaluate_policy_reports_each_episode_and_the_end():
    rec = Recorder()
    env = _env()
    res = evaluate_policy(baseline_policy(), env, 4, 0, progress=False, observer=rec)
    ends = rec.of(EpisodeEnded)
    assert [e.episode for e in ends] == [0, 1, 2, 3]
    assert np.mean([e.success for e in ends]) == res["success_rate"]
    assert np.mean([e.manipulations for e in ends]) == res["mean_steps"]
    assert all(e.scans >= e.manipulations + 1 for e in ends)  # the reset's scan and one after each manipulation
    assert len(rec.of(ManipulationDone)) == sum(e.manipulations for e in ends)
    assert rec.events[-1] == RunEnded("finished", "evaluate", res)
    assert "stopped" not in res and env.observers == ()
    same = evaluate_policy(baseline_policy(), _env(), 4, 0, progress=False)
    assert same == res


def test_a_stopped_evaluation_ends_after_the_manipulation_in_flight_and_leaves_that_episode_out():
    full = evaluate_policy(baseline_policy(), _env(), 6, 0, progress=False, record=True)
    stop = StopToken()
    rec = StopAfter(stop, 4)
    res = evaluate_policy(baseline_policy(), _env(), 6, 0, progress=False, record=True, observer=rec, stop=stop)
    assert res["stopped"] and len(rec.of(ManipulationDone)) == 4  # none after the one in flight
    ends = rec.of(EpisodeEnded)
    assert res["episodes"] == len(ends) < 6
    assert {r["episode"] for r in res["records"]} == set(range(len(ends)))
    key = [(r["episode"], r["step"], r["reward"]) for r in full["records"]]
    assert [(r["episode"], r["step"], r["reward"]) for r in res["records"]] == key[: len(res["records"])]
    assert rec.events[-1].status == "stopped"
    already = StopToken()
    already.request()
    none = evaluate_policy(baseline_policy(), _env(), 3, 0, progress=False, stop=already)
    assert none["episodes"] == 0 and none["stopped"] and np.isnan(none["success_rate"])
