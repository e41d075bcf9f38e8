"""Measure the autonomous assembly of the 42-atom kagome lattice on the simulator; prints JSON on stdout.

    python benchmarks/bench_build.py [--seeds 10] [--skip-slow] [--policy baseline|tuned|CHECKPOINT] [--builds-only]

Sections:

* ``builds`` — the kagome42 build from 63 randomly deposited adatoms (1.5 × the design, uniform over the design's
  box + 2 nm), per configuration and seed: manipulations, the straight-line lower bound Σ⌈d/2 nm⌉, dimers,
  placement precision (simulator truth), planning time, the lower bound of one straight move per adatom that
  must move, the parking moves and the stray adatoms left within 1 nm of the footprint; the ratios of the
  manipulations and of the straight-line count at the 2 nm reach to that bound; and where the manipulations go
  (``breakdown``, :func:`atomlib.planning.accounting.manipulation_breakdown`: first moves, further legs,
  corrections after a miss, goals met again; the misses by the simulator's cause, the manipulations driven above
  the tip's excitation threshold). ``--builds-only`` runs only these, for ``--policy``, with and without the
  builder's aim correction;
* ``registry`` — the lattice estimate of each default build against the simulator's lattice, and the orientation
  from the build's own displacement statistics (the paper's Fig. 3a method) alone;
* ``lower_bounds`` — Σ⌈d/2 nm⌉ for the paper's assignment (Euclidean cost, nominal placement) and for ours;
* ``planners`` — exact any-angle planner vs RRT on the same problems (every adatom → assigned site, all other
  adatoms as obstacles): path length ratio, planning time;
* ``bad_input`` — what the builder says to designs it cannot build.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

from atomlib.planning.accounting import manipulation_breakdown
from atomlib.planning.assign import align_design, align_on_lattice, assign
from atomlib.planning.builder import Builder
from atomlib.planning.designs import BuildError, Design, get_design
from atomlib.planning.paths import rrt_path, shortest_path
from atomlib.planning.policy_adapter import make_policy
from atomlib.planning.records import BuildConfig
from atomlib.planning.sim_build import run_build
from atomlib.sim.microscope import SimulatedMicroscope
from atomlib.sim.presets import get_tip

A_NM = 0.288
THR_NM = A_NM / math.sqrt(3)


def _stats(values) -> dict:
    v = np.asarray([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return {}
    return {"median": float(np.median(v)), "mean": float(v.mean()), "min": float(v.min()), "max": float(v.max())}


def bench_builds(seeds, configs) -> dict:
    out = {}
    for name, (tip, policy_spec, cfg) in configs.items():
        policy = make_policy(policy_spec, tip=tip, seed=0)
        rows = []
        for seed in seeds:
            if hasattr(policy, "observe"):
                # a policy with a context of recent manipulations starts each build afresh (builds independent)
                policy = make_policy(policy_spec, tip=tip, seed=0)
            t0 = time.perf_counter()
            res = run_build("kagome42", policy, tip, seed, progress=False, config=cfg, return_result=True)
            s = res.summary
            straight = s["moves_lower_bound"] + s["parking_lower_bound"]
            rows.append({
                "seed": seed, "status": s["status"], "manipulations": s["manipulations"], "scans": s["scans"],
                "moves_lower_bound": s["moves_lower_bound"],
                "paper_assignment_moves_lower_bound": s["paper_assignment_moves_lower_bound"],
                "parking_lower_bound": s["parking_lower_bound"], "one_move_lower_bound": s["one_move_lower_bound"],
                "park_manipulations": s["park_manipulations"],
                "stray_adatoms_near_footprint": s["stray_adatoms_near_footprint"],
                "dimers_formed": s["dimers_formed"], "all_within_a_over_sqrt3": s["all_within_a_over_sqrt3"],
                "placed_fraction": s["placed_fraction"], "on_design_site_fraction": s["on_design_site_fraction"],
                "mean_site_error_nm": round(s["mean_site_error_nm"], 4), "planning_s": s["planning_s"],
                "planning_wall_s": s["planning_wall_s"],
                "wall_s": round(time.perf_counter() - t0, 2),
                "registry_vs_truth": s.get("registry_vs_truth"),
                "displacement_orientation_error_mrad": s.get("displacement_orientation_error_mrad"),
                "displacement_orientation_n": s.get("displacement_orientation_n"),
                "straight_line_manipulations": straight,
                "manipulations_over_one_move_bound": round(s["manipulations"] / s["one_move_lower_bound"], 4),
                "manipulations_over_straight_line": round(s["manipulations"] / straight, 4),
                "straight_line_over_one_move_bound": round(straight / s["one_move_lower_bound"], 4),
                "breakdown": manipulation_breakdown(res.moves, s["site_tolerance_nm"],
                                                    excitation_bias_mV=_excitation_mV(tip)),
            })
            print(f"{name} seed {seed}: {s['status']} {s['manipulations']} manipulations", file=sys.stderr, flush=True)
        ok = [r["dimers_formed"] == 0 and r["all_within_a_over_sqrt3"] for r in rows]
        out[name] = {
            "tip": tip, "policy": policy_spec, "config": {k: v for k, v in vars(cfg).items()},
            "seeds_ok_0_dimers_all_within_a_over_sqrt3": f"{sum(ok)}/{len(rows)}",
            "manipulations": _stats(r["manipulations"] for r in rows),
            "moves_lower_bound": _stats(r["moves_lower_bound"] for r in rows),
            "paper_assignment_moves_lower_bound": _stats(r["paper_assignment_moves_lower_bound"] for r in rows),
            "one_move_lower_bound": _stats(r["one_move_lower_bound"] for r in rows),
            "straight_line_manipulations": _stats(r["straight_line_manipulations"] for r in rows),
            "manipulations_over_one_move_bound": _stats(r["manipulations_over_one_move_bound"] for r in rows),
            "manipulations_over_straight_line": _stats(r["manipulations_over_straight_line"] for r in rows),
            "straight_line_over_one_move_bound": _stats(r["straight_line_over_one_move_bound"] for r in rows),
            "breakdown_total": _sum_breakdowns([r["breakdown"] for r in rows]),
            "stray_adatoms_near_footprint": _stats(r["stray_adatoms_near_footprint"] for r in rows),
            "on_design_site_fraction": _stats(r["on_design_site_fraction"] for r in rows),
            "dimers_formed_total": int(sum(r["dimers_formed"] for r in rows)),
            "planning_s": _stats(r["planning_s"] for r in rows),
            "planning_wall_s": _stats(r["planning_wall_s"] for r in rows),
            "runs": rows,
        }
    return out


def _excitation_mV(tip: str) -> float | None:
    """The tip's excitation threshold (simulator truth, to count the manipulations driven above it), or None."""
    v = float(get_tip(tip).excitation_bias_mV)
    return v if math.isfinite(v) else None


def _sum_breakdowns(rows) -> dict:
    """The builds' breakdowns added up (counts, and counts by cause); the mean bias averaged."""
    out: dict = {}
    for b in rows:
        for k, v in b.items():
            if isinstance(v, dict):
                acc = out.setdefault(k, {})
                for c, n in v.items():
                    acc[c] = acc.get(c, 0) + n
            elif k != "mean_bias_mV" and v is not None:
                out[k] = out.get(k, 0) + v
    biases = [b["mean_bias_mV"] for b in rows if b.get("mean_bias_mV") is not None]
    out["mean_bias_mV"] = float(np.mean(biases)) if biases else None
    return out


def registry_table(build_rows) -> dict:
    orient = [r["registry_vs_truth"]["orientation_error_mrad"] for r in build_rows if r["registry_vs_truth"]]
    same = [r["registry_vs_truth"]["same_site_fraction"] for r in build_rows if r["registry_vs_truth"]]
    off = [r["registry_vs_truth"]["offset_error_nm"] for r in build_rows if r["registry_vs_truth"]]
    fcc = [r["registry_vs_truth"]["fcc_labelled_fcc"] for r in build_rows if r["registry_vs_truth"]]
    disp = [r["displacement_orientation_error_mrad"] for r in build_rows]
    return {
        "positions_fit": {"orientation_error_mrad_abs": _stats(np.abs(orient)), "offset_error_nm": _stats(off),
                          "design_sites_on_true_adsorption_sites": _stats(same),
                          "fcc_hcp_labels_right": f"{sum(fcc)}/{len(fcc)}"},
        "displacements_only": {"orientation_error_mrad_abs": _stats(np.abs([d for d in disp if d is not None])),
                               "displacements_per_build": _stats(r["displacement_orientation_n"] for r in build_rows)},
    }


def _deposit(seed: int):
    d = get_design("kagome42")
    m = SimulatedMicroscope(tip="tip2", seed=seed)
    lo, hi = d.bounding_box_nm()
    atoms = m.deposit_random(63, lo - 2, hi + 2)
    return d, m, atoms


def bench_lower_bounds(seeds) -> dict:
    rows = []
    for seed in seeds:
        d, m, atoms = _deposit(seed)
        nominal = d.nominal_positions_nm()
        tol = A_NM / (2 * math.sqrt(3))
        row = {
            "seed": seed,
            "paper_distance_cost_nominal": assign(atoms, nominal, cost="distance", tolerance_nm=tol).moves_lower_bound,
            "manipulation_cost_nominal": assign(atoms, nominal, tolerance_nm=tol).moves_lower_bound,
            "manipulation_cost_aligned_free": align_design(atoms, nominal, center_nm=nominal.mean(0),
                                                           tolerance_nm=tol).assignment.moves_lower_bound,
            "manipulation_cost_aligned_on_lattice": align_on_lattice(atoms, d, m.lattice, center_nm=nominal.mean(0),
                                                                     tolerance_nm=tol).assignment.moves_lower_bound,
        }
        rows.append(row)
    keys = [k for k in rows[0] if k != "seed"]
    return {"per_seed": rows, **{k: _stats(r[k] for r in rows) for k in keys}}


def _planning_problems(seed: int):
    """(start, goal, obstacles) problems of a build: every adatom of the deposit to its assigned site, and a
    spare adatom to a site left open in the finished structure (which has to weave through it)."""
    d, m, atoms = _deposit(seed)
    nominal = d.nominal_positions_nm()
    pl = align_on_lattice(atoms, d, m.lattice, center_nm=nominal.mean(0))
    probs = []
    for k, i in enumerate(pl.assignment.atom_of_site):
        probs.append(("deposit", atoms[i], pl.sites_nm[k], np.delete(atoms, i, axis=0)))
    spare = atoms[pl.assignment.spare(len(atoms))]
    rng = np.random.default_rng(seed)
    for k in rng.choice(len(pl.sites_nm), size=min(20, len(pl.sites_nm)), replace=False):
        far = spare[np.linalg.norm(spare - pl.sites_nm[k], axis=1) > 3.0]
        if len(far):
            start = far[rng.integers(len(far))]
            obstacles = np.concatenate([np.delete(pl.sites_nm, k, axis=0), spare[~np.all(spare == start, axis=1)]])
            probs.append(("into_structure", start, pl.sites_nm[k], obstacles))
    return probs


def bench_planners(seeds, safety_nm: float = 0.6) -> dict:
    out = {}
    by_kind: dict[str, dict[str, list]] = {}
    longer, fails = 0, 0
    for seed in seeds:
        for j, (kind, start, goal, obstacles) in enumerate(_planning_problems(seed)):
            if np.linalg.norm(goal - start) < 0.05:
                continue
            acc = by_kind.setdefault(kind, {"ratio": [], "ratio_detour": [], "ratio_smooth": [], "t_exact": [],
                                            "t_rrt": []})
            t0 = time.perf_counter()
            p = shortest_path(start, goal, obstacles, safety_nm)
            acc["t_exact"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            q = rrt_path(start, goal, obstacles, safety_nm, rng=np.random.default_rng([seed, j]))
            acc["t_rrt"].append(time.perf_counter() - t0)
            qs = rrt_path(start, goal, obstacles, safety_nm, rng=np.random.default_rng([seed, j]),
                          smooth_iterations=200)
            if p is None or q is None:
                # The goal inside another adatom's disc (that adatom moves first in a build), or no RRT path.
                fails += 1
                continue
            r = p.length_nm / q.length_nm
            acc["ratio"].append(r)
            acc["ratio_smooth"].append(p.length_nm / qs.length_nm)
            if len(p.points_nm) > 2:
                acc["ratio_detour"].append(r)
            longer += int(p.length_nm > q.length_nm + 1e-9) + int(p.length_nm > qs.length_nm + 1e-9)
    for kind, acc in by_kind.items():
        out[kind] = {
            "problems": len(acc["ratio"]),
            "length_ratio_exact_over_rrt": _stats(acc["ratio"]),
            "length_ratio_exact_over_rrt_detour_problems": {**_stats(acc["ratio_detour"]), "n": len(acc["ratio_detour"])},
            "length_ratio_exact_over_rrt_smoothed_200": _stats(acc["ratio_smooth"]),
            "exact_ms_per_plan": _stats(1e3 * np.asarray(acc["t_exact"])),
            "rrt_ms_per_plan": _stats(1e3 * np.asarray(acc["t_rrt"])),
        }
    out["exact_longer_than_rrt_count"] = longer
    out["skipped_goal_blocked_or_rrt_failed"] = fails
    return out


def bench_bad_input() -> dict:
    out = {}
    cases = {
        "sites_closer_than_a": (Design("dimer", np.array([[0, 0, 0], [0, 0, 1], [20, 0, 0]])), 12),
        "more_sites_than_adatoms": ("kagome_unit", 5),
        "sites_closer_than_the_safety_radius": (Design("near", np.array([[0, 0, 0], [2, 0, 0], [20, 0, 0]])), 12),
    }
    for name, (design, n) in cases.items():
        m = SimulatedMicroscope(tip="tip2", seed=0)
        lo, hi = get_design("kagome_unit").bounding_box_nm()
        m.deposit_random(n, lo - 2, hi + 2)
        try:
            Builder(m, design, progress=False).run()
            out[name] = {"raised": None}
        except BuildError as exc:
            out[name] = {"raised": type(exc).__name__, "message": str(exc), "manipulations_done": m.n_manipulations}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--skip-slow", action="store_true", help="only the default configuration (tip2, baseline)")
    ap.add_argument("--policy", default="baseline",
                    help="the default configuration's policy: baseline, tuned or an agent's checkpoint (tip2)")
    ap.add_argument("--builds-only", action="store_true",
                    help="only the builds (no registry, lower-bound, planner or bad-input sections)")
    args = ap.parse_args(argv)
    seeds = list(range(args.seeds))
    label = "baseline" if args.policy == "baseline" else "policy"
    first = f"atomlib_tip2_{label}"
    configs = {first: ("tip2", args.policy, BuildConfig())}
    if args.builds_only:
        # the same builds without the aim correction: what it saves
        configs[f"atomlib_tip2_{label}_without_aim_correction"] = ("tip2", args.policy,
                                                                   BuildConfig(aim_correction=False))
    if not args.skip_slow and not args.builds_only:
        configs.update({
            "atomlib_tip1_tuned": ("tip1", "tuned", BuildConfig()),
            "atomlib_tip1_baseline": ("tip1", "baseline", BuildConfig()),
            "paper_style_tip2_baseline": ("tip2", "baseline",
                                          BuildConfig(cost="distance", align=False, planner="rrt", registry="none")),
            "atomlib_snap_tip2_baseline": ("tip2", "baseline", BuildConfig(registry="snap")),
        })
    t0 = time.perf_counter()
    builds = bench_builds(seeds, configs)
    if args.builds_only:
        json.dump({"design": "kagome42", "adatoms_deposited": 63, "seeds": seeds, "builds": builds,
                   "wall_s": round(time.perf_counter() - t0, 1)}, sys.stdout, indent=1,
                  default=lambda o: o.item() if isinstance(o, np.generic) else str(o))
        sys.stdout.write("\n")
        return 0
    result = {
        "design": "kagome42", "adatoms_deposited": 63, "seeds": seeds,
        "builds": builds,
        "registry": registry_table(builds[first]["runs"]),
        "lower_bounds": bench_lower_bounds(seeds),
        "planners": bench_planners(seeds),
        "bad_input": bench_bad_input(),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    json.dump(result, sys.stdout, indent=1, default=lambda o: o.item() if isinstance(o, np.generic) else str(o))
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
