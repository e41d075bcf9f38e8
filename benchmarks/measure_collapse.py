"""Diagnose a late drop in a training run's success: one run of the supplement's configuration (fast mode, the
recommended SAC config) with per-episode diagnostics of the agent and of the simulated microscope.

Per episode it records: the success, the episode length, every entropy coefficient α (one per action component),
the mean critic and actor loss and policy entropy of the episode's updates, the mean Q(s, a) of the replayed
pairs and Q(s, ã) of the policy's actions, the mean bias and conductance sent, the share of successful
transitions among those the updates may sample (the re-exploration's window), the re-exploration starts, and
the env side: the simulated tip's name, its G50 and A_dir, and the physics events (tip changes, crashes,
pick-ups, chain breaks). It prints a JSON summary over windows of ``--window`` episodes and writes the
per-episode table to ``--out`` (CSV) when given.

    PYTHONPATH=$PWD python benchmarks/measure_collapse.py --species co_highbias --episodes 1000 --seed 0 \
        [--config '{"settled_lr_scale": 1.0}'] [--out episodes.csv]

With ``--config '{"settled_lr_scale": 1.0}'`` (the learning rate constant, as before the settled phase) and seed 0
this is the supplement's Co high-bias run whose success fell to 78 % over episodes 900-999.
``benchmarks/measure_collapse_branches.py`` continues such a run from one checkpoint under variants.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter

import numpy as np
import pandas as pd

from atomlib.agent import SACConfig, Trainer
from atomlib.agent import sac as sac_module
from atomlib.env import AtomManipulationEnv

ACTION_NAMES = ("start_x", "start_y", "end_x", "end_y", "bias", "conductance")


class _Recorder:
    """Collects the losses of every SAC update and the critic's outputs (Q of the replayed and of the policy's
    actions) by wrapping ``update`` and the module's ``mlp_forward``: the same arithmetic, only read."""

    def __init__(self, agent) -> None:
        self.agent, self.rows, self._calls = agent, [], []
        self._update, self._forward = agent.update, sac_module.mlp_forward
        agent.update = self.update
        sac_module.mlp_forward = self.forward

    def forward(self, layers, x):
        out = self._forward(layers, x)
        if layers is self.agent.critic.net.layers:
            self._calls.append(float(out[0].min(0).values.mean()))
        return out

    def update(self, batch):
        self._calls = []
        stats = self._update(batch)
        # the critic is called twice per update: at the replayed (s, a), then at the policy's (s, ã)
        q_sa, q_pi = (self._calls + [np.nan, np.nan])[:2]
        self.rows.append({**stats, "q_sa": q_sa, "q_pi": q_pi, "reward_mean": float(np.mean(batch.reward)),
                          "terminal_share": float(np.mean(batch.terminated))})
        return stats

    def take(self) -> dict[str, float]:
        rows, self.rows = self.rows, []
        if not rows:
            return {}
        return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def run(species: str, tip: str, episodes: int, seed: int, config: SACConfig) -> pd.DataFrame:
    """One training run as the supplement's (``atomlib.pipeline.training.train_many``), with diagnostics."""
    env = AtomManipulationEnv(species=species, tip=tip, sim_seed=seed, fast=True)
    tr = Trainer(env, config, seed=seed, out_dir=None, durable=False)
    rec = _Recorder(tr.agent)
    events: Counter = Counter()
    infos: list[dict] = []
    orig_step = env.step

    def step(a):
        out = orig_step(a)
        info = out[-1]
        infos.append(info)
        return out

    env.step = step
    table = []
    for _ in range(episodes):
        infos.clear()
        res = tr.run_episode()
        ev = Counter(e for i in infos for e in (i.get("manipulation_metadata") or {}).get("events", []))
        events.update(ev)
        b = tr.buffer
        n = len(b)
        n_win = tr.reexploration.sample_window(n, tr.history["steps"][:-1], res.steps)
        idx = (b.ptr - 1 - np.arange(n_win)) % b.capacity
        backend_tip = tr.backend.tip
        row = {
            "episode": res.episode, "success": res.success, "steps": res.steps, "error_nm": res.error_nm,
            **{f"alpha_{k}": v for k, v in zip(ACTION_NAMES, tr.agent.alphas)},
            **tr_stats(rec.take()),
            "bias_mV": float(np.mean([i["bias_mV"] for i in infos])),
            "conductance_uA_per_V": float(np.mean([i["conductance_uA_per_V"] for i in infos])),
            "replay_window": int(n_win), "replay_success_share": float(np.mean(b.terminated[idx])),
            "reexplore_start": bool(tr.reexploration.starts and tr.reexploration.starts[-1] == tr.episode),
            "reexplore_active": tr.reexploration.active, "lr_scale": tr.reexploration.lr_scale,
            "tip": backend_tip.name, "tip_g50": backend_tip.g50_uA_per_V, "tip_a_dir": backend_tip.a_dir,
            **{f"ev_{k}": ev.get(k, 0) for k in ("tip_change", "tip_crash", "picked_up", "chain_broken", "dimer")},
            "lost": any(i.get("adatom_lost") for i in infos),
        }
        table.append(row)
    env.close()
    return pd.DataFrame(table)


def tr_stats(s: dict[str, float]) -> dict[str, float]:
    keys = ("critic_loss", "actor_loss", "entropy", "q_sa", "q_pi", "reward_mean", "terminal_share")
    return {k: s.get(k, np.nan) for k in keys}


def windows(df: pd.DataFrame, window: int) -> list[dict]:
    out = []
    for lo in range(0, len(df), window):
        w = df.iloc[lo:lo + window]
        row = {"episodes": f"{lo}-{lo + len(w) - 1}", "success": round(float(w["success"].mean()), 3),
               "steps": round(float(w["steps"].mean()), 2)}
        for k in [c for c in df.columns if c.startswith("alpha_")]:
            row[k] = float(f"{w[k].iloc[-1]:.3g}")
        for k in ("critic_loss", "actor_loss", "entropy", "q_sa", "q_pi", "bias_mV", "conductance_uA_per_V",
                  "replay_success_share", "replay_window", "tip_g50", "tip_a_dir"):
            row[k] = float(f"{w[k].mean():.4g}")
        row["reexplore_starts"] = [int(e) + 1 for e in w.loc[w["reexplore_start"], "episode"]]
        row["tips"] = sorted(set(w["tip"]))
        for k in [c for c in df.columns if c.startswith("ev_")]:
            row[k] = int(w[k].sum())
        row["lost"] = int(w["lost"].sum())
        out.append(row)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--species", default="co_highbias")
    p.add_argument("--tip", default="tip1")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--window", type=int, default=50)
    p.add_argument("--config", default="{}", help="SACConfig.recommended overrides, JSON")
    p.add_argument("--out", default=None, help="per-episode CSV")
    a = p.parse_args(argv)
    cfg = SACConfig.recommended(**json.loads(a.config))
    t0 = time.perf_counter()
    df = run(a.species, a.tip, a.episodes, a.seed, cfg)
    if a.out:
        df.to_csv(a.out, index=False)
    rate = df["success"].rolling(100, min_periods=1).mean().to_numpy()
    json.dump({"species": a.species, "tip": a.tip, "episodes": a.episodes, "seed": a.seed, "config": json.loads(a.config),
               "final_rolling100_success": float(rate[-1]), "wall_s": round(time.perf_counter() - t0, 1),
               "windows": windows(df, a.window)}, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
