"""The alternative reward the paper tried and dropped (its Supplementary Fig. S10), as an env variant.

The paper's Eq. 1 depends only on the error ε. It also considered adding a term
r' ∝ (x_adatom,t+1 − x_adatom,t) · x_target that rewards moving the adatom towards the target direction, and
found that an agent trained with it overshoots: the term keeps paying for movement along the target
direction after the adatom has passed the target. :class:`DirectionalRewardEnv` adds that term so the
pipeline's supplement stage can show the effect.
"""

from __future__ import annotations

import math

import numpy as np

from atomlib.env import AtomManipulationEnv, _prev_from_info

__all__ = ["DirectionalRewardEnv", "directional_term"]


def directional_term(prev_nm, achieved_nm, desired_nm, a_nm: float) -> np.ndarray:
    """(x_{t+1} − x_t) · x̂_target / a for batches of (n, 2) positions relative to the episode start.

    The target direction is the unit vector from the episode's start (the origin of the relative frame) to the
    target; a target at the origin contributes 0.
    """
    prev = np.asarray(prev_nm, dtype=float).reshape(-1, 2)
    ach = np.asarray(achieved_nm, dtype=float).reshape(-1, 2)
    des = np.asarray(desired_nm, dtype=float).reshape(-1, 2)
    norm = np.linalg.norm(des, axis=1)
    unit = np.divide(des, norm[:, None], out=np.zeros_like(des), where=norm[:, None] > 0)
    return np.einsum("ij,ij->i", ach - prev, unit) / a_nm


class DirectionalRewardEnv(AtomManipulationEnv):
    """:class:`~atomlib.env.AtomManipulationEnv` with reward Eq. 1 + ``weight`` · r' (see the module docstring).

    Everything else (observations, success, termination, scans) is the base env's; HER relabelling goes
    through :meth:`compute_reward`, so the replayed rewards carry the extra term too.
    """

    def __init__(self, *args, weight: float = 1.0, **kwargs) -> None:
        if not (isinstance(weight, (int, float)) and math.isfinite(weight) and weight >= 0):
            raise ValueError(f"weight must be a finite number >= 0, got {weight!r}")
        super().__init__(*args, **kwargs)
        self.weight = float(weight)

    def compute_reward(self, achieved_goal, desired_goal, info):
        base = super().compute_reward(achieved_goal, desired_goal, info)
        ach = np.asarray(achieved_goal, dtype=float)
        n = len(ach.reshape(-1, 2))
        extra = self.weight * directional_term(_prev_from_info(info, n), ach, desired_goal, self.a_nm)
        return float(base + extra[0]) if ach.ndim == 1 else np.asarray(base + extra, dtype=np.float64)
