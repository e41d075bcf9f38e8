"""How well a fine-tuning's landing model knows the tip: the model fitted to its drags against the tip's truth.

For each tip and fine-tuning seed: :func:`atomlib.agent.pretrain.finetune` of the pretrained agent ``--agent`` for
``--episodes`` episodes (its defaults, the landing prior included or, with ``--no-prior``, left out), then its
drags read back from the run's episode log (tip start and end relative to the observed adatom before, the
observed displacement along the tip path: what the trainer's landing model is fitted to) and fitted three ways
with :func:`atomlib.policies.fit_landing_model` (the trainer's windows): the drags alone (0.3 nm window about
moved = travel, then 0.15 nm about that fit), the drags with the simulator's prior
(:func:`atomlib.sim.presets.landing_prior`; 0.15 nm about the prior's prediction, then 0.12 nm about that fit)
and the prior alone. Each model's
landing (moved = travel/k − ℓ) at travels 0.6, 1.0, 1.4 and 1.8 nm against the true tip's, in pm; printed per
run and as the RMS over runs, also over the runs on tips whose truth is not the prior's mean (tip1 and prior:1000
sit on it) and where the drags alone give no fit (fewer than 20 followed drags).

    python benchmarks/measure_landing_fit.py --agent RUN_DIR [--tips tip1,prior:1020,...] [--seeds 1,2]
        [--episodes 50] [--no-prior] [--save-drags DIR]
    python benchmarks/measure_landing_fit.py --merge A.json B.json     # runs of several processes, one summary
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import numpy as np

TRAVELS_NM = np.array([0.6, 1.0, 1.4, 1.8])


def drags_from_log(log) -> tuple[np.ndarray, np.ndarray]:
    """(travel, moved along the path) of every manipulation of an episode log whose tip path is > 0.2 nm, from
    observed positions and the commanded tip start and end, as the trainer's landing model reads them."""
    from atomlib.policies import drags_along_path

    before = log[["atom_before_x_nm", "atom_before_y_nm"]].to_numpy(float)
    after = log[["atom_after_x_nm", "atom_after_y_nm"]].to_numpy(float)
    return drags_along_path(log[["tip_start_x_nm", "tip_start_y_nm"]].to_numpy(float) - before,
                            log[["tip_end_x_nm", "tip_end_y_nm"]].to_numpy(float) - before, after - before)


def landing_error_pm(fit: dict | None, k: float, lag: float) -> float | None:
    """RMS over :data:`TRAVELS_NM` of the model's landing minus the tip's true one, pm (None: no model)."""
    if fit is None:
        return None
    err = (TRAVELS_NM / fit["piezo_scale"] - fit["lag_nm"]) - (TRAVELS_NM / k - lag)
    return round(1000 * float(np.sqrt(np.mean(err**2))), 1)


def score_drags(travel: np.ndarray, moved: np.ndarray, k: float, lag: float) -> dict:
    from atomlib.policies import fit_landing_model
    from atomlib.sim.presets import landing_prior

    out = {}
    for name, fit in (("drags_alone", fit_landing_model(travel, moved)),
                      ("with_prior", fit_landing_model(travel, moved, prior=landing_prior())),
                      ("prior_only", fit_landing_model(travel[:0], moved[:0], prior=landing_prior()))):
        out[name] = {"k": None if fit is None else round(fit["piezo_scale"], 4),
                     "lag_nm": None if fit is None else round(fit["lag_nm"], 4),
                     "landing_rms_pm": landing_error_pm(fit, k, lag)}
    return out


def summary(rows: list[dict]) -> dict:
    def rms(name: str, keep) -> dict:
        v = [r[name]["landing_rms_pm"] for r in rows if keep(r)]
        ok = [x for x in v if x is not None]
        return {"rms_pm": round(float(np.sqrt(np.mean(np.square(ok)))), 1) if ok else None, "runs": len(ok),
                "no_fit": len(v) - len(ok)}

    def off_mean(r: dict) -> bool:  # tip1 and prior:1000 sit on the prior's mean
        return r["tip"] not in ("tip1", "prior:1000")

    return {name: {"all": rms(name, lambda r: True), "truth_not_the_prior_mean": rms(name, off_mean)}
            for name in ("drags_alone", "with_prior", "prior_only")}


def merge(paths: list[str]) -> dict:
    """The outputs of several runs of this script (e.g. tips split over processes) as one: their runs in order,
    the summary over all of them, each part's wall time."""
    parts = [json.load(open(p)) for p in paths]
    rows = [r for part in parts for r in part["runs"]]
    keys = ("agent", "episodes", "seeds", "finetune_landing_prior", "travels_nm")
    for part in parts[1:]:
        for k in keys:
            if part[k] != parts[0][k]:
                raise SystemExit(f"--merge: {k} differs between the files: {parts[0][k]!r} and {part[k]!r}")
    return {**{k: parts[0][k] for k in keys}, "summary": summary(rows), "runs": rows, "merged_from": len(parts),
            "wall_s": [part["wall_s"] for part in parts], "cpus": parts[0]["cpus"], "python": parts[0]["python"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--merge", nargs="+", default=None, metavar="JSON", help="merge outputs of this script")
    ap.add_argument("--agent", default=None, help="a pretrain run folder")
    ap.add_argument("--tips", default=",".join(["tip1", "tip2", "tip3"] + [f"prior:{k}" for k in range(1000, 1020)]))
    ap.add_argument("--seeds", default="1", help="fine-tuning seeds, comma-separated")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--no-prior", action="store_true", help="fine-tune without the landing prior (the drags alone)")
    ap.add_argument("--save-drags", default=None, metavar="DIR", help="also save each run's drags as DIR/TIP_SEED.npz")
    args = ap.parse_args()
    if args.merge:
        print(json.dumps(merge(args.merge)))
        return
    if not args.agent:
        raise SystemExit("give --agent RUN_DIR (a pretrain run) or --merge")
    import torch

    from atomlib.agent.pretrain import finetune
    from atomlib.data.store import read_episode_log
    from atomlib.sim.presets import check_tip_name, get_tip

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    tips = [check_tip_name(t.strip()) for t in args.tips.split(",") if t.strip()]
    seeds = [int(s) for s in args.seeds.split(",")]
    rows = []
    overrides = {"landing_prior": None} if args.no_prior else None
    for tip in tips:
        truth = get_tip(tip)
        for seed in seeds:
            with tempfile.TemporaryDirectory() as tmp:
                out = os.path.join(tmp, "ft")
                finetune(args.agent, out, tip=tip, episodes=args.episodes, seed=seed, progress=False,
                         durable=False, checkpoint_every=10**9, config_overrides=overrides)
                travel, moved = drags_from_log(read_episode_log(os.path.join(out, "log")))
            if args.save_drags:
                os.makedirs(args.save_drags, exist_ok=True)
                np.savez(os.path.join(args.save_drags, f"{tip.replace(':', '_')}_{seed}.npz"), travel_nm=travel,
                         moved_nm=moved, true_k=truth.piezo_scale, true_lag_nm=truth.lag_nm)
            rows.append({"tip": tip, "seed": seed, "true_k": round(truth.piezo_scale, 4),
                         "true_lag_nm": round(truth.lag_nm, 4), "drags": len(travel),
                         **score_drags(travel, moved, truth.piezo_scale, truth.lag_nm)})
    print(json.dumps({"agent": args.agent, "episodes": args.episodes, "seeds": seeds,
                      "finetune_landing_prior": not args.no_prior, "travels_nm": TRAVELS_NM.tolist(),
                      "summary": summary(rows), "runs": rows, "wall_s": round(time.perf_counter() - t0, 1),
                      "cpus": os.cpu_count(), "python": platform.python_version()}))


if __name__ == "__main__":
    main()
