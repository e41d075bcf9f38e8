import json, math, sys
import numpy as np, torch
torch.set_num_threads(1)
from atomlib.classifier_context import ContextClassifier
from atomlib.env import AtomManipulationEnv
from atomlib.landing import LandingPredictor
from atomlib.policies import tuned_policy
from atomlib.scan_policy import ContextScanPolicy, SkipAudit
THR = 0.288 / math.sqrt(3)
tip = sys.argv[1]
ctx = ContextClassifier.load('/tmp/h2s8/cls/context.pt'); fol = ContextClassifier.load('/tmp/h2s8/cls/follow.pt')
last = {}
class F:
    def __init__(s, f): s.f = f; s.history_length = f.history_length
    def predict_uncertainty(s, *a, **k):
        p, sp = s.f.predict_uncertainty(*a, **k); last['pf'] = p; last['fspread'] = sp; return p, sp
class C(F):
    def predict_uncertainty(s, *a, **k):
        p, sp = s.f.predict_uncertainty(*a, **k); last['pm'] = p; last['mspread'] = sp; return p, sp
class P(LandingPredictor):
    def predict(s, *a, **k):
        r = super().predict(*a, **k); last['raw'] = None if r is None else r.p_success; last['pos'] = None if r is None else r.position_nm.copy(); last['psite'] = None if r is None else r.p_site; return r
sp = ContextScanPolicy(C(ctx), predictor=P(), seed=0, landing='follow', follow=F(fol), follow_threshold=0.9)
pol, _ = tuned_policy(tip, 0, 150, progress=False)
env = AtomManipulationEnv(tip=tip, sim_seed=0, scan_policy=sp, fast=True)
rows = []
for ep in range(300):
    obs, info = env.reset(seed=ep)
    for _ in range(env.max_steps):
        last.clear(); before = info['true_adatom_nm']
        obs, r, term, trunc, info = env.step(pol.action(env, obs))
        if info.get('p_success') is not None and info['p_success'] > 0.5:
            t = info['true_adatom_nm']; tgt = info['target_nm']
            e, s_ = info['tip_end_nm'], info['tip_start_nm']
            u = (e - s_) / np.linalg.norm(e - s_)
            d = t - last['pos']
            rows.append(dict(ps=info['p_success'], raw=last.get('raw'), pf=last.get('pf'), fs=last.get('fspread'), pm=last.get('pm'), psite=last.get('psite'),
                             miss=bool(np.linalg.norm(t - tgt) >= THR), err_pred=float(np.linalg.norm(d)), along=float(d @ u), perp=float(d[0]*u[1]-d[1]*u[0]),
                             n_hops=info['manipulation_metadata'].get('n_hops'), moved=float(np.linalg.norm(t-before)), L=float(np.linalg.norm(e-s_)),
                             bias=info['bias_mV'], G=info['conductance_uA_per_V'], reason=info['scan_reason']))
        if term or trunc: break
json.dump(rows, open(f'/tmp/h2s8/diag_{tip}.json', 'w'))
hi = [r for r in rows if r['ps'] >= 0.97]
print(len(rows), len(hi), sum(r['miss'] for r in hi))
for r in hi:
    if r['miss']: print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()})
