"""Command line: ``python -m atomlib {evaluate,train,pretrain,build,ingest,classifier-train,sweep}``; JSON on
stdout, progress on stderr.

Each subcommand imports what it runs inside its function, so ``--help`` and a usage error answer at once and
``evaluate`` of a fixed policy never loads torch; these imports only point down the layers (cli is the top layer,
import-linter checks it). The argument types are in :mod:`atomlib.cli_args`, ``pretrain`` / ``train --init`` /
``sweep`` / ``build`` in :mod:`atomlib.cli_runs`, ``classifier-train`` in :mod:`atomlib.cli_classifier`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from typing import Any

from atomlib.backends import BACKENDS, DRY_RUNS, open_backend
from atomlib.cli_args import (
    TIP_HELP,
    bounded_int,
    field_values,
    fraction,
    int_list,
    is_checkpoint,
    port_int,
    positive_int,
    seed_int,
    tip_name,
)
from atomlib.cli_classifier import add_scan_policy_arguments, cmd_classifier_train, scan_policy_from_args
from atomlib.cli_runs import (
    add_build_parser,
    add_pretrain_parser,
    add_sweep_parser,
    cmd_finetune,
)
from atomlib.data.store import strict_json, to_jsonable
from atomlib.sim.presets import SPECIES_PRESETS, TIP_PRESETS, TipCondition, check_tip_name

POLICY_NAMES = ("baseline", "tuned", "random")


def _policy(text: str) -> str:
    if text in POLICY_NAMES or is_checkpoint(text):
        return text
    raise argparse.ArgumentTypeError(f"{text[:80]!r} is not one of {', '.join(POLICY_NAMES)}, "
                                     "or a training run folder / checkpoint file")


def _make_env_factory(args: argparse.Namespace, scan_policy: Any = None):
    from atomlib.env import AtomManipulationEnv

    backend = getattr(args, "backend", "sim")
    record = getattr(args, "record", None)
    if record is not None and (backend not in DRY_RUNS or args.dry_run):
        raise ValueError(f"--record arms a hardware backend ({', '.join(DRY_RUNS)}) without --dry-run; "
                         f"it has nothing to arm with --backend {backend}{' --dry-run' if args.dry_run else ''}")
    if backend == "sim":
        def make():
            return AtomManipulationEnv(species=args.species, tip=args.tip, sim_seed=args.seed, fast=args.fast,
                                       scan_policy=scan_policy)

        return make
    if args.fast:
        raise ValueError(f"--fast needs the simulator's truth; it cannot be used with --backend {backend}")
    kw: dict[str, Any] = {"species": args.species}
    if backend in DRY_RUNS:
        kw["dry_run"] = args.dry_run
        if not args.dry_run and record is None:
            raise ValueError(f"--backend {backend} sends commands to the instrument: give --record PATH (the "
                             "commissioning record notebooks/commissioning.ipynb wrote at it), or --dry-run")
    if record is not None:
        kw["record"] = record
    if backend in ("nanonis", "nanonis-emulator"):
        if args.host is not None:
            kw["host"] = args.host
        if args.port is not None:
            kw["port"] = args.port
    if backend.endswith("-emulator") or args.dry_run:
        kw.update(tip=args.tip, seed=args.seed)

    def make_backend():
        return AtomManipulationEnv(backend=open_backend(backend, **kw), species=args.species, scan_policy=scan_policy)

    return make_backend


def _tuned(args: argparse.Namespace):
    from atomlib.policies import tuned_policy

    return tuned_policy(args.tip, args.seed, args.tune_episodes, species=args.species, progress=not args.quiet)


def cmd_evaluate(args: argparse.Namespace) -> dict[str, Any]:
    from atomlib.policies import RandomPolicy, baseline_policy, evaluate_policy, fit_overshoot

    t0 = time.perf_counter()
    # first: a usage error or a bad classifier file answers before a tuned search or a checkpoint load runs
    scan_policy, classifier_note = scan_policy_from_args(args)
    extra: dict[str, Any] = {} if classifier_note is None else {"classifier": classifier_note}
    if args.policy == "baseline":
        policy = baseline_policy()
    elif args.policy == "tuned":
        policy, search = _tuned(args)
        extra["tuned_params"] = search["best"]
        extra["geometry_fit"] = search["geometry_fit"]
    elif args.policy == "random":
        policy = RandomPolicy(args.seed)
    elif is_checkpoint(args.policy):
        from atomlib.agent.train import load_agent

        agent, run = load_agent(args.policy)
        if isinstance(run.get("context"), dict):  # a pretrained agent: it reads its context of manipulations
            from atomlib.agent.pretrain import load_pretrained, pretrained_policy

            agent, run = load_pretrained(args.policy)
            extra["context"] = run["context_k"]
            # its bias capped below a threshold the tip's misses show, its landing model refitted to the tip's drags
            policy = pretrained_policy(agent)
        else:
            policy = agent.policy(deterministic=True)
        extra["checkpoint_episodes"] = run["episodes_done"]
    else:
        raise ValueError(f"--policy {args.policy!r} is not one of {', '.join(POLICY_NAMES)}, "
                         "or a training run folder / checkpoint file")
    env = _make_env_factory(args, scan_policy)()
    if "context" in extra:
        from atomlib.agent.context import ContextWrapper

        env = ContextWrapper(env, extra["context"])
    res = evaluate_policy(policy, env, args.episodes, args.seed, progress=not args.quiet)
    if args.policy == "tuned":
        extra["overshoot_fit"] = fit_overshoot(policy, env)
    res.update(extra)
    res.update({"policy": args.policy, "tip": args.tip, "species": args.species, "seed": args.seed,
                "fast": args.fast, "scan_policy": args.scan_policy, "wall_s": round(time.perf_counter() - t0, 3)})
    if scan_policy is not None:
        res["scan_counts"] = dict(scan_policy.counts)
    backend = getattr(env.unwrapped, "backend", None)
    if args.tip not in TIP_PRESETS and isinstance(getattr(backend, "tip", None), TipCondition):
        res["tip_drawn"] = dataclasses.asdict(backend.tip)  # random or prior:K: the condition it stands for
    env.close()
    return res


def cmd_train(args: argparse.Namespace) -> dict[str, Any]:
    if args.init is not None:
        return cmd_finetune(args)
    import torch

    from atomlib.agent.sac import SACConfig
    from atomlib.agent.train import Trainer
    from atomlib.env import AtomManipulationEnv
    from atomlib.sim.presets import parse_tip_schedule

    # One thread and deterministic kernels: the same seed gives the same run, and a resumed run repeats the
    # uninterrupted one exactly (and one core is polite on a shared machine).
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    schedule = [(ep, check_tip_name(t)) for ep, t in parse_tip_schedule(args.tip_schedule)]
    tip = schedule[0][1] if schedule and schedule[0][0] == 0 else args.tip
    overrides: dict[str, Any] = {}
    if args.no_her:
        overrides["her"] = False
    if args.no_ere:
        overrides["ere"] = False
    if args.updates_per_step is not None:
        overrides["updates_per_step"] = args.updates_per_step
    if args.hidden_sizes is not None:
        overrides["hidden_sizes"] = args.hidden_sizes
    overrides.update(field_values(args.set))
    names = {f.name for f in dataclasses.fields(SACConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"--set: unknown SACConfig fields {unknown}; allowed: {sorted(names)}")
    preset = "paper" if args.paper else args.config
    config = SACConfig.paper(**overrides) if preset == "paper" else SACConfig.recommended(**overrides)
    env = AtomManipulationEnv(species=args.species, tip=tip, sim_seed=args.seed, fast=args.fast)
    trainer = Trainer(env, config, seed=args.seed, out_dir=args.out, resume=args.resume, tip_schedule=schedule,
                      run_info={"tip": tip}, durable=not args.no_fsync,
                      **({} if args.checkpoint_every is None else {"checkpoint_every": args.checkpoint_every}))
    out = trainer.run(args.episodes, progress=not args.quiet)
    env.close()
    out.update({"seed": args.seed, "species": args.species, "fast": args.fast, "config": preset,
                "her": config.her, "ere": config.ere,
                "updates_per_step": config.updates_per_step, "tip_schedule": [list(x) for x in schedule]})
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m atomlib", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    ev = sub.add_parser("evaluate", help="evaluate a policy on the simulated microscope; prints JSON")
    ev.add_argument("--policy", required=True, type=_policy,
                    help="baseline, tuned, random, or a training run folder / checkpoint file (deterministic action)")
    ev.add_argument("--tip", default="tip1", type=tip_name, metavar="TIP", help=TIP_HELP)
    ev.add_argument("--species", default="ag", choices=sorted(SPECIES_PRESETS), help="species/regime preset")
    ev.add_argument("--episodes", type=positive_int, default=1000)
    ev.add_argument("--seed", type=seed_int, default=0)
    ev.add_argument("--fast", action="store_true", help="skip scan rendering and vision (true position + noise)")
    ev.add_argument("--tune-episodes", type=positive_int, default=300, help="episodes per candidate of the tuned search")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.add_argument("--backend", default="sim",
                    choices=sorted(BACKENDS),
                    help="microscope backend (default: the simulator)")
    ev.add_argument("--host", default=None, help="Nanonis TCP host")
    ev.add_argument("--port", type=port_int, default=None, help="Nanonis TCP port (the software's setting; often 6501)")
    ev.add_argument("--dry-run", action="store_true", help="hardware backends: log every command, send none")
    ev.add_argument("--record", default=None, metavar="PATH",
                    help="hardware backends: the commissioning record that arms the instrument (written by "
                         "notebooks/commissioning.ipynb; verified against the instrument before anything moves)")
    add_scan_policy_arguments(ev)
    ev.set_defaults(func=cmd_evaluate)

    tr = sub.add_parser("train", help="train the SAC + HER + ERE agent on the simulated microscope; prints JSON")
    tr.add_argument("--tip", default="tip1", type=tip_name, metavar="TIP", help=TIP_HELP)
    tr.add_argument("--species", default="ag", choices=sorted(SPECIES_PRESETS), help="species/regime preset")
    tr.add_argument("--episodes", type=positive_int, required=True, help="episodes in total (a resume counts earlier ones)")
    tr.add_argument("--seed", type=seed_int, default=0)
    tr.add_argument("--out", required=True, help="run folder: run.json, checkpoint.pt, log/")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    tr.add_argument("--tip-schedule", default=None, metavar="EP:TIP,...",
                    help="switch the simulated tip before these episodes, e.g. '0:tip1,800:tip2,1400:tip3'")
    tr.add_argument("--fast", action="store_true", help="skip scan rendering and vision (true position + noise)")
    tr.add_argument("--no-her", action="store_true", help="ablation: no hindsight experience replay")
    tr.add_argument("--no-ere", action="store_true", help="ablation: uniform replay instead of ERE")
    tr.add_argument("--config", choices=["recommended", "paper"], default="recommended",
                    help="hyper-parameters: atomlib's (default; see atomlib.agent.sac.RECOMMENDED) or the paper's")
    tr.add_argument("--paper", action="store_true", help="same as --config paper")
    tr.add_argument("--updates-per-step", type=positive_int, default=None, help="SAC updates per manipulation")
    tr.add_argument("--hidden-sizes", type=int_list, default=None, metavar="N,N",
                    help="hidden layer widths of actor and critics (default: the config's, 64,64 recommended, 256,256 paper)")
    tr.add_argument("--set", action="append", metavar="FIELD=JSON",
                    help="any SACConfig field, e.g. --set reexplore_drop=0.3 --set ere=true (repeatable)")
    tr.add_argument("--checkpoint-every", type=positive_int, default=None, help="episodes between checkpoints")
    tr.add_argument("--no-fsync", action="store_true", help="skip fsync of log files and checkpoints (faster, "
                    "still safe against a killed process, not against a power cut)")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.add_argument("--init", default=None, metavar="DIR",
                    help="start from the pretrained agent in DIR (a `pretrain` run folder or checkpoint): few-shot "
                         "fine-tuning with its configuration and context (config options are then refused)")
    tr.set_defaults(func=cmd_train)

    ing = sub.add_parser("ingest", help="labelled current traces (and the episode log) from the published dataset "
                         "or the simulator, as the pipeline's ingest stage; prints JSON")
    ing.add_argument("--out", required=True, help="output folder (emptied first): traces.npz, ingest.json, episodes/")
    ing.add_argument("--published", default=None, metavar="PATH",
                     help="folder holding the paper's training_data/NNNNN.npy; without it (or when it holds none) "
                          "the simulator stands in")
    ing.add_argument("--n-traces", type=positive_int, default=10_000, help="simulated traces (simulator source)")
    ing.add_argument("--tips", default="tip1,tip2,tip3", help="comma-separated tip conditions (simulator source)")
    ing.add_argument("--seed", type=seed_int, default=0)
    ing.add_argument("--quiet", action="store_true", help="no progress bar")
    ing.set_defaults(func=cmd_ingest)

    ct = sub.add_parser("classifier-train", help="train the paper's current-trace CNN on labelled traces (a traces.npz "
                        "as ingest writes it); prints held-out accuracy, TPR and TNR as JSON")
    ct.add_argument("--model", default="paper", choices=("paper", "context", "follow"),
                    help="paper: the paper's CNN on --traces; context: the context classifier (trace read against "
                         "the tip path and the adatom position) on --n-traces simulated manipulations; follow: the "
                         "same, labelled by whether the tip took the adatom along to the end of its path (the "
                         "--follow-classifier of evaluate --landing follow)")
    ct.add_argument("--traces", default=None, metavar="NPZ", help="labelled traces, e.g. data/ingest/traces.npz "
                    "(--model paper)")
    ct.add_argument("--n-traces", type=positive_int, default=6000,
                    help="simulated manipulations of --model context (a traces.npz holds no tip paths)")
    ct.add_argument("--tips", default="tip1,tip2,tip3", help="comma-separated tip presets of --model context")
    ct.add_argument("--prior-tips", type=bounded_int(0, 1000, "a tip count"), default=0,
                    help="tips drawn from the simulator's prior added to --tips (--model context)")
    ct.add_argument("--out", required=True, metavar="FILE", help="classifier file to write (atomically)")
    ct.add_argument("--seed", type=seed_int, default=0, help="seed of the weights, the shuffling and the held-out split")
    ct.add_argument("--epochs", type=positive_int, default=None, help="passes over the training traces "
                    "(default: ClassifierConfig's, the paper's)")
    ct.add_argument("--test-fraction", type=fraction, default=0.1, help="share of the traces held out, in (0, 1)")
    ct.add_argument("--quiet", action="store_true", help="no progress line")
    ct.set_defaults(func=cmd_classifier_train)

    add_build_parser(sub)
    add_sweep_parser(sub)
    add_pretrain_parser(sub)
    return p


def cmd_ingest(args: argparse.Namespace) -> dict[str, Any]:
    from atomlib.pipeline.ingest import ingest

    tips = [t.strip() for t in args.tips.split(",") if t.strip()]
    bad = [t for t in tips if t not in TIP_PRESETS]
    if not tips or bad:
        raise ValueError(f"--tips {args.tips!r}: each must be one of {sorted(TIP_PRESETS)}")
    if args.published is not None:
        from pathlib import Path

        if not Path(args.published).is_dir():
            raise ValueError(f"--published {args.published!r} is not a folder")
    return ingest(args.out, published_path=args.published, n_traces=args.n_traces, tips=tips, seed=args.seed,
                  progress=not args.quiet)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= 2000 else text[:1997] + "..."


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        out = args.func(args)
    except (ValueError, RuntimeError, TypeError, OSError) as exc:
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except MemoryError:
        print("error: not enough memory for these options (a buffer or network size too large?)", file=sys.stderr)
        return 2
    json.dump(strict_json(out), sys.stdout, default=to_jsonable, indent=None, allow_nan=False)
    sys.stdout.write("\n")
    return 0
