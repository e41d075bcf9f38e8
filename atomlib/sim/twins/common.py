"""What the simulator's twins share: the simulated microscope behind them, and float tidying."""

from __future__ import annotations

from typing import Any

from atomlib.sim.microscope import SimulatedMicroscope

__all__ = ["simulator", "tidy"]


def simulator(
    sim: SimulatedMicroscope | None, species: Any, tip: Any, seed: int | None
) -> SimulatedMicroscope:
    """``sim``, or a new SimulatedMicroscope of ``species``/``tip``/``seed`` when ``sim`` is None."""
    if sim is not None:
        return sim
    return SimulatedMicroscope(species=species, tip=tip, seed=seed)


def tidy(x: float, digits: int = 12) -> float:
    """``x`` to ``digits`` significant digits: undoes float noise of unit conversions (6.000000000000001)."""
    return float(f"{x:.{digits}g}")
