"""Is a late drop in success the agent or the simulated microscope? Continue one training run from the same
checkpoint under variants and compare the success of the next episodes.

The checkpoint (``Trainer.save``, e.g. ``run/checkpoint.pt`` of a run with ``--out``-style folder) holds the agent,
replay, simulator and every random state. Each variant continues it for ``--episodes`` episodes: ``base`` as it
was; ``lr=X`` with every Adam learning rate (actor, critics, α) set to X; ``actor_lr=X`` / ``critic_lr=X`` only
that network's; ``frozen`` no learning at all (learning rate 0: the policy as it was); ``alpha_floor=X`` the
entropy coefficients kept at X or more. Draw 0 keeps the checkpoint's random states (``base`` then repeats the
original run exactly); draw k > 0 reseeds the agent's, the env's and the simulator's generators, so the spread
over draws shows what is chance. Printed as JSON: per variant and draw, the success over the episodes and by 20.

    PYTHONPATH=$PWD python benchmarks/measure_collapse_branches.py CHECKPOINT --species co_highbias \\
        --variants base,frozen,lr=3e-4,actor_lr=3e-4,critic_lr=3e-4,alpha_floor=0.01 --draws 0,1,2
"""

from __future__ import annotations

import argparse
import json
import math
import sys


def branch(checkpoint: str, species: str, tip: str, sim_seed: int, variant: str, draw: int, episodes: int) -> dict:
    """Continue the run of ``checkpoint`` under ``variant`` for ``episodes`` episodes."""
    import numpy as np
    import torch

    from atomlib.agent import SACConfig, Trainer
    from atomlib.agent.checkpoint import load_checkpoint
    from atomlib.env import AtomManipulationEnv

    config = SACConfig.from_dict(load_checkpoint(checkpoint)["config"])
    env = AtomManipulationEnv(species=species, tip=tip, sim_seed=sim_seed, fast=True)
    tr = Trainer(env, config, seed=sim_seed, durable=False)
    tr.load(checkpoint)
    start = tr.episode
    if draw:
        tr.agent.rng = np.random.default_rng(1000 + draw)
        tr.base.np_random = np.random.default_rng(2000 + draw)
        tr.backend.rng = np.random.default_rng(4000 + draw)
        torch.manual_seed(3000 + draw)
    name, _, value = variant.partition("=")
    groups = tr.agent.optimizer.param_groups  # actor, critics, α (SACAgent's one Adam)
    if name in ("lr", "frozen"):
        for g in groups:
            g["lr"] = 0.0 if name == "frozen" else float(value)
    elif name in ("actor_lr", "critic_lr"):
        groups[0 if name == "actor_lr" else 1]["lr"] = float(value)
    elif name not in ("base", "alpha_floor"):
        raise SystemExit(f"unknown variant {variant!r}")
    success = []
    for _ in range(episodes):
        if name == "alpha_floor":
            with torch.no_grad():
                tr.agent.log_alpha.clamp_(min=math.log(float(value)))
        success.append(tr.run_episode().success)
    s = np.asarray(success, dtype=float)
    return {"variant": variant, "draw": draw, "from_episode": start, "success": round(float(s.mean()), 3),
            "by20": [round(float(s[i:i + 20].mean()), 3) for i in range(0, len(s), 20)],
            "reexplorations": [e for e in tr.reexploration.starts if e > start]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--species", default="co_highbias")
    p.add_argument("--tip", default="tip1")
    p.add_argument("--seed", type=int, default=0, help="the run's seed (sim_seed and Trainer seed)")
    p.add_argument("--variants", default="base,frozen,lr=3e-4")
    p.add_argument("--draws", default="0,1,2")
    p.add_argument("--episodes", type=int, default=100)
    a = p.parse_args(argv)
    out = [branch(a.checkpoint, a.species, a.tip, a.seed, v, int(d), a.episodes)
           for v in a.variants.split(",") for d in a.draws.split(",")]
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
