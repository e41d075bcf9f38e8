"""The assembly loop end to end on the simulator: builds, bad input, partial builds, crashes and resume."""

import argparse
import json
import math
import pickle

import matplotlib
import numpy as np
import pytest

from atomlib.cli_runs import add_build_parser
from atomlib.data.store import EpisodeLog
from atomlib.figures.build import fig3c_build, fig_s9_units
from atomlib.instrument import SafetyError, SafetyLimits
from atomlib.planning.builder import Builder
from atomlib.planning.designs import BuildError, Design, get_design
from atomlib.planning.records import BuildConfig
from atomlib.planning.sim_build import SimulatedCrash, run_build
from atomlib.sim.microscope import SimulatedMicroscope
from atomlib.sim.presets import get_species
from atomlib.vision import blob_reference, resolve_pairs

A = 0.288


class Proxy:
    """A Microscope that records what is asked of a simulator and can refuse manipulations after a number."""

    def __init__(self, mic, fail_after=None):
        self.mic, self.limits, self.species = mic, mic.limits, mic.species
        self.regions, self.n, self.fail_after = [], 0, fail_after

    def scan(self, region, bias_mV):
        self.regions.append(region)
        return self.mic.scan(region, bias_mV)

    def lateral_manipulation(self, start_nm, end_nm, bias_mV, conductance_uA_per_V):
        if self.fail_after is not None and self.n >= self.fail_after:
            raise SafetyError("proxy refuses this manipulation")
        self.n += 1
        return self.mic.lateral_manipulation(start_nm, end_nm, bias_mV, conductance_uA_per_V)

    def close(self):
        self.mic.close()

    def true_adatom_positions_nm(self):
        return self.mic.true_adatom_positions_nm()

    def true_nearest_site_nm(self, p):
        return self.mic.true_nearest_site_nm(p)

    @property
    def drift_offset_nm(self):
        return self.mic.drift_offset_nm

    @property
    def lattice(self):
        return self.mic.lattice


def _deposited(design, n, seed, tip="tip2", limits=None):
    m = SimulatedMicroscope(tip=tip, seed=seed, limits=limits)
    lo, hi = get_design(design).bounding_box_nm()
    m.deposit_random(n, lo - 2, hi + 2)
    return m


def test_kagome_unit_builds_on_its_adsorption_sites_and_logs_every_manipulation(tmp_path):
    res = run_build("kagome_unit", "baseline", "tip2", 0, out_dir=tmp_path, progress=False, return_result=True)
    s = res.summary
    assert s["status"] == "complete"
    assert s["dimers_formed"] == 0 and s["true_pairs_closer_than_a"] == 0
    assert s["on_design_site_fraction"] == 1.0 and s["all_within_a_over_sqrt3"]
    assert s["manipulations"] <= s["moves_lower_bound"] + s["parking_lower_bound"] + 4
    assert s["registry_vs_truth"]["same_site_fraction"] == 1.0
    for key in ("atoms", "manipulations", "scans", "dimers_formed", "placed_fraction", "mean_site_error_nm",
                "on_design_site_fraction", "planning_s"):
        assert key in s
    log = EpisodeLog(tmp_path / "log")
    assert log.episodes() == list(range(s["manipulations"]))
    df = log.read()
    assert np.all(np.isfinite(df["true_error_nm"])) and df["scanned"].all()
    assert len(log.trace(0, 0)) > 100
    assert json.loads((tmp_path / "build_result.json").read_text())["manipulations"] == s["manipulations"]


def test_same_seed_same_build():
    a = run_build("kagome_unit", "baseline", "tip2", 4, progress=False, return_result=True)
    b = run_build("kagome_unit", "baseline", "tip2", 4, progress=False, return_result=True)
    assert a.summary["manipulations"] == b.summary["manipulations"]
    assert [m["atom_after_nm"] for m in a.moves] == [m["atom_after_nm"] for m in b.moves]


def test_a_build_folder_is_the_same_files_for_the_same_seed_under_a_fixed_source_date(tmp_path, monkeypatch):
    # a pipeline stage fixes SOURCE_DATE_EPOCH: the folder then holds no clock reading (rows' times, the state's
    # planning times), so dvc.lock's hash of it stays put; the summary still reports the planning time
    import hashlib

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "0")
    outs = [run_build("kagome_unit", "baseline", "tip2", 4, out_dir=tmp_path / n, progress=False, return_result=True)
            for n in ("a", "b")]
    files = [{p.relative_to(tmp_path / n).as_posix(): hashlib.md5(p.read_bytes()).hexdigest()
              for p in sorted((tmp_path / n).rglob("*")) if p.is_file()} for n in ("a", "b")]
    assert files[0] == files[1] and len(files[0]) > 1
    assert outs[0].summary["planning_s"] > 0
    state = json.loads(next((tmp_path / "a").glob("*.json")).read_text())
    assert state.get("planning_s", 0.0) == 0.0


def test_sites_closer_than_a_are_refused_before_anything_is_scanned():
    m = _deposited("kagome_unit", 12, 0)
    tight = Design("dimer", np.array([[0, 0, 0], [0, 0, 1], [20, 0, 0]]))  # fcc + its hcp neighbour: a/√3 apart
    with pytest.raises(BuildError, match="dimer"):
        Builder(m, tight, progress=False).run()
    assert m.n_manipulations == 0 and m.n_scans == 0
    near = Design("near", np.array([[0, 0, 0], [2, 0, 0], [20, 0, 0]]))  # 2a = 0.576 nm < the safety radius
    with pytest.raises(BuildError, match="safety radius"):
        Builder(m, near, progress=False).run()
    assert m.n_manipulations == 0


def test_more_sites_than_adatoms_is_refused_before_anything_moves():
    m = _deposited("kagome_unit", 5, 1)
    with pytest.raises(BuildError, match="only 5 adatoms"):
        Builder(m, "kagome_unit", progress=False).run()
    assert m.n_manipulations == 0


def test_sites_outside_the_tips_frame_are_refused():
    lim = SafetyLimits(bias_mV=(1.0, 20.0), conductance_uA_per_V=(0.5, 10.0), frame_half_width_nm=4.0)
    m = _deposited("kagome_unit", 12, 2, limits=lim)
    with pytest.raises(BuildError, match="outside the tip's allowed frame"):
        Builder(m, "kagome_unit", progress=False).run()
    assert m.n_manipulations == 0


def test_a_refused_manipulation_mid_build_ends_it_reported_with_the_log_saved(tmp_path):
    p = Proxy(_deposited("kagome_unit", 12, 3), fail_after=3)
    res = Builder(p, "kagome_unit", out_dir=tmp_path, progress=False).run()
    assert res.summary["status"] == "aborted" and "refuses" in res.summary["error"]
    assert len(EpisodeLog(tmp_path / "log")) == 3
    state = json.loads((tmp_path / "build_state.json").read_text())
    assert state["status"] == "aborted" and state["manipulations"] == 3


def test_budget_spent_gives_a_partial_build_with_the_log_saved(tmp_path):
    res = run_build("kagome_unit", "baseline", "tip2", 5, out_dir=tmp_path, progress=False,
                    config=BuildConfig(max_manipulations=2))
    assert res["status"] == "partial" and res["manipulations"] == 2
    assert res["placed_fraction"] < 1.0
    assert len(EpisodeLog(tmp_path / "log")) == 2


class DeadSpot(Proxy):
    """A sample with a defect: the tip cannot bring an adatom within 0.6 nm of ``spot_nm`` (the move stops short)."""

    def __init__(self, mic, spot_nm):
        super().__init__(mic)
        self.spot = np.asarray(spot_nm, dtype=float)

    def lateral_manipulation(self, start_nm, end_nm, bias_mV, conductance_uA_per_V):
        end = np.asarray(end_nm, dtype=float)
        if np.linalg.norm(end - self.spot) < 0.6:
            end = np.asarray(start_nm, dtype=float) + 1e-3  # the adatom does not follow
        return super().lateral_manipulation(start_nm, end, bias_mV, conductance_uA_per_V)


def test_an_unreachable_site_is_given_up_and_reported_as_a_partial_build(tmp_path):
    m = _deposited("kagome_unit", 12, 6)
    probe = Builder(m, "kagome_unit", progress=False)
    probe.atoms = probe.survey(*probe._work_box())[0]
    probe.registry = None
    probe.cfg = BuildConfig(registry="none")
    probe.place()
    spot = probe.sites[0]  # where site 0 goes (the placement is deterministic)
    cfg = BuildConfig(registry="none", max_attempts_per_site=3)
    res = Builder(DeadSpot(_deposited("kagome_unit", 12, 6), spot), "kagome_unit", config=cfg, out_dir=tmp_path,
                  progress=False).run()
    assert res.summary["status"] == "partial"
    assert any("given up" in e for e in res.summary["events"])
    assert res.summary["placed_fraction"] == pytest.approx(7 / 8)
    assert len(EpisodeLog(tmp_path / "log")) == res.summary["manipulations"]


def test_crash_mid_build_then_resume_completes_with_every_manipulation_logged_once(tmp_path):
    with pytest.raises(SimulatedCrash):
        run_build("kagome_unit", "baseline", "tip2", 7, out_dir=tmp_path, progress=False, crash_after=3)
    assert len(EpisodeLog(tmp_path / "log")) == 3
    with pytest.raises(BuildError, match="already holds a build"):
        run_build("kagome_unit", "baseline", "tip2", 7, out_dir=tmp_path, progress=False)
    res = run_build("kagome_unit", "baseline", "tip2", 7, out_dir=tmp_path, progress=False, resume=True)
    assert res["status"] == "complete" and res["on_design_site_fraction"] == 1.0
    log = EpisodeLog(tmp_path / "log")
    assert log.episodes() == list(range(res["manipulations"]))
    assert any("resumed" in e for e in res["events"])


def test_resume_drops_a_logged_manipulation_the_sample_checkpoint_does_not_have(tmp_path):
    with pytest.raises(SimulatedCrash):
        run_build("kagome_unit", "baseline", "tip2", 8, out_dir=tmp_path, progress=False, crash_after=3)
    pk = tmp_path / "microscope.pkl"
    payload = pickle.loads(pk.read_bytes())
    payload["manipulations"] = 2  # as if the process died between the log row and the sample checkpoint
    pk.write_bytes(pickle.dumps(payload))
    res = run_build("kagome_unit", "baseline", "tip2", 8, out_dir=tmp_path, progress=False, resume=True)
    assert res["status"] == "complete"
    assert EpisodeLog(tmp_path / "log").episodes() == list(range(res["manipulations"]))
    assert (tmp_path / "log" / "superseded").is_dir()


def test_small_scan_frames_tile_the_survey_within_the_safety_limit():
    sp = get_species("ag")
    lim = SafetyLimits(bias_mV=sp.limits.bias_mV, conductance_uA_per_V=sp.limits.conductance_uA_per_V,
                       max_travel_nm=4.0, max_scan_size_nm=8.0)
    p = Proxy(_deposited("kagome_unit", 12, 9, limits=lim))
    res = Builder(p, "kagome_unit", progress=False).run()
    assert res.summary["status"] == "complete"
    assert max(r.size_nm for r in p.regions) <= 8.0
    assert len(res.before_scans) >= 4  # the 10 × 12.6 nm survey in several tiles


def test_progress_bar_goes_to_stderr(capsys):
    run_build("kagome_unit", "baseline", "tip2", 10, progress=True)
    err = capsys.readouterr().err
    assert "build kagome_unit" in err


def test_any_callable_policy_plugs_in():
    def policy(obs):
        # The paper's baseline written by hand in the env's normalised action: tip from the adatom to the target
        # + 0.1 nm (end range ±2 nm), 10 mV (5–15) and 6 µA/V (3–6).
        v = np.asarray(obs["desired_goal"]) - np.asarray(obs["achieved_goal"])
        end = v + 0.1 * v / np.linalg.norm(v)
        return np.concatenate([[0.0, 0.0], np.clip(end / 2.0, -1, 1), [0.0, 1.0]]).astype(np.float32)

    res = run_build("kagome_unit", policy, "tip2", 11, progress=False)
    assert res["status"] == "complete" and res["dimers_formed"] == 0


def test_cli_subcommand_registers_and_returns_the_json_fields():
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command", required=True)
    add_build_parser(sub)
    args = parser.parse_args(["build", "--design", "kagome_unit", "--tip", "tip2", "--seed", "12", "--quiet"])
    out = args.func(args)
    json.dumps(out)
    for key in ("atoms", "manipulations", "scans", "dimers_formed", "placed_fraction", "mean_site_error_nm",
                "on_design_site_fraction", "planning_s"):
        assert key in out


def test_unresolved_pairs_are_split_from_the_image():
    m = SimulatedMicroscope(tip="tip2", seed=0)
    lat = m.lattice
    pair, _ = lat.nearest_site(np.array([[0.0, 0.0], [0.6, 0.1]]))  # 0.6 nm apart: one bump for vision
    singles, _ = lat.nearest_site(np.array([[-2.5, 2.5], [2.5, 2.5], [-2.5, -2.5], [2.5, -2.0]]))
    m.place_adatoms(np.concatenate([pair, singles]))
    from atomlib.instrument import ScanRegion
    from atomlib.vision import locate_adatoms

    scan = m.scan(ScanRegion((0.0, 0.0), 8.0, 146))
    seen = locate_adatoms(scan)
    atoms, clusters = resolve_pairs(scan, seen, blob_reference(scan, seen))
    truth = m.true_adatom_positions_nm()
    assert len(atoms) == 6 and len(clusters) == 0
    assert np.max(np.min(np.linalg.norm(truth[:, None] - atoms[None], axis=2), axis=1)) < 0.05


def test_figures_draw_the_build():
    res = run_build("kagome_unit", "baseline", "tip2", 13, progress=False, return_result=True)
    f = fig3c_build(res.before_scans, res.after_scans, res.sites_nm, res.moves, res.drift_nm)
    g = fig_s9_units(res.before_scans, res.after_scans, res.sites_nm, res.design.units, res.moves, res.drift_nm)
    assert isinstance(f, matplotlib.figure.Figure) and len(f.axes) >= 2
    # the after panel shows the scanned area, not an empty strip beside it (the 1 nm zone may run past its edge)
    after = f.axes[1]
    ext = np.array([im.get_extent() for im in after.images])
    (x0, x1), (y0, y1) = after.get_xlim(), after.get_ylim()
    assert x0 >= ext[:, 0].min() - 1e-9 and x1 <= ext[:, 1].max() + 1e-9
    assert y0 >= ext[:, 2].min() - 1e-9 and y1 <= ext[:, 3].max() + 1e-9
    assert g.axes[0].get_title().startswith("unit 1")
    with pytest.raises(ValueError, match="at least one unit"):
        fig_s9_units(res.before_scans, res.after_scans, res.sites_nm, [], res.moves)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_kagome42_from_random_deposits(seed):
    s = run_build("kagome42", "baseline", "tip2", seed, progress=False)
    assert s["status"] == "complete" and s["dimers_formed"] == 0
    assert s["all_within_a_over_sqrt3"] and s["on_design_site_fraction"] >= 0.95
    assert s["manipulations"] <= 55
    assert s["planning_s"] <= 1.0
    assert s["adatoms_deposited"] == 63


@pytest.mark.slow
def test_rrt_planner_and_the_papers_choices_also_build():
    cfg = BuildConfig(planner="rrt", cost="distance", align=False, registry="none")
    s = run_build("kagome_unit", "baseline", "tip2", 14, progress=False, config=cfg)
    assert s["status"] == "complete" and s["dimers_formed"] == 0
    assert s["all_within_a_over_sqrt3"]
    assert math.isfinite(s["mean_site_error_nm"])


def test_a_trained_agents_checkpoint_folder_plugs_in(tmp_path):
    agent_mod = pytest.importorskip("atomlib.agent")
    ag = agent_mod.SACAgent(agent_mod.SACConfig.paper(), seed=0)  # untrained: only the plumbing is tested
    (tmp_path / "run").mkdir()
    agent_mod.save_checkpoint(tmp_path / "run", {"config": ag.config.to_dict(), "agent": ag.state_dict(),
                                                 "episodes_done": 0}, durable=False)
    res = run_build("kagome_unit", str(tmp_path / "run"), "tip2", 0, progress=False,
                    config=BuildConfig(max_manipulations=3))
    assert res["manipulations"] == 3 and res["status"] == "partial"
    with pytest.raises(BuildError, match="neither"):
        run_build("kagome_unit", str(tmp_path / "missing"), "tip2", 0, progress=False)


def test_spares_inside_the_footprint_are_parked_beyond_1_nm_and_their_moves_counted():
    """A clean build (the paper's Fig. 3c): spare adatoms in the unit's middle and right beside it leave the area
    within 1 nm of its footprint; the parking moves are manipulations like any other."""
    d = get_design("kagome_unit")
    sites = d.nominal_positions_nm()
    rng = np.random.default_rng(3)
    atoms = sites + rng.normal(0, 0.6, sites.shape)  # every site with an adatom near it
    lo, hi = sites.min(axis=0), sites.max(axis=0)
    spares = np.array([sites.mean(axis=0) + [0.1, 0.2], [lo[0] - 0.6, sites.mean(axis=0)[1]],
                       [hi[0] + 4.0, hi[1] + 3.0]])  # the middle, 0.6 nm off the left edge, far away
    m = SimulatedMicroscope(tip="tip2", seed=5)
    m.place_adatoms(np.vstack([atoms, spares]))
    s = Builder(m, d, "baseline", BuildConfig(), progress=False).run().summary
    assert s["status"] == "complete" and s["placed_fraction"] == 1.0
    assert s["stray_adatoms_near_footprint"] == 0 and s["nearest_stray_nm"] > 1.0
    assert s["park_manipulations"] >= 2  # the middle one and the one beside the edge
    assert s["parking_lower_bound"] >= 1 and s["atoms_to_move"] >= 2
    assert s["manipulations"] >= s["park_manipulations"] + 1
    assert s["one_move_lower_bound"] <= s["atoms_to_move"] <= s["moves_lower_bound"] + s["parking_lower_bound"]


def test_a_spare_by_the_survey_edge_is_parked_beyond_it_when_the_survey_holds_no_free_spot():
    """The placement may move the design towards the survey's edge; a spare inside the structure there still
    gets a spot outside the keep-clear zone (beyond the survey, where the scan after the move sees it)."""
    from atomlib.planning.footprint import Footprint

    m = SimulatedMicroscope(tip="tip2", seed=0)
    b = Builder(m, "kagome42", "baseline", BuildConfig(), progress=False)
    lo, _ = b._work_box()
    nominal = b.design.nominal_positions_nm(b.center)
    b.sites = nominal + [0.0, lo[1] + 0.9 - nominal[:, 1].min()]  # zone + margin 1.1 nm past the survey
    row = b.sites[np.abs(b.sites[:, 1] - b.sites[:, 1].min()) < 0.01]
    mid = row[np.argsort(np.abs(row[:, 0] - b.sites[:, 0].mean()))[:2]]  # the bottom row's middle pair
    b.atoms = np.vstack([b.sites, mid.mean(axis=0) + [0.0, 0.4]])  # a spare just inside the bottom edge
    goal, path = b._park_goal(len(b.atoms) - 1, 0)
    assert goal is not None and path is not None
    assert Footprint(b.sites).signed_distance_nm(goal[None])[0] >= BuildConfig().keep_clear_nm + 0.3 - 1e-9
