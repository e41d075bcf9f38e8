"""The pretrained agent through a tip change in the middle of a run: how soon it is back at the new tip's level.

For each pair A→B, ``--runs`` runs (run r on sim seed ``seed + r``): ``--before`` episodes on tip A, then the
simulated tip switched to B (``SimulatedMicroscope.set_tip``, as a scheduled tip change of ``train`` does it)
and ``--after`` episodes on B. The agent acts with its deterministic policy, its context on and no weight update
(zero-shot): at the change the context still holds A's manipulations and refills from B's as the run goes on.
Two levels to be back at, both on B:

- ``tuned``: the four-parameter policy tuned on B (:func:`atomlib.policies.tuned_policy`), evaluated as
  ``bench_pretrain.py`` does (fast mode, sim seed ``seed``, ``--episodes`` episodes): the issue's reference;
- ``settled``: the same agent in the same runs with B from the start (the control B→B), over its episodes
  ``before + 1 … before + after``: what the agent reaches on B at all, so that a miss of the tuned level can be
  told apart into the change (a slow refill of the context) and the tip (the zero-shot gap of
  ``bench_pretrain.py``).

Per pair: the success before the change (last 20 episodes on A), the success of each of the first 30 episodes
after it (mean over the runs), their mean, and the level it is back at: ``success_after_30``, the success over
post-change episodes 31 … ``--after`` pooled over the runs (a run with fewer than 30 + ``--window`` post-change
episodes: its last ``--window``), with its standard error across the runs. The bar "back within 3 pts in ≤ 30
episodes" is met on a pair where that level is at or above the tuned level − ``--tol`` pts; the worst pair is
named. The control's own level over the same episodes (``control_success_after_30``, and whether it meets the
bar) tells a miss caused by the change from one caused by the tip (the zero-shot gap).

As a diagnostic only, the first episode j after the change from which the trailing ``--window`` success (mean
over the runs and over post-change episodes max(1, j'−window+1) … j') stays within ``--tol`` pts of each level
up to the end of the run (``back_at_tuned_episode``, ``back_at_settled_episode``; ``null``: not back within the
run). It is not the bar: with 30 runs a 10-episode window holds 300 episodes, a standard error of ~2.9 pts at a
success of 0.45, so "stays within 3 pts for 50 windows" fails by chance where nothing changed — the same
criterion on the control (``control_back_at_settled_episode``) is later than 30 on three of the eight default
pairs (prior:1001, 1005, 1007; 30 runs, the pretrained agent of 3000 episodes).

``--clear`` adds the same runs with the context emptied at the change (what an agent told of the change could
do); ``--online R`` adds R runs of online fine-tuning from the pretrained agent through the same change
(:func:`atomlib.agent.pretrain.finetune` with a tip schedule; success of its training episodes, i.e. its
stochastic behaviour policy while it learns, against its own control B→B).

    python benchmarks/bench_tip_change.py --agent RUN_DIR [--pairs tip1:tip2,...] [--runs 30] [--before 40]
        [--after 60] [--clear] [--online 0]
    python benchmarks/bench_tip_change.py --quick      # pretrains a tiny agent itself: a smoke test, not a result
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from collections.abc import Sequence

import numpy as np

# the sibling script's tuned reference and tiny agent, so that both benchmarks compare with the same numbers
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_pretrain import quick_agent, tuned_reference

DEFAULT_PAIRS = ("tip1:tip2,tip2:tip3,tip3:tip1,prior:1000:prior:1001,prior:1002:prior:1003,"
                 "prior:1004:prior:1005,prior:1006:prior:1007,prior:1008:prior:1009")
CURVE_EPISODES = 30
"""Episodes after the change whose success is reported one by one (the issue's bar: back in ≤ 30)."""
BEFORE_WINDOW = 20
"""Episodes before the change whose mean is the success "before"."""


def parse_pairs(text: str) -> list[tuple[str, str]]:
    """``"tip1:tip2,prior:3:tip1"`` → [("tip1", "tip2"), ("prior:3", "tip1")] (a tip is ``NAME`` or
    ``prior:K``); ValueError naming the entry that is not two tip names."""
    from atomlib.sim.presets import PRIOR_PREFIX, check_tip_name

    pairs = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        bits, names = part.split(":"), []
        i = 0
        while i < len(bits):
            if bits[i] + ":" == PRIOR_PREFIX and i + 1 < len(bits):
                names.append(f"{PRIOR_PREFIX}{bits[i + 1]}")
                i += 2
            else:
                names.append(bits[i])
                i += 1
        if len(names) != 2:
            raise ValueError(f"tip pair {part!r} is not FROM:TO (e.g. tip1:tip2 or prior:1000:prior:1001)")
        try:
            pairs.append((check_tip_name(names[0]), check_tip_name(names[1])))
        except ValueError as exc:
            raise ValueError(f"tip pair {part!r}: {exc}") from None
    if not pairs:
        raise ValueError(f"no tip pairs in {text!r}")
    return pairs


def trailing_success(curve: Sequence[float], window: int) -> np.ndarray:
    """Trailing mean of ``curve`` (success per episode after the change) over at most ``window`` episodes, only
    episodes after the change: element j is the mean of curve[max(0, j − window + 1) … j]."""
    from atomlib.analysis import rolling_stats

    return rolling_stats(curve, window)[0]


def recovery_episode(curve: Sequence[float], level: float, tol_pts: float = 3.0, window: int = 10) -> int | None:
    """The first episode j (1 = the first after the change) from which the trailing-``window`` success stays at
    or above ``level`` − ``tol_pts``/100 to the end of ``curve``; None when its last value is below."""
    t = trailing_success(curve, window)
    ok = t >= level - tol_pts / 100.0 - 1e-12
    if len(ok) == 0 or not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    return 1 if len(bad) == 0 else int(bad[-1]) + 2


def level_after(runs: np.ndarray, before: int, window: int) -> tuple[float, float, int]:
    """Success over the post-change episodes from 31 on (``runs``: runs × episodes, the change at ``before``),
    pooled over the runs, its standard error across the runs' own means (0 with one run), and the first
    post-change episode counted (1-based). A run with fewer than ``CURVE_EPISODES + window`` post-change
    episodes: its last ``window``."""
    post = np.asarray(runs, float)[:, before:]
    start = max(0, min(CURVE_EPISODES, post.shape[1] - window))
    per_run = post[:, start:].mean(1)
    se = float(per_run.std(ddof=1) / np.sqrt(len(per_run))) if len(per_run) > 1 else 0.0
    return float(per_run.mean()), se, start + 1


def change_run(agent, k: int, tip_a: str, tip_b: str, before: int, after: int, sim_seed: int, *,
               clear: bool = False, make_env=None) -> np.ndarray:
    """Success (0/1) of each of ``before + after`` episodes of one run: ``before`` on ``tip_a``, then the tip set
    to ``tip_b`` (``clear``: and the context emptied), the agent's deterministic policy throughout. ``make_env``:
    ``(tip, sim_seed, k) -> env``, default :func:`~atomlib.agent.pretrain.make_context_env`."""
    from atomlib.agent.pretrain import make_context_env, pretrained_policy

    env = (make_env or make_context_env)(tip_a, sim_seed, k)
    act = pretrained_policy(agent)
    out = np.zeros(before + after)
    try:
        for ep in range(before + after):
            if ep == before:
                env.unwrapped.backend.set_tip(tip_b)
                if clear:  # a known change: the context and the guard's evidence forgotten
                    env.clear()
                    act.reset()
            obs, info = env.reset(seed=sim_seed if ep == 0 else None)
            for _ in range(env.max_steps):
                obs, _, term, trunc, info = env.step(act(obs))
                if term or trunc:
                    break
            out[ep] = float(bool(info.get("is_success", False)))
    finally:
        env.close()
    return out


def online_run(agent_dir: str, tmp: str, tip_a: str, tip_b: str, before: int, after: int, seed: int) -> np.ndarray:
    """Success of each training episode of an online fine-tuning from ``agent_dir`` through the change
    A→B at episode ``before`` (A = B: the control)."""
    from atomlib.agent.pretrain import finetune
    from atomlib.analysis import episode_table
    from atomlib.data.store import read_episode_log

    out = os.path.join(tmp, f"online_{seed}_{tip_a}_{tip_b}".replace(":", "_"))
    sched = [(0, tip_a)] + ([(before, tip_b)] if tip_b != tip_a else [])
    finetune(agent_dir, out, tip=tip_a, episodes=before + after, seed=seed, tip_schedule=sched, progress=False,
             durable=False, checkpoint_every=10**9)
    table = episode_table(read_episode_log(os.path.join(out, "log")))
    return table["success"].to_numpy(float)


def summarise_pair(change: np.ndarray, control: np.ndarray, before: int, tuned_level: float | None,
                   tol_pts: float, window: int) -> dict:
    """The per-pair numbers from the runs' successes (runs × episodes) through the change and in the control."""
    curve = change[:, before:].mean(0)
    settled = float(control[:, before:].mean())
    out = {
        "before_change_success": round(float(change[:, max(0, before - BEFORE_WINDOW):before].mean()), 4),
        "after_change_success_by_episode": [round(float(x), 4) for x in curve[:CURVE_EPISODES]],
        "after_change_success_first_30": round(float(curve[:CURVE_EPISODES].mean()), 4),
        "after_change_success_first_5": round(float(curve[:5].mean()), 4),
        "settled_success": round(settled, 4),
        "back_at_settled_episode": recovery_episode(curve, settled, tol_pts, window),
        # the criterion on the control itself (no change): where the settled level is far from 0 and 1 its
        # trailing success dips more than tol below its own mean by chance, and a change's "back" episode up to
        # this one says nothing
        "control_back_at_settled_episode": recovery_episode(control[:, before:].mean(0), settled, tol_pts, window),
    }
    level, level_se, first = level_after(change, before, window)
    ctl_level, ctl_se, _ = level_after(control, before, window)
    out.update({"level_from_episode": first, "success_after_30": round(level, 4),
                "success_after_30_se": round(level_se, 4), "control_success_after_30": round(ctl_level, 4),
                "control_success_after_30_se": round(ctl_se, 4)})
    if tuned_level is not None:
        floor = tuned_level - tol_pts / 100.0 - 1e-12
        out.update({"tuned_success": round(tuned_level, 4),
                    "settled_gap_to_tuned_pts": round(100 * (settled - tuned_level), 2),
                    "after_30_gap_to_tuned_pts": round(100 * (level - tuned_level), 2),
                    "back_at_tuned_episode": recovery_episode(curve, tuned_level, tol_pts, window),
                    "back_within_3pts_in_30": bool(level >= floor),
                    "control_within_3pts": bool(ctl_level >= floor)})
    return out


def bench(agent_dir: str, pairs: list[tuple[str, str]], args) -> dict:
    from atomlib.agent.pretrain import load_pretrained, pretrained_run

    run = pretrained_run(agent_dir, "--agent")
    k = run["context_k"]
    agent, _ = load_pretrained(agent_dir)
    seeds = [args.seed + r for r in range(args.runs)]
    tuned, control, rows = {}, {}, []
    for a, b in pairs:
        t0 = time.perf_counter()
        if b not in tuned:
            ref, best = tuned_reference(b, args.seed, args.tune_episodes, args.episodes)
            tuned[b] = {"success_rate": ref["success_rate"], "params": best}
        if b not in control:
            control[b] = np.stack([change_run(agent, k, b, b, args.before, args.after, s) for s in seeds])
        change = np.stack([change_run(agent, k, a, b, args.before, args.after, s) for s in seeds])
        p_t = tuned[b]["success_rate"]
        row = {"from": a, "to": b, "tuned_params_on_to": tuned[b]["params"],
               "tuned_success_se": round(float(np.sqrt(p_t * (1 - p_t) / args.episodes)), 4),
               **summarise_pair(change, control[b], args.before, tuned[b]["success_rate"], args.tol, args.window)}
        if args.clear:
            cleared = np.stack([change_run(agent, k, a, b, args.before, args.after, s, clear=True) for s in seeds])
            row["context_cleared"] = summarise_pair(cleared, control[b], args.before, tuned[b]["success_rate"],
                                                    args.tol, args.window)
        if args.online:
            with tempfile.TemporaryDirectory() as tmp:
                on = np.stack([online_run(agent_dir, tmp, a, b, args.before, args.after, s)
                               for s in seeds[:args.online]])
                on_ctl = np.stack([online_run(agent_dir, tmp, b, b, args.before, args.after, s)
                                   for s in seeds[:args.online]])
            row["online"] = summarise_pair(on, on_ctl, args.before, tuned[b]["success_rate"], args.tol, args.window)
        row["wall_s"] = round(time.perf_counter() - t0, 2)
        rows.append(row)
        if args.rows_jsonl:
            with open(args.rows_jsonl, "a") as f:
                f.write(json.dumps(row) + "\n")
    return {"agent_episodes": run["episodes_done"], "context": k, "rows": rows}


def bars(rows: list[dict]) -> dict:
    """The issue's bar per variant: the pairs not back within 3 pts of the tuned level in ≤ 30 episodes."""
    out = {}
    for variant in ("zero_shot", "context_cleared", "online"):
        sub = [(r, r if variant == "zero_shot" else r.get(variant)) for r in rows]
        sub = [(r, s) for r, s in sub if s is not None]
        if not sub:
            continue
        missed = [f"{r['from']}->{r['to']}" for r, s in sub if not s["back_within_3pts_in_30"]]
        worst_r, worst_s = min(sub, key=lambda rs: rs[1]["after_30_gap_to_tuned_pts"])
        out[variant] = {"met": not missed, "missed_on": missed,
                        "control_missed_on": [f"{r['from']}->{r['to']}" for r, s in sub
                                              if not s["control_within_3pts"]],
                        "worst_pair": {"pair": f"{worst_r['from']}->{worst_r['to']}",
                                       "after_30_gap_to_tuned_pts": worst_s["after_30_gap_to_tuned_pts"],
                                       "first_30_minus_tuned_pts": round(100 * (
                                           worst_s["after_change_success_first_30"] - worst_s["tuned_success"]), 2),
                                       "back_at_tuned_episode": worst_s["back_at_tuned_episode"]}}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", default=None, help="a pretrain run folder (or checkpoint)")
    ap.add_argument("--pairs", default=DEFAULT_PAIRS, help="FROM:TO tip pairs, comma-separated")
    ap.add_argument("--runs", type=int, default=30, help="runs per pair (sim seeds seed … seed+runs-1)")
    ap.add_argument("--before", type=int, default=40, help="episodes on the first tip")
    ap.add_argument("--after", type=int, default=60, help="episodes on the second tip")
    ap.add_argument("--window", type=int, default=10, help="trailing window of the 'back' criterion, episodes")
    ap.add_argument("--tol", type=float, default=3.0, help="'back' means within this many pts of the level")
    ap.add_argument("--episodes", type=int, default=300, help="evaluation episodes of the tuned policy")
    ap.add_argument("--tune-episodes", type=int, default=150, help="episodes per candidate of the tuned search")
    ap.add_argument("--clear", action="store_true", help="also runs with the context emptied at the change")
    ap.add_argument("--online", type=int, default=0, help="also this many online fine-tuning runs per pair")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rows-jsonl", default=None, help="also append each pair's row to this file as it is done")
    ap.add_argument("--quick", action="store_true", help="pretrain a tiny agent here and bench one pair briefly")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    pairs = parse_pairs(args.pairs)
    for name in ("runs", "before", "after"):
        if getattr(args, name) < 1:
            sys.exit(f"--{name} must be >= 1, got {getattr(args, name)}")
    with tempfile.TemporaryDirectory() as tmp:
        agent_dir = args.agent
        if args.quick:
            agent_dir = quick_agent(tmp)
            pairs, args.runs, args.before, args.after = [("tip1", "tip2")], 2, 5, 8
            args.episodes, args.tune_episodes, args.clear, args.online = 20, 10, True, 1
        if agent_dir is None:
            sys.exit("give --agent RUN_DIR (a pretrain run) or --quick")
        res = bench(agent_dir, pairs, args)
    out = {"agent": args.agent if not args.quick else "quick (tiny, pretrained here)",
           "agent_episodes": res["agent_episodes"], "context": res["context"], "runs": args.runs,
           "before": args.before, "after": args.after, "window": args.window, "tol_pts": args.tol,
           "tuned_episodes": args.episodes, "tune_episodes": args.tune_episodes, "online_runs": args.online,
           "seed": args.seed, "per_pair": res["rows"], "bars": bars(res["rows"]),
           "mean_first_30_minus_tuned_pts": round(100 * float(np.mean(
               [r["after_change_success_first_30"] - r["tuned_success"] for r in res["rows"]])), 2),
           "mean_after_30_minus_tuned_pts": round(float(np.mean(
               [r["after_30_gap_to_tuned_pts"] for r in res["rows"]])), 2),
           "wall_s": round(time.perf_counter() - t0, 2), "cpus": os.cpu_count(),
           "load_average_1min": os.getloadavg()[0], "python": platform.python_version()}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
