"""Is the current trace bit-identical to a reference version of ``atomlib/sim/trace.py``? Printed as JSON.

The reference is the file at a git revision (``--ref``, default: the last version before the trace synthesis
was made faster), written to a scratch directory and imported from there: no second implementation lives in
the package. Two comparisons:

* microscopes — for each tip (``tip1``–``tip3`` and several ``prior:K``) two simulated microscopes of one seed
  with three adatoms close together make the same random drags (0.2–3 nm, every bias and conductance the
  safety limits allow, so pulling and sliding, hazards on, so tip changes), one with the reference trace
  functions, one with the package's; every current sample, every adatom position after each drag and both
  generators' final states must be equal. The reference run counts, through a recording generator, the
  instabilities and hop-and-back events it drew.
* direct calls — :func:`~atomlib.sim.trace.physical_current_trace` on random geometries (no adatom, far ones,
  several near ones, a captured one with hops, zero travel, 64–4 000 samples), random trace parameters (the
  prior's, forced hop-and-back, many instabilities, slow and fast preamplifiers and feedbacks, sample rates
  100 Hz–20 kHz) and tip changes: equal samples and equal generator states after each call.

    python benchmarks/trace_identity.py [--ref REV] [--manipulations 300] [--direct 3000]

Exits non-zero when anything differs.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from atomlib.sim import microscope, trace
from atomlib.sim.presets import random_tip_trace

REPO = Path(__file__).resolve().parents[1]
DEFAULT_REF = "1eb40dc"  # atomlib/sim/trace.py as it was before the trace synthesis was made faster
TIPS = ("tip1", "tip2", "tip3", "prior:0", "prior:1", "prior:2", "prior:5", "prior:17")


def load_reference(rev: str, scratch: Path):
    """``atomlib/sim/trace.py`` at ``rev``, imported as the module ``trace_reference`` from ``scratch``."""
    src = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:atomlib/sim/trace.py"], check=True,
                         capture_output=True, text=True).stdout
    path = scratch / "trace_reference.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("trace_reference", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["trace_reference"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


class CountingGenerator:
    """A generator stand-in that forwards every draw and counts what the trace drew: instabilities (the Poisson
    draw) and hop-and-back events (the only integer draw of a (20, 120) range)."""

    def __init__(self, rng: np.random.Generator, counts: dict) -> None:
        self._rng, self._counts = rng, counts

    def poisson(self, *a, **k):
        v = self._rng.poisson(*a, **k)
        self._counts["instabilities"] += int(v)
        self._counts["traces_with_instabilities"] += int(v > 0)
        return v

    def integers(self, *a, **k):
        if a[:2] == (20, 120):
            self._counts["hop_and_back"] += 1
        return self._rng.integers(*a, **k)

    def __getattr__(self, name):
        return getattr(self._rng, name)


def _drags(m, rng: np.random.Generator, count: int, kinds: dict, tip_name: str):
    """``count`` random drags from near the first adatom; yields each Manipulation."""
    lim = m.limits
    for _ in range(count):
        a = m.true_adatom_positions_nm()[0]
        th = rng.uniform(0, 2 * np.pi)
        start = a + rng.normal(0.0, 0.05, 2)
        length = rng.uniform(0.2, 3.0)
        bias = rng.uniform(*lim.bias_mV)
        g = rng.uniform(lim.conductance_uA_per_V[0], min(lim.conductance_uA_per_V[1], lim.max_current_A / (bias * 1e-9)))
        slide = g >= m.tip.trace.slide_conductance_uA_per_V
        r = m.lateral_manipulation(start, start + length * np.array([np.cos(th), np.sin(th)]), bias, g)
        if kinds is not None:
            moved = r.metadata["n_hops"] > 0
            kinds["moved" if moved else "not_moved"] += 1
            kinds["sliding_regime" if slide else "pulling_regime"] += 1
            kinds["tip_change_or_crash"] += int(bool({"tip_change", "tip_crash"} & set(r.metadata["events"])))
            kinds["per_tip"][tip_name] = kinds["per_tip"].get(tip_name, 0) + 1
        yield r


def compare_microscopes(ref, n_manip: int, seeds: tuple[int, ...]) -> dict:
    """Same drags on two microscopes of one seed, one recording with the reference trace functions."""
    counts = {"instabilities": 0, "traces_with_instabilities": 0, "hop_and_back": 0}
    kinds = {"moved": 0, "not_moved": 0, "sliding_regime": 0, "pulling_regime": 0, "tip_change_or_crash": 0,
             "per_tip": {}}
    mismatches = []
    compared = 0

    def ref_trace(*a, **k):
        return ref.physical_current_trace(*a[:5], CountingGenerator(a[5], counts), **k)

    own = (microscope.physical_current_trace, microscope.advance_like_idealised)
    for tip in TIPS:
        for seed in seeds:
            runs = []
            for use_ref in (True, False):
                microscope.physical_current_trace, microscope.advance_like_idealised = (
                    (ref_trace, ref.advance_like_idealised) if use_ref else own)
                try:
                    m = microscope.SimulatedMicroscope(tip=tip, seed=seed,
                                                       adatoms_nm=[[0.0, 0.0], [0.6, 0.1], [-0.3, 0.7]])
                    drags = list(_drags(m, np.random.default_rng(seed + 1000), n_manip,
                                        kinds if use_ref else None, tip))
                finally:
                    microscope.physical_current_trace, microscope.advance_like_idealised = own
                runs.append((drags, m.rng.bit_generator.state, m.trace_rng.bit_generator.state))
            (ra, pa, ta), (rb, pb, tb) = runs
            for k, (x, y) in enumerate(zip(ra, rb)):
                compared += 1
                if not (np.array_equal(x.current_A, y.current_A)
                        and np.array_equal(x.metadata["true_after_nm"], y.metadata["true_after_nm"])):
                    mismatches.append({"tip": tip, "seed": seed, "manipulation": k,
                                       "max_abs_diff_A": float(np.max(np.abs(x.current_A - y.current_A)))})
            if pa != pb or ta != tb:
                mismatches.append({"tip": tip, "seed": seed, "generator_states_differ": True})
    return {"traces_compared": compared, "mismatches": mismatches[:20], "n_mismatches": len(mismatches),
            "kinds": kinds, "reference_draws": counts}


def _random_case(rng: np.random.Generator, kinds: dict):
    """One random call of physical_current_trace: (args, keyword args)."""
    tip = random_tip_trace(rng)
    variant = rng.integers(0, 6)
    if variant == 1:
        tip = replace(tip, hop_back_prob=1.0)
    elif variant == 2:
        tip = replace(tip, instability_per_nm=float(rng.uniform(5, 30)))
    elif variant == 3:  # slow preamplifier (its long-memory filter) and a fast feedback
        tip = replace(tip, bandwidth_Hz=float(rng.uniform(5.0, 60.0)), feedback_time_s=float(rng.uniform(1e-4, 0.01)))
    elif variant == 4:  # a preamplifier faster than the sampling, no noise of either kind, no corrugation
        tip = replace(tip, bandwidth_Hz=1e9, white_rel=0.0, pink_rel=0.0, corrugation_rel=0.0,
                      instability_per_nm=0.0)
    kinds[f"variant_{int(variant)}"] = kinds.get(f"variant_{int(variant)}", 0) + 1
    n = int(rng.choice([64, 100, 777, 1200, 1201, 2000, 4000]))
    start = rng.uniform(-1, 1, 2)
    travel = 0.0 if rng.random() < 0.05 else rng.uniform(0.05, 3.0)
    th = rng.uniform(0, 2 * np.pi)
    end = start + travel * np.array([np.cos(th), np.sin(th)])
    m_ad = int(rng.integers(0, 5))
    ads = start + rng.uniform(-0.5, 1.5, (m_ad, 1)) * (end - start) + rng.normal(0, 0.3, (m_ad, 2))
    captured = hops = sites = None
    if m_ad and rng.random() < 0.6:
        captured = int(rng.integers(0, m_ad))
        h = int(rng.integers(0, 12))
        hops = np.sort(rng.uniform(-0.05, 1.05, h)) if rng.random() < 0.8 else rng.uniform(0, 1, h)
        sites = ads[captured] + np.cumsum(rng.normal(0, 0.15, (h, 2)), axis=0)
        kinds["captured_with_hops" if h else "captured_no_hop"] = kinds.get(
            "captured_with_hops" if h else "captured_no_hop", 0) + 1
    kw = {"captured": captured}
    if hops is not None:
        kw.update(hop_sites_nm=sites, hop_fractions=hops)
    if rng.random() < 0.9:
        kw.update(reciprocal_nm=np.array([[25.1, 0.0], [12.6, 21.8], [12.6, -21.8]]) * rng.uniform(0.9, 1.1),
                  lattice_offset_nm=rng.uniform(-0.5, 0.5, 2))
    geom_kw = {"start_nm": start, "end_nm": end, "adatoms_nm": ads, **kw}
    g = float(rng.uniform(0.5, 10.0))
    call_kw = {"sample_rate_Hz": float(rng.choice([100.0, 1000.0, 1000.0, 2500.0, 20000.0]))}
    if rng.random() < 0.2:
        call_kw["tip_change_at"] = float(rng.uniform(-0.1, 1.1))
        kinds["tip_change"] = kinds.get("tip_change", 0) + 1
    kinds["sliding_regime" if g >= tip.slide_conductance_uA_per_V else "pulling_regime"] += 1
    return n, geom_kw, float(rng.uniform(-20, 20)), g, tip, call_kw


def compare_direct(ref, count: int, seed: int) -> dict:
    """``count`` random direct calls, the same generator state given to both implementations."""
    case_rng = np.random.default_rng(seed)
    kinds = {"sliding_regime": 0, "pulling_regime": 0}
    counts = {"instabilities": 0, "traces_with_instabilities": 0, "hop_and_back": 0}
    mismatches = []
    for k in range(count):
        n, geom_kw, bias, g, tip, call_kw = _random_case(case_rng, kinds)
        a, b = np.random.default_rng([seed, k]), np.random.default_rng([seed, k])
        ta = ref.physical_current_trace(n, ref.TraceGeometry(**geom_kw), bias, g, ref.TipTraceParams(
            **{f: getattr(tip, f) for f in tip.__dataclass_fields__}), CountingGenerator(a, counts), **call_kw)
        tb = trace.physical_current_trace(n, trace.TraceGeometry(**geom_kw), bias, g, tip, b, **call_kw)
        if not (np.array_equal(ta, tb) and a.bit_generator.state == b.bit_generator.state):
            mismatches.append({"case": k, "n": n, "max_abs_diff_A": float(np.max(np.abs(ta - tb)))})
    return {"traces_compared": count, "mismatches": mismatches[:20], "n_mismatches": len(mismatches),
            "kinds": kinds, "reference_draws": counts}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ref", default=DEFAULT_REF, help="git revision of the reference atomlib/sim/trace.py")
    ap.add_argument("--manipulations", type=int, default=150, help="drags per tip and seed")
    ap.add_argument("--seeds", default="0,1", help="comma-separated microscope seeds")
    ap.add_argument("--direct", type=int, default=3000, help="direct calls on random geometries")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        ref = load_reference(args.ref, Path(scratch))
        seeds = tuple(int(s) for s in args.seeds.split(","))
        out = {"reference": args.ref, "tips": list(TIPS), "seeds": list(seeds),
               "microscope": compare_microscopes(ref, args.manipulations, seeds),
               "direct": compare_direct(ref, args.direct, seed=7)}
    out["identical"] = out["microscope"]["n_mismatches"] == 0 and out["direct"]["n_mismatches"] == 0
    print(json.dumps(out))
    return 0 if out["identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
