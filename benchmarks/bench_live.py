"""What a live view costs a training run: wall time of the same short run without and with one, as JSON.

The same training (same seed, same env, scans rendered and located, so the view has scans to draw) runs
alternately bare (``train(...)`` without an observer) and through a :class:`~atomlib.live.view.LiveView`
(``view.run_training(...)``, its renderer drawing the figure as the run goes), ``--repeats`` times each; reported
are the runs' wall and process CPU times (the view's making apart; CPU time, renderer thread included, is the
measure that a loaded machine disturbs least), the overheads (median with / median without − 1), the figure's
redraws and the time of the last one, and whether the two runs ended with the same numbers (they must: an observer changes nothing).

    python benchmarks/bench_live.py [--episodes 20] [--repeats 3] [--min-interval-s 0.25] [--max-draw-fraction 0.1]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import platform
import statistics
import time


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--scan-pixels", type=int, default=64)
    p.add_argument("--min-interval-s", type=float, default=0.25)
    p.add_argument("--max-draw-fraction", type=float, default=0.1)
    args = p.parse_args()

    from atomlib.agent.sac import SACConfig
    from atomlib.agent.train import train
    from atomlib.env import AtomManipulationEnv
    from atomlib.live import LiveView

    def run(with_view: bool) -> tuple[float, float, dict, dict]:
        env = AtomManipulationEnv(tip="tip1", sim_seed=0, scan_pixels=args.scan_pixels)
        kw = {"config": SACConfig.recommended(), "episodes": args.episodes, "seed": 0, "progress": False}
        view_info = {}
        if with_view:
            t_make = time.perf_counter()
            view = LiveView(mode="SIMULATOR", min_interval_s=args.min_interval_s,
                            max_draw_fraction=args.max_draw_fraction)
            draws = []
            png = view.figure.png
            view.figure.png = lambda state: draws.append(time.perf_counter()) or png(state)
            t0, c0 = time.perf_counter(), time.process_time()  # the run only: a view is made once, shows many
            view.run_training(env, **kw)
            out = view.wait()
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            view_info = {"make_view_s": round(t0 - t_make, 3), "redraws": len(draws),
                         "last_redraw_s": round(view._draw_s, 4), "frames": view.model.snapshot().frames}
            view.close()
        else:
            t0, c0 = time.perf_counter(), time.process_time()
            out = train(env, **kw)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        env.close()
        return wall, cpu, out, view_info

    bare, live, bare_cpu, live_cpu, infos, same = [], [], [], [], [], True
    for _ in range(args.repeats):
        w0, c0, out0, _ = run(False)
        w1, c1, out1, info = run(True)
        bare.append(round(w0, 3))
        live.append(round(w1, 3))
        bare_cpu.append(round(c0, 3))
        live_cpu.append(round(c1, 3))
        infos.append(info)
        keys = ("episodes", "rolling100_success", "rolling100_mean_error_nm", "updates", "alpha")
        same = same and all(out0[k] == out1[k] for k in keys)
    print(json.dumps({
        "episodes": args.episodes, "repeats": args.repeats, "scan_pixels": args.scan_pixels,
        "min_interval_s": args.min_interval_s, "max_draw_fraction": args.max_draw_fraction,
        "wall_s_without_view": bare, "wall_s_with_view": live,
        "overhead": round(statistics.median(live) / statistics.median(bare) - 1, 4),
        "cpu_s_without_view": bare_cpu, "cpu_s_with_view": live_cpu,
        "cpu_overhead": round(statistics.median(live_cpu) / statistics.median(bare_cpu) - 1, 4),
        "view": infos, "same_numbers": same, "python": platform.python_version(), "cpus": os.cpu_count(),
    }, indent=1))


if __name__ == "__main__":
    main()
