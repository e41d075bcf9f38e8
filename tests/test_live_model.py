"""The live view's logic: what LiveModel keeps from a run's events (no widgets, no browser)."""

import math
import threading

import numpy as np
import pytest

from atomlib.env import AtomManipulationEnv
from atomlib.events import EpisodeEnded, ManipulationDone, PlanUpdated, RunEnded, ScanTaken, TargetSet
from atomlib.instrument import Manipulation, Scan, ScanRegion
from atomlib.live import LiveFigure, LiveModel
from atomlib.policies import baseline_policy, evaluate_policy


def _scan(center=(0.0, 0.0)):
    z = np.zeros((16, 16))
    return Scan(z, z.copy(), ScanRegion(center, 7.0, 16), 500.0)


def _manipulation():
    t = np.linspace(0, 0.1, 20)
    return Manipulation(np.zeros(2), np.ones(2), 10.0, 5.0, np.full(20, 5e-8), t, t, np.zeros(20), t)


def test_scans_count_as_frames_and_keep_their_adatoms():
    m = LiveModel()
    assert m.snapshot().frames == 0 and m.snapshot().status == "idle"
    m(ScanTaken(_scan(), np.array([[1.0, 2.0]]), "env"))
    m(ScanTaken(_scan((1.0, 0.0)), np.zeros((0, 2)), "env"))
    s = m.snapshot()
    assert s.frames == 2 and s.scan.region.center_nm == (1.0, 0.0) and s.adatoms_nm.shape == (0, 2)


def test_target_manipulation_and_plan_are_kept_the_plan_in_the_instrument_frame():
    m = LiveModel()
    m(TargetSet(np.array([1.0, 1.0]), np.array([0.0, 0.0])))
    man = _manipulation()
    m(ManipulationDone(man, 0))
    m(PlanUpdated(np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[2.0, 2.0]]), np.zeros((3, 2)), np.array([0.5, -0.5])))
    s = m.snapshot()
    np.testing.assert_allclose(s.target_nm, [1, 1])
    assert s.manipulation is man and s.manipulations == 1
    np.testing.assert_allclose(s.plan_path_nm, [[0.5, -0.5], [1.5, -0.5]])
    np.testing.assert_allclose(s.sites_nm, [[2.5, 1.5]])


def test_rolling_success_error_and_scans_per_manipulation_over_the_window():
    m = LiveModel(window=2)
    for ep, (ok, err, steps, scans) in enumerate([(True, 0.1, 2, 3), (False, 0.9, 5, 6), (True, 0.3, 1, 4)]):
        m(EpisodeEnded(ep, ok, err, steps, scans))
    s = m.snapshot()
    assert s.episodes == 3 and s.success == (True, False, True)
    assert s.rolling_success == (1.0, 0.5, 0.5)
    assert s.rolling_error_nm == pytest.approx((0.1, 0.1, 0.3))  # mean over the window's successes
    assert s.scans_per_manipulation == pytest.approx((1.5, 1.2, 4.0))
    assert s.rolling_scans_per_manipulation == pytest.approx((1.5, 1.35, 2.6))
    m(EpisodeEnded(3, False, math.nan, 0, 1))  # no manipulation: no ratio
    assert math.isnan(m.snapshot().scans_per_manipulation[-1])
    assert m.snapshot().rolling_scans_per_manipulation[-1] == pytest.approx(4.0)


def test_mode_and_status_take_only_their_values_and_a_run_end_keeps_its_summary():
    m = LiveModel(mode="DRY-RUN")
    assert m.snapshot().mode == "DRY-RUN"
    with pytest.raises(ValueError, match="ARMED"):
        m.set_mode("armed")
    with pytest.raises(ValueError, match="running"):
        m.set_status("busy")
    with pytest.raises(TypeError, match="event"):
        m("a scan")
    with pytest.raises(ValueError, match="window"):
        LiveModel(window=0)
    m(ScanTaken(_scan(), np.zeros((0, 2))))
    m(EpisodeEnded(0, True, 0.1, 1, 2))
    m.begin_run()  # a new run: its own episodes, the frames go on
    s = m.snapshot()
    assert s.episodes == 0 and s.rolling_success == () and s.frames == 1 and s.scan is not None
    m(RunEnded("stopped", "train", {"episodes": 3}))
    s = m.snapshot()
    assert s.status == "running" and s.ended == "stopped" and s.result == {"episodes": 3} and s.what == "train"


def test_every_change_is_counted_and_announced_and_concurrent_events_are_not_lost():
    calls = []
    m = LiveModel(on_change=lambda: calls.append(1))
    m(ScanTaken(_scan(), np.zeros((0, 2))))
    m.set_status("running")
    s = m.snapshot()
    assert s.version == 2 and s.figure_version == 1 and len(calls) == 2  # the status is no figure change

    def feed():
        for _ in range(500):
            m(ScanTaken(_scan(), np.zeros((0, 2))))

    threads = [threading.Thread(target=feed) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert m.snapshot().frames == 1 + 4 * 500


def test_the_model_follows_a_real_evaluation_and_the_figure_draws_it():
    m = LiveModel(window=100)
    env = AtomManipulationEnv(tip="tip1", sim_seed=2, scan_pixels=64)
    res = evaluate_policy(baseline_policy(), env, 3, 0, progress=False, observer=m)
    s = m.snapshot()
    assert s.episodes == 3 and s.rolling_success[-1] == res["success_rate"]
    assert s.manipulations == round(res["mean_steps"] * 3)
    assert s.frames >= s.manipulations + 3 and s.result == res and s.ended == "finished"
    png = LiveFigure(dpi=40).png(s)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert LiveFigure(dpi=40).png(LiveModel().snapshot())[:4] == b"\x89PNG"  # nothing to show yet
