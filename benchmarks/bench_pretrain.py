"""A pretrained agent on tips it never saw, against the tuned policy on each tip, printed as JSON.

For every tip (default: prior:1000 … prior:1019, which a default pretraining run on prior:0 … never meets,
plus tip1–3): the tuned four-parameter policy (:func:`atomlib.policies.tuned_policy`, tuned on the held-out
stream) and the pretrained agent's deterministic policy, zero-shot (its context fills from its own
manipulations on that tip, no weight update), each evaluated on the same fast-mode episodes (same sim seed and
episode seed); optionally the agent again after ``--finetune`` online episodes on that tip (few-shot, on another
seed's stream, the pretraining's replay buffer kept); with ``--ablate-context`` the agent zero-shot with its
context kept empty. Per tip: success, mean error (nm, observed) and the nearest-site rate (truth); the differences
to the tuned policy; the worst tip named; the issue's bars as booleans (zero-shot success within 3 pts; after
fine-tuning within 1 pt, mean error ≤ tuned + 0.002 nm and nearest-site rate ≥ tuned − 2 pts).

    python benchmarks/bench_pretrain.py --agent RUN_DIR [--episodes 300] [--tune-episodes 150] [--finetune 50]
        [--ablate-context]
    python benchmarks/bench_pretrain.py --quick      # pretrains a tiny agent itself: a smoke test, not a result
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time

DEFAULT_TIPS = [f"prior:{k}" for k in range(1000, 1020)] + ["tip1", "tip2", "tip3"]
METRICS = ("success_rate", "mean_error_nm", "nearest_site_rate")


def _metrics(res: dict) -> dict:
    return {k: res[k] for k in METRICS}


def _gap(a: dict, ref: dict) -> dict:
    def d(k):
        return None if a[k] is None or ref[k] is None else round(a[k] - ref[k], 4)
    return {"success_pts": None if d("success_rate") is None else round(100 * d("success_rate"), 2),
            "error_nm": d("mean_error_nm"), "nearest_pts": None if d("nearest_site_rate") is None
            else round(100 * d("nearest_site_rate"), 2)}


def quick_agent(tmp: str) -> str:
    """A tiny agent pretrained in ``tmp`` (40 episodes, 4 tips, context 2): for the smoke tests of the scripts."""
    from atomlib.agent.pretrain import pretrain, pretrain_config

    agent_dir = os.path.join(tmp, "pre")
    pretrain(agent_dir, episodes=40, tip_every=10, context=2, progress=False, durable=False,
             config=pretrain_config(hidden_sizes=(16, 16)))
    return agent_dir


def tuned_reference(tip: str, seed: int, tune_episodes: int, episodes: int) -> tuple[dict, dict]:
    """The tuned policy of ``tip`` (searched on the held-out stream) evaluated on the fast env of sim seed
    ``seed``, ``episodes`` episodes: its metrics and its parameters."""
    from atomlib.env import AtomManipulationEnv
    from atomlib.policies import evaluate_policy, tuned_policy

    tuned, search = tuned_policy(tip, seed, tune_episodes, progress=False)
    env = AtomManipulationEnv(tip=tip, sim_seed=seed, fast=True)
    ref = _metrics(evaluate_policy(tuned, env, episodes, seed, progress=False))
    env.close()
    return ref, search["best"]


def cached_tuned_reference(tip: str, args) -> tuple[dict, dict]:
    """:func:`tuned_reference` of ``tip``, read from ``--tuned-cache`` where it holds this tip, seed and episode
    counts (written there otherwise): the tuned policy does not depend on the agent, so benches of several agents
    need it once."""
    if not args.tuned_cache:
        return tuned_reference(tip, args.seed, args.tune_episodes, args.episodes)
    key = f"{tip}|seed={args.seed}|tune={args.tune_episodes}|episodes={args.episodes}"
    cache = json.load(open(args.tuned_cache)) if os.path.exists(args.tuned_cache) else {}
    if key not in cache:
        ref, best = tuned_reference(tip, args.seed, args.tune_episodes, args.episodes)
        cache[key] = {"tuned": ref, "tuned_params": best}
        with open(args.tuned_cache, "w") as f:
            json.dump(cache, f, indent=1)
    return cache[key]["tuned"], cache[key]["tuned_params"]


def aim_stats(policy, env, episodes: int, seed: int) -> dict:
    """Where the policy aims, against the target: per manipulation of at least 0.3 nm of tip path, the point the
    simulator's adatom heads for (the path end s + (e − s)/k, short of it by the lag ℓ along the path: the tip's
    true k and ℓ) minus the target, along and across the adatom → target direction, nm. A mean off zero is a bias
    of the aim, the standard deviation its scatter."""
    import numpy as np

    act = policy.action if hasattr(policy, "action") else (lambda _env, o: policy(o))
    rows = []
    for ep in range(int(episodes)):
        obs, info = env.reset(seed=seed if ep == 0 else None)
        for _ in range(env.unwrapped.max_steps):
            # the direction from the observation (info's positions are the surface's, the observation's are shifted)
            tip, w = env.unwrapped.backend.tip, np.asarray(obs["desired_goal"], float) - obs["achieved_goal"]
            obs, _r, term, trunc, info = env.step(act(env, obs))
            s, e, g = (np.asarray(info[k], float) for k in ("tip_start_nm", "tip_end_nm", "target_nm"))
            path = (e - s) / tip.piezo_scale
            n = np.linalg.norm(path)
            if n > 0.3 and np.linalg.norm(w) > 1e-6:
                miss, w = s + path * (1 - tip.lag_nm / n) - g, w / np.linalg.norm(w)
                rows.append((miss @ w, w[0] * miss[1] - w[1] * miss[0]))
            if term or trunc:
                break
    x = np.array(rows).reshape(-1, 2)
    r = lambda v: round(float(v), 4)  # noqa: E731
    return {"manipulations": len(x), "along_mean_nm": r(x[:, 0].mean()), "along_sd_nm": r(x[:, 0].std()),
            "across_mean_nm": r(x[:, 1].mean()), "across_sd_nm": r(x[:, 1].std()),
            "rms_nm": r(np.sqrt((x ** 2).sum(1).mean()))}


def _overrides(items: list[str]) -> dict:
    """``--finetune-set`` items as SACConfig overrides (the CLI's ``--set`` parsing)."""
    from atomlib.cli_args import field_values

    return field_values(items, "--finetune-set")


def bench_tip(agent_dir: str, tip: str, args, k: int) -> dict:
    from atomlib.agent.pretrain import finetune, load_pretrained, make_context_env, pretrained_policy
    from atomlib.policies import evaluate_policy

    t0 = time.perf_counter()
    ref, best = cached_tuned_reference(tip, args)
    agent, _ = load_pretrained(agent_dir)
    env = make_context_env(tip, args.seed, k)
    def policy(a):  # the agent as evaluations use it, with this run's ablations
        return pretrained_policy(a, guard=not args.no_guard, online_landing=not args.fixed_landing)

    zero = _metrics(evaluate_policy(policy(agent), env, args.episodes, args.seed,
                                    progress=False))
    env.close()
    row = {"tip": tip, "tuned": ref, "tuned_params": best, "zero_shot": zero, "zero_shot_gap": _gap(zero, ref)}
    if args.ablate_context:
        env = make_context_env(tip, args.seed, k, blind=True)
        blind = _metrics(evaluate_policy(policy(agent), env, args.episodes, args.seed,
                                         progress=False))
        env.close()
        row.update({"zero_shot_blind": blind, "zero_shot_blind_gap": _gap(blind, ref)})
    if args.finetune:
        with tempfile.TemporaryDirectory() as tmp:
            # few-shot online episodes on another stream of the same tip, then the same evaluation episodes
            finetune(agent_dir, os.path.join(tmp, "ft"), tip=tip, episodes=args.finetune, seed=args.seed + 1,
                     progress=False, durable=False, config_overrides=_overrides(args.finetune_set) or None)
            tuned_agent, _ = load_pretrained(os.path.join(tmp, "ft"))
        env = make_context_env(tip, args.seed, k)
        ft = _metrics(evaluate_policy(policy(tuned_agent), env, args.episodes, args.seed,
                                      progress=False))
        env.close()
        row.update({"finetuned": ft, "finetuned_gap": _gap(ft, ref)})
        if args.aim:
            env = make_context_env(tip, args.seed, k)
            row["aim_finetuned"] = aim_stats(policy(tuned_agent), env, args.aim, args.seed)
            row["finetuned_geometry"] = tuned_agent.geometry
            env.close()
    if args.aim:
        from atomlib.env import AtomManipulationEnv
        from atomlib.policies import tuned_policy

        env = AtomManipulationEnv(tip=tip, sim_seed=args.seed, fast=True)
        tuned, _ = tuned_policy(tip, args.seed, args.tune_episodes, progress=False)
        row["aim_tuned"] = aim_stats(tuned, env, args.aim, args.seed)
        env.close()
        env = make_context_env(tip, args.seed, k)
        row["aim_zero_shot"] = aim_stats(policy(agent), env, args.aim, args.seed)
        env.close()
    row["wall_s"] = round(time.perf_counter() - t0, 2)
    return row


def _bars(rows: list[dict], finetune: int) -> dict:
    out = {"zero_shot_within_3pts": [r["tip"] for r in rows if r["zero_shot_gap"]["success_pts"] < -3.0]}
    if finetune:
        out["finetuned_within_1pt"] = [r["tip"] for r in rows if r["finetuned_gap"]["success_pts"] < -1.0]
        out["finetuned_error_within_2pm"] = [r["tip"] for r in rows if r["finetuned_gap"]["error_nm"] is None
                                             or r["finetuned_gap"]["error_nm"] > 0.002]
        out["finetuned_nearest_within_2pts"] = [r["tip"] for r in rows if r["finetuned_gap"]["nearest_pts"] is None
                                                or r["finetuned_gap"]["nearest_pts"] < -2.0]
    # lists of the tips that miss each bar; the bar holds where the list is empty
    return {k: {"met": not v, "missed_on": v} for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", default=None, help="a pretrain run folder (or checkpoint)")
    ap.add_argument("--tips", default=",".join(DEFAULT_TIPS))
    ap.add_argument("--episodes", type=int, default=300, help="evaluation episodes per policy and tip")
    ap.add_argument("--tune-episodes", type=int, default=150, help="episodes per candidate of the tuned search")
    ap.add_argument("--finetune", type=int, default=0, help="online fine-tuning episodes per tip (0: none)")
    ap.add_argument("--finetune-set", action="append", default=[], metavar="FIELD=JSON",
                    help="a SACConfig field for the fine-tuning (repeatable), e.g. updates_per_step=16")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-guard", action="store_true",
                    help="the agent's own bias, without the excitation guard's ceiling (the ablation)")
    ap.add_argument("--fixed-landing", action="store_true",
                    help="aim with the agent's landing model as loaded (the last pretraining tip's, or the "
                         "fine-tuning's), not refitted online to the tip's drags (the ablation)")
    ap.add_argument("--ablate-context", action="store_true",
                    help="also evaluate zero-shot with the context kept empty (does the agent use it?)")
    ap.add_argument("--aim", type=int, default=0, metavar="EPISODES",
                    help="also measure where the tuned policy and the agent aim (bias and scatter of the aim point "
                         "against the target, by the tip's true piezo scale and lag) over this many episodes")
    ap.add_argument("--tuned-cache", default=None, metavar="JSON",
                    help="read the tuned policy's results from this file (keyed by tip, seed, episode counts), "
                         "adding the missing ones: the same reference for every agent benched")
    ap.add_argument("--rows-jsonl", default=None, help="also append each tip's row to this file as it is done")
    ap.add_argument("--quick", action="store_true", help="pretrain a tiny agent here and bench two tips briefly")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from atomlib.agent.pretrain import pretrained_run, tips_seen

    t0 = time.perf_counter()
    tips = [t.strip() for t in args.tips.split(",") if t.strip()]
    with tempfile.TemporaryDirectory() as tmp:
        agent_dir = args.agent
        if args.quick:
            agent_dir = quick_agent(tmp)
            tips, args.episodes, args.tune_episodes, args.finetune = ["prior:1000", "tip1"], 20, 10, 3
            args.ablate_context, args.aim = True, 3
        if agent_dir is None:
            sys.exit("give --agent RUN_DIR (a pretrain run) or --quick")
        run = pretrained_run(agent_dir, "--agent")
        seen = set(tips_seen(run.get("tip_schedule", []), run["episodes_done"]))
        overlap = sorted(set(tips) & seen)
        rows = []
        for tip in tips:
            rows.append(bench_tip(agent_dir, tip, args, run["context_k"]))
            if args.rows_jsonl:  # each tip's row as soon as it is done: progress, and a partial result if cut short
                with open(args.rows_jsonl, "a") as f:
                    f.write(json.dumps(rows[-1]) + "\n")
    worst = min(rows, key=lambda r: r["zero_shot_gap"]["success_pts"])
    out = {
        "agent": args.agent if not args.quick else "quick (tiny, pretrained here)",
        "agent_episodes": run["episodes_done"], "context": run["context_k"],
        "pretraining_tips": len(seen), "eval_tips_seen_in_pretraining": overlap,
        "episodes": args.episodes, "tune_episodes": args.tune_episodes, "finetune_episodes": args.finetune,
        "finetune_overrides": _overrides(args.finetune_set),
        "guard": not args.no_guard, "online_landing": not args.fixed_landing,
        "seed": args.seed, "per_tip": rows,
        "worst_zero_shot": {"tip": worst["tip"], **worst["zero_shot_gap"]},
        "mean_zero_shot_gap_pts": round(sum(r["zero_shot_gap"]["success_pts"] for r in rows) / len(rows), 2),
        "bars": _bars(rows, args.finetune),
    }
    if args.ablate_context:
        out["mean_zero_shot_blind_gap_pts"] = round(
            sum(r["zero_shot_blind_gap"]["success_pts"] for r in rows) / len(rows), 2)
    if args.finetune:
        wf = min(rows, key=lambda r: r["finetuned_gap"]["success_pts"])
        out["worst_finetuned"] = {"tip": wf["tip"], **wf["finetuned_gap"]}
        out["mean_finetuned_gap_pts"] = round(sum(r["finetuned_gap"]["success_pts"] for r in rows) / len(rows), 2)
    out.update({"wall_s": round(time.perf_counter() - t0, 2), "cpus": os.cpu_count(),
                "load_average_1min": os.getloadavg()[0], "python": platform.python_version()})
    print(json.dumps(out))


if __name__ == "__main__":
    main()
