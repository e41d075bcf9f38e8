"""A build's manipulation as one row of the episode log (a one-step episode, rewarded by Eq. 1)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from atomlib.data.schema import row_from_step, wall_clock_s
from atomlib.data.store import EpisodeLog
from atomlib.instrument import Manipulation
from atomlib.lattice import success_threshold_nm
from atomlib.rewards import reward_eq1

__all__ = ["log_row"]


def log_row(log: EpisodeLog, rec: dict[str, Any], action, manip: Manipulation, atom_instr: np.ndarray,
            target_instr: np.ndarray, after_instr: np.ndarray, a_nm: float) -> None:
    """Append manipulation ``rec`` of a build to ``log``: observed positions in the instrument frame, and the
    simulator's truth where the manipulation's metadata carries it."""
    md = manip.metadata or {}
    prev_err = float(np.linalg.norm(atom_instr - target_instr))
    err = float(np.linalg.norm(after_instr - target_instr))
    reward, success = _reward_and_success(prev_err, err, a_nm)
    tb, ta = md.get("true_before_nm"), md.get("true_after_nm")
    true_before = true_after = true_err = None
    if tb is not None and ta is not None and len(tb):
        j = md.get("moved_index")
        if j is None:
            j = int(np.argmin(np.linalg.norm(np.asarray(tb) - atom_instr, axis=1)))
        true_before, true_after = tb[j], ta[j]
        true_err = float(np.linalg.norm(np.asarray(ta[j]) - target_instr))
    row = row_from_step(
        str(md.get("backend", "unknown")), rec["n"], 0, tip=str(md.get("tip", "unknown")), target_nm=target_instr,
        atom_before_nm=atom_instr, atom_after_nm=after_instr, true_atom_before_nm=true_before,
        true_atom_after_nm=true_after, tip_start_nm=rec["tip_start_nm"], tip_end_nm=rec["tip_end_nm"],
        bias_mV=rec["bias_mV"], conductance_uA_per_V=rec["conductance_uA_per_V"], action=action, reward=reward,
        success=success, error_nm=err, true_error_nm=true_err, terminated=success, truncated=not success,
        adatom_lost=rec["lost"], scanned=True, n_scans=1, true_n_hops=md.get("n_hops"), timestamp_s=wall_clock_s())
    log.append_episode([row], [manip.current_A])


def _reward_and_success(prev_error_nm: float, error_nm: float, a_nm: float) -> tuple[float, bool]:
    """A one-step episode's reward (Eq. 1; NaN when the adatom's position is unknown) and success (error below
    a/√3), as the episode log records a build's manipulation."""
    reward = float(reward_eq1(prev_error_nm, error_nm, a_nm)) if math.isfinite(error_nm) else math.nan
    return reward, bool(error_nm < success_threshold_nm(a_nm))
