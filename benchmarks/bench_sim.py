"""Simulator speed, printed as JSON: env steps/s (manipulation + rendered scan + vision) and bare physics.

Pinned to one CPU core with single-threaded numerical libraries. Aims: ≥ 300 env steps/s and
≥ 5 000 manipulations/s.

    python benchmarks/bench_sim.py [--steps 2000] [--manipulations 20000]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def bench_trace(n_traces: int, tip: str) -> dict:
    """The current trace alone: the physical model (what the microscope records) and the idealised one, per
    1.2 nm drag with a captured adatom and six hops."""
    from atomlib.sim.presets import get_tip
    from atomlib.sim.trace import TraceGeometry, physical_current_trace, synth_current_trace

    fr = np.array([0.2, 0.3, 0.45, 0.6, 0.75, 1.0])
    geom = TraceGeometry(start_nm=np.zeros(2), end_nm=np.array([1.2, 0.0]), adatoms_nm=np.zeros((1, 2)), captured=0,
                         hop_sites_nm=np.array([[0.167 * (i + 1), 0.0] for i in range(6)]), hop_fractions=fr,
                         reciprocal_nm=np.array([[25.1, 0.0], [12.6, 21.8], [12.6, -21.8]]))
    params = get_tip(tip).trace
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(n_traces):
        physical_current_trace(1200, geom, 10.0, 6.0, params, rng)
    phys = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(n_traces):
        synth_current_trace(1200, fr, 10.0, 6.0, rng)
    ideal = time.perf_counter() - t0
    return {"physical_traces_per_s": round(n_traces / phys, 1), "idealised_traces_per_s": round(n_traces / ideal, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--manipulations", type=int, default=20000)
    ap.add_argument("--tip", default="tip1")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    import cv2

    cv2.setNumThreads(1)
    from atomlib.env import AtomManipulationEnv
    from atomlib.policies import baseline_policy
    from atomlib.sim.microscope import SimulatedMicroscope
    from atomlib.sim.physics import simulate_manipulation

    # 1. env steps: the baseline policy (realistic paths), rendering + vision after every manipulation
    env = AtomManipulationEnv(tip=args.tip, sim_seed=0)
    pol = baseline_policy()
    obs, _ = env.reset(seed=0)
    steps = resets = 0
    t0 = time.perf_counter()
    while steps < args.steps:
        obs, r, term, trunc, info = env.step(pol.action(env, obs))
        steps += 1
        if term or trunc:
            obs, _ = env.reset()
            resets += 1
    env_s = time.perf_counter() - t0

    # 2. bare physics: simulate_manipulation on a 1.2 nm drag, no trace, no rendering
    m = SimulatedMicroscope(tip=args.tip, seed=0)
    rng = np.random.default_rng(0)
    pos = m.true_adatom_positions_nm()
    th = rng.uniform(0, 2 * np.pi, args.manipulations)
    t0 = time.perf_counter()
    for k in range(args.manipulations):
        u = np.array([np.cos(th[k]), np.sin(th[k])])
        out = simulate_manipulation(pos, pos[0], pos[0] + 1.2 * u, 10.0, 6.0, m.tip, m.species, m.lattice, rng)
        pos = out.positions_nm
    phys_s = time.perf_counter() - t0

    # 3. one simulated microscope manipulation incl. the current trace (what the env calls)
    t0 = time.perf_counter()
    n3 = max(args.manipulations // 4, 1)
    for k in range(n3):
        a = m.true_adatom_positions_nm()[0]
        u = np.array([np.cos(th[k]), np.sin(th[k])])
        m.lateral_manipulation(a, a + 1.2 * u, 10.0, 6.0)
    micro_s = time.perf_counter() - t0

    traces = bench_trace(max(args.manipulations // 4, 1), args.tip)

    print(json.dumps({
        "env_steps_per_s": round(steps / env_s, 1),
        "env_steps": steps,
        "env_resets": resets,
        "physics_manipulations_per_s": round(args.manipulations / phys_s, 1),
        "microscope_manipulations_per_s_with_trace": round(n3 / micro_s, 1),
        "trace_1200_samples": traces,
        "cores": 1,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }))


if __name__ == "__main__":
    main()
