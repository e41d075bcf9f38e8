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

Import from the submodule you need: the package itself imports nothing, so code (and a pipeline stage) that
reads the lattice registry does not load the builder, the planners or the agent.
"""
