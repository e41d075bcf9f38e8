import json, sys, numpy as np
from scipy.special import betaincinv
levels = (0.9, 0.93, 0.95, 0.97, 0.98, 0.99, 0.995)
def thr_of(L, rate, cred, minl):
    for lv in levels:
        sel = [m for sc, m in L if sc >= lv]
        n, k = len(sel), sum(sel)
        if n >= minl and betaincinv(k + .5, n - k + .5, cred) <= rate:
            return lv
    return None
def sim(rows, edges, rate, cred=0.8, minl=20, audit=0.1, seed=0):
    rng = np.random.default_rng(seed); lab = {}; allL = []; dec = miss = 0
    for r in rows:
        s = int(np.searchsorted(edges, r['L'])); L = lab.setdefault(s, [])
        ok = False
        for t in (thr_of(allL, rate, cred, minl), thr_of(L, rate, cred, minl) if edges.size else None):
            ok |= t is not None and r['ps'] >= t
        if ok and rng.random() >= audit:
            dec += 1; miss += r['miss']
        else:
            L.append((r['ps'], r['miss'])); allL.append((r['ps'], r['miss']))
    return dec, miss
for tip in ('tip1', 'tip2', 'tip3'):
    rows = json.load(open(f'/tmp/h2s8/diag_{tip}.json'))
    for edges in ((), (1.2,), (0.9, 1.3)):
        for rate in (0.02, 0.03):
            print(tip, edges, rate, sim(rows, np.array(edges), rate))
