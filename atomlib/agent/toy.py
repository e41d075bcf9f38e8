"""A toy goal-conditioned env with the AtomManipulationEnv contract, for fast agent tests (no physics).

The "adatom" moves exactly by the commanded tip end displacement (``action[2:4]`` × 2 nm) plus Gaussian noise;
the other action components are ignored. Observation, goals, reward (the paper's Eq. 1 with a configurable
success radius) and episode end follow :class:`atomlib.env.AtomManipulationEnv`, so a learner that cannot
solve this in a few hundred episodes has a bug.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from atomlib.lattice import A_AG111_NM
from atomlib.rewards import compute_reward

__all__ = ["PointReachEnv"]


class PointReachEnv(gym.Env):
    """Reach a target 0.288–2 nm away by commanding displacements (nm), at most ``max_steps`` times.

    Parameters
    ----------
    threshold_nm : success radius, nm.
    noise_nm : standard deviation of the displacement noise, nm.
    max_steps : manipulations per episode.
    """

    metadata = {"render_modes": []}  # noqa: RUF012 - gymnasium's convention

    def __init__(self, threshold_nm: float = 0.3, noise_nm: float = 0.01, max_steps: int = 5) -> None:
        super().__init__()
        self.threshold_nm = float(threshold_nm)
        self.noise_nm = float(noise_nm)
        self.max_steps = int(max_steps)
        self.a_nm = A_AG111_NM
        box = spaces.Box(-15.0, 15.0, shape=(2,), dtype=np.float64)
        self.observation_space = spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        self.action_space = spaces.Box(-1.0, 1.0, shape=(6,), dtype=np.float32)
        self._pos = np.zeros(2)
        self._goal = np.zeros(2)
        self._t = 0

    def _obs(self):
        return {"observation": self._pos.copy(), "achieved_goal": self._pos.copy(), "desired_goal": self._goal.copy()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._pos = np.zeros(2)
        d = self.np_random.uniform(self.a_nm, 2.0)
        th = self.np_random.uniform(0, 2 * math.pi)
        self._goal = d * np.array([math.cos(th), math.sin(th)])
        self._t = 0
        return self._obs(), {"error_nm": float(np.linalg.norm(self._goal)), "target_nm": self._goal.copy(),
                             "adatom_nm": self._pos.copy()}

    def step(self, action):
        a = np.asarray(action, dtype=float)
        if a.shape != (6,) or np.any(np.abs(a) > 1 + 1e-6):
            raise ValueError(f"action must be in [-1, 1]^6, got {a}")
        prev = self._pos.copy()
        self._pos = self._pos + 2.0 * a[2:4] + self.np_random.normal(0, self.noise_nm, 2)
        self._t += 1
        err = float(np.linalg.norm(self._pos - self._goal))
        ok = err < self.threshold_nm
        r = self.compute_reward(self._pos, self._goal, {"prev_achieved_goal": prev})
        info = {"prev_achieved_goal": prev, "error_nm": err, "is_success": ok, "target_nm": self._goal.copy(),
                "adatom_nm": self._pos.copy(), "tip_start_nm": prev, "tip_end_nm": prev + 2.0 * a[2:4],
                "bias_mV": 10.0, "conductance_uA_per_V": 5.0, "scanned": True, "scans": 1}
        return self._obs(), r, ok, (not ok) and self._t >= self.max_steps, info

    def compute_reward(self, achieved_goal, desired_goal, info):
        """Eq. 1 at this env's success radius, batched (:func:`atomlib.rewards.compute_reward`)."""
        return compute_reward(achieved_goal, desired_goal, info, a_nm=self.a_nm,
                              threshold_nm=self.threshold_nm)
