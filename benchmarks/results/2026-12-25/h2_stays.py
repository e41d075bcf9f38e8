"""Offline: on h2_scores.py's rows (/tmp/h2s9/scores.json), P(moved) of the stays against the moves, and the
miss rate of the followed landings at each score level, per tip."""
import json, collections
import numpy as np
rows = json.load(open("/tmp/h2s9/scores.json"))
for tip in ["tip1","tip2","tip3","prior100","prior101","prior102"]:
    R = [r for r in rows if r["tip"] == tip]
    print("==", tip, len(R), collections.Counter(r["kind"] for r in R), collections.Counter(r["reason"] for r in R))
    # stays: pm distribution vs moves
    st = np.array([r["pm"] for r in R if r["kind"] == "stayed" and r["pm"] is not None])
    mv = np.array([r["pm"] for r in R if r["kind"] != "stayed" and r["pm"] is not None])
    for t in (0.1, 0.2, 0.3, 0.4, 0.5):
        print("  pm<=%.1f: stays %d/%d  moves %d/%d" % (t, (st <= t).sum(), len(st), (mv <= t).sum(), len(mv)))
    # landings: score = raw*pf (no follow threshold) among moves
    for cut in (0.9, 0.5, 0.0):
        for lv in (0.6, 0.7, 0.8, 0.9, 0.95, 0.97):
            sel = [r for r in R if r["pf"] is not None and r["pf"] >= cut and r["raw"] is not None and r["raw"] * r["pf"] >= lv]
            if cut==0.9 or lv<=0.9:
                n = len(sel); k = sum(r["kind"] != "landed_on_target" for r in sel)
                kl = sum(r["kind"] != "landed_on_target" for r in sel if r["L"] >= 1.2); nl = sum(r["L"] >= 1.2 for r in sel)
                print("  pf>=%.1f score>=%.2f: n %d miss %d (%.3f)  long n %d miss %d" % (cut, lv, n, k, k / max(n, 1), nl, kl))
