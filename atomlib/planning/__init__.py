"""Autonomous assembly: designs, lattice registry, assignment, path planning and the build loop.

* :mod:`~atomlib.planning.designs` — target structures in lattice coordinates (the paper's 42-atom kagome, ...);
* :mod:`~atomlib.planning.registry` — the surface lattice's orientation and offset from manipulation-induced
  displacements (the paper's Fig. 3a) and adatom positions;
* :mod:`~atomlib.planning.assign` — Hungarian assignment (cost in manipulations) and design placement;
* :mod:`~atomlib.planning.paths` — the exact any-angle shortest path among disc obstacles, RRT, splitting into
  moves of at most 2 nm;
* :mod:`~atomlib.planning.builder` — the scan → assign → plan → move loop, resumable, and ``run_build`` (the
  CLI's ``build`` command).
"""

from atomlib.planning.assign import Assignment, Placement, align_design, align_on_lattice, assign, cost_matrix
from atomlib.planning.builder import (
                                      BuildConfig,
                                      Builder,
                                      BuildError,
                                      BuildResult,
                                      add_build_parser,
                                      make_policy,
                                      run_build,
)
from atomlib.planning.designs import DESIGNS, Design, DesignError, get_design, kagome, kagome42
from atomlib.planning.paths import PlannedPath, plan_path, rrt_path, shortest_path, split_path
from atomlib.planning.registry import (
                                      RegistryEstimate,
                                      compare_lattices,
                                      estimate_registry,
                                      fit_lattice,
                                      orientation_from_displacements,
                                      snap_to_sites,
)

__all__ = [
                                      "DESIGNS",
                                      "Assignment",
                                      "BuildConfig",
                                      "BuildError",
                                      "BuildResult",
                                      "Builder",
                                      "Design",
                                      "DesignError",
                                      "Placement",
                                      "PlannedPath",
                                      "RegistryEstimate",
                                      "add_build_parser",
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
