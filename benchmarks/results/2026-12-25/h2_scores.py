"""Diagnosis: every manipulation of the tuned policy under a scan after every one (the `always` trajectory),
with what ours_follow would have scored it (P(moved), P(followed), the predictor's P(success) before and after
the P(followed) discount, the site probability) and what it did in truth. Writes JSON lines to argv[2].

    PYTHONPATH=. python benchmarks/results/2026-12-25/h2_scores.py CLS_DIR OUT.json [tips...]
"""
import dataclasses, json, math, sys
import numpy as np, torch
torch.set_num_threads(1)
sys.path.insert(0, "benchmarks")
import bench_scan_policy as b
from atomlib.classifier_context import ContextClassifier
from atomlib.context_data import prior_tips
from atomlib.env import AtomManipulationEnv
from atomlib.landing import LandingPredictor
from atomlib.policies import tuned_policy
from atomlib.scan_policy import ContextScanPolicy

cls_dir, out = sys.argv[1], sys.argv[2]
names = sys.argv[3:] or ["tip1", "tip2", "tip3", "prior100", "prior101", "prior102"]
ctx = ContextClassifier.load(f"{cls_dir}/context.pt"); fol = ContextClassifier.load(f"{cls_dir}/follow.pt")
last = {}
class Rec:
    def __init__(s, f, key): s.f, s.key, s.history_length = f, key, f.history_length
    def predict_uncertainty(s, *a, **k):
        p, sp = s.f.predict_uncertainty(*a, **k); last[s.key] = (float(p), float(sp)); return p, sp
class P(LandingPredictor):
    def predict(s, *a, **k):
        r = super().predict(*a, **k)
        last["raw"] = None if r is None else r.p_success; last["psite_raw"] = None if r is None else r.p_site
        return r
class Always(ContextScanPolicy):
    def decide(s, *a, **k):
        d = super().decide(*a, **k)
        last["reason"] = d.reason
        return dataclasses.replace(d, scan=True, predicted_nm=None, predicted_success=False)
tips = {"tip1": "tip1", "tip2": "tip2", "tip3": "tip3"}
for i, t in enumerate(prior_tips(range(100, 103), 7)):
    tips[t.name] = t
rows = []
for name in names:
    tip = tips[name]
    pol, _ = tuned_policy(tip, 0, 150, progress=False)
    sp = Always(Rec(ctx, "m"), predictor=P(), seed=0, landing="follow", follow=Rec(fol, "f"), follow_threshold=0.9)
    env = AtomManipulationEnv(tip=tip, sim_seed=0, scan_policy=sp, fast=True)
    for ep in range(300):
        obs, info = env.reset(seed=ep)
        for step in range(env.max_steps):
            last.clear(); before = info["true_adatom_nm"]
            obs, r, term, trunc, info = env.step(pol.action(env, obs))
            s_, e = info["tip_start_nm"], info["tip_end_nm"]
            rows.append(dict(tip=name, ep=ep, step=step, end=bool(step == env.max_steps - 1),
                             pm=last.get("m", (None, None))[0], ms=last.get("m", (None, None))[1],
                             pf=last.get("f", (None, None))[0], fs=last.get("f", (None, None))[1],
                             raw=last.get("raw"), psite=last.get("psite_raw"), ps=info.get("p_success"),
                             reason=last.get("reason"), L=float(np.linalg.norm(e - s_)),
                             kind=b.truth_kind(before, info["true_adatom_nm"], info["target_nm"], e, b.THR_NM),
                             err=float(info["true_error_nm"]), term=bool(term)))
            if term or trunc:
                break
    print(name, len(rows), file=sys.stderr)
json.dump(rows, open(out, "w"))
