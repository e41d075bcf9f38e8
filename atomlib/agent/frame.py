"""The agent's aligned action frame: the actor's tanh outputs as offsets in the frame of the target.

The tip end of a lateral manipulation lies near the target, so the actor gives it as an offset from the target
(within ±``end_residual_nm``) instead of the whole ±``end_range_nm`` map of the env, and explores where
manipulations can succeed; tip start and tip-end offset are along and across the adatom → target direction, so the
correction it learns (lag, piezo scale) is the same for every direction (the task's rotation symmetry, broken only
by the lattice, which the state still shows).

For frame coordinates t in [−1, 1]^A the env action is clip(offset + M t), a per-state affine map: M is
block-diagonal, k·R for the tip start (components 0, 1), (end_residual / end_range)·R for the tip-end offset
(2, 3) and k for the rest (k = 1 + ``margin``); R = [[c, −s], [s, c]] turns (along, across) into (x, y); the
offset puts the tip end on the target and everything else mid-range. Every function takes numpy arrays or torch
tensors.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["AlignedFrame"]


class AlignedFrame:
    """The aligned frame of an env whose action has the tip end at components 2, 3.

    Parameters
    ----------
    action_dim : components of the env's action (≥ 4).
    margin : the actor's range for tip start, bias and conductance is the env's widened by this fraction (then
        clipped to the box), so that the policy can sit exactly on a limit.
    end_residual_nm : half-range of the tip end's offset from the target, nm.
    end_range_nm : the env's tip-end range (action ±1 = ±this many nm).
    """

    def __init__(self, action_dim: int, margin: float, end_residual_nm: float, end_range_nm: float) -> None:
        if action_dim < 4:
            raise ValueError(f"the aligned action frame needs the tip end at action indices 2, 3, got action_dim "
                             f"{action_dim}")
        if not (np.isfinite(end_range_nm) and end_range_nm > 0):
            raise ValueError(f"end_range_nm must be a finite number > 0 (nm), got {end_range_nm!r}")
        self.end_range_nm = float(end_range_nm)
        # the per-component scale k of M: 1 + margin, except the tip-end offset's end_residual / end_range
        self.scale = np.ones(action_dim, np.float32)
        self.scale[:] = 1.0 + margin
        self.scale[2:4] = end_residual_nm / end_range_nm

    def at(self, observation: np.ndarray, desired_goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The map of states (observation, goal): (offset (..., A), rotation (..., 2) = R's first column (c, s))."""
        o, g = np.asarray(observation, np.float32), np.asarray(desired_goal, np.float32)
        d = g - o
        off = np.zeros((*d.shape[:-1], len(self.scale)), np.float32)
        off[..., 2:4] = d / np.float32(self.end_range_nm)
        rot = np.zeros(d.shape, np.float32)
        rot[..., 0] = 1.0
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        ok = n[..., 0] > 1e-6  # a goal on the adatom has no direction: keep x, y
        rot[ok] = d[ok] / n[ok]
        return off, rot

    @staticmethod
    def rotate(v, rot, inverse: bool = False):
        """R (or Rᵀ) applied to the tip start (components 0, 1) and the tip-end offset (2, 3) of v (..., A), the
        rest passed through."""
        c, s_ = rot[..., 0:1], rot[..., 1:2]
        if inverse:
            s_ = -s_
        parts = []
        for i in (0, 2):
            x, y = v[..., i:i + 1], v[..., i + 1:i + 2]
            parts += [c * x - s_ * y, s_ * x + c * y]
        parts.append(v[..., 4:])
        return np.concatenate(parts, -1) if isinstance(v, np.ndarray) else torch.cat(parts, -1)

    def _k(self, like):
        return self.scale if isinstance(like, np.ndarray) else torch.from_numpy(self.scale)

    def to_env(self, t, off, rot):
        """Env action clip(offset + M t) and the pre-clip value, for frame coordinates t."""
        raw = off + self.rotate(t * self._k(t), rot)
        return (np.clip(raw, -1.0, 1.0) if isinstance(t, np.ndarray) else raw.clamp(-1.0, 1.0)), raw

    def to_frame(self, a, off, rot):
        """Frame coordinates M⁻¹(a − offset) of env actions a: what the critic sees."""
        return self.rotate(a - off, rot, inverse=True) / self._k(a)

    def backward(self, g: torch.Tensor, rot: torch.Tensor, in_box: torch.Tensor) -> torch.Tensor:
        """dL/dt from dL/d(critic's action) ``g`` through to_frame(to_env(t)) = M⁻¹(clip(off + M t) − off):
        Mᵀ(in_box ⊙ M⁻ᵀ g), with ``in_box`` 1 where offset + M t was inside [−1, 1] (M's 2×2 blocks are k·R)."""
        k = torch.from_numpy(self.scale)
        return self.rotate(self.rotate(g / k, rot) * in_box, rot, inverse=True) * k
