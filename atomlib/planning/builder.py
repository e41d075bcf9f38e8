"""The assembly loop: scan, locate, place the design, assign, plan, move one segment, re-scan, repeat.

:class:`Builder` drives any :class:`~atomlib.instrument.Microscope`. It sees the sample only through scans
(:func:`atomlib.vision.locate_adatoms`) and never asks a simulator for the truth while building; the truth is read
once at the end, for the report, when the backend offers it (:mod:`atomlib.planning.score`).

One iteration:

1. the sites already filled (an adatom within the site tolerance) are done; every other adatom is free;
2. the free adatoms are assigned to the open sites (:func:`~atomlib.planning.assign.assign`, cost in
   manipulations), and spare adatoms inside the structure's keep-clear zone (within ``keep_clear_nm`` of the
   design's footprint, :mod:`atomlib.planning.footprint`) get a parking cost: the straight moves out of it;
3. the first move that can be planned (spare adatoms in the way first, then sites from the structure's centre
   outwards) is planned with the exact any-angle planner around every other adatom (safety radius), and its
   first segment (≤ ``max_segment_nm``) is handed to the policy as a one-step goal;
4. one lateral manipulation, one local scan around it (updating the adatoms and the drift estimate), one row
   in the episode log; then back to 1. A failed or surprising move needs no special case: the next iteration
   re-plans from what the scan shows.

Positions are kept in the *surface* frame (the instrument frame at the survey, corrected for the drift that
the builder measures from adatoms that did not move and, once the registry is known, from the lattice itself).
Everything a restart needs is written after every manipulation (:class:`~atomlib.data.store.EpisodeLog` for the
manipulations, ``build_state.json`` for the plan), so a crashed build resumes where it stopped, and so does one
ended by a :class:`~atomlib.events.StopToken` (status ``stopped``: after the manipulation in flight, without the
final survey). Observers get the build's :mod:`atomlib.events`: every scan with the adatoms found in it, each
planned move, each segment's target and manipulation.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from atomlib import events as run_events
from atomlib.data.schema import clock_is_fixed
from atomlib.data.store import EpisodeLog, write_json
from atomlib.instrument import GroundTruth, Microscope, SafetyError, ScanRegion
from atomlib.lattice import A_AG111_NM, success_threshold_nm
from atomlib.planning.accounting import manipulation_breakdown
from atomlib.planning.aim import AimModel
from atomlib.planning.assign import assign
from atomlib.planning.build_log import log_row
from atomlib.planning.designs import BuildError, Design, get_design
from atomlib.planning.footprint import Footprint
from atomlib.planning.paths import plan_path, segment_clearance_nm, split_path
from atomlib.planning.placement import check_atoms, check_design, park_cost, place_design, site_tolerance_nm
from atomlib.planning.policy_adapter import PolicyDriver, make_policy, policy_reach
from atomlib.planning.records import BuildConfig, BuildResult, BuildState, PlannedMove, PlanningClock
from atomlib.planning.registry import (
    RegistryEstimate,
    estimate_registry,
    orientation_from_displacements,
)
from atomlib.planning.score import orientation_error_mrad, score_against_truth
from atomlib.planning.surface import dedupe, enclosing_frame, merge_local_scan, survey_drift, tile_frames
from atomlib.vision import BlobReference, VisionError, blob_reference, locate_adatoms, resolve_pairs

__all__ = ["PARK_BEYOND_SURVEY_NM", "PARK_MARGIN_NM", "Builder"]

PARK_MARGIN_NM = 0.3
"""Spare adatoms are parked this far beyond the keep-clear zone: a move lands within ~a/√3 of its target, and a
spare that lands back inside the zone is moved again, nm."""
PARK_BEYOND_SURVEY_NM = 1.0
"""How far beyond the survey's area a spare adatom may be parked when the area holds no free spot outside the
keep-clear zone, nm."""

class Builder:
    """Build a design out of the adatoms on a microscope's sample.

    Parameters
    ----------
    microscope : any Microscope backend.
    design : a :class:`~atomlib.planning.designs.Design` or a design name.
    policy : ``baseline``, ``tuned``, a checkpoint path, or a policy object (see :func:`make_policy`).
    config : :class:`BuildConfig`.
    center_nm : where the design's bounding-box centre goes nominally (instrument frame), nm.
    out_dir : folder for the episode log (``log/``) and the plan (``build_state.json``); None: nothing is
        written (tests, dry runs).
    resume : continue the build recorded in ``out_dir``.
    progress : tqdm progress bar on stderr.
    checkpoint_fn : called after every manipulation with the number done (the CLI pickles the simulator here,
        standing in for the physical sample that survives a crash).
    observer : callables given the build's :mod:`atomlib.events`.
    stop : a :class:`~atomlib.events.StopToken`: the build ends after the manipulation in flight, resumable.
    """

    def __init__(self, microscope: Microscope, design: Design | str, policy: Any = "baseline",
                 config: BuildConfig | None = None, *, center_nm=(0.0, 0.0), out_dir: str | os.PathLike | None = None,
                 resume: bool = False, progress: bool = True, checkpoint_fn: Callable[[int], None] | None = None,
                 tip: str | None = None, seed: int = 0,
                 observer: run_events.RunObserver | tuple[run_events.RunObserver, ...] | None = None,
                 stop: run_events.StopToken | None = None) -> None:
        if not isinstance(microscope, Microscope):
            raise TypeError(f"microscope must implement the Microscope protocol, got {type(microscope).__name__}")
        self.mic = microscope
        self.design = get_design(design)
        self.cfg = config if config is not None else BuildConfig()
        self.policy = make_policy(policy, tip, seed)
        self.driver = PolicyDriver(self.policy, microscope)
        self.reach = policy_reach(self.policy, self.driver.env.end_range_nm)
        self.center = np.asarray(center_nm, dtype=float).reshape(2)
        self.a_nm = float(getattr(getattr(microscope, "species", None), "a_nm", A_AG111_NM))
        self.scan_bias = self.cfg.scan_bias_mV if self.cfg.scan_bias_mV is not None else float(
            getattr(getattr(microscope, "species", None), "scan_bias_mV", 500.0))
        self.progress = progress
        self.checkpoint_fn = checkpoint_fn
        self.observers, self.stop = run_events.observers_of(observer), run_events.check_stop(stop)
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.resume = bool(resume)
        self.log = None
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            self.log = EpisodeLog(self.out_dir / "log")
            if not resume and (len(self.log) or (self.out_dir / BuildState.FILE).exists()):
                raise BuildError(f"{self.out_dir} already holds a build; pass resume=True (CLI: --resume) to continue it, or use a new folder")
        # state
        self.atoms = np.zeros((0, 2))  # surface frame, nm
        self.clusters = np.zeros((0, 2))  # bumps of more than one adatom (dimers): obstacles only, nm
        self.blob_ref: BlobReference | None = None
        self.drift = np.zeros(2)  # instrument = surface + drift, nm
        self.sites = np.zeros((0, 2))
        self.ideal_sites = np.zeros((0, 2))
        self.registry: RegistryEstimate | None = None
        self.n_manip = 0
        self.n_scans = 0
        self.clock = PlanningClock()
        self.moves: list[dict[str, Any]] = []
        self.events: list[str] = []
        self.before_scans: list = []
        self.after_scans: list = []
        self.placement_info: dict[str, Any] = {}
        self.site_attempts = np.zeros(len(self.design.sites_ijs), dtype=int)
        self.status = "new"
        self.error: str | None = None
        self.error_traceback: str | None = None
        self._last_atom: np.ndarray | None = None
        self._last_site: int | None = None
        self.aim = AimModel()

    # -- frames and scans -----------------------------------------------------------------------------
    def _tiles(self, lo: np.ndarray, hi: np.ndarray) -> list[ScanRegion]:
        """Frames that cover the box [lo, hi] (instrument frame), each within ``SafetyLimits.max_scan_size_nm`` and
        ``max_pixels`` at the configured pixel pitch."""
        cfg = self.cfg
        return tile_frames(lo, hi, max_size_nm=min(self.mic.limits.max_scan_size_nm, cfg.max_pixels * cfg.pixel_nm),
                           edge_margin_nm=cfg.edge_margin_nm, min_size_nm=cfg.local_scan_nm, pixel_nm=cfg.pixel_nm)

    def _scan_positions(self, region: ScanRegion) -> tuple[np.ndarray, np.ndarray, Any]:
        """Scan a frame; return the adatoms and clusters inside its interior (instrument frame), and the scan."""
        for attempt in range(3):
            scan = self.mic.scan(region, self.scan_bias)
            self.n_scans += 1
            try:
                pos = locate_adatoms(scan)
                break
            except (OverflowError, FloatingPointError, np.linalg.LinAlgError) as exc:
                # A numerical failure of vision on one noisy frame: the next frame (new noise) usually passes.
                self.events.append(f"vision failed on a scan ({type(exc).__name__}: {exc}); scanning again")
                if attempt == 2:
                    raise
        ref = self.blob_ref or blob_reference(scan, pos)
        if self.blob_ref is None and ref is not None and len(pos) >= 10:
            self.blob_ref = ref  # from the survey: many isolated adatoms
        clusters = np.zeros((0, 2))
        if ref is not None:
            pos, clusters = resolve_pairs(scan, pos, ref)
        run_events.emit(self.observers, run_events.ScanTaken(scan, pos, "build"))
        half = region.size_nm / 2 - self.cfg.edge_margin_nm
        c = np.asarray(region.center_nm)
        keep = np.all(np.abs(pos - c) <= half, axis=1) if len(pos) else np.zeros(0, bool)
        keep_c = np.all(np.abs(clusters - c) <= half, axis=1) if len(clusters) else np.zeros(0, bool)
        return pos[keep], clusters[keep_c], scan

    def survey(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, list]:
        """Scan the box [lo, hi] (instrument frame) in tiles; return adatoms, clusters (instrument frame), scans."""
        found, clus, scans = [], [], []
        for region in self._tiles(lo, hi):
            pos, cl, scan = self._scan_positions(region)
            found.append(pos)
            clus.append(cl)
            scans.append(scan)
        pos = np.concatenate(found) if found else np.zeros((0, 2))
        cl = np.concatenate(clus) if clus else np.zeros((0, 2))
        return dedupe(pos, 0.25), dedupe(cl, 0.25), scans

    # -- drift and registry ---------------------------------------------------------------------------
    def _update_from_local(self, pos_instr: np.ndarray, region: ScanRegion, moved_from: np.ndarray | None,
                           clusters_instr: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Merge a local scan into the adatom list and update the drift estimate (:func:`merge_local_scan`).
        Returns the detections (surface frame) and which of them matched an adatom that should not have moved."""
        m = merge_local_scan(self.atoms, self.clusters, self.drift, self.registry, pos_instr, region, moved_from,
                             clusters_instr, self.cfg.edge_margin_nm)
        if moved_from is not None and m.n_fewer > 0:
            self.events.append(f"manipulation {self.n_manip - 1}: {m.n_fewer} adatom(s) fewer in the frame")
        self.atoms, self.clusters, self.drift = m.atoms_nm, m.clusters_nm, m.drift_nm
        return m.detections_nm, m.matched

    def _match_survey(self, pos_instr: np.ndarray, clusters_instr: np.ndarray | None = None) -> None:
        """After a restart: find the drift that maps the stored adatoms onto a new survey, then merge it."""
        drift = survey_drift(self.atoms, self.drift, pos_instr)
        if drift is None:
            return
        self.drift = drift
        self.atoms = np.zeros((0, 2))
        self.clusters = np.zeros((0, 2))
        self._update_from_local(pos_instr, self._everything(pos_instr), None, clusters_instr)

    def _everything(self, pos_instr: np.ndarray) -> ScanRegion:
        """A notional frame that holds every given point and every adatom known (to merge a whole survey)."""
        pts = np.concatenate([pos_instr.reshape(-1, 2), self.atoms + self.drift]) if len(self.atoms) else pos_instr
        return enclosing_frame(pts, self.cfg.edge_margin_nm)

    # -- placement ---------------------------------------------------------------------------------------
    def _park_cost(self, atoms: np.ndarray, sites: np.ndarray) -> np.ndarray:
        return park_cost(atoms, sites, self.cfg.keep_clear_nm, self.cfg.max_segment_nm)

    def _site_tolerance(self) -> float:
        return site_tolerance_nm(self.cfg.registry, self.a_nm)

    def place(self) -> None:
        """Choose where the design goes (surface frame) and, with a registry, put its sites on adsorption sites."""
        self.sites, self.ideal_sites, self.placement_info = place_design(
            self.atoms, self.clusters, self.design, self.registry, self.center, self.cfg, self.a_nm)

    def check_design(self) -> None:
        """Refuse, before anything is scanned or moved, a design that cannot be built (:func:`check_design`)."""
        check_design(self.design, self.cfg, self.mic.limits, self.center, self.a_nm)

    # -- one iteration ----------------------------------------------------------------------------------
    def _filled(self) -> tuple[np.ndarray, np.ndarray]:
        """For each site, the adatom on it (index), −1 (open) or −2 (given up, no adatom near it); and a mask of
        adatoms that fill a site. A site given up keeps the adatom nearest to it (within 0.35 nm) as it is."""
        tol = self._site_tolerance()
        fill = np.full(len(self.sites), -1)
        on = np.zeros(len(self.atoms), dtype=bool)
        given_up = self.site_attempts >= self.cfg.max_attempts_per_site
        if len(self.atoms) == 0:
            fill[given_up] = -2
            return fill, on
        d = np.linalg.norm(self.sites[:, None] - self.atoms[None], axis=2)
        for s in np.argsort(d.min(axis=1)):
            a = int(np.argmin(np.where(on, np.inf, d[s])))
            lim = 0.35 if given_up[s] else tol
            if d[s, a] <= lim and not on[a]:
                fill[s] = a
                on[a] = True
        fill[(fill == -1) & given_up] = -2
        return fill, on

    def _obstacles(self, atom_idx: int) -> tuple[np.ndarray, np.ndarray]:
        """Every other adatom (safety radius) and every cluster (0.3 nm more: its extent is uncertain)."""
        others = np.delete(self.atoms, atom_idx, axis=0)
        c = np.concatenate([others, self.clusters]) if len(self.clusters) else others
        r = np.concatenate([np.full(len(others), self.cfg.safety_radius_nm),
                            np.full(len(self.clusters), self.cfg.safety_radius_nm + 0.3)])
        return c, r

    def _plan(self, atom_idx: int, goal: np.ndarray, call: int):
        c, r = self._obstacles(atom_idx)
        kw = {}
        if self.cfg.planner == "rrt":
            kw["rng"] = np.random.default_rng([self.cfg.rrt_seed, call])
        return plan_path(self.atoms[atom_idx], goal, c, r, self.cfg.planner, **kw)

    def _park_goal(self, atom_idx: int, call: int):
        """A spot outside the keep-clear zone (``PARK_MARGIN_NM`` beyond it, for the landing error) and away from
        other adatoms, as few straight segments away as can be planned, with its path (or None)."""
        x = self.atoms[atom_idx]
        others, _ = self._obstacles(atom_idx)
        fp = Footprint(self.sites)
        need = float(fp.exit_nm(x[None], self.cfg.keep_clear_nm)[0]) + PARK_MARGIN_NM
        radii = np.unique(np.concatenate([[0.6, 0.9, 1.2, 1.5, 1.9, 2.5, 3.2, 4.0],
                                          np.arange(need, need + 2.5, 0.3)]))
        t = np.arange(36) * 2 * math.pi / 36
        c = (x + radii[:, None, None] * np.stack([np.cos(t), np.sin(t)], 1)[None]).reshape(-1, 2)
        ds = fp.signed_distance_nm(c)
        do = np.min(np.linalg.norm(c[:, None] - others[None], axis=2), axis=1) if len(others) else np.full(len(c), np.inf)
        lo, hi = self._work_box()
        free = (ds >= self.cfg.keep_clear_nm + PARK_MARGIN_NM) & (do >= self.cfg.safety_radius_nm + 0.3)
        # Within what the surveys see; where the placement moved the design towards the survey's edge and left
        # no room there, up to PARK_BEYOND_SURVEY_NM beyond it (the scan after the move still sees the adatom).
        for grow in (-self.cfg.edge_margin_nm, PARK_BEYOND_SURVEY_NM):
            ok = free & np.all((c >= lo - grow) & (c <= hi + grow), axis=1)
            if ok.any():
                break
        order = np.lexsort((-ds, np.linalg.norm(c - x, axis=1)))
        tried = 0
        for k in order:
            if not ok[k]:
                continue
            path = self._plan(atom_idx, c[k], call)
            tried += 1
            if path is not None:
                return c[k], path
            if tried >= 6:
                break
        return None, None

    def step_plan(self) -> PlannedMove | None:
        """Choose the next move, or None when nothing can move."""
        with self.clock:
            return self._step_plan()

    def _step_plan(self) -> PlannedMove | None:
        cfg = self.cfg
        fill, on = self._filled()
        open_sites = np.flatnonzero(fill == -1)
        free = np.flatnonzero(~on)
        call = self.n_manip
        # Spare adatoms in the structure's keep-clear zone (after assignment) go first: they are in the way.
        if len(open_sites) > len(free):
            self.events.append(f"not enough adatoms: {len(open_sites)} open sites, {len(free)} free adatoms")
            return None
        pc = self._park_cost(self.atoms[free], self.sites)
        extra = None
        if self._last_site is not None and self._last_atom is not None and len(open_sites) and len(free):
            # The adatom moved last continues to its site unless something else is now clearly better.
            dist = np.linalg.norm(self.atoms[free] - self._last_atom, axis=1)
            k = int(np.argmin(dist))
            if dist[k] < 0.3 and self._last_site in open_sites:
                extra = np.zeros((len(free), len(open_sites)))
                extra[k, int(np.flatnonzero(open_sites == self._last_site)[0])] = -0.5
        if len(open_sites):
            asg = assign(self.atoms[free], self.sites[open_sites], cost=cfg.cost, max_segment_nm=cfg.max_segment_nm,
                         tolerance_nm=self._site_tolerance(), park_cost=pc, extra_cost=extra)
            pairs = [(int(free[a]), int(open_sites[s])) for s, a in enumerate(asg.atom_of_site)]
            spare = free[asg.spare(len(free))]
        else:
            pairs, spare = [], free
        parking = [int(i) for i in spare if self._park_cost(self.atoms[i:i + 1], self.sites)[0] > 0]
        centroid = self.sites.mean(axis=0)
        # Continue the move in progress first, then parking, then sites from the structure's centre outwards.
        order: list[tuple[str, int, int]] = []
        for i, s in pairs:
            if self._last_site == s and self._last_atom is not None and np.linalg.norm(self.atoms[i] - self._last_atom) < 0.3:
                order.insert(0, ("site", i, s))
        order += [("park", i, -1) for i in parking]
        order += sorted((("site", i, s) for i, s in pairs if ("site", i, s) not in order),
                        key=lambda m: float(np.linalg.norm(self.sites[m[2]] - centroid)))
        for kind, i, s in order:
            if kind == "park":
                goal, path = self._park_goal(i, call)
            else:
                goal = self.sites[s]
                path = self._plan(i, goal, call)
            if path is not None:
                return PlannedMove(i, goal, path, kind, s)
        return None

    def execute(self, move: PlannedMove) -> dict[str, Any]:
        """Do the first segment of a planned move: policy action, manipulation, local scan, log row."""
        cfg = self.cfg
        i = move.atom
        x0 = self.atoms[i].copy()
        others, _ = self._obstacles(i)
        with self.clock:
            way = split_path(move.path.points_nm, cfg.max_segment_nm, others, cfg.clearance_nm, reach_nm=self.reach)
        target = way[1]
        final = len(way) == 2
        # The policy is handed the point that makes it land on the target, by its landing offset so far.
        aim = self.aim.aim(x0, target) if cfg.aim_correction else target.copy()
        atom_instr = x0 + self.drift
        target_instr = target + self.drift
        phys, action = self.driver.physical(aim + self.drift - atom_instr)
        start = atom_instr + phys["start_rel_nm"]
        end = atom_instr + phys["end_rel_nm"]
        # The tip must meet our adatom before any other: a tip start off the adatom that passes another one
        # within capture range (0.22 nm + margin) is moved onto the adatom.
        if (len(others) and np.linalg.norm(phys["start_rel_nm"]) > 1e-9
                and segment_clearance_nm(start, atom_instr, others + self.drift).min() < 0.32):
            start = atom_instr.copy()
        run_events.emit(self.observers, run_events.TargetSet(target_instr, atom_instr))
        manip = self.mic.lateral_manipulation(start, end, phys["bias_mV"], phys["conductance_uA_per_V"])
        self.n_manip += 1
        run_events.emit(self.observers, run_events.ManipulationDone(manip, self.n_manip - 1))
        rec = {
            "n": self.n_manip - 1, "kind": move.kind, "site": int(move.site), "final": bool(final),
            "atom_before_nm": x0.tolist(), "target_nm": target.tolist(), "aim_nm": aim.tolist(),
            "path_nm": move.path.points_nm.tolist(), "segments_planned": len(way) - 1,
            "tip_start_nm": start.tolist(), "tip_end_nm": end.tolist(), "bias_mV": phys["bias_mV"],
            "conductance_uA_per_V": phys["conductance_uA_per_V"],
            # simulator truth, for evaluation only (the builder never acts on it)
            "dimer_true": (manip.metadata or {}).get("dimer_with") is not None,
            "events_true": [str(e) for e in (manip.metadata or {}).get("events", [])],
        }
        mid = (atom_instr + target_instr) / 2
        size = float(min(max(cfg.local_scan_nm, np.linalg.norm(target - x0) + 5.0), self.mic.limits.max_scan_size_nm))
        region = ScanRegion(tuple(mid), size, math.ceil(size / cfg.pixel_nm))
        try:
            pos, clus, _ = self._scan_positions(region)
        except BaseException:
            # The manipulation happened: it goes into the log (outcome unknown) before the error goes on.
            rec.update({"atom_after_nm": [math.nan, math.nan], "error_nm": math.nan, "lost": True,
                        "drift_nm": self.drift.tolist()})
            self._log_row(rec, action, manip, atom_instr, target_instr, np.full(2, math.nan))
            self.moves.append(rec)
            raise
        n_before = len(self.atoms)
        new, matched = self._update_from_local(pos, region, x0, clus)
        # Where did our adatom go? The detection nearest the target among those that are not another adatom
        # seen before; if every detection is one, ours did not move (or merged).
        cand = new[~matched]
        if len(cand):
            after = cand[int(np.argmin(np.linalg.norm(cand - target, axis=1)))].copy()
        elif len(new):
            after = new[int(np.argmin(np.linalg.norm(new - x0, axis=1)))].copy()
        else:
            after = x0.copy()
        # A broken hop chain leaves the adatom anywhere along the path; lost means nowhere near it.
        lost = bool(segment_clearance_nm(x0, target, after[None])[0] > 0.5) or not len(new)
        err = float(np.linalg.norm(after - target))
        rec.update({"atom_after_nm": after.tolist(), "error_nm": err, "drift_nm": self.drift.tolist(), "lost": lost,
                    "count_drop": bool(len(self.atoms) < n_before)})
        self._log_row(rec, action, manip, atom_instr, target_instr, after + self.drift)
        self.moves.append(rec)
        # what the manipulation did, for a policy that reads its recent manipulations (a resume starts it empty)
        self.driver.record(action, atom_instr, start, end, after + self.drift,
                           bool(np.linalg.norm(after - aim) < success_threshold_nm(self.a_nm)), lost)
        if not lost:
            self.aim.add(x0, aim, after)
        self._last_atom = after
        self._last_site = int(move.site) if move.kind == "site" else None
        if move.kind == "site" and final:
            self.site_attempts[int(move.site)] += 1
            if self.site_attempts[int(move.site)] == cfg.max_attempts_per_site:
                self.events.append(f"site {move.site}: given up after {cfg.max_attempts_per_site} final moves")
        if lost:
            self.events.append(f"manipulation {rec['n']}: adatom not found near its target; re-surveying")
            self._resurvey()
        return rec

    def _log_row(self, rec, action, manip, atom_instr, target_instr, after_instr) -> None:
        if self.log is not None:
            log_row(self.log, rec, action, manip, atom_instr, target_instr, after_instr, self.a_nm)

    def _resurvey(self) -> None:
        lo, hi = self._work_box()
        pos, clus, _ = self.survey(lo + self.drift, hi + self.drift)
        self._match_survey(pos, clus)

    def _work_box(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.design.bounding_box_nm(self.center)
        m = self.cfg.survey_margin_nm
        return lo - m, hi + m

    # -- state ---------------------------------------------------------------------------------------------
    def _state(self) -> BuildState:
        # The planning times carried for a resume are clock readings: left out (0) where the clock is fixed (a
        # pipeline stage), so the state file is the same for the same build; the summary still has them.
        fixed = clock_is_fixed()
        return BuildState(
            design=self.design.name, center_nm=self.center.tolist(), config=asdict(self.cfg), sites_nm=self.sites,
            ideal_sites_nm=self.ideal_sites, atoms_nm=self.atoms, clusters_nm=self.clusters, drift_nm=self.drift,
            blob_reference=self.blob_ref, registry=self.registry, manipulations=self.n_manip, scans=self.n_scans,
            planning_s=0.0 if fixed else self.clock.cpu_s, planning_wall_s=0.0 if fixed else self.clock.wall_s,
            placement=self.placement_info,
            moves=self.moves, events=self.events, status=self.status, site_attempts=self.site_attempts,
            error=self.error, error_traceback=self.error_traceback)

    def save(self) -> None:
        """Write the plan and progress (atomically) next to the episode log."""
        if self.out_dir is not None:
            self._state().write(self.out_dir / BuildState.FILE)

    def _load(self) -> None:
        st = BuildState.read(self.out_dir / BuildState.FILE)
        if st.design != self.design.name:
            raise BuildError(f"{self.out_dir} holds a build of {st.design!r}, not {self.design.name!r}")
        self.sites, self.ideal_sites, self.atoms, self.clusters = st.sites_nm, st.ideal_sites_nm, st.atoms_nm, st.clusters_nm
        if st.blob_reference is not None:
            self.blob_ref = st.blob_reference
        self.drift = st.drift_nm
        self.registry = st.registry
        self.n_scans = st.scans
        self.clock = PlanningClock(st.planning_s, st.planning_wall_s)
        self.placement_info = st.placement
        self.moves = st.moves
        self.aim = AimModel.from_moves(self.moves)
        self.site_attempts = st.site_attempts
        self.events = st.events
        # The log is the record of what the microscope did; the state may lag it by the manipulation in flight.
        self.n_manip = max(st.manipulations, len(self.log) if self.log is not None else 0)
        if self.n_manip > len(self.moves):
            self.events.append(f"resumed: {self.n_manip - len(self.moves)} manipulation(s) logged after the last saved plan")

    # -- the whole build ------------------------------------------------------------------------------------
    def run(self) -> BuildResult:
        """Build the design (or continue it); returns the result. Errors after the first move end the build as
        ``aborted`` with the log and the plan saved; errors before it raise :class:`BuildError`."""
        cfg = self.cfg
        budget = cfg.max_manipulations or 3 * self.design.n_sites
        t_wall = time.perf_counter()
        lo, hi = self._work_box()
        self.check_design()
        for region in self._tiles(lo, hi):
            try:
                self.mic.limits.check_scan(region, self.scan_bias)  # refuse before anything is scanned or moved
            except SafetyError as exc:
                raise BuildError(f"the survey of the build area cannot be scanned: {exc}") from None
        if self.resume and self.out_dir is not None and (self.out_dir / BuildState.FILE).exists():
            self._load()
            pos, clus, scans = self.survey(lo + self.drift, hi + self.drift)
            self._match_survey(pos, clus)
            self.events.append(f"resumed after {self.n_manip} manipulations")
        else:
            pos, clus, scans = self.survey(lo, hi)
            self.before_scans = scans
            self.atoms = pos.copy()
            self.clusters = clus.copy()
            check_atoms(self.design, len(pos))
            if cfg.registry != "none":
                with self.clock:
                    self.registry = estimate_registry(self.atoms, a_nm=self.a_nm)
            with self.clock:
                self.place()
        self.status = "building"
        self.save()
        bar = tqdm(total=max(self.placement_info.get("moves_lower_bound", 1) + self.placement_info.get("parking_lower_bound", 0), 1),
                   initial=min(self.n_manip, 10**9), desc=f"build {self.design.name}", unit="manip", file=sys.stderr,
                   disable=not self.progress, mininterval=0.5)
        stuck = 0
        try:
            while True:
                fill, on = self._filled()
                need_park = any(self._park_cost(self.atoms[~on], self.sites) > 0)
                if (fill != -1).all() and not need_park:
                    self.status = "complete" if (fill >= 0).all() else "partial"
                    break
                if self.n_manip >= budget:
                    self.status = "partial"
                    self.events.append(f"budget of {budget} manipulations spent")
                    break
                if self.stop is not None and self.stop.requested:
                    self.status = "stopped"
                    self.events.append(f"stopped after {self.n_manip} manipulations")
                    break
                move = self.step_plan()
                if move is None:
                    stuck += 1
                    if (fill != -1).all():
                        self.status = "complete" if (fill >= 0).all() else "partial"
                        self.events.append("spare adatoms left inside the keep-clear zone: no free spot to park them")
                        break
                    if stuck >= cfg.max_stuck:
                        self.status = "partial"
                        self.events.append("no plannable move left (sites blocked or enclosed)")
                        break
                    self._resurvey()
                    continue
                stuck = 0
                run_events.emit(self.observers, run_events.PlanUpdated(move.path.points_nm, self.sites, self.atoms,
                                                                       self.drift, move.kind))
                self.execute(move)
                if self.checkpoint_fn is not None:
                    self.checkpoint_fn(self.n_manip)
                self.save()
                bar.total = max(bar.total, bar.n + 1)
                bar.update(1)
        except KeyboardInterrupt:
            self.status = "interrupted"
            self.save()
            bar.close()
            raise
        except Exception as exc:  # noqa: BLE001 - any failure mid-build ends it as reported, never loses the log
            import traceback

            self.status = "aborted"
            self.error = f"{type(exc).__name__}: {exc}"
            self.events.append(f"aborted: {self.error}")
            self.error_traceback = traceback.format_exc(limit=-4)
        bar.close()
        if self.status != "stopped":  # a stop ends the build now: no final survey (a resume surveys anyway)
            try:
                lo2, hi2 = self._work_box()
                pos, clus, scans = self.survey(lo2 + self.drift, hi2 + self.drift)
                self.after_scans = scans
                self._update_from_local(pos, self._everything(pos), None, clus)
            except (SafetyError, VisionError, RuntimeError, ValueError) as exc:
                self.events.append(f"final survey failed: {exc}")
        self.save()
        summary = self.summary(time.perf_counter() - t_wall)
        if self.out_dir is not None:  # without its times where the clock is fixed (see _state)
            times = ("planning_s", "planning_wall_s", "wall_s") if clock_is_fixed() else ()
            write_json(self.out_dir / "build_result.json", {k: v for k, v in summary.items() if k not in times},
                       indent=1)
        ended = "stopped" if self.status == "stopped" else "finished"
        run_events.emit(self.observers, run_events.RunEnded(ended, "build", summary))
        return BuildResult(summary, self.before_scans, self.after_scans, self.moves, self.sites.copy(), self.drift.copy(),
                           self.design)

    # -- report ----------------------------------------------------------------------------------------------
    def summary(self, wall_s: float = math.nan) -> dict[str, Any]:
        """The JSON summary (observed numbers, and the simulator's truth where the backend knows it)."""
        tol = self._site_tolerance()
        fill, _ = self._filled()
        out: dict[str, Any] = {
            "design": self.design.name, "atoms": int(self.design.n_sites), "status": self.status, "error": self.error,
            "manipulations": int(self.n_manip), "scans": int(self.n_scans), "planning_s": round(self.clock.cpu_s, 4),
            "planning_wall_s": round(self.clock.wall_s, 4),
            "wall_s": round(wall_s, 3), "adatoms_seen": len(self.atoms),
            "observed_filled_fraction": float((fill >= 0).mean()) if len(fill) else 0.0,
            "site_tolerance_nm": tol, "registry_mode": self.cfg.registry, "planner": self.cfg.planner,
            "cost": self.cfg.cost, **{k: v for k, v in self.placement_info.items() if not isinstance(v, np.ndarray)},
            "events": list(self.events),
        }
        out["adatom_count_drops"] = int(sum(1 for m in self.moves if m.get("count_drop")))
        out["moves_final"] = int(sum(1 for m in self.moves if m.get("final")))
        out["park_manipulations"] = int(sum(1 for m in self.moves if m.get("kind") == "park"))
        out["breakdown"] = manipulation_breakdown(self.moves, tol)
        if self.registry is not None:
            out["registry"] = {k: v for k, v in self.registry.to_dict().items()}
        truth = self.mic if isinstance(self.mic, GroundTruth) else None
        if truth is not None and len(self.sites):
            out.update(score_against_truth(truth, self.sites, self.ideal_sites, self.drift, self.moves, self.registry,
                                           self.a_nm))
        disp = np.array([np.subtract(m["atom_after_nm"], m["atom_before_nm"]) for m in self.moves]) if self.moves else None
        if disp is not None and len(disp) >= 10:
            try:
                o, _score, n = orientation_from_displacements(disp, self.a_nm)
                out["displacement_orientation_rad"] = o
                out["displacement_orientation_n"] = n
                if truth is not None:
                    out["displacement_orientation_error_mrad"] = orientation_error_mrad(o, truth.lattice)
            except ValueError:
                pass
        return out

