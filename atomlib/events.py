"""What a run tells its observers, and how it is asked to stop: the seam between the loops and a live view.

The env (:class:`~atomlib.env.AtomManipulationEnv`), the training loop (:class:`~atomlib.agent.train.Trainer`),
:func:`~atomlib.policies.evaluate_policy` and the :class:`~atomlib.planning.builder.Builder` call their
observers with the events below, in the order things happen, on the thread that runs them. An observer is any
callable ``observer(event) -> None``; it only reads (the arrays it gets are the run's own: copy what you keep)
and must be quick, since the run waits for it. No observer, no cost: the loops draw no random number and
change no value for an observer, so a run's numbers are the same with or without one.

=================== =================================================================================
event               when, and what it carries
=================== =================================================================================
:class:`ScanTaken`  after every scan: the :class:`~atomlib.instrument.Scan` (forward and backward) and
                    the adatoms the run located in it (nm, instrument frame; may be empty)
:class:`TargetSet`  when a new target is set (an env reset, a build's next segment): target and adatom
:class:`ManipulationDone` after every lateral manipulation: the
                    :class:`~atomlib.instrument.Manipulation` (tip path, current trace)
:class:`EpisodeEnded` after every episode of a training run or an evaluation: index, success, error,
                    manipulations and scans
:class:`PlanUpdated` when a build has planned its next move: the path, the design's sites, the adatoms
:class:`RunEnded`   when a loop ends: ``"finished"`` (all done) or ``"stopped"`` (a :class:`StopToken`)
=================== =================================================================================

A :class:`StopToken` is checked between manipulations (never during one): the loop ends after the
manipulation in flight, leaving its log and checkpoint consistent so that a resume continues the run.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from atomlib.instrument import Manipulation, Scan

__all__ = [
    "EpisodeEnded",
    "ManipulationDone",
    "PlanUpdated",
    "RunEnded",
    "RunEvent",
    "RunObserver",
    "ScanTaken",
    "StopToken",
    "TargetSet",
    "attached",
    "check_stop",
    "emit",
    "observers_of",
]


@dataclass(frozen=True)
class ScanTaken:
    """A scan the run took, with the adatoms it located in it."""

    scan: Scan
    adatoms_nm: np.ndarray
    """(n, 2) positions located in the scan, nm (instrument frame); (0, 2) when none was found."""
    source: str = ""
    """Who scanned: ``"env"`` or ``"build"``."""


@dataclass(frozen=True)
class TargetSet:
    """A new target for the adatom."""

    target_nm: np.ndarray
    """(2,) target position, nm (instrument frame)."""
    adatom_nm: np.ndarray | None = None
    """(2,) where the adatom to move was seen, nm; None where unknown."""


@dataclass(frozen=True)
class ManipulationDone:
    """A lateral manipulation the run did: its record holds the tip path and the current trace."""

    manipulation: Manipulation
    step: int = 0
    """The manipulation's index in its episode (env) or in the build."""


@dataclass(frozen=True)
class EpisodeEnded:
    """One episode of a training run or an evaluation ended."""

    episode: int
    success: bool
    error_nm: float
    """Distance from the adatom to the target at the end, nm (NaN where unknown)."""
    manipulations: int
    scans: int
    """Scans of the episode, its reset's included."""


@dataclass(frozen=True)
class PlanUpdated:
    """A build planned its next move."""

    path_nm: np.ndarray
    """(k, 2) waypoints of the move from the adatom to its goal, nm (the builder's surface frame)."""
    sites_nm: np.ndarray
    """(m, 2) the design's sites, nm (surface frame)."""
    atoms_nm: np.ndarray
    """(n, 2) the adatoms the builder knows, nm (surface frame)."""
    drift_nm: np.ndarray
    """(2,) instrument = surface + drift, nm: add it to draw the plan over a scan."""
    kind: str = "site"
    """``"site"`` (to a site of the design) or ``"park"`` (a spare adatom out of the way)."""


@dataclass(frozen=True)
class RunEnded:
    """A loop (training, evaluation, build) ended."""

    status: str
    """``"finished"`` or ``"stopped"``."""
    what: str = ""
    """``"train"``, ``"evaluate"`` or ``"build"``."""
    detail: dict[str, Any] | None = None


RunEvent = ScanTaken | TargetSet | ManipulationDone | EpisodeEnded | PlanUpdated | RunEnded
RunObserver = Callable[[RunEvent], None]
"""Called with every event of a run, on the run's thread."""


def observers_of(observer: RunObserver | Iterable[RunObserver] | None) -> tuple[RunObserver, ...]:
    """One observer, several or None as a tuple; TypeError naming the value for anything not callable."""
    if observer is None:
        return ()
    obs = (observer,) if callable(observer) else tuple(observer)
    for o in obs:
        if not callable(o):
            raise TypeError(f"an observer must be a callable observer(event), got {o!r}")
    return obs


def emit(observers: tuple[RunObserver, ...], event: RunEvent) -> None:
    """Hand ``event`` to every observer, in order."""
    for o in observers:
        o(event)


class StopToken:
    """Asks a run to end after the manipulation in flight; thread-safe (a button may press it from another thread).

    Examples
    --------
    >>> stop = StopToken()
    >>> stop.requested
    False
    >>> stop.request(); stop.requested
    True
    """

    def __init__(self) -> None:
        self._event = threading.Event()

    def request(self) -> None:
        """Ask the run to stop (idempotent)."""
        self._event.set()

    @property
    def requested(self) -> bool:
        """Whether a stop was asked for."""
        return self._event.is_set()

    def __repr__(self) -> str:
        return f"StopToken(requested={self.requested})"


def check_stop(stop: StopToken | None) -> StopToken | None:
    """``stop`` if it is a StopToken or None; TypeError naming the value otherwise (at a loop's boundary)."""
    if stop is not None and not isinstance(stop, StopToken):
        raise TypeError(f"stop must be an atomlib.events.StopToken or None, got {type(stop).__name__}")
    return stop


@contextmanager
def attached(target: Any, observers: tuple[RunObserver, ...]) -> Iterator[None]:
    """Add ``observers`` to ``target.observers`` (an env's) for the block, then put back what was there."""
    if not observers:
        yield
        return
    before = tuple(getattr(target, "observers", ()))
    target.observers = before + tuple(o for o in observers if o not in before)
    try:
        yield
    finally:
        target.observers = before
