"""What limits a pretrained agent zero-shot on its worst tips: its drive, its aim, or a physics the prior lacks.

For each tip: the tip's parameters (G₅₀, lag, piezo scale, A_dir, the excitation threshold V_exc), then the tuned
policy and the pretrained agent (deterministic, context on, no weight update) on the same fast-mode episodes,
each with per manipulation: mean bias and conductance, the share of manipulations after which the adatom did
not move (a chain that never started or broke at once: too weak a drive for the tip's G₅₀), the share of
manipulations with each simulator event (``chain_broken``, ``excited_hops``: tip2's apex threshold, ``dimer``,
…), and the success. Then the agent with one thing changed at a time:

- ``max_drive``: its bias and conductance set to the top of the ranges (its tip path kept): is its drive short?
- ``bias_cap``: its bias capped at ``--bias-cap`` mV (its tip path and conductance kept): does a lower bias
  recover a tip with an excitation threshold?

In both the agent's context shows the drive it proposed, not the one sent (:class:`DriveOverride`; ``--raw-override``:
the one sent).
- ``no_excitation`` (tips with a finite V_exc only): the same tip with V_exc = ∞, the agent unchanged: is the
  threshold the whole gap?

    python benchmarks/measure_zero_shot_limits.py --agent RUN_DIR [--tips tip2,prior:1001,...]
        [--episodes 300] [--bias-cap 10]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from collections import deque
from dataclasses import replace

import numpy as np

from atomlib.agent.context import ITEM_FEATURES

DEFAULT_TIPS = "tip1,tip2,tip3,prior:1000,prior:1001,prior:1005,prior:1009,prior:1014,prior:1017"


def bias_action(bias_mV: float, lo: float, hi: float) -> float:
    """The normalised action component of ``bias_mV`` in the range [lo, hi] (the env's linear map, inverted)."""
    return float(np.clip(2.0 * (bias_mV - lo) / (hi - lo) - 1.0, -1.0, 1.0))


class DriveOverride:
    """The agent's action with its bias and conductance changed by ``change(action) -> action``.

    The agent reads its own past bias and conductance in its context (items 6, 7): an override seen there feeds
    back into its next actions (measured: max drive on tip1 as it happened, the agent answers with bias −1 and
    other tip paths, success 0). So unless ``raw``, the agent is shown a context whose drive entries hold what it
    proposed itself, and only the env gets the changed drive.
    """

    def __init__(self, pi, k: int, change, *, raw: bool = False) -> None:
        self.pi, self.k, self.change, self.raw = pi, int(k), change, bool(raw)
        self.proposed: deque = deque(maxlen=self.k)  # newest first, one per manipulation like the context

    def __call__(self, obs):
        o = np.array(obs["observation"], np.float32)
        if not self.raw:
            ctx = o[2:].reshape(self.k, ITEM_FEATURES)  # a view: edits go into o
            for i, drive in enumerate(self.proposed):
                if ctx[i, 0] > 0:
                    ctx[i, 6:8] = drive
        a = np.array(self.pi({**obs, "observation": o}), np.float32)
        self.proposed.appendleft(a[4:6].copy())
        return self.change(a)


def run_stats(act, env, episodes: int, seed: int, *, tip_override=None) -> dict:
    """Run ``act(obs) -> action`` for ``episodes`` episodes on ``env`` (``tip_override``: a TipCondition set
    right after the seeded first reset, which restarts the simulator on its own tip) and summarise."""
    bias, cond, still, succ, steps, events = [], [], [], [], 0, {}
    for ep in range(episodes):
        obs, info = env.reset(seed=seed if ep == 0 else None)
        if ep == 0 and tip_override is not None:
            env.unwrapped.backend.set_tip(tip_override)
        before = np.asarray(info["adatom_nm"], float)
        for _ in range(env.max_steps):
            obs, _, term, trunc, info = env.step(act(obs))
            steps += 1
            bias.append(info["bias_mV"])
            cond.append(info["conductance_uA_per_V"])
            now = np.asarray(info["adatom_nm"], float)
            still.append(bool(np.linalg.norm(now - before) < 0.05))
            for e in info["manipulation_metadata"].get("events") or ():
                events[e] = events.get(e, 0) + 1
            before = now
            if term or trunc:
                break
        succ.append(bool(info.get("is_success", False)))
    return {"success_rate": round(float(np.mean(succ)), 4), "mean_bias_mV": round(float(np.mean(bias)), 3),
            "mean_conductance_uA_per_V": round(float(np.mean(cond)), 3),
            "unmoved_share": round(float(np.mean(still)), 4),
            "event_share": {e: round(n / steps, 4) for e, n in sorted(events.items())},
            "manipulations_per_episode": round(steps / episodes, 3)}


def tip_row(agent, k: int, tip: str, args) -> dict:
    from atomlib.agent.pretrain import make_context_env
    from atomlib.env import AtomManipulationEnv
    from atomlib.policies import tuned_policy
    from atomlib.sim.presets import get_tip

    t = get_tip(tip)
    row = {"tip": tip, "params": {"g50_uA_per_V": round(t.g50_uA_per_V, 3), "lag_nm": round(t.lag_nm, 4),
                                  "piezo_scale": round(t.piezo_scale, 4), "a_dir": round(t.a_dir, 3),
                                  "excitation_bias_mV": None if math.isinf(t.excitation_bias_mV)
                                  else t.excitation_bias_mV}}
    pol, search = tuned_policy(tip, args.seed, args.tune_episodes, progress=False)
    env = AtomManipulationEnv(tip=tip, sim_seed=args.seed, fast=True)
    row["tuned"] = {**run_stats(lambda o: pol.action(env, o), env, args.episodes, args.seed),
                    "params": search["best"]}
    env.close()
    pi = agent.policy(deterministic=True)
    cap = bias_action(args.bias_cap, *env.species.bias_mV)

    def max_drive(a):
        a[4], a[5] = 1.0, 1.0
        return a

    def capped(a):
        a[4] = min(a[4], cap)
        return a

    variants = {"zero_shot": (pi, None),
                "max_drive": (DriveOverride(pi, k, max_drive, raw=args.raw_override), None),
                "bias_cap": (DriveOverride(pi, k, capped, raw=args.raw_override), None)}
    if not math.isinf(t.excitation_bias_mV):
        variants["no_excitation"] = (pi, replace(t, excitation_bias_mV=math.inf))
    for name, (act, override) in variants.items():
        env = make_context_env(tip, args.seed, k)
        row[name] = run_stats(act, env, args.episodes, args.seed, tip_override=override)
        env.close()
        row[name]["gap_to_tuned_pts"] = round(100 * (row[name]["success_rate"] - row["tuned"]["success_rate"]), 2)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", required=True, help="a pretrain run folder (or checkpoint)")
    ap.add_argument("--tips", default=DEFAULT_TIPS)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--tune-episodes", type=int, default=150)
    ap.add_argument("--bias-cap", type=float, default=10.0, help="mV, the bias_cap variant's ceiling")
    ap.add_argument("--raw-override", action="store_true",
                    help="let the overridden drive show in the agent's context (see DriveOverride)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from atomlib.agent.pretrain import load_pretrained

    t0 = time.perf_counter()
    agent, run = load_pretrained(args.agent)
    rows = [tip_row(agent, run["context_k"], tip.strip(), args) for tip in args.tips.split(",") if tip.strip()]
    print(json.dumps({"agent": args.agent, "agent_episodes": run["episodes_done"], "episodes": args.episodes,
                      "tune_episodes": args.tune_episodes, "bias_cap_mV": args.bias_cap,
                      "raw_override": args.raw_override, "seed": args.seed,
                      "per_tip": rows, "wall_s": round(time.perf_counter() - t0, 2), "cpus": os.cpu_count(),
                      "load_average_1min": os.getloadavg()[0], "python": platform.python_version()}))


if __name__ == "__main__":
    main()
