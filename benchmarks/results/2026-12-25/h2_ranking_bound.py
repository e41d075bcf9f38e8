"""Offline: on h2_scores.py's rows, per tip and path-length class (under / over 1.2 nm), the most landings a
threshold on a score could declare with an empirical miss rate <= 2 % (chosen in-sample: a bound on what any
calibration of these classifiers can reach). python h2_ranking_bound.py (reads /tmp/h2s9/scores.json)."""
import json
import numpy as np
rows = json.load(open("/tmp/h2s9/scores.json"))
scores = {"raw*pf": lambda r: r["raw"]*r["pf"], "raw*pf^4": lambda r: r["raw"]*r["pf"]**4,
          "raw*(pf-fs)": lambda r: r["raw"]*max(r["pf"]-r["fs"],0), "raw*(pf-2fs)": lambda r: r["raw"]*max(r["pf"]-2*r["fs"],0),
          "min(raw,pf-2fs)": lambda r: min(r["raw"], r["pf"]-2*r["fs"])}
for tip in ["tip1","tip2","tip3","prior100","prior101","prior102"]:
    R = [r for r in rows if r["tip"] == tip and r["raw"] is not None]
    print("==", tip, len(R))
    for name, f in scores.items():
        s = np.array([f(r) for r in R]); y = np.array([r["kind"] != "landed_on_target" for r in R]); L = np.array([r["L"] for r in R])
        # best n at miss rate <= 2% (empirical), per class
        out = []
        for cls, m in (("short", L < 1.2), ("long", L >= 1.2), ("all", L > 0)):
            best = (0, 0, None)
            for t in np.unique(s[m]):
                sel = m & (s >= t)
                n, k = sel.sum(), y[sel].sum()
                if n >= 20 and k / n <= 0.02 and n > best[0]:
                    best = (int(n), int(k), round(float(t), 3))
            out.append((cls, best))
        print("  %-16s" % name, out)
