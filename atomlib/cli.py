"""Command line: ``python -m atomlib {evaluate,tune}``; JSON on stdout, progress on stderr."""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any, Sequence

import numpy as np

from atomlib.sim.presets import SPECIES_PRESETS, TIP_PRESETS

TIP_CHOICES = sorted(TIP_PRESETS) + ["random"]


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _make_env_factory(args: argparse.Namespace):
    from atomlib.env import AtomManipulationEnv

    def make():
        return AtomManipulationEnv(species=args.species, tip=args.tip, sim_seed=args.seed, fast=args.fast)

    return make


def _tuned(args: argparse.Namespace):
    from atomlib.policies import tune_fixed_policy

    # Tuning runs in fast mode (true position + 10 pm noise) on its own seed stream: its episodes are not the
    # evaluation's episodes.
    def make():
        from atomlib.env import AtomManipulationEnv

        return AtomManipulationEnv(species=args.species, tip=args.tip, sim_seed=args.seed + 10_000, fast=True)

    return tune_fixed_policy(make, episodes=args.tune_episodes, seed=args.seed + 10_000, progress=not args.quiet)


def cmd_evaluate(args: argparse.Namespace) -> dict[str, Any]:
    from atomlib.policies import RandomPolicy, baseline_policy, evaluate_policy, fit_overshoot

    t0 = time.perf_counter()
    extra: dict[str, Any] = {}
    if args.policy == "baseline":
        policy = baseline_policy()
    elif args.policy == "tuned":
        policy, search = _tuned(args)
        extra["tuned_params"] = search["best"]
        extra["geometry_fit"] = search["geometry_fit"]
    elif args.policy == "random":
        policy = RandomPolicy(args.seed)
    else:
        raise SystemExit(f"error: --policy {args.policy!r} is not one of baseline, tuned, random")
    env = _make_env_factory(args)()
    res = evaluate_policy(policy, env, args.episodes, args.seed, progress=not args.quiet)
    if args.policy == "tuned":
        extra["overshoot_fit"] = fit_overshoot(policy, env)
    res.update(extra)
    res.update({"policy": args.policy, "tip": args.tip, "species": args.species, "seed": args.seed,
                "fast": args.fast, "wall_s": round(time.perf_counter() - t0, 3)})
    env.close()
    return res


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m atomlib", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    ev = sub.add_parser("evaluate", help="evaluate a policy on the simulated microscope; prints JSON")
    ev.add_argument("--policy", required=True, help="baseline, tuned or random")
    ev.add_argument("--tip", default="tip1", choices=TIP_CHOICES, help="simulated tip condition")
    ev.add_argument("--species", default="ag", choices=sorted(SPECIES_PRESETS), help="species/regime preset")
    ev.add_argument("--episodes", type=_positive_int, default=1000)
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--fast", action="store_true", help="skip scan rendering and vision (true position + noise)")
    ev.add_argument("--tune-episodes", type=_positive_int, default=300, help="episodes per candidate of the tuned search")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.set_defaults(func=cmd_evaluate)
    return p


def _jsonable(o: Any):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        out = args.func(args)
    except (ValueError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    json.dump(out, sys.stdout, default=_jsonable, indent=None)
    sys.stdout.write("\n")
    return 0
