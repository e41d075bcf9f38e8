"""The command line's long runs besides ``train``: ``pretrain``, ``train --init`` (fine-tuning), ``sweep`` and
``build``. Each handler imports what it runs inside its function, so ``--help`` answers at once."""

from __future__ import annotations

import argparse
from typing import Any

from atomlib.cli_args import (
    TIP_HELP,
    bounded_int,
    comma_list,
    is_checkpoint,
    json_list,
    positive_int,
    seed_int,
    tip_name,
)
from atomlib.sim.presets import SPECIES_PRESETS, check_tip_name

__all__ = ["add_build_parser", "add_pretrain_parser", "add_sweep_parser", "cmd_finetune", "deterministic_torch"]


def deterministic_torch() -> None:
    import torch

    # as ``train``: the same seed gives the same run, and a resumed run repeats the uninterrupted one
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)


def cmd_finetune(args: argparse.Namespace) -> dict[str, Any]:
    """``train --init DIR``: few-shot fine-tuning of a pretrained agent (:func:`atomlib.agent.pretrain.finetune`)."""
    from atomlib.agent.pretrain import finetune
    from atomlib.sim.presets import parse_tip_schedule

    given = [name for name, on in (("--no-her", args.no_her), ("--no-ere", args.no_ere),
                                   ("--updates-per-step", args.updates_per_step is not None),
                                   ("--hidden-sizes", args.hidden_sizes is not None), ("--set", bool(args.set)),
                                   ("--paper", args.paper), ("--config", args.config != "recommended")) if on]
    if given:
        raise ValueError(f"--init {args.init!r} fine-tunes the pretrained agent with its own configuration; "
                         f"{', '.join(given)} cannot change it")
    if not is_checkpoint(args.init):
        raise ValueError(f"--init {args.init!r}: no such run folder or checkpoint file (one written by "
                         "`python -m atomlib pretrain`)")
    deterministic_torch()
    schedule = [(ep, check_tip_name(t)) for ep, t in parse_tip_schedule(args.tip_schedule)]
    tip = schedule[0][1] if schedule and schedule[0][0] == 0 else args.tip
    return finetune(args.init, args.out, tip=tip, episodes=args.episodes, seed=args.seed, species=args.species,
                    fast=args.fast, tip_schedule=schedule, resume=args.resume, progress=not args.quiet,
                    durable=not args.no_fsync, checkpoint_every=args.checkpoint_every)


def _pretrain_tip(text: str) -> str:
    tip = tip_name(text)
    if tip != "random" and not tip.startswith("prior:"):
        raise argparse.ArgumentTypeError(f"--tip {text!r}: pretraining runs over a sequence of tips, so prior:K "
                                         "(prior:K, prior:K+1, ...) or random (fresh draws from the seed)")
    return tip


def add_pretrain_parser(subparsers) -> Any:
    """Register ``pretrain`` on the CLI's subparsers; the handler returns the trainer's summary."""
    p = subparsers.add_parser("pretrain", help="pretrain one agent across tip conditions of the prior (fast "
                              "simulator, hazards on, a context of recent manipulations); prints JSON")
    p.add_argument("--out", required=True, help="run folder: run.json, checkpoint.pt, log/")
    p.add_argument("--seed", type=seed_int, default=0)
    # defaults: atomlib.agent.pretrain.PRETRAIN (not imported here: it loads torch, and --help answers at once)
    p.add_argument("--episodes", type=positive_int, default=None,
                   help="episodes in total (a resume counts earlier ones); default: the pretraining's budget")
    p.add_argument("--tip", type=_pretrain_tip, default=None, metavar="prior:K|random",
                   help="the tips: prior:K, prior:K+1, ... (default prior:0) or random draws from the seed")
    p.add_argument("--tip-every", type=positive_int, default=None, help="episodes per tip condition")
    p.add_argument("--context", type=bounded_int(1, 64, "a context length"), default=None,
                   help="manipulations in the agent's context")
    p.add_argument("--species", default="ag", choices=sorted(SPECIES_PRESETS), help="species/regime preset")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--checkpoint-every", type=positive_int, default=None, help="episodes between checkpoints")
    p.add_argument("--no-fsync", action="store_true", help="skip fsync of log files and checkpoints")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    def handler(args) -> dict[str, Any]:
        from atomlib.agent.pretrain import pretrain

        deterministic_torch()
        given = {k: getattr(args, k) for k in ("episodes", "tip", "tip_every", "context")
                 if getattr(args, k) is not None}
        return pretrain(args.out, seed=args.seed, species=args.species, resume=args.resume, progress=not args.quiet,
                        durable=not args.no_fsync, checkpoint_every=args.checkpoint_every, **given)

    p.set_defaults(func=handler)
    return p


def add_sweep_parser(subparsers) -> Any:
    """Register ``sweep`` on the CLI's subparsers; the handler returns the sweep's summary."""
    p = subparsers.add_parser("sweep", help="train a grid of runs (tips × seeds × SACConfig values), each a run "
                              "folder, one by one or in parallel on Ray; prints JSON")
    p.add_argument("--out", required=True, help="sweep folder: sweep.json and one run folder per trial")
    p.add_argument("--tips", type=comma_list(tip_name), default=["tip1"], metavar="TIP,...", help=TIP_HELP)
    p.add_argument("--seeds", type=comma_list(seed_int), default=[0], metavar="SEED,...")
    p.add_argument("--episodes", type=positive_int, required=True, help="episodes per trial")
    p.add_argument("--config", choices=["recommended", "paper"], default="recommended")
    p.add_argument("--grid", type=json_list, action="append", metavar="FIELD=[JSON,...]",
                   help="a SACConfig field and its values, e.g. --grid learning_rate=[0.001,0.0003] (repeatable)")
    p.add_argument("--species", default="ag", choices=sorted(SPECIES_PRESETS), help="species/regime preset")
    p.add_argument("--no-fast", action="store_true", help="train with rendered scans and vision (slow)")
    p.add_argument("--backend", choices=["ray", "sequential"], default="ray")
    p.add_argument("--workers", type=positive_int, default=None, help="Ray: CPUs of the local instance")
    p.add_argument("--address", default=None, help="Ray: join this cluster (e.g. 'auto') instead of a local one")
    p.add_argument("--no-fsync", action="store_true", help="skip fsync of logs and checkpoints")

    def handler(args) -> dict[str, Any]:
        from atomlib.sweep import grid, run_sweep

        axes: dict[str, list[Any]] = {"tip": args.tips, "seed": args.seeds}
        for key, values in args.grid or []:
            if key in axes:
                raise ValueError(f"--grid {key}: given twice (tips and seeds have their own options)")
            axes[key] = values
        trials = grid({"episodes": args.episodes, "config": args.config, "species": args.species,
                       "fast": not args.no_fast}, **axes)
        return run_sweep(trials, args.out, backend=args.backend, workers=args.workers, address=args.address,
                         durable=not args.no_fsync)

    p.set_defaults(func=handler)
    return p


def add_build_parser(subparsers) -> Any:
    """Register ``build`` on the CLI's subparsers; the handler returns the JSON summary."""
    p = subparsers.add_parser("build", help="build a design from randomly deposited adatoms on the simulator; prints JSON")
    p.add_argument("--design", default="kagome42", help="design name (kagome42, kagome_unit, line10, ring12, honeycomb, lieb)")
    p.add_argument("--policy", default="baseline", help="baseline, tuned, or a trained agent's checkpoint folder")
    p.add_argument("--tip", default="tip1", type=tip_name, metavar="TIP", help=TIP_HELP)
    p.add_argument("--seed", type=seed_int, default=0)
    p.add_argument("--out", default=None, help="folder for the episode log and the plan (resumable)")
    p.add_argument("--resume", action="store_true", help="continue the build in --out")
    p.add_argument("--n-atoms", type=positive_int, default=None, help="adatoms to deposit (default 1.5 × the design)")
    p.add_argument("--registry", default="lattice", choices=["lattice", "snap", "none"])
    p.add_argument("--planner", default="exact", choices=["exact", "rrt"])
    p.add_argument("--cost", default="manipulations", choices=["manipulations", "distance"])
    p.add_argument("--no-align", action="store_true", help="keep the nominal placement (the paper's)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    def handler(args) -> dict[str, Any]:
        from atomlib.planning.records import BuildConfig
        from atomlib.planning.sim_build import run_build

        if args.resume and args.out is None:
            raise ValueError("--resume needs --out: the folder of the build to continue")
        cfg = BuildConfig(registry=args.registry, planner=args.planner, cost=args.cost, align=not args.no_align)
        return run_build(args.design, args.policy, args.tip, args.seed, out_dir=args.out, resume=args.resume,
                         n_atoms=args.n_atoms, config=cfg, progress=not args.quiet)

    p.set_defaults(func=handler)
    return p
