"""Command line: ``python -m atomlib {evaluate,train,build,ingest}``; JSON on stdout, progress on stderr.

Each subcommand imports what it runs inside its function, so ``--help`` and a usage error answer at once and
``evaluate`` of a fixed policy never loads torch; these imports only point down the layers (cli is the top layer,
import-linter checks it).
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
from atomlib.data.store import strict_json, to_jsonable
from atomlib.sim.presets import SPECIES_PRESETS, TIP_NAMES_HELP, TIP_PRESETS, check_tip_name

TIP_CHOICES = sorted(TIP_PRESETS) + ["random"]
"""The named tips of ``--tip`` (it also takes ``prior:K``, :func:`tip_name`)."""


def tip_name(text: str) -> str:
    """The argparse type of ``--tip``: a preset, ``random``, or ``prior:K`` (K ≥ 0), canonical."""
    try:
        return check_tip_name(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


TIP_HELP = f"simulated tip condition: {TIP_NAMES_HELP}"


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _bounded_int(lo: int, hi: int, what: str):
    """An argparse type: an integer in [lo, hi]; the message states the range."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} (an integer in [{lo}, {hi}]), got {text[:40]!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"expected {what} (an integer in [{lo}, {hi}]), got {v}")
        return v
    return parse


_seed = _bounded_int(0, 2**63 - 1, "a seed")
_port = _bounded_int(1, 65535, "a TCP port")
MAX_HIDDEN = 8192
"""Widest hidden layer the CLI accepts (a 64-wide layer is the recommended one, 256 the paper's)."""
POLICY_NAMES = ("baseline", "tuned", "random")


def _int_list(text: str) -> tuple[int, ...]:
    try:
        out = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers, got {text[:40]!r}") from None
    if not out or min(out) < 1 or max(out) > MAX_HIDDEN:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers in [1, {MAX_HIDDEN}], got {text[:40]!r}")
    return out


def _policy(text: str) -> str:
    if text in POLICY_NAMES or _is_checkpoint(text):
        return text
    raise argparse.ArgumentTypeError(f"{text[:80]!r} is not one of {', '.join(POLICY_NAMES)}, "
                                     "or a training run folder / checkpoint file")


def _make_env_factory(args: argparse.Namespace):
    from atomlib.env import AtomManipulationEnv

    backend = getattr(args, "backend", "sim")
    if backend == "sim":
        def make():
            return AtomManipulationEnv(species=args.species, tip=args.tip, sim_seed=args.seed, fast=args.fast)

        return make
    if args.fast:
        raise ValueError(f"--fast needs the simulator's truth; it cannot be used with --backend {backend}")
    kw: dict[str, Any] = {"species": args.species}
    if backend in DRY_RUNS:
        kw["dry_run"] = args.dry_run
    if backend in ("nanonis", "nanonis-emulator"):
        if args.host is not None:
            kw["host"] = args.host
        if args.port is not None:
            kw["port"] = args.port
    if backend.endswith("-emulator") or args.dry_run:
        kw.update(tip=args.tip, seed=args.seed)

    def make_backend():
        return AtomManipulationEnv(backend=open_backend(backend, **kw), species=args.species)

    return make_backend


def _tuned(args: argparse.Namespace):
    from atomlib.policies import tuned_policy

    return tuned_policy(args.tip, args.seed, args.tune_episodes, species=args.species, progress=not args.quiet)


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
    elif _is_checkpoint(args.policy):
        from atomlib.agent.train import load_agent

        agent, run = load_agent(args.policy)
        policy = agent.policy(deterministic=True)
        extra["checkpoint_episodes"] = run["episodes_done"]
    else:
        raise ValueError(f"--policy {args.policy!r} is not one of {', '.join(POLICY_NAMES)}, "
                         "or a training run folder / checkpoint file")
    env = _make_env_factory(args)()
    res = evaluate_policy(policy, env, args.episodes, args.seed, progress=not args.quiet)
    if args.policy == "tuned":
        extra["overshoot_fit"] = fit_overshoot(policy, env)
    res.update(extra)
    res.update({"policy": args.policy, "tip": args.tip, "species": args.species, "seed": args.seed,
                "fast": args.fast, "wall_s": round(time.perf_counter() - t0, 3)})
    env.close()
    return res


def _is_checkpoint(text: str) -> bool:
    from pathlib import Path

    p = Path(text)
    return p.is_dir() or p.is_file()  # a FIFO or device is neither: refused, never opened


def cmd_train(args: argparse.Namespace) -> dict[str, Any]:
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
    for item in args.set or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE (a SACConfig field, VALUE in JSON), e.g. reexplore_drop=0.3")
        try:
            overrides[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            raise ValueError(f"--set {item!r}: VALUE must be JSON (numbers, true/false, \"text\", [lists])") from None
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
    ev.add_argument("--episodes", type=_positive_int, default=1000)
    ev.add_argument("--seed", type=_seed, default=0)
    ev.add_argument("--fast", action="store_true", help="skip scan rendering and vision (true position + noise)")
    ev.add_argument("--tune-episodes", type=_positive_int, default=300, help="episodes per candidate of the tuned search")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.add_argument("--backend", default="sim",
                    choices=sorted(BACKENDS),
                    help="microscope backend (default: the simulator)")
    ev.add_argument("--host", default=None, help="Nanonis TCP host")
    ev.add_argument("--port", type=_port, default=None, help="Nanonis TCP port (the software's setting; often 6501)")
    ev.add_argument("--dry-run", action="store_true", help="hardware backends: log every command, send none")
    ev.set_defaults(func=cmd_evaluate)

    tr = sub.add_parser("train", help="train the SAC + HER + ERE agent on the simulated microscope; prints JSON")
    tr.add_argument("--tip", default="tip1", type=tip_name, metavar="TIP", help=TIP_HELP)
    tr.add_argument("--species", default="ag", choices=sorted(SPECIES_PRESETS), help="species/regime preset")
    tr.add_argument("--episodes", type=_positive_int, required=True, help="episodes in total (a resume counts earlier ones)")
    tr.add_argument("--seed", type=_seed, default=0)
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
    tr.add_argument("--updates-per-step", type=_positive_int, default=None, help="SAC updates per manipulation")
    tr.add_argument("--hidden-sizes", type=_int_list, default=None, metavar="N,N",
                    help="hidden layer widths of actor and critics (default: the config's, 64,64 recommended, 256,256 paper)")
    tr.add_argument("--set", action="append", metavar="FIELD=JSON",
                    help="any SACConfig field, e.g. --set reexplore_drop=0.3 --set ere=true (repeatable)")
    tr.add_argument("--checkpoint-every", type=_positive_int, default=None, help="episodes between checkpoints")
    tr.add_argument("--no-fsync", action="store_true", help="skip fsync of log files and checkpoints (faster, "
                    "still safe against a killed process, not against a power cut)")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=cmd_train)

    ing = sub.add_parser("ingest", help="labelled current traces (and the episode log) from the published dataset "
                         "or the simulator, as the pipeline's ingest stage; prints JSON")
    ing.add_argument("--out", required=True, help="output folder (emptied first): traces.npz, ingest.json, episodes/")
    ing.add_argument("--published", default=None, metavar="PATH",
                     help="folder holding the paper's training_data/NNNNN.npy; without it (or when it holds none) "
                          "the simulator stands in")
    ing.add_argument("--n-traces", type=_positive_int, default=10_000, help="simulated traces (simulator source)")
    ing.add_argument("--tips", default="tip1,tip2,tip3", help="comma-separated tip conditions (simulator source)")
    ing.add_argument("--seed", type=_seed, default=0)
    ing.add_argument("--quiet", action="store_true", help="no progress bar")
    ing.set_defaults(func=cmd_ingest)

    add_build_parser(sub)
    add_sweep_parser(sub)
    return p


def _json_list(text: str) -> tuple[str, list[Any]]:
    """``FIELD=[v1, v2, ...]`` (JSON) of ``--grid``."""
    key, sep, value = text.partition("=")
    try:
        values = json.loads(value) if sep else None
    except json.JSONDecodeError:
        values = None
    if not key.strip() or not isinstance(values, list) or not values:
        raise argparse.ArgumentTypeError(f"--grid {text[:80]!r}: expected FIELD=[JSON values], e.g. "
                                         "learning_rate=[0.001,0.0003]")
    return key.strip(), values


def _names(parse):
    """An argparse type: comma-separated items, each through ``parse``."""
    def items(text: str) -> list:
        out = [parse(x.strip()) for x in text.split(",") if x.strip()]
        if not out:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text[:40]!r}")
        return out
    return items


def add_sweep_parser(subparsers) -> Any:
    """Register ``sweep`` on the CLI's subparsers; the handler returns the sweep's summary."""
    p = subparsers.add_parser("sweep", help="train a grid of runs (tips × seeds × SACConfig values), each a run "
                              "folder, one by one or in parallel on Ray; prints JSON")
    p.add_argument("--out", required=True, help="sweep folder: sweep.json and one run folder per trial")
    p.add_argument("--tips", type=_names(tip_name), default=["tip1"], metavar="TIP,...", help=TIP_HELP)
    p.add_argument("--seeds", type=_names(_seed), default=[0], metavar="SEED,...")
    p.add_argument("--episodes", type=_positive_int, required=True, help="episodes per trial")
    p.add_argument("--config", choices=["recommended", "paper"], default="recommended")
    p.add_argument("--grid", type=_json_list, action="append", metavar="FIELD=[JSON,...]",
                   help="a SACConfig field and its values, e.g. --grid learning_rate=[0.001,0.0003] (repeatable)")
    p.add_argument("--species", default="ag", choices=sorted(SPECIES_PRESETS), help="species/regime preset")
    p.add_argument("--no-fast", action="store_true", help="train with rendered scans and vision (slow)")
    p.add_argument("--backend", choices=["ray", "sequential"], default="ray")
    p.add_argument("--workers", type=_positive_int, default=None, help="Ray: CPUs of the local instance")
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
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--out", default=None, help="folder for the episode log and the plan (resumable)")
    p.add_argument("--resume", action="store_true", help="continue the build in --out")
    p.add_argument("--n-atoms", type=_positive_int, default=None, help="adatoms to deposit (default 1.5 × the design)")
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
