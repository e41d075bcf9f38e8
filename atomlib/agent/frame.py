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

With a landing model (:meth:`AlignedFrame.set_geometry`: the piezo scale k and the adatom's lag ℓ, fitted online
from the agent's own manipulations), the tip-end offset is instead from the tip end that, by the model, lands the
adatom on the target from the tip start s the actor chose: s + k(|w| + ℓ)·ŵ with w = target − s (the simulator's
path ends at s + (end − s)/k and the adatom stops ℓ short of it). The shift from the target to that end depends on
the (clipped) start only and is the model's, not the actor's: no gradient flows through it, so to_frame ∘ to_env is
still the identity inside the box and :meth:`AlignedFrame.backward` is unchanged.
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
        self.geometry: tuple[float, float] | None = None
        self.start_range_nm: float | None = None

    def set_geometry(self, piezo_scale: float | None, lag_nm: float = 0.0, start_range_nm: float | None = None) -> None:
        """Use the landing model (piezo scale k, lag ℓ nm; the env's tip-start range, action ±1 = ±this many nm) for
        the tip-end offset; ``piezo_scale`` None goes back to the offset from the target."""
        if piezo_scale is None:
            self.geometry = None
            return
        if not (np.isfinite(piezo_scale) and piezo_scale > 0 and np.isfinite(lag_nm)):
            raise ValueError(f"the landing model needs a finite piezo scale > 0 and a finite lag, got "
                             f"{piezo_scale!r}, {lag_nm!r}")
        if start_range_nm is None or not (np.isfinite(start_range_nm) and start_range_nm > 0):
            raise ValueError(f"the landing model needs the env's tip-start range (nm > 0), got {start_range_nm!r}")
        self.geometry, self.start_range_nm = (float(piezo_scale), float(lag_nm)), float(start_range_nm)

    def end_shift(self, start, target):
        """The landing model's tip end minus the target, in action units (..., 2), for the normalised tip start and
        target (target / end_range) (..., 2), by the model set with :meth:`set_geometry`; zero where the start is
        on the target (no direction)."""
        k, lag = self.geometry
        torch_in = not isinstance(start, np.ndarray)
        if torch_in:
            start, target = start.detach().numpy(), target.detach().numpy()
        s = start.astype(np.float64) * self.start_range_nm
        d = target.astype(np.float64) * self.end_range_nm
        w = d - s
        n = np.linalg.norm(w, axis=-1, keepdims=True)
        ok = n > 1e-3
        u = np.where(ok, w / np.where(ok, n, 1.0), 0.0)
        shift = np.where(ok, (s + k * (n + lag) * u - d) / self.end_range_nm, 0.0).astype(np.float32)
        return torch.from_numpy(shift) if torch_in else shift

    def _with_shift(self, a, off, start, sign: float):
        """``a`` with the landing model's end shift (times ``sign``) added to the tip end (components 2, 3)."""
        if self.geometry is None:
            return a
        shift = self.end_shift(start, off[..., 2:4]) * sign
        pad = [a[..., :2], a[..., 2:4] + shift, a[..., 4:]]
        return np.concatenate(pad, -1) if isinstance(a, np.ndarray) else torch.cat(pad, -1)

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
        if self.geometry is not None:  # the end offset from the model's end for the start as the env clips it
            start = np.clip(raw[..., :2], -1.0, 1.0) if isinstance(raw, np.ndarray) else raw[..., :2].clamp(-1.0, 1.0)
            raw = self._with_shift(raw, off, start, 1.0)
        return (np.clip(raw, -1.0, 1.0) if isinstance(t, np.ndarray) else raw.clamp(-1.0, 1.0)), raw

    def to_frame(self, a, off, rot):
        """Frame coordinates M⁻¹(a − offset) of env actions a: what the critic sees."""
        return self.rotate(self._with_shift(a - off, off, a[..., :2], -1.0), rot, inverse=True) / self._k(a)

    def backward(self, g: torch.Tensor, rot: torch.Tensor, in_box: torch.Tensor) -> torch.Tensor:
        """dL/dt from dL/d(critic's action) ``g`` through to_frame(to_env(t)) = M⁻¹(clip(off + M t) − off):
        Mᵀ(in_box ⊙ M⁻ᵀ g), with ``in_box`` 1 where offset + M t was inside [−1, 1] (M's 2×2 blocks are k·R)."""
        k = torch.from_numpy(self.scale)
        return self.rotate(self.rotate(g / k, rot) * in_box, rot, inverse=True) * k
