"""Is a dip in a learnt run's success the agent or the episodes it met? Reads the per-episode tables that
``benchmarks/measure_collapse.py --out`` writes and compares the worst ``--window`` episodes after the run first
reached ``--reach`` (:func:`atomlib.agent.learnt_stability`) with the ``--before`` episodes ahead of them.

Per table (one seed) it prints as JSON: the run's last-window success, its worst window after learning and that
window's episode, what chance gives for a policy that no longer changes at the run's own rate
(:func:`atomlib.pipeline.supplement.chance_worst`), and for the dip and the episodes before it: the success, the
success of targets in easy (h(θ) < 0.5) and hard directions, the share of hard and of far targets, the failures
by kind (the adatom lost; ended short of the target after hops; never moved), the hops and the manipulations
without a hop in failed episodes, the policy's first bias, conductance and tip end (along / across the target
direction, relative to its distance), α of the tip-end components, the critic's loss, the learning-rate scale
and the re-exploration starts.

    PYTHONPATH=$PWD python benchmarks/measure_dips.py run0.csv run1.csv run2.csv [--window 100] [--before 300]
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import pandas as pd


def _stats(w: pd.DataFrame) -> dict:
    ok = w["success"].astype(bool)
    hard = w["target_hardness"] >= 0.5
    fail = w[~ok]
    far = w["start_error_nm"] >= 1.2
    r = lambda x: None if x is None or not np.isfinite(x) else round(float(x), 3)
    return {
        "episodes": f"{int(w['episode'].iloc[0])}-{int(w['episode'].iloc[-1])}", "success": r(ok.mean()),
        "success_easy": r(ok[~hard].mean()) if (~hard).any() else None,
        "success_hard": r(ok[hard].mean()) if hard.any() else None,
        "success_hard_far": r(ok[hard & far].mean()) if (hard & far).any() else None,
        "hard_share": r(hard.mean()), "far_share": r(far.mean()), "hard_far_share": r((hard & far).mean()),
        "failures": {"lost": int(fail["lost"].astype(bool).sum()),
                     "short_after_hops": int(((fail["hops"] > 0) & ~fail["lost"].astype(bool)).sum()),
                     "never_moved": int(((fail["hops"] == 0) & ~fail["lost"].astype(bool)).sum()),
                     "hard_direction": int((fail["target_hardness"] >= 0.5).sum())},
        "failed_hops": r(fail["hops"].mean()) if len(fail) else None,
        "failed_no_hop_steps": r(fail["no_hop_steps"].mean()) if len(fail) else None,
        "first_bias_mV": r(w["first_bias_mV"].mean()), "first_conductance": r(w["first_conductance"].mean()),
        "first_end_along_rel": r((w["first_end_along_nm"] / w["start_error_nm"]).mean()),
        "first_end_across_rel_abs": r((w["first_end_across_nm"] / w["start_error_nm"]).abs().mean()),
        "alpha_end": float(f"{w[['alpha_end_x', 'alpha_end_y']].to_numpy().mean():.3g}"),
        "critic_loss": r(w["critic_loss"].mean()), "lr_scale": r(w["lr_scale"].mean()),
        "reexplore_starts": [int(e) + 1 for e in w.loc[w["reexplore_start"].astype(bool), "episode"]],
    }


def analyse(df: pd.DataFrame, window: int, reach: float, before: int) -> dict:
    from atomlib.agent import learnt_stability
    from atomlib.pipeline.supplement import chance_worst

    df = df.sort_values("episode", kind="stable").reset_index(drop=True)
    s = df["success"].astype(bool).to_numpy()
    learnt = learnt_stability(s, window, reach)
    out = {"episodes": len(df), "last": learnt["last"], "reached_episode": learnt["reached_episode"],
           "worst_after": learnt["worst_after"], "worst_after_episode": learnt["worst_after_episode"],
           "chance": chance_worst(s, window, reach), "after_learning": None, "dip": None, "before_dip": None}
    if learnt["reached_episode"] is None:
        return out
    end = learnt["worst_after_episode"]
    out["after_learning"] = _stats(df.iloc[learnt["reached_episode"]:])
    out["dip"] = _stats(df.iloc[end - window:end])
    lo = max(end - window - before, 0)
    if lo < end - window:
        out["before_dip"] = _stats(df.iloc[lo:end - window])
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("tables", nargs="+", help="per-episode CSVs of measure_collapse.py --out")
    p.add_argument("--window", type=int, default=100)
    p.add_argument("--reach", type=float, default=0.95)
    p.add_argument("--before", type=int, default=300)
    a = p.parse_args(argv)
    out = {path: analyse(pd.read_csv(path), a.window, a.reach, a.before) for path in a.tables}
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
