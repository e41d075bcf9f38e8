"""How often can any fixed-parameter policy succeed on a preset? The success ceiling of straight drags, to tell a
learning agent's plateau (or its dips) from what the simulated physics allows.

For one species/tip preset (fast mode, the training env's seed stream ``--seed``), fixed policies
(:class:`atomlib.policies.FixedPolicy`: bias, conductance, tip end = scale·target + overshoot along it) each run
``--episodes`` episodes with the same seed (common random numbers): the preset's largest bias and conductance
(the strongest drive, :func:`atomlib.sim.physics.drive`) with the tip's piezo scale and a grid of overshoots, and
the paper's baseline, and a two-leg route (:class:`TwoLegPolicy`: in a hard direction, first along a close-packed
row; what a policy that knows the lattice can do beyond straight drags). ``--g50-scale`` runs the same on the
preset with another G50 scale (a what-if of the regime). Per policy: the success rate and its standard error, the mean steps, and the failures split
by what happened (adatom lost/picked up; the adatom ended short of the target, i.e. the hop chain broke, or past
it or beside it), plus the success by direction hardness h(θ) of the target (0 along the close-packed rows, 1
along ⟨11-2⟩) and the per-hop probability at the strongest drive at h = 0, 0.5, 1. Printed as JSON.

    PYTHONPATH=$PWD python benchmarks/measure_ceiling.py --species co_close --tip tip1 --episodes 1000 \
        [--g50-scale 1.0] [--only baseline,max_drive_overshoot_0.1]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys

import numpy as np


class TwoLegPolicy:
    """A drag along the target direction where that is easy (h(θ) < ``h_max``), else along the close-packed row
    that brackets it first: the target vector split into its components a·u₁ + b·u₂ on the two rows 60° apart
    around it, the first manipulation drags a·u₁ (the next one then finds the rest along a row). The strongest
    drive and the tip's piezo scale and overshoot of ``straight`` (a :class:`atomlib.policies.FixedPolicy`)."""

    def __init__(self, straight, h_max: float = 0.25) -> None:
        self.straight, self.h_max = straight, float(h_max)

    def action(self, env, obs):
        from atomlib.sim.physics import direction_hardness

        b = env.backend
        v = np.asarray(obs["desired_goal"], float) - np.asarray(obs["achieved_goal"], float)
        theta = float(np.arctan2(v[1], v[0]))
        if float(direction_hardness(theta, b.lattice, b.tip)) < self.h_max:
            return self.straight.action(env, obs)
        phi0 = b.lattice.orientation_rad + b.tip.dir_axis_offset_rad
        k = np.floor((theta - phi0) / (np.pi / 3))
        t1, t2 = phi0 + k * np.pi / 3, phi0 + (k + 1) * np.pi / 3
        u1, u2 = np.array([np.cos(t1), np.sin(t1)]), np.array([np.cos(t2), np.sin(t2)])
        ca, cb = np.linalg.solve(np.column_stack([u1, u2]), v)
        leg = ca * u1 if ca >= cb else cb * u2
        p = self.straight
        end = np.clip(p.tip_end_rel_nm(leg), -env.end_range_nm, env.end_range_nm)
        return env.physical_to_action(np.zeros(2), end, p.bias_mV, p.conductance_uA_per_V)


def run_policy(policy, species, tip: str, seed: int, episodes: int) -> dict:
    """``episodes`` episodes of ``policy``; success and failure modes, by direction hardness of the target."""
    from atomlib.env import AtomManipulationEnv
    from atomlib.sim.physics import direction_hardness

    env = AtomManipulationEnv(species=species, tip=tip, sim_seed=seed, fast=True)
    rows = []
    for ep in range(episodes):
        obs, info = env.reset(seed=seed if ep == 0 else None)
        start, target = np.asarray(info["adatom_nm"], float), np.asarray(info["target_nm"], float)
        v = target - start
        dist = float(np.linalg.norm(v))
        for _ in range(env.max_steps):
            obs, _reward, term, trunc, info = env.step(policy.action(env, obs))
            if term or trunc:
                break
        mode = "success" if info["is_success"] else "lost" if info.get("adatom_lost") else None
        if mode is None:  # where the adatom ended: along the target line short of or past the target, or beside
            rel = np.asarray(info["adatom_nm"], float) - target
            along, across = float(np.dot(rel, v)) / dist, abs(float(v[0] * rel[1] - v[1] * rel[0])) / dist
            mode = "beside" if across > abs(along) else "short" if along < 0 else "past"
        rows.append({"mode": mode, "h": float(direction_hardness(float(np.arctan2(v[1], v[0])), env.backend.lattice,
                                                                   env.backend.tip))})
    env.close()
    modes = [r["mode"] for r in rows]
    rate = float(np.mean([m == "success" for m in modes]))
    out = {"success_rate": round(rate, 4), "success_stderr": round(float(np.sqrt(rate * (1 - rate) / episodes)), 4),
           "failures": {m: modes.count(m) for m in ("lost", "short", "past", "beside")}}
    hs = np.array([r["h"] for r in rows])
    ok = np.array([m == "success" for m in modes])
    bins = [(0.0, 0.25), (0.25, 0.5), (0.5, 0.75), (0.75, 1.01)]
    out["success_by_hardness"] = {f"{lo:.2f}-{min(hi, 1):.2f}": round(float(ok[(hs >= lo) & (hs < hi)].mean()), 3)
                                  for lo, hi in bins if ((hs >= lo) & (hs < hi)).any()}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--species", default="co_close")
    p.add_argument("--tip", default="tip1")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--overshoots", default="0.05,0.1,0.15,0.2", help="overshoots (nm) at the strongest drive")
    p.add_argument("--g50-scale", type=float, default=None,
                   help="the species preset with this G50 scale instead of its own (what-if of the regime)")
    p.add_argument("--only", default="", help="comma-separated policy names to run (default: all)")
    a = p.parse_args(argv)

    from atomlib.policies import FixedPolicy, baseline_policy
    from atomlib.sim.physics import DEFAULT_CONSTANTS, hop_probability
    from atomlib.sim.presets import get_species, get_tip

    species, tip = get_species(a.species), get_tip(a.tip)
    if a.g50_scale is not None:
        from dataclasses import replace

        species = replace(species, g50_scale=float(a.g50_scale))
    vmax, gmax = species.bias_mV[1], species.conductance_uA_per_V[1]

    from atomlib.lattice import Lattice

    lat = Lattice(a_nm=species.a_nm)
    per_hop = {f"h={h}": round(float(hop_probability(
        vmax, gmax, lat.orientation_rad + tip.dir_axis_offset_rad + float(np.arccos(1 - 2 * h)) / 6, tip, species,
        lat, DEFAULT_CONSTANTS)), 4) for h in (0.0, 0.5, 1.0)}
    out = {"species": a.species, "g50_scale": species.g50_scale, "tip": a.tip, "seed": a.seed, "episodes": a.episodes,
           "strongest_drive": {"bias_mV": vmax, "conductance_uA_per_V": gmax, "per_hop_probability": per_hop},
           "policies": []}
    cands = [("baseline", baseline_policy())] + [
        (f"max_drive_overshoot_{o}", FixedPolicy(vmax, gmax, tip.piezo_scale, float(o)))
        for o in a.overshoots.split(",")]
    cands += [(f"two_leg_overshoot_{o}", TwoLegPolicy(FixedPolicy(vmax, gmax, tip.piezo_scale, float(o))))
              for o in a.overshoots.split(",")[:2]]
    if a.only:
        cands = [c for c in cands if c[0] in a.only.split(",")]
    for name, pol in cands:
        out["policies"].append({"policy": name, **run_policy(pol, species, a.tip, a.seed, a.episodes)})
        print(json.dumps(out["policies"][-1]), file=sys.stderr)
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
