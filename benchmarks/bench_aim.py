"""Where a deterministic policy aims, read from the tip's physics instead of from episodes, printed as JSON.

For ``--targets`` targets drawn as the env draws them (adatom at the origin), the policy's action gives a tip path;
the aim point is where the piezo takes the tip end (commanded vector / piezo scale) less the adatom's lag along the
path (``atomlib.sim.physics.simulate_manipulation``: the hop chain heads for that point and the landing snaps to a
site near it). Its offset from the target, along and across the target direction, is the policy's precision
without the landing's randomness: a change of 0.005 nm shows here, where the nearest-site rate of 200 evaluation
episodes has a standard error of ~3 points. ``--oracle-episodes`` measures what an aim offset costs: the exact
aim (start on the adatom, the tuned policy's bias and conductance), moved by fixed offsets, on held-out episodes.

The recommended agent (``--set FIELD=JSON`` overrides a SACConfig field) is trained on ``--tip`` for
``--episodes`` episodes (one thread), and its deterministic policy (the averaged actor, and the actor itself) is
measured every ``--every`` episodes; ``--tuned`` adds the tuned fixed policy's aim (tuned as the pipeline's).

    python benchmarks/bench_aim.py --tip tip1 --seed 0 --episodes 1000 --every 100 --tuned
    python benchmarks/bench_aim.py --tip tip1 --episodes 0 --oracle-episodes 400
    python benchmarks/bench_aim.py --tip tip1 --episodes 600 --set landing_model=true --set end_residual_nm=0.005

With ``landing_model`` each row also gives the agent's fitted piezo scale and lag (``landing_model``).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
from typing import Any

import numpy as np


def aim_offset(env, tip, target: np.ndarray, action: np.ndarray) -> np.ndarray:
    """(along, across) offset of the aim point of ``action`` from ``target`` (adatom at the origin), nm."""
    phys = env.action_to_physical(action)
    s, e = phys["start_rel_nm"], phys["end_rel_nm"]
    v = (e - s) / tip.piezo_scale
    aim = s + v - tip.lag_nm * v / np.linalg.norm(v)
    u = target / np.linalg.norm(target)
    return np.array([(aim - target) @ u, (aim - target) @ np.array([-u[1], u[0]])])


def aim_stats(act, tip_name: str, n: int = 1000, seed: int = 0) -> dict[str, Any]:
    """Aim offsets of ``act(target) -> action`` over ``n`` targets: mean and RMS along and across the target
    direction, their RMS, the mean along-offset per fifth of the distance range, and the RMS of what a
    correction linear in the distance (fitted to these targets) would leave."""
    from atomlib.env import AtomManipulationEnv
    from atomlib.sim.presets import get_tip

    env, tip = AtomManipulationEnv(fast=True), get_tip(tip_name)
    rng = np.random.default_rng(seed)
    d = rng.uniform(env.min_target_nm, env.max_target_nm, n)
    th = rng.uniform(0, 2 * np.pi, n)
    targets = np.stack([d * np.cos(th), d * np.sin(th)], 1)
    off = np.array([aim_offset(env, tip, t, act(t)) for t in targets])
    fifth = np.minimum(((d - env.min_target_nm) / (env.max_target_nm - env.min_target_nm) * 5).astype(int), 4)
    resid = off[:, 0] - np.polyval(np.polyfit(d, off[:, 0], 1), d)
    r = lambda x: round(float(x), 4)
    return {"along_mean_nm": r(off[:, 0].mean()), "along_rms_nm": r(np.sqrt(np.mean(off[:, 0] ** 2))),
            "across_mean_nm": r(off[:, 1].mean()), "across_rms_nm": r(np.sqrt(np.mean(off[:, 1] ** 2))),
            "rms_nm": r(np.sqrt(np.mean(np.sum(off ** 2, 1)))),
            "along_mean_by_distance_fifth_nm": [r(off[fifth == i, 0].mean()) for i in range(5)],
            "rms_after_linear_distance_correction_nm": r(np.sqrt(np.mean(resid ** 2 + off[:, 1] ** 2)))}


def oracle(tip_name: str, episodes: int, bias_mV: float, conductance: float) -> dict[str, Any]:
    """Error and nearest-site rate of the exact aim and of aims moved by fixed offsets (random direction per
    manipulation, along, across the target direction), on the held-out episodes of seed 0."""
    from atomlib.policies import HELD_OUT_SEED_OFFSET, evaluate_policy, held_out_env
    from atomlib.sim.presets import get_tip

    tip = get_tip(tip_name)
    out: dict[str, Any] = {}
    for kind, mags in (("exact", (0.0,)), ("random", (0.02, 0.03, 0.05)), ("along", (0.03,)), ("across", (0.03,))):
        for mag in mags:
            env = held_out_env(tip_name, 0)
            rng = np.random.default_rng(1)

            def pol(obs, env=env, kind=kind, mag=mag, rng=rng):
                t = np.asarray(obs["desired_goal"], float) - np.asarray(obs["achieved_goal"], float)
                u = t / np.linalg.norm(t)
                phi = {"random": rng.uniform(0, 2 * np.pi), "along": 0.0, "across": np.pi / 2}.get(kind, 0.0)
                aim = t + mag * np.array([u[0] * np.cos(phi) - u[1] * np.sin(phi), u[1] * np.cos(phi) + u[0] * np.sin(phi)])
                end = np.clip(tip.piezo_scale * (aim + tip.lag_nm * aim / np.linalg.norm(aim)), -env.end_range_nm,
                              env.end_range_nm)
                return env.physical_to_action(np.zeros(2), end, bias_mV, conductance)

            ev = evaluate_policy(pol, env, episodes, seed=HELD_OUT_SEED_OFFSET, progress=False)
            out[f"{kind}_{mag}"] = {k: ev[k] for k in ("success_rate", "mean_error_nm", "nearest_site_rate")}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tip", default="tip1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=1000, help="training episodes (0: no agent)")
    ap.add_argument("--every", type=int, default=100, help="measure the agent's aim every this many episodes")
    ap.add_argument("--targets", type=int, default=1000)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=JSON", help="override a SACConfig field")
    ap.add_argument("--tuned", action="store_true", help="also the tuned fixed policy's aim")
    ap.add_argument("--oracle-episodes", type=int, default=0, help="episodes per oracle aim (0: skip)")
    args = ap.parse_args()

    out: dict[str, Any] = {"benchmark": "agent aim", "tip": args.tip, "seed": args.seed, "episodes": args.episodes}
    tuned = None
    if args.tuned or args.oracle_episodes:
        from dataclasses import asdict

        from atomlib.policies import tuned_policy

        tuned, _ = tuned_policy(args.tip, 0, progress=False)
        out["tuned_params"] = asdict(tuned)
    if args.tuned:
        from atomlib.env import AtomManipulationEnv

        env = AtomManipulationEnv(fast=True)
        out["tuned"] = aim_stats(lambda t: tuned.action(env, {"desired_goal": t, "achieved_goal": np.zeros(2)}),
                                 args.tip, args.targets)
    if args.oracle_episodes:
        out["oracle"] = oracle(args.tip, args.oracle_episodes, tuned.bias_mV, tuned.conductance_uA_per_V)
    if args.episodes:
        import torch

        from atomlib.agent import SACConfig, Trainer
        from atomlib.env import AtomManipulationEnv

        torch.set_num_threads(1)
        overrides = {k: json.loads(v) for k, _, v in (s.partition("=") for s in args.set)}
        cfg = SACConfig.recommended(**overrides)
        tr = Trainer(AtomManipulationEnv(tip=args.tip, sim_seed=args.seed, fast=True), cfg, seed=args.seed)
        origin = np.zeros(2)
        rows = []
        for done in range(args.every, args.episodes + 1, args.every):
            tr.run(done, progress=False)
            row = {"episodes": done, "success_last": float(np.mean(tr.history["success"][-args.every:])),
                   "landing_model": tr.agent.geometry}  # the fitted k, ℓ with landing_model (None without)
            for name, averaged in (("averaged", True), ("actor", False)):
                row[name] = aim_stats(lambda t, a=averaged: tr.agent.act(origin, t, deterministic=True, averaged=a),
                                      args.tip, args.targets)
            rows.append(row)
            print(json.dumps({"episodes": done, "averaged_rms_nm": row["averaged"]["rms_nm"],
                              "actor_rms_nm": row["actor"]["rms_nm"]}), file=sys.stderr, flush=True)
        out.update(overrides=overrides, agent=rows)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
