"""Simulator speed, printed as JSON: env steps/s (manipulation + rendered scan + vision) and bare physics, and
under ``vector`` the batched fast mode (atomlib.vector_env) for several batch sizes beside the single fast env.

Pinned to one CPU core with single-threaded numerical libraries (as ``OMP_NUM_THREADS=1 taskset -c 0``). Aims:
≥ 300 env steps/s, ≥ 5 000 manipulations/s, and ≥ 30 000 vector manipulations/s. Numbers taken on a machine
other processes share are lower bounds.

``trace_vs_idealised`` compares, in one process and interleaved, simulated-microscope manipulations with the
physical current trace (what the microscope records) and with the idealised trace it recorded before (drawn from
the physics generator, nothing drawn to keep that stream): per repetition a fresh microscope of each kind makes the
same 1.2 nm drags; medians over the repetitions, per wall-clock and per CPU second, and their ratio (aim ≥ 0.9).

    python benchmarks/bench_sim.py [--steps 2000] [--manipulations 20000] [--vector-manipulations 100000]
    python benchmarks/bench_sim.py --only-vector
    python benchmarks/bench_sim.py --only-trace [--repeats 7]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import platform
import time

import numpy as np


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


def trace_vs_idealised(tip: str, manipulations: int, repeats: int) -> dict:
    """Microscope manipulations/s with the physical trace and with the idealised one, interleaved (module doc)."""
    from atomlib.sim import microscope
    from atomlib.sim.trace import synth_current_trace

    physical = (microscope.physical_current_trace, microscope.advance_like_idealised)
    th = np.random.default_rng(0).uniform(0, 2 * np.pi, manipulations)

    def run(idealised: bool) -> tuple[float, float]:
        m = microscope.SimulatedMicroscope(tip=tip, seed=0)
        if idealised:
            def trace(n, geom, bias_mV, g, _tip, _rng, *, tip_change_at, **_):
                return synth_current_trace(n, geom.hop_fractions, bias_mV, g, m.rng, tip_change_at=tip_change_at)

            microscope.physical_current_trace, microscope.advance_like_idealised = trace, lambda *a: None
        try:
            w0, c0 = time.perf_counter(), time.process_time()
            for k in range(manipulations):
                a = m.true_adatom_positions_nm()[0]
                m.lateral_manipulation(a, a + 1.2 * np.array([np.cos(th[k]), np.sin(th[k])]), 10.0, 6.0)
            return manipulations / (time.perf_counter() - w0), manipulations / (time.process_time() - c0)
        finally:
            microscope.physical_current_trace, microscope.advance_like_idealised = physical

    rates: dict[str, list] = {"idealised": [], "physical": []}
    for _ in range(repeats):
        for kind, got in rates.items():
            got.append(run(kind == "idealised"))
    med = {kind: np.median(np.array(v), axis=0) for kind, v in rates.items()}
    return {
        "manipulations_per_repeat": manipulations, "repeats": repeats,
        "idealised_per_s": round(float(med["idealised"][0]), 1), "physical_per_s": round(float(med["physical"][0]), 1),
        "idealised_per_cpu_s": round(float(med["idealised"][1]), 1),
        "physical_per_cpu_s": round(float(med["physical"][1]), 1),
        "ratio_wall": round(float(med["physical"][0] / med["idealised"][0]), 3),
        "ratio_cpu": round(float(med["physical"][1] / med["idealised"][1]), 3),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--manipulations", type=int, default=20000)
    ap.add_argument("--tip", default="tip1")
    ap.add_argument("--vector-manipulations", type=int, default=100_000, help="manipulations per batch size")
    ap.add_argument("--vector-sizes", default="64,256,1024", help="comma-separated numbers of sub-envs")
    ap.add_argument("--only-vector", action="store_true", help="skip the single-env sections")
    ap.add_argument("--only-trace", action="store_true", help="only the physical-vs-idealised trace comparison")
    ap.add_argument("--repeats", type=int, default=7, help="interleaved repetitions of that comparison")
    ap.add_argument("--trace-manipulations", type=int, default=1000, help="manipulations per repetition")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    sizes = tuple(int(x) for x in args.vector_sizes.split(","))
    if args.only_trace:
        print(json.dumps({"trace_vs_idealised": trace_vs_idealised(args.tip, args.trace_manipulations, args.repeats),
                          "cores": 1, "python": platform.python_version(), "machine": platform.machine()}))
        return
    if args.only_vector:
        print(json.dumps({"vector": vector_rates(args.tip, sizes, args.vector_manipulations), "cores": 1,
                          "python": platform.python_version(), "machine": platform.machine()}))
        return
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
        obs, _, term, trunc, _ = env.step(pol.action(env, obs))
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
        "trace_vs_idealised": trace_vs_idealised(args.tip, args.trace_manipulations, args.repeats),
        "vector": vector_rates(args.tip, sizes, args.vector_manipulations),
        "cores": 1,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }))


def vector_rates(tip: str, sizes: tuple[int, ...], manipulations: int) -> dict:
    """The batched fast mode: manipulations/s through the vector env (baseline actions, observation, reward;
    next-step autoreset, where a sub-env that resets in a step does not manipulate in it and is not counted, and
    same-step autoreset) and
    through the bare batched physics (1.2 nm drags from the adatom), per number of sub-envs; and, to compare,
    the single env in its fast mode (one manipulation per step, with the current trace it simulates).

    Each rate is given per wall-clock second and per CPU second of this process (``*_per_cpu_s``): on a machine
    other processes share, the second is close to what an idle core gives."""
    from atomlib.env import AtomManipulationEnv
    from atomlib.policies import baseline_policy
    from atomlib.sim.vector import simulate_manipulations
    from atomlib.vector_env import AtomManipulationVectorEnv, fixed_actions

    def timed(run) -> tuple[float, float]:
        w0, c0 = time.perf_counter(), time.process_time()
        count = run()
        return count / (time.perf_counter() - w0), count / (time.process_time() - c0)

    env = AtomManipulationEnv(tip=tip, sim_seed=0, fast=True)
    pol = baseline_policy()

    def single() -> int:
        obs, _ = env.reset(seed=0)
        steps = max(manipulations // 20, 100)
        for _ in range(steps):
            obs, _, term, trunc, _ = env.step(pol.action(env, obs))
            if term or trunc:
                obs, _ = env.reset()
        return steps

    wall, cpu = timed(single)
    out: dict = {"single_fast_env_steps_per_s": round(wall, 1), "single_fast_env_steps_per_cpu_s": round(cpu, 1),
                 "per_num_envs": {}}
    rng = np.random.default_rng(0)
    for n in sizes:
        venv = AtomManipulationVectorEnv(n, tip=tip, sim_seed=0)

        def stepped(venv=venv) -> int:
            obs, _ = venv.reset(seed=0)
            done = 0
            while done < manipulations:
                obs, _, _, _, info = venv.step(fixed_actions(venv, obs))
                done += int(info["_is_success"].sum())
            return done

        def physics(venv=venv, n=n) -> int:
            sim = venv.sim
            pos = sim.true_adatom_positions_nm()
            bias, cond = np.full(n, 10.0), np.full(n, 6.0)
            batches = max(manipulations // n, 1)
            th = rng.uniform(0, 2 * np.pi, (batches, n))
            for b in range(batches):
                u = np.stack([np.cos(th[b]), np.sin(th[b])], axis=1)
                pos = simulate_manipulations(pos, pos, pos + 1.2 * u, bias, cond, sim.tips, sim.species,
                                             sim.lattices, rng).positions_nm
            return batches * n

        (ew, ec), (pw, pc) = timed(stepped), timed(physics)
        # same-step autoreset: every sub-env manipulates in every step (a next-step reset takes a step of its own)
        sw, sc = timed(lambda n=n: stepped(AtomManipulationVectorEnv(n, tip=tip, sim_seed=0,
                                                                     autoreset_mode="same_step")))
        out["per_num_envs"][str(n)] = {"env_manipulations_per_s": round(ew, 1),
                                       "env_manipulations_per_cpu_s": round(ec, 1),
                                       "env_same_step_manipulations_per_s": round(sw, 1),
                                       "env_same_step_manipulations_per_cpu_s": round(sc, 1),
                                       "physics_manipulations_per_s": round(pw, 1),
                                       "physics_manipulations_per_cpu_s": round(pc, 1)}
    out["load_average_1min"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return out


if __name__ == "__main__":
    main()
