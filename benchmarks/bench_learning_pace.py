"""The paper's agent's learning pace on the simulator, printed as JSON: a calibration check of the simulated tip.

The paper's agent (Table 1's hyper-parameters, ``train --paper``) reached 100 % success over 100 episodes after
~2000 episodes (~6000 manipulations) at the instrument. Per seed this trains it on one tip (fast mode) and reports
the episodes and manipulations until the trailing-100 success first reaches 100 %, the manipulations per episode
until then, and the success per 500 episodes. With ``--schedule`` one more run per seed follows a tip schedule
and reports, after each change, the lowest trailing-50 success on the new tip and the episodes until the
trailing-100 success (a window wholly on the new tip) is back at 95 % (Fig. 2a,b's drop and recovery).

Each run is the command a user would type (``python -m atomlib train --paper --fast ...``) in a folder under
``--out``; the numbers are read back from its episode log.

    python benchmarks/bench_learning_pace.py [--seeds 720,721,722] [--episodes 4000] [--tip tip1]
        [--schedule 0:tip1,3300:tip2,4000:tip3 --schedule-episodes 4600 [--schedule-only]] [--out DIR]

A scheduled run whose folder under ``--out`` (``schedule_seedN``) already holds a checkpoint is resumed, so
the episodes before the first change can be trained once (``train ... --tip-schedule S --episodes E`` with E
the first change) and the changes measured from there.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np


def _train(out: str, seed: int, episodes: int, tip_args: list[str]) -> float:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "atomlib", "train", "--paper", "--fast", "--quiet", "--no-fsync",
                    "--episodes", str(episodes), "--seed", str(seed), "--out", out, *tip_args],
                   check=True, env=env, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _episodes(run: str, with_bias: bool = False):
    from atomlib.data.store import read_episode_log

    df = read_episode_log(os.path.join(run, "log"), columns=["episode", "success", "bias_mV"])
    ep = df.groupby("episode").agg(success=("success", "max"), n=("episode", "size"), bias=("bias_mV", "mean"))
    if with_bias:
        return ep["success"].to_numpy(float), ep["n"].to_numpy(int), ep["bias"].to_numpy(float)
    return ep["success"].to_numpy(float), ep["n"].to_numpy(int)


def _first_full(success: np.ndarray, level: float, window: int) -> int | None:
    """Episodes (counted from the segment's start) until the trailing ``window`` success first reaches ``level``."""
    if len(success) < window:
        return None
    hit = np.nonzero(np.convolve(success, np.ones(window), "valid") / window >= level - 1e-12)[0]
    return int(hit[0] + window) if len(hit) else None


def pace(run: str) -> dict:
    s, n = _episodes(run)
    first = _first_full(s, 1.0, 100)
    manips = int(n[:first].sum()) if first else None
    return {"episodes_to_100": first, "manipulations_to_100": manips,
            "manipulations_per_episode": round(manips / first, 2) if first else None,
            "success_per_500": [round(float(s[i:i + 500].mean()), 3) for i in range(0, len(s), 500)]}


def after_changes(run: str, schedule: str) -> list[dict]:
    from atomlib.sim.presets import parse_tip_schedule

    s, n, bias = _episodes(run, with_bias=True)
    changes = parse_tip_schedule(schedule)
    ends = [int(c[0]) for c in changes[1:]] + [len(s)]
    out = []
    for (start, tip), end in zip(changes[1:], ends[1:]):
        start = int(start)
        seg = s[start:end]
        if len(seg) == 0:  # the run ended at (or before) this change
            out.append({"episode": start, "tip": str(tip), "episodes_on_tip": 0})
            continue
        trail = np.convolve(seg, np.ones(50), "valid") / 50 if len(seg) >= 50 else np.zeros(0)
        out.append({"episode": start, "tip": str(tip),
                    "before_trailing100": round(float(s[max(0, start - 100):start].mean()), 3) if start else None,
                    "lowest_trailing50": float(trail.min()) if trail.size else None,
                    "lowest_at": int(np.argmin(trail) + 50) if trail.size else None,
                    "first100_success": round(float(seg[:100].mean()), 3),
                    "episodes_to_95": _first_full(seg, 0.95, 100),
                    # what the agent changed to recover (the paper's Fig. S8): the mean bias and the
                    # manipulations per episode just before the change, over its first and its last 100 episodes
                    "bias_mV_before_first_last100": [round(float(bias[max(0, start - 100):start].mean()), 2),
                                                     round(float(bias[start:start + 100].mean()), 2),
                                                     round(float(bias[max(start, end - 100):end].mean()), 2)],
                    "manipulations_per_episode_before_first_last100": [
                        round(float(n[max(0, start - 100):start].mean()), 2),
                        round(float(n[start:start + 100].mean()), 2),
                        round(float(n[max(start, end - 100):end].mean()), 2)]})
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="720,721,722")
    ap.add_argument("--episodes", type=int, default=4000)
    ap.add_argument("--tip", default="tip1")
    ap.add_argument("--schedule", default=None, help="also one scheduled run per seed, e.g. 0:tip1,3300:tip2")
    ap.add_argument("--schedule-episodes", type=int, default=4600)
    ap.add_argument("--schedule-only", action="store_true", help="only the scheduled runs (no single-tip run)")
    ap.add_argument("--out", default=None, help="where the run folders go (default: a temporary folder)")
    args = ap.parse_args(argv)
    seeds = [int(x) for x in args.seeds.split(",")]
    root = args.out or tempfile.mkdtemp(prefix="bench_pace_")
    result = {"config": "paper", "fast": True, "tip": args.tip, "episodes": args.episodes, "seeds": seeds,
              "paper": {"episodes_to_100": "~2000", "manipulations_to_100": "~6000"}, "runs": {}}
    if args.schedule_only and not args.schedule:
        ap.error("--schedule-only needs --schedule")
    for seed in seeds:
        result["runs"][str(seed)] = {}
        if not args.schedule_only:
            run = os.path.join(root, f"{args.tip}_seed{seed}")
            wall = _train(run, seed, args.episodes, ["--tip", args.tip])
            result["runs"][str(seed)] = {**pace(run), "wall_s": round(wall, 1)}
        if args.schedule:
            result["runs"][str(seed)]["schedule"] = scheduled(os.path.join(root, f"schedule_seed{seed}"), seed,
                                                              args.schedule, args.schedule_episodes)
    if not args.schedule_only:
        hits = [r["episodes_to_100"] for r in result["runs"].values()]
        result["episodes_to_100"] = hits
        result["seeds_reaching_100"] = int(sum(h is not None for h in hits))
    print(json.dumps(result))


def scheduled(run: str, seed: int, schedule: str, episodes: int) -> dict:
    """One run through ``schedule`` (resumed where ``run`` already holds a checkpoint, e.g. one copied from a
    run with the same options stopped before the first change: the same episodes as an uninterrupted run)."""
    resume = ["--resume"] if os.path.exists(os.path.join(run, "checkpoint.pt")) else []
    wall = _train(run, seed, episodes, ["--tip-schedule", schedule, *resume])
    return {"tip_schedule": schedule, "resumed": bool(resume), "wall_s": round(wall, 1), **pace(run),
            "after_changes": after_changes(run, schedule)}


if __name__ == "__main__":
    main()
