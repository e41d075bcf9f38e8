"""Scans saved by predicting the landing site, and what they cost in TRUE success, printed as JSON.

For each tip and seed, two arms on the same per-episode seeds (``seed + episode``; a seeded reset restarts the
simulator, so both arms see the same targets and the same first manipulation):

* ``every_step`` — the env's default, a scan after every manipulation;
* ``predicted`` — ScanPolicy with a LandingPredictor (CNN + formula c = 4 + hop spikes say "moved"; the
  predictor places the adatom on a lattice site; no scan when P(success) ≥ confidence (a predicted success
  ends the episode) or ≤ 1 − confidence; random scans with p; ``--confirm`` scans to confirm every predicted
  success instead).

Success is the TRUE one: the simulator's adatom within a/√3 of the target when the episode ends (info's
``true_error_nm``), whatever the env believed. Reported per arm: ``scans_per_manipulation`` (post-manipulation
scans / manipulations), ``frames_per_manipulation`` (every rendered frame incl. reset scans), true and
observed success; for the predicted arm the count of ``wrong_predictions`` (an unscanned prediction > 0.1 nm
from the truth), ``wrong_success`` (declared success, truly not) and the scan reasons; and the paired
difference of true success.

    python benchmarks/measure_scans_predicted.py [--episodes 500] [--tips tip1,tip3] [--seeds 300] [--p 0.2]
        [--policy tuned|agent:PATH] [--confirm] [--fast] [--confidence 0.97] [--min-site-prob 0.7]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import math
import time

import numpy as np

THR_NM = 0.288 / math.sqrt(3)


def _r(x, nd=4):
    return None if x is None else round(float(x), nd)


def run_arm(act, tip: str, episodes: int, seed: int, scan_policy=None, fast: bool = False) -> dict:
    """Episodes with per-episode seeds; summary with true success and the scan bookkeeping."""
    from atomlib.env import AtomManipulationEnv

    env = AtomManipulationEnv(tip=tip, sim_seed=seed, scan_policy=scan_policy, fast=fast)
    true_ok, obs_ok, n_manip, n_scanned, frames, wrong, wrong_succ, n_pred, reasons = [], [], 0, 0, 0, 0, 0, 0, {}
    pred_err = []
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        frames += info["scans"]
        for _ in range(env.max_steps):
            obs, _reward, term, trunc, info = env.step(act(env, obs))
            n_manip += 1
            frames += info["scans"]
            # fast mode without a scan policy observes after every step but reports scanned=False (no frame)
            n_scanned += bool(info["scanned"]) if (scan_policy is not None or not fast) else 1
            rs = info.get("scan_reason", "every_step")
            reasons[rs] = reasons.get(rs, 0) + 1
            if info.get("predicted"):
                n_pred += 1
                e = float(np.linalg.norm(info["predicted_nm"] - info["true_adatom_nm"]))
                pred_err.append(e)
                wrong += e > 0.1
            if term or trunc:
                break
        t_ok = info.get("true_error_nm") is not None and info["true_error_nm"] < THR_NM
        true_ok.append(t_ok)
        obs_ok.append(bool(info["is_success"]))
        wrong_succ += bool(info["is_success"] and info.get("predicted") and not t_ok)
    env.close()
    out = {"episodes": episodes, "true_success": _r(np.mean(true_ok)), "observed_success": _r(np.mean(obs_ok)),
           "manipulations": n_manip, "manipulations_per_episode": _r(n_manip / episodes),
           "scans_per_manipulation": _r(n_scanned / n_manip), "frames_per_manipulation": _r(frames / n_manip),
           "decisions": reasons}
    if scan_policy is not None:
        out.update({"predictions_used": n_pred, "wrong_predictions": int(wrong), "wrong_success": int(wrong_succ),
                    "mean_prediction_error_nm": _r(np.mean(pred_err)) if pred_err else None,
                    "predictor": repr(scan_policy.predictor)})
    out["_true"] = true_ok
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--tips", default="tip1,tip3")
    ap.add_argument("--seeds", default="300", help="comma-separated base seeds")
    ap.add_argument("--p", type=float, default=0.2, help="random verification scan probability")
    ap.add_argument("--confidence", type=float, default=0.97)
    ap.add_argument("--min-site-prob", type=float, default=0.7, help="ScanPolicy.min_site_prob")
    ap.add_argument("--confirm", action="store_true", help="confirm every predicted success by a scan")
    ap.add_argument("--policy", default="tuned", help="tuned or agent:PATH")
    ap.add_argument("--weights", default="/tmp/atomlib_clf.pt", help="pretrained classifier (made here when missing)")
    ap.add_argument("--n-train", type=int, default=10_000)
    ap.add_argument("--fast", action="store_true", help="fast mode (no rendering); the default renders scans")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from atomlib.classifier import load_or_pretrain
    from atomlib.env import AtomManipulationEnv
    from atomlib.landing import LandingPredictor
    from atomlib.policies import tune_fixed_policy
    from atomlib.scan_policy import ScanPolicy
    from atomlib.traces import EmpiricalFormula

    t0 = time.perf_counter()
    clf, _ = load_or_pretrain(args.weights, n_traces=args.n_train)
    results, pooled = {}, {}
    for tip in args.tips.split(","):
        diffs, tot = [], {"every": [0, 0, 0.0], "pred": [0, 0, 0.0]}  # manipulations, scans, true successes
        if args.policy == "tuned":
            pol, search = tune_fixed_policy(lambda tip=tip: AtomManipulationEnv(tip=tip, sim_seed=200, fast=True),
                                            episodes=150, seed=200, progress=False)
            act, extra = pol.action, {"policy_params": search["best"]}
        elif args.policy.startswith("agent:"):
            from atomlib.agent import load_agent

            agent, run = load_agent(args.policy.split(":", 1)[1])
            fn = agent.policy(deterministic=True)
            act, extra = (lambda _e, o, fn=fn: fn(o)), {"agent_trained_on": run.get("tip")}
        else:
            raise SystemExit(f"unknown policy {args.policy!r}")
        for seed in (int(s) for s in args.seeds.split(",")):
            t1 = time.perf_counter()
            a = run_arm(act, tip, args.episodes, seed, fast=args.fast)
            sp = ScanPolicy(clf, formula=EmpiricalFormula(4.0), random_scan_prob=args.p, seed=seed,
                            predictor=LandingPredictor(), confidence=args.confidence, confirm_success=args.confirm,
                            min_site_prob=args.min_site_prob)
            b = run_arm(act, tip, args.episodes, seed, sp, fast=args.fast)
            d = np.asarray(b.pop("_true"), float) - np.asarray(a.pop("_true"), float)
            diffs.append(d)
            for key, arm in (("every", a), ("pred", b)):
                tot[key][0] += arm["manipulations"]
                tot[key][1] += round(arm["scans_per_manipulation"] * arm["manipulations"])
                tot[key][2] += arm["true_success"] * arm["episodes"]
            results[f"{tip}/seed{seed}"] = {
                **extra, "every_step": a, "predicted": b,
                "true_success_diff_points": _r(100 * d.mean(), 2),
                "paired_stderr_points": _r(100 * d.std(ddof=1) / math.sqrt(len(d)), 2),
                "within_1_point": bool(abs(d.mean()) <= 0.01 + 1e-12),
                "scans_target_met": bool(b["scans_per_manipulation"] <= 0.6),
                "seconds": round(time.perf_counter() - t1, 1)}
        dd = np.concatenate(diffs)
        pooled[tip] = {"episodes": len(dd),
                       "every_step": {"scans_per_manipulation": _r(tot["every"][1] / tot["every"][0]),
                                      "true_success": _r(tot["every"][2] / len(dd))},
                       "predicted": {"scans_per_manipulation": _r(tot["pred"][1] / tot["pred"][0]),
                                     "true_success": _r(tot["pred"][2] / len(dd))},
                       "true_success_diff_points": _r(100 * dd.mean(), 2),
                       "paired_stderr_points": _r(100 * dd.std(ddof=1) / math.sqrt(len(dd)), 2),
                       "within_1_point": bool(abs(dd.mean()) <= 0.01 + 1e-12),
                       "scans_target_met": bool(tot["pred"][1] / tot["pred"][0] <= 0.6)}
    print(json.dumps({"benchmark": "scans_predicted", "config": vars(args), "results": results, "pooled": pooled,
                      "seconds": round(time.perf_counter() - t0, 1)}, indent=1))


if __name__ == "__main__":
    main()
