"""The sites stage's numbers: the surface lattice's orientation from the movements of a run's manipulations (the
paper's Fig. 3a), for each seed the train stage ran, against the simulator's hidden lattice where it is known.

:func:`movements` reads the displacements of a run's scanned manipulations; :func:`orientation_metrics` fits the
orientation to them (:func:`atomlib.planning.registry.orientation_from_displacements`) and, for a simulated run,
compares it with the truth modulo 60°; :func:`train_run_logs` finds the train stage's runs, its first seed's and
its further seeds', so the stage reports the orientation error of each seed (the report's spread).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from atomlib.planning.registry import orientation_from_displacements
from atomlib.sim.microscope import SimulatedMicroscope

__all__ = ["movements", "orientation_metrics", "train_run_logs"]

_SEED_DIR = re.compile(r"^seed_(\d+)$")


def train_run_logs(train_dir: str | Path, seed: int) -> list[tuple[int, Path]]:
    """``(seed, episode-log folder)`` of the train stage's runs in ``train_dir``, in seed order: its first seed
    ``seed`` (``run/log``), then each further seed found under ``seeds/seed_N/run/log``."""
    root = Path(train_dir)
    runs = [(int(seed), root / "run" / "log")]
    more = root / "seeds"
    if more.is_dir():
        found = sorted((int(m.group(1)), p / "run" / "log") for p in more.iterdir()
                       if (m := _SEED_DIR.match(p.name)) and (p / "run" / "log").is_dir())
        runs += [r for r in found if r[0] != int(seed)]
    return runs


def movements(log: pd.DataFrame, published: bool = False) -> np.ndarray:
    """``(n, 2)`` displacements (after − before, nm) of a log's manipulations: the scanned ones of a simulated run
    (only a scan sees where the adatom went), every row of the published log (each one was imaged)."""
    rows = log if published else log[log["scanned"].astype(bool)]
    return (rows[["atom_after_x_nm", "atom_after_y_nm"]].to_numpy(float)
            - rows[["atom_before_x_nm", "atom_before_y_nm"]].to_numpy(float))


def orientation_metrics(displacements: np.ndarray, source: str, sim_seed: int | None) -> dict[str, Any]:
    """The orientation fitted to ``displacements`` (degrees; None where too few of them moved, as in a tiny CI
    run) and its coherence; for a simulated run (``sim_seed``: the train stage's simulator seed, whose lattice the
    agent never saw) the true orientation and the error modulo 60°."""
    try:
        orientation, score, n_used = orientation_from_displacements(displacements)
    except ValueError as exc:
        print(exc)
        orientation, score, n_used = None, None, 0
    out: dict[str, Any] = {"source": source, "manipulations": int(len(displacements)), "movements_used": int(n_used),
                           "orientation_deg": None if orientation is None else math.degrees(orientation),
                           "coherence": score}
    if sim_seed is not None:
        truth = SimulatedMicroscope(seed=int(sim_seed)).lattice.orientation_rad % (math.pi / 3)
        out["true_orientation_deg"] = math.degrees(truth)
        if orientation is not None:
            diff = (orientation - truth + math.pi / 6) % (math.pi / 3) - math.pi / 6
            out["orientation_error_deg"] = abs(math.degrees(diff))
    return out
