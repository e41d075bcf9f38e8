"""The manipulation task's rewards in one place: the paper's Eq. 1, the lost-adatom penalty, the alternative.

The paper's Eq. 1 depends only on the error ε = |adatom − target|:
r = −(ε_{t+1} − ε_t)/a + (+1 if ε_{t+1} < a/√3 else −1). A manipulation after which the adatom is not found
any more earns :data:`LOST_REWARD` instead. The paper also tried adding a term
r' = (x_{t+1} − x_t) · x̂_target / a that rewards moving the adatom along the target direction (its
Supplementary Fig. S10) and dropped it: an agent trained with it overshoots, because the term keeps paying for
movement along the target direction after the adatom has passed the target.

:func:`step_reward` is the reward of a step for everyone who needs one: the env's ``step`` and its batched
``compute_reward`` (HER relabelling), the toy env and the structure builder's episode log. Pure numpy.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from atomlib.lattice import A_AG111_NM, success_threshold_nm

__all__ = ["LOST_REWARD", "compute_reward", "directional_term", "reward_eq1", "step_reward"]

LOST_REWARD = -2.0
"""Reward of a manipulation that loses the adatom (not found any more, no ε to measure); the episode ends."""


def reward_eq1(prev_error_nm, error_nm, a_nm: float = A_AG111_NM, threshold_nm: float | None = None):
    """The paper's Eq. 1: −(ε_{t+1} − ε_t)/a + (+1 if ε_{t+1} < threshold else −1). Works on arrays.

    ``threshold_nm`` is the success radius, nm (default: the paper's a/√3,
    :func:`~atomlib.lattice.success_threshold_nm`).
    """
    thr = success_threshold_nm(a_nm) if threshold_nm is None else threshold_nm
    prev = np.asarray(prev_error_nm, dtype=float)
    err = np.asarray(error_nm, dtype=float)
    r = -(err - prev) / a_nm + np.where(err < thr, 1.0, -1.0)
    return r if r.ndim else float(r)


def directional_term(prev_nm, achieved_nm, desired_nm, a_nm: float) -> np.ndarray:
    """r' = (x_{t+1} − x_t) · x̂_target / a for batches of (n, 2) positions relative to the episode start, nm.

    The target direction is the unit vector from the episode's start (the origin of the relative frame) to the
    target; a target at the origin contributes 0.
    """
    prev = np.asarray(prev_nm, dtype=float).reshape(-1, 2)
    ach = np.asarray(achieved_nm, dtype=float).reshape(-1, 2)
    des = np.asarray(desired_nm, dtype=float).reshape(-1, 2)
    norm = np.linalg.norm(des, axis=1)
    unit = np.divide(des, norm[:, None], out=np.zeros_like(des), where=norm[:, None] > 0)
    return np.einsum("ij,ij->i", ach - prev, unit) / a_nm


def step_reward(prev_achieved_nm, achieved_nm, desired_nm, *, a_nm: float = A_AG111_NM, lost=False,
                threshold_nm: float | None = None, directional_weight: float = 0.0) -> np.ndarray:
    """The reward of one manipulation or of a batch: Eq. 1 (+ weight · r'), :data:`LOST_REWARD` where lost.

    Parameters
    ----------
    prev_achieved_nm, achieved_nm, desired_nm : adatom before, adatom after and target, (2,) or (n, 2), nm
        (for the directional term relative to the episode's start).
    a_nm : lattice constant, nm (the shaping term's scale).
    lost : bool or (n,) bools: the adatom was not found after the manipulation.
    threshold_nm : success radius, nm; default a/√3.
    directional_weight : weight of the alternative reward's term r' (0: the paper's Eq. 1).

    Returns
    -------
    (n,) float64 array (n = 1 for a single transition).
    """
    prev = np.asarray(prev_achieved_nm, dtype=float).reshape(-1, 2)
    ach = np.asarray(achieved_nm, dtype=float).reshape(-1, 2)
    des = np.asarray(desired_nm, dtype=float).reshape(-1, 2)
    err = np.linalg.norm(ach - des, axis=1)
    prev_err = np.linalg.norm(prev - des, axis=1)
    r = reward_eq1(prev_err, err, a_nm, threshold_nm)
    if directional_weight:
        r = r + directional_weight * directional_term(prev, ach, des, a_nm)
    return np.where(np.asarray(lost, dtype=bool), LOST_REWARD, r).astype(np.float64, copy=False)


Info = Mapping[str, Any] | Sequence[Mapping[str, Any]]


def _from_info(info: Info, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(previous achieved goals (n, 2), lost flags (n,)) from one info dict (maybe of arrays) or a list."""
    if isinstance(info, Mapping):
        prev = np.asarray(info["prev_achieved_goal"], dtype=float)
        lost = np.broadcast_to(np.asarray(info.get("adatom_lost", False), dtype=bool).reshape(-1), (n,))
    else:
        prev = np.asarray([i["prev_achieved_goal"] for i in info], dtype=float)
        lost = np.asarray([bool(i.get("adatom_lost", False)) for i in info], dtype=bool)
    return prev.reshape(n, 2), lost


def compute_reward(achieved_goal, desired_goal, info, *, a_nm: float = A_AG111_NM,
                   threshold_nm: float | None = None, directional_weight: float = 0.0):
    """:func:`step_reward` in the goal-env form: a float for one transition, a float64 array for a batch.

    ``info`` is one step's info dict, a list of them, or a dict of arrays; it must hold ``prev_achieved_goal``
    and may hold ``adatom_lost`` (absent: not lost, as in a HER buffer that keeps only the goals).
    """
    ach = np.asarray(achieved_goal, dtype=float)
    n = len(ach.reshape(-1, 2))
    prev, lost = _from_info(info, n)
    r = step_reward(prev, ach, desired_goal, a_nm=a_nm, lost=lost, threshold_nm=threshold_nm,
                    directional_weight=directional_weight)
    return float(r[0]) if ach.ndim == 1 else r
