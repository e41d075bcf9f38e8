"""The context classifier on one manipulation, an older atomlib against this one in the same process, their
calls alternating (A, B, A, B, ...), so that the shared machine's drifting load falls on both alike; JSON.

    git archive f811974 atomlib | tar -x -C /tmp/old      # the older package, as it was
    nice -n 19 env OMP_NUM_THREADS=1 PYTHONPATH=$PWD python benchmarks/results/2026-12-25/h1_context_ab.py \
        --old-src /tmp/old [--repeats 1000]

The older package is copied under the name ``atomlib_old`` (its imports rewritten) into a temporary folder.
Both classifiers are trained alike (600 simulated manipulations, 2 epochs, seed 0) and timed on the
manipulations of median and 95th-percentile length, as ``bench_classifier.py``'s ``_context_speed`` does:
``predict_uncertainty`` (wall and process time), and apart its features (``prepare``) and networks.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import importlib
import json
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _old_package(src: Path) -> str:
    """Copy ``src/atomlib`` to a temporary ``atomlib_old`` package; its folder (for sys.path)."""
    tmp = Path(tempfile.mkdtemp(prefix="atomlib_old_"))
    shutil.copytree(src / "atomlib", tmp / "atomlib_old")
    for f in (tmp / "atomlib_old").rglob("*.py"):
        text = f.read_text()
        f.write_text(re.sub(r"\batomlib(?=[.\s])", "atomlib_old", text))
    return str(tmp)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--old-src", type=Path, required=True, help="folder holding the older atomlib/ package")
    ap.add_argument("--repeats", type=int, default=1000)
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    import torch

    torch.set_num_threads(1)
    sys.path.insert(0, _old_package(args.old_src))
    out: dict = {"benchmark": "context_classifier_ab", "repeats": args.repeats, "rows": {}}
    sides = {}
    for name, pkg in (("old", "atomlib_old"), ("new", "atomlib")):
        cc = importlib.import_module(f"{pkg}.classifier_context")
        data = importlib.import_module(f"{pkg}.context_data").simulate_context_traces(600, seed=0)
        sides[name] = (cc.ContextClassifier(cc.ContextConfig(epochs=2), seed=0).fit(data), data)
    data = sides["new"][1]
    lengths = np.array([len(t) for t in data.traces])
    for q in (50, 95):
        i = int(np.argmin(np.abs(lengths - np.percentile(lengths, q))))
        a = (data.traces[i], data.start_nm[i], data.end_nm[i], data.adatom_nm[i])
        kw = {"bias_mV": float(data.bias_mV[i]), "conductance_uA_per_V": float(data.conductance_uA_per_V[i]),
              "history": (0.5, 20)}
        batch = ([a[0]], [a[1]], [a[2]], [a[3]], [kw["bias_mV"]], [kw["conductance_uA_per_V"]], [kw["history"]])
        calls = {}
        for name, (clf, _) in sides.items():
            x, g = clf.prepare(*batch)
            calls[name] = {"predict_uncertainty": lambda c=clf: c.predict_uncertainty(*a, **kw),
                           "features": lambda c=clf: c.prepare(*batch),
                           "networks": lambda c=clf, x=x, g=g: c._member_probs(x, g)}
        row: dict = {}
        for part in ("predict_uncertainty", "features", "networks"):
            wall = {n: np.empty(args.repeats) for n in calls}
            cpu = {n: np.empty(args.repeats) for n in calls}
            for _ in range(50):
                for n in calls:
                    calls[n][part]()
            for r in range(args.repeats):
                for n in calls:
                    c0, t0 = time.process_time(), time.perf_counter()
                    calls[n][part]()
                    wall[n][r], cpu[n][r] = time.perf_counter() - t0, time.process_time() - c0
            row[part] = {n: {"median_ms": round(1e3 * float(np.median(wall[n])), 4),
                             "cpu_median_ms": round(1e3 * float(np.median(cpu[n])), 4)} for n in calls}
            row[part]["speedup_wall"] = round(float(np.median(wall["old"]) / np.median(wall["new"])), 2)
        p_old = sides["old"][0].predict_uncertainty(*a, **kw)
        p_new = sides["new"][0].predict_uncertainty(*a, **kw)
        row["p_old_new"] = [list(p_old), list(p_new)]
        out["rows"][f"p{q}_length_{len(a[0])}_samples"] = row
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
