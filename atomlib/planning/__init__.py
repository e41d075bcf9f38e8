"""Autonomous assembly: designs, lattice registry, assignment, path planning and the build loop.

* :mod:`~atomlib.planning.designs` — target structures in lattice coordinates (the paper's 42-atom kagome, ...);
* :mod:`~atomlib.planning.registry` — the surface lattice's orientation and offset from manipulation-induced
  displacements (the paper's Fig. 3a) and adatom positions;
* :mod:`~atomlib.planning.assign` — Hungarian assignment (cost in manipulations) and design placement;
* :mod:`~atomlib.planning.paths` — the exact any-angle shortest path among disc obstacles, RRT, splitting into
  moves of at most 2 nm;
* :mod:`~atomlib.planning.policy_adapter` — the policy a build uses (baseline, tuned, a checkpoint, any object),
  called in the env's convention;
* :mod:`~atomlib.planning.builder` — the scan → assign → plan → move loop, resumable, with
  :mod:`~atomlib.planning.records` (its configuration, its state on disk, its result),
  :mod:`~atomlib.planning.surface` (adatoms and drift from scans) and :mod:`~atomlib.planning.placement`
  (checks before a build, where the design goes);
* :mod:`~atomlib.planning.score` — a finished build against the simulator's truth;
* :mod:`~atomlib.planning.sim_build` — ``run_build``, a build on the simulator from random deposits (the CLI's
  ``build`` command).
"""

from atomlib.planning.assign import Assignment, Placement, align_design, align_on_lattice, assign, cost_matrix
from atomlib.planning.builder import Builder
from atomlib.planning.designs import DESIGNS, BuildError, Design, DesignError, get_design, kagome, kagome42
from atomlib.planning.paths import PlannedPath, plan_path, rrt_path, shortest_path, split_path
from atomlib.planning.policy_adapter import make_policy
from atomlib.planning.records import BuildConfig, BuildResult, BuildState
from atomlib.planning.registry import (
                                      RegistryEstimate,
                                      compare_lattices,
                                      estimate_registry,
                                      fit_lattice,
                                      orientation_from_displacements,
                                      snap_to_sites,
)
from atomlib.planning.sim_build import run_build

__all__ = [
                                      "DESIGNS",
                                      "Assignment",
                                      "BuildConfig",
                                      "BuildError",
                                      "BuildResult",
                                      "BuildState",
                                      "Builder",
                                      "Design",
                                      "DesignError",
                                      "Placement",
                                      "PlannedPath",
                                      "RegistryEstimate",
                                      "align_design",
                                      "align_on_lattice",
                                      "assign",
                                      "compare_lattices",
                                      "cost_matrix",
                                      "estimate_registry",
                                      "fit_lattice",
                                      "get_design",
                                      "kagome",
                                      "kagome42",
                                      "make_policy",
                                      "orientation_from_displacements",
                                      "plan_path",
                                      "rrt_path",
                                      "run_build",
                                      "shortest_path",
                                      "snap_to_sites",
                                      "split_path",
]
