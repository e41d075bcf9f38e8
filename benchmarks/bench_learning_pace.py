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
        [--schedule 0:tip1,3300:tip2,4000:tip3 --schedule-episodes 4600] [--out DIR]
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


def _episodes(run: str):
    from atomlib.data.store import read_episode_log

    df = read_episode_log(os.path.join(run, "log"), columns=["episode", "success"])
    ep = df.groupby("episode").agg(success=("success", "max"), n=("episode", "size"))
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

    s, _ = _episodes(run)
    changes = parse_tip_schedule(schedule)
    ends = [int(c[0]) for c in changes[1:]] + [len(s)]
    out = []
    for (start, tip), end in zip(changes[1:], ends[1:]):
        seg = s[int(start):end]
        low = float(np.min(np.convolve(seg, np.ones(50), "valid") / 50)) if len(seg) >= 50 else None
        out.append({"episode": int(start), "tip": str(tip), "lowest_trailing50": low,
                    "episodes_to_95": _first_full(seg, 0.95, 100)})
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="720,721,722")
    ap.add_argument("--episodes", type=int, default=4000)
    ap.add_argument("--tip", default="tip1")
    ap.add_argument("--schedule", default=None, help="also one scheduled run per seed, e.g. 0:tip1,3300:tip2")
    ap.add_argument("--schedule-episodes", type=int, default=4600)
    ap.add_argument("--out", default=None, help="where the run folders go (default: a temporary folder)")
    args = ap.parse_args(argv)
    seeds = [int(x) for x in args.seeds.split(",")]
    root = args.out or tempfile.mkdtemp(prefix="bench_pace_")
    result = {"config": "paper", "fast": True, "tip": args.tip, "episodes": args.episodes, "seeds": seeds,
              "paper": {"episodes_to_100": "~2000", "manipulations_to_100": "~6000"}, "runs": {}}
    for seed in seeds:
        run = os.path.join(root, f"{args.tip}_seed{seed}")
        wall = _train(run, seed, args.episodes, ["--tip", args.tip])
        result["runs"][str(seed)] = {**pace(run), "wall_s": round(wall, 1)}
        if args.schedule:
            run = os.path.join(root, f"schedule_seed{seed}")
            _train(run, seed, args.schedule_episodes, ["--tip-schedule", args.schedule])
            result["runs"][str(seed)]["schedule"] = {"tip_schedule": args.schedule,
                                                     "after_changes": after_changes(run, args.schedule)}
    hits = [r["episodes_to_100"] for r in result["runs"].values()]
    result["episodes_to_100"] = hits
    result["seeds_reaching_100"] = int(sum(h is not None for h in hits))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
