"""Where to aim a move so that the adatom lands on its target: the policy's landing offset, learned in the build.

A policy that is precise on average can still land its adatom off the target in a systematic way for some
moves: an agent trained like the train stage's (tip1 then tip2, fast mode) and sent 1.4–2 nm on tip2 lands its
adatom ~0.18 nm (one hollow) to the left of the move and ~0.07 nm beyond it, where its moves under 1.4 nm land
on target (the moves that no excitation disturbed, three kagome builds). Each such miss costs a correction; in
20 builds aiming against it saved 3.5 of 76 manipulations (benchmarks/RESULTS.md). The builder may not change the policy's action, but it chooses the target it hands to
the policy: :class:`AimModel` learns, from the build's own manipulations (the commanded target, and where the
scan after the move found the adatom), the landing offset in the frame of the move as a function of the move's
length, and :meth:`AimModel.aim` shifts the target by its opposite.

The offset of a move of length d is the median (robust to the random hops of a failed or excited move) of the
offsets of the moves already done whose length is within ``window_nm`` of d, shrunk towards 0 by n/(n + ``shrink``),
and none is applied below ``min_samples`` such moves or where it is smaller than ``min_offset_nm`` (an adatom
lands on a lattice site: a shift of a fraction of the hollow spacing changes nothing but the noise).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

__all__ = ["AimModel"]


def _frame(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = float(np.hypot(*v))
    u = v / d if d > 1e-9 else np.array([1.0, 0.0])
    return u, np.array([-u[1], u[0]])


class AimModel:
    """The policy's landing offset (along and across the commanded move, nm) against the move's length.

    Parameters
    ----------
    window_nm : moves whose length is within this of a new move's inform its offset, nm.
    min_samples : fewest such moves before an offset is applied.
    shrink : the median is shrunk by n / (n + shrink) (few samples: a smaller correction).
    min_offset_nm : offsets shorter than this are not applied, nm.
    max_residual_nm : a landing farther than this from where it was aimed (a broken chain, an adatom lost or
        bumped) is not the policy's offset and is left out, nm.
    """

    def __init__(self, window_nm: float = 0.3, min_samples: int = 3, shrink: float = 1.0,
                 min_offset_nm: float = 0.05, max_residual_nm: float = 0.45) -> None:
        if not (window_nm > 0 and min_samples >= 1 and shrink >= 0 and min_offset_nm >= 0 and max_residual_nm > 0):
            raise ValueError("AimModel: window_nm and max_residual_nm must be > 0, min_samples >= 1, shrink and "
                             f"min_offset_nm >= 0; got {window_nm!r}, {min_samples!r}, {shrink!r}, "
                             f"{min_offset_nm!r}, {max_residual_nm!r}")
        self.window_nm, self.min_samples, self.shrink = float(window_nm), int(min_samples), float(shrink)
        self.min_offset_nm, self.max_residual_nm = float(min_offset_nm), float(max_residual_nm)
        self.length_nm: list[float] = []
        self.offset_nm: list[np.ndarray] = []  # (along, across) the commanded move

    def add(self, atom_nm, aim_nm, landed_nm) -> bool:
        """Record one manipulation: the adatom before it, the target handed to the policy, where it landed (any
        one frame, nm). Returns whether it was kept (a landing not found, or too far off, is not)."""
        x, a, y = (np.asarray(p, float).reshape(2) for p in (atom_nm, aim_nm, landed_nm))
        r = y - a
        if not np.all(np.isfinite(r)) or float(np.hypot(*r)) > self.max_residual_nm:
            return False
        v = a - x
        u, w = _frame(v)
        self.length_nm.append(float(np.hypot(*v)))
        self.offset_nm.append(np.array([r @ u, r @ w]))
        return True

    @classmethod
    def from_moves(cls, moves: Iterable[Mapping[str, Any]], **kw: Any) -> AimModel:
        """The model learned from a build's move records (``atom_before_nm``, ``aim_nm`` or else ``target_nm``,
        ``atom_after_nm``), e.g. after a resume."""
        m = cls(**kw)
        for rec in moves:
            if rec.get("lost"):
                continue
            m.add(rec["atom_before_nm"], rec.get("aim_nm", rec["target_nm"]), rec["atom_after_nm"])
        return m

    def offset(self, length_nm: float) -> np.ndarray:
        """The expected landing offset (along, across) of a move of ``length_nm``; zeros when not known."""
        if not self.length_nm:
            return np.zeros(2)
        L = np.asarray(self.length_nm)
        near = np.abs(L - float(length_nm)) <= self.window_nm
        n = int(near.sum())
        if n < self.min_samples:
            return np.zeros(2)
        off = np.median(np.asarray(self.offset_nm)[near], axis=0) * n / (n + self.shrink)
        return off if float(np.hypot(*off)) >= self.min_offset_nm else np.zeros(2)

    def aim(self, atom_nm, target_nm) -> np.ndarray:
        """The point to hand to the policy so that the adatom at ``atom_nm`` lands at ``target_nm`` (nm)."""
        x, t = np.asarray(atom_nm, float).reshape(2), np.asarray(target_nm, float).reshape(2)
        v = t - x
        off = self.offset(float(np.hypot(*v)))
        if not off.any():
            return t.copy()
        u, w = _frame(v)
        return t - off[0] * u - off[1] * w
