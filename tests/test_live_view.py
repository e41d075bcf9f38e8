"""The live view's widget: its DOM contract, runs in the background, the Stop button, the mode indicator."""

import time

import ipywidgets as widgets
import pytest

from atomlib.agent import SACConfig
from atomlib.backends import open_backend
from atomlib.data import read_episode_log
from atomlib.env import AtomManipulationEnv
from atomlib.events import ScanTaken
from atomlib.live import LiveView
from atomlib.planning.designs import get_design
from atomlib.policies import baseline_policy
from tests.observers import Recorder


@pytest.fixture
def scope():
    s = open_backend("sim", seed=1)
    yield s
    s.close()


@pytest.fixture
def view(scope):
    v = LiveView(scope, min_interval_s=0.0, dpi=30)
    yield v
    v.close()


def _env(scope, **kw):
    return AtomManipulationEnv(backend=scope, **{"scan_pixels": 48, **kw})


def _until(condition, timeout_s=60.0):
    t0 = time.perf_counter()
    while not condition():
        assert time.perf_counter() - t0 < timeout_s, "timed out"
        time.sleep(0.01)


def test_the_dom_contract(view):
    assert "atomlib-live" in view.widget._dom_classes and isinstance(view.widget, widgets.Box)
    assert view.frame_label._dom_classes == ("atomlib-live-frame",) and view.frame_label.value == "frame 0"
    assert isinstance(view.stop_button, widgets.Button) and view.stop_button.description == "Stop"
    assert view.stop_button._dom_classes == ("atomlib-live-stop",)
    assert view.mode_label._dom_classes == ("atomlib-live-mode",) and view.mode_label.value == "SIMULATOR"
    assert view.status_label._dom_classes == ("atomlib-live-status",) and view.status_label.value == "idle"
    inside = [view.frame_label, view.stop_button, view.mode_label, view.status_label, view.image]

    def walk(w):
        yield w
        for c in getattr(w, "children", ()):
            yield from walk(c)

    assert all(any(w is x for x in walk(view.widget)) for w in inside)
    assert "application/vnd.jupyter.widget-view+json" in view._repr_mimebundle_()


def test_an_evaluation_runs_in_the_background_and_the_view_counts_its_frames(view, scope):
    rec = Recorder()
    view.run_evaluation(baseline_policy(), _env(scope, observers=rec), 3, 0)
    assert view.running and view.status_label.value in ("idle", "running")
    res = view.wait()
    assert res["episodes"] == 3 and not res["stopped"]
    scans = len(rec.of(ScanTaken))  # the env's observers see the env's events
    assert view.frame_label.value == f"frame {scans}" and view.status_label.value == "finished"
    assert view.image.value[:8] == b"\x89PNG\r\n\x1a\n" and view.stop_button.disabled
    assert "episodes 3" in view.metrics_label.value


def test_the_stop_button_ends_a_run_after_the_manipulation_in_flight(view, scope):
    view.run_evaluation(baseline_policy(), _env(scope), 500, 0)
    _until(lambda: view.model.snapshot().manipulations >= 3)
    _until(lambda: not view.stop_button.disabled)
    assert view.status_label.value == "running"
    view.stop_button.click()
    res = view.wait()
    assert res["stopped"] and res["episodes"] < 500
    assert view.status_label.value == "stopped" and view.stop_button.disabled


def test_training_stopped_from_the_view_resumes_with_every_episode_once(view, scope, tmp_path):
    env = AtomManipulationEnv(tip="tip1", sim_seed=0, fast=True)
    kw = {"config": SACConfig(hidden_sizes=(16, 16)), "episodes": 8, "out_dir": tmp_path, "durable": False,
          "checkpoint_every": 3}
    view.run_training(env, **kw)
    _until(lambda: view.model.snapshot().episodes >= 2)
    view.stop()
    first = view.wait()
    assert first["stopped"] and view.status_label.value == "stopped"
    view.run_training(env, resume=True, **kw)
    second = view.wait()
    assert not second["stopped"] and second["episodes"] == 8 and view.status_label.value == "finished"
    log = read_episode_log(tmp_path / "log")
    assert sorted(log["episode"].unique()) == list(range(8))
    assert log.groupby(["episode", "step"]).size().max() == 1


def test_wait_presses_stop_after_its_timeout_and_one_run_at_a_time(view, scope):
    view.run_evaluation(baseline_policy(), _env(scope), 500, 0)
    with pytest.raises(RuntimeError, match="a run is going"):
        view.run_evaluation(baseline_policy(), _env(scope), 1, 0)
    res = view.wait(timeout_s=0.5)
    assert res["stopped"] and view.status_label.value == "stopped"


def test_a_failing_run_is_shown_and_raised_by_wait(view):
    def broken(observer, stop):
        raise RuntimeError("the tip crashed")

    view.start(broken)
    with pytest.raises(RuntimeError, match="tip crashed"):
        view.wait()
    assert view.status_label.value == "failed" and "tip crashed" in view.model.snapshot().error


def test_a_build_shows_its_plan():
    mic = open_backend("sim", tip="tip2", seed=7)
    lo, hi = get_design("kagome_unit").bounding_box_nm()
    mic.deposit_random(12, lo - 2, hi + 2)
    v = LiveView(mic, min_interval_s=0.0, dpi=30)
    v.run_build("kagome_unit")
    result = v.wait()
    s = v.model.snapshot()
    assert result.summary["status"] == "complete" and v.status_label.value == "finished"
    assert s.plan_path_nm is not None and s.sites_nm.shape == (8, 2) and s.what == "build"
    assert s.manipulations == result.summary["manipulations"] and s.frames == result.summary["scans"]
    v.close()
    mic.close()


def test_a_thread_bound_driver_is_opened_and_run_on_the_views_instrument_thread_and_the_mode_changes_only_on_update():
    v = LiveView(min_interval_s=0.0, dpi=30)
    assert v.mode_label.value == ""
    dry = v.open("createc", dry_run=True, seed=0)  # Createc's COM proxy belongs to the thread that made it
    v.flush()
    assert v.mode_label.value == "DRY-RUN"
    with pytest.raises(Exception, match="thread"):
        dry.scan(None, 500.0)  # not from this one
    armed = v.call(open_backend, "createc-emulator", seed=0)
    v.scope = armed  # nothing polls the scope: the indicator stays until the arm step says so
    v.run_evaluation(baseline_policy(), _env(dry, scan_pixels=32), 1, 0)
    with pytest.raises(RuntimeError, match="a run is going"):
        v.call(dry.close)
    assert v.wait()["episodes"] == 1
    assert v.mode_label.value == "DRY-RUN"
    assert v.update_mode() == "ARMED"
    v.flush()
    assert v.mode_label.value == "ARMED"
    v.call(dry.close)
    v.call(armed.close)
    other = LiveView(mode="SIMULATOR", dpi=30)
    assert other.mode_label.value == "SIMULATOR"
    with pytest.raises(ValueError, match="DRY-RUN"):
        LiveView(mode="LIVE")
    with pytest.raises(ValueError, match="min_interval_s"):
        LiveView(mode="ARMED", min_interval_s=-1)
    for x in (v, other):
        x.close()
