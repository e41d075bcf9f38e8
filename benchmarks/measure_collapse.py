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
from atomlib.sim.physics import DEFAULT_CONSTANTS, direction_hardness

CAPTURE_RADIUS_NM = DEFAULT_CONSTANTS.capture_radius_nm
"""A manipulation whose tip path passes farther than this from the adatom does not capture it (P < 1/2)."""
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


def run(species, tip: str, episodes: int, seed: int, config: SACConfig, save_at: dict[int, str] | None = None,
        out: str | None = None, flush_every: int = 100, resume: str | None = None) -> pd.DataFrame:
    """One training run as the supplement's (``atomlib.pipeline.training.train_many``), with diagnostics."""
    env = AtomManipulationEnv(species=species, tip=tip, sim_seed=seed, fast=True)
    tr = Trainer(env, config, seed=seed, out_dir=None, durable=False)
    if resume:  # the run from its checkpoint on (measured on co_close seed 0 from episode 1000: not the same
        tr.load(resume)  # episodes as the uninterrupted run's, 16 % of 300 successes differ; the same statistics)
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
    orig_reset = env.reset
    reset_adatom: list = [None]

    def reset(*args, **kwargs):
        obs, info = orig_reset(*args, **kwargs)
        reset_adatom[0] = np.asarray(info["adatom_nm"], float)
        return obs, info

    env.reset = reset
    table = []
    for _ in range(episodes - tr.episode):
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
            **_episode_physics(infos, reset_adatom[0], tr.backend),
        }
        table.append(row)
        if save_at and tr.episode in save_at:
            tr.save(save_at[tr.episode])
        if out and len(table) % flush_every == 0:  # the table so far, so a long run can be read while it runs
            pd.DataFrame(table).to_csv(out, index=False)
    env.close()
    return pd.DataFrame(table)


def _episode_physics(infos: list[dict], start_adatom, backend) -> dict[str, float]:
    """What the microscope did in one episode: hops per manipulation and how many manipulations did not move
    the adatom, the error before the first and after the last manipulation, and where the policy put the tip's
    end relative to the target (its distance, and along the adatom→target line the share of the way covered:
    1 = on the target, > 1 past it)."""
    if not infos:
        return {}
    hops = [int((i.get("manipulation_metadata") or {}).get("n_hops", 0)) for i in infos]
    first = infos[0]
    err0 = float(np.hypot(*(np.asarray(first["target_nm"]) - start_adatom)))
    end_off, reach, missed = [], [], 0
    before = [start_adatom] + [np.asarray(i["adatom_nm"], float) for i in infos[:-1]]
    for i, a in zip(infos, before):
        t, e = (np.asarray(i[k], float) for k in ("target_nm", "tip_end_nm"))
        st = np.asarray(i["tip_start_nm"], float)
        path = e - st
        u_len = float(np.hypot(*path))
        along_path = float(np.clip(np.dot(a - st, path) / u_len, 0.0, u_len)) if u_len > 1e-9 else 0.0
        foot = st + (path / u_len if u_len > 1e-9 else 0.0) * along_path
        missed += bool(np.hypot(*(a - foot)) > CAPTURE_RADIUS_NM)
        end_off.append(float(np.hypot(*(e - t))))
        d = t - a
        n = float(np.hypot(*d))
        reach.append(float(np.dot(e - a, d) / n**2) if n > 1e-6 else np.nan)
    v = np.asarray(first["target_nm"], float) - start_adatom
    u = v / max(float(np.hypot(*v)), 1e-9)
    e0 = np.asarray(first["tip_end_nm"], float) - start_adatom
    s0 = np.asarray(first["tip_start_nm"], float) - start_adatom
    theta = float(np.arctan2(v[1], v[0]))
    return {"start_error_nm": err0, "target_theta_rad": theta,
            "target_hardness": float(direction_hardness(theta, backend.lattice, backend.tip)),
            "first_end_along_nm": float(np.dot(e0, u)), "first_end_across_nm": float(u[0] * e0[1] - u[1] * e0[0]),
            "first_start_along_nm": float(np.dot(s0, u)), "first_start_across_nm": float(u[0] * s0[1] - u[1] * s0[0]),
            "missed_steps": int(missed), "final_error_nm": float(infos[-1]["error_nm"]), "hops": int(sum(hops)),
            "no_hop_steps": int(sum(h == 0 for h in hops)), "first_hops": hops[0],
            "end_to_target_nm": float(np.mean(end_off)), "end_reach": float(np.nanmean(reach)) if np.isfinite(reach).any() else np.nan,
            "first_end_reach": reach[0], "first_bias_mV": float(first["bias_mV"]),
            "first_conductance": float(first["conductance_uA_per_V"])}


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
    p.add_argument("--g50-scale", type=float, default=None,
                   help="train on the species preset with this G50 scale instead of its own (what-if of the regime)")
    p.add_argument("--resume", default=None, help="continue from this checkpoint (--save-at's) to --episodes "
                   "(a continuation, not a replay of the uninterrupted run's episodes)")
    p.add_argument("--save-at", default="", help="checkpoints after these episodes: comma-separated N=PATH "
                   "(for measure_collapse_branches.py)")
    a = p.parse_args(argv)
    save_at = {int(k): v for k, _, v in (item.partition("=") for item in a.save_at.split(",") if item)}
    cfg = SACConfig.recommended(**json.loads(a.config))
    t0 = time.perf_counter()
    species = a.species
    if a.g50_scale is not None:
        from dataclasses import replace

        from atomlib.sim.presets import get_species

        species = replace(get_species(a.species), g50_scale=float(a.g50_scale))
    df = run(species, a.tip, a.episodes, a.seed, cfg, save_at, a.out, resume=a.resume)
    if a.out:
        df.to_csv(a.out, index=False)
    rate = df["success"].rolling(100, min_periods=1).mean().to_numpy()
    json.dump({"species": a.species, "g50_scale": a.g50_scale, "tip": a.tip, "episodes": a.episodes, "seed": a.seed, "config": json.loads(a.config),
               "final_rolling100_success": float(rate[-1]), "wall_s": round(time.perf_counter() - t0, 1),
               "windows": windows(df, a.window)}, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
