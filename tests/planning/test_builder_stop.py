"""Stopping a build (a live view's Stop button) and resuming it; what a build tells its observers."""

from atomlib.data.store import EpisodeLog
from atomlib.events import ManipulationDone, PlanUpdated, RunEnded, ScanTaken, StopToken, TargetSet
from atomlib.planning.builder import Builder
from atomlib.planning.designs import get_design
from atomlib.planning.sim_build import run_build
from atomlib.sim.microscope import SimulatedMicroscope
from tests.observers import StopAfter


def test_a_stopped_build_ends_after_the_manipulation_in_flight_and_build_resume_completes_it(tmp_path):
    stop = StopToken()
    rec = StopAfter(stop, 3)
    res = run_build("kagome_unit", "baseline", "tip2", 7, out_dir=tmp_path, progress=False, observer=rec, stop=stop)
    assert res["status"] == "stopped" and res["manipulations"] == 3
    assert any("stopped after 3" in e for e in res["events"])
    assert EpisodeLog(tmp_path / "log").episodes() == [0, 1, 2]
    kinds = [type(e) for e in rec.events]
    assert kinds[-1] is RunEnded and rec.events[-1].status == "stopped"
    # each manipulation: its plan, its target, the manipulation, then the local scan
    first = kinds.index(PlanUpdated)
    assert kinds[first:first + 4] == [PlanUpdated, TargetSet, ManipulationDone, ScanTaken]
    assert kinds[:first] == [ScanTaken] * first and first >= 1  # the survey
    survey = rec.events[0]
    assert survey.source == "build" and survey.adatoms_nm.shape[1] == 2 and len(survey.adatoms_nm) >= 8
    plan = rec.events[first]
    assert plan.sites_nm.shape == (8, 2) and plan.path_nm.shape[1] == 2
    third = [i for i, k in enumerate(kinds) if k is ManipulationDone][2]
    assert set(kinds[third + 1:-1]) == {ScanTaken}  # its local scan, and no final survey
    done = run_build("kagome_unit", "baseline", "tip2", 7, out_dir=tmp_path, progress=False, resume=True)
    assert done["status"] == "complete" and done["on_design_site_fraction"] == 1.0
    assert EpisodeLog(tmp_path / "log").episodes() == list(range(done["manipulations"]))


def test_a_builder_stopped_on_a_microscope_resumes_on_the_same_one(tmp_path):
    mic = SimulatedMicroscope(tip="tip2", seed=7)
    lo, hi = get_design("kagome_unit").bounding_box_nm()
    mic.deposit_random(12, lo - 2, hi + 2)
    stop = StopToken()
    res = Builder(mic, "kagome_unit", out_dir=tmp_path, progress=False, observer=StopAfter(stop, 2), stop=stop).run()
    assert res.summary["status"] == "stopped" and res.summary["manipulations"] == 2 and res.after_scans == []
    again = Builder(mic, "kagome_unit", out_dir=tmp_path, progress=False, resume=True).run()
    assert again.summary["status"] == "complete"
    assert EpisodeLog(tmp_path / "log").episodes() == list(range(again.summary["manipulations"]))
