"""What a live view shows, from a run's events: the logic of :class:`~atomlib.live.view.LiveView`, no widgets.

:class:`LiveModel` is a :data:`~atomlib.events.RunObserver`: hand it to a training run, an evaluation or a build
(``observer=model``) and it keeps the latest scan with the adatoms found in it, the current target, the planned
path of a build, the last manipulation's tip path and current trace, the episodes' outcomes (rolling success,
error and scans per manipulation), the run's status and the command mode. It is called on the run's thread
and read on others: every change happens under one lock, and :meth:`LiveModel.snapshot` hands out a
consistent copy.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from atomlib.agent.train import rolling_metrics
from atomlib.events import (
    EpisodeEnded,
    ManipulationDone,
    PlanUpdated,
    RunEnded,
    RunEvent,
    ScanTaken,
    TargetSet,
)
from atomlib.instrument import Manipulation, Scan

__all__ = ["MODES", "STATUSES", "LiveModel", "LiveState"]

MODES = ("DRY-RUN", "ARMED", "SIMULATOR")
"""Where a run's commands go (:func:`atomlib.backends.command_mode`)."""
STATUSES = ("idle", "running", "stopped", "finished", "failed")
"""A live view's run: none yet, one going, ended by Stop, ended by itself, ended by an error."""


@dataclass(frozen=True)
class LiveState:
    """One consistent view of a :class:`LiveModel` (arrays are the run's own: read, do not change)."""

    version: int = 0
    """Increases with every change."""
    figure_version: int = 0
    """Increases with every change of what the figure draws (scans, target, plan, manipulation, episodes)."""
    frames: int = 0
    """Scans seen so far."""
    scan: Scan | None = None
    adatoms_nm: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    target_nm: np.ndarray | None = None
    adatom_nm: np.ndarray | None = None
    plan_path_nm: np.ndarray | None = None
    """The planned move of a build, instrument frame (the plan's surface frame + drift), nm."""
    sites_nm: np.ndarray | None = None
    """A build's design sites, instrument frame, nm."""
    manipulation: Manipulation | None = None
    manipulations: int = 0
    """Manipulations seen so far."""
    episodes: int = 0
    success: tuple[bool, ...] = ()
    error_nm: tuple[float, ...] = ()
    scans_per_manipulation: tuple[float, ...] = ()
    """Per episode: its scans (reset included) over its manipulations."""
    rolling_success: tuple[float, ...] = ()
    rolling_error_nm: tuple[float, ...] = ()
    """Mean error of the successful episodes of the window, nm (NaN where none succeeded)."""
    rolling_scans_per_manipulation: tuple[float, ...] = ()
    mode: str = ""
    status: str = "idle"
    what: str = ""
    """The last loop that ended: ``train``, ``evaluate`` or ``build``."""
    result: dict[str, Any] | None = None
    """The summary of the last loop that ended."""
    ended: str = ""
    """How the last loop ended: ``finished`` or ``stopped`` ("" before any ended)."""
    error: str = ""


class LiveModel:
    """Consumes :mod:`atomlib.events` and holds what a live view shows.

    Parameters
    ----------
    window : episodes in the rolling success, error and scans per manipulation.
    mode : the initial command mode, one of :data:`MODES` ("" for none yet).
    on_change : called (without the lock) after every change, e.g. to wake a renderer.
    """

    def __init__(self, window: int = 20, mode: str = "", on_change: Callable[[], None] | None = None) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window must be a positive integer (episodes), got {window!r}")
        self.window = window
        self._lock = threading.Lock()
        self._state = LiveState()
        self.on_change = on_change
        if mode:
            self.set_mode(mode)

    # -- events ---------------------------------------------------------------------------------------------
    def __call__(self, event: RunEvent) -> None:
        """Take one event of a run (the observer protocol)."""
        if isinstance(event, ScanTaken):
            adatoms = np.asarray(event.adatoms_nm, float).reshape(-1, 2)
            self._update(True, lambda s: {"frames": s.frames + 1, "scan": event.scan, "adatoms_nm": adatoms})
        elif isinstance(event, TargetSet):
            target = np.asarray(event.target_nm, float)
            adatom = None if event.adatom_nm is None else np.asarray(event.adatom_nm, float)
            self._update(True, lambda s: {"target_nm": target, "adatom_nm": adatom})
        elif isinstance(event, ManipulationDone):
            self._update(True, lambda s: {"manipulation": event.manipulation, "manipulations": s.manipulations + 1})
        elif isinstance(event, PlanUpdated):
            drift = np.asarray(event.drift_nm, float)
            path = np.asarray(event.path_nm, float) + drift
            sites = np.asarray(event.sites_nm, float).reshape(-1, 2) + drift
            self._update(True, lambda s: {"plan_path_nm": path, "sites_nm": sites})
        elif isinstance(event, EpisodeEnded):
            self._update(True, lambda s: self._episode(s, event))
        elif isinstance(event, RunEnded):
            self._update(False, lambda s: {"what": event.what, "result": event.detail, "ended": event.status})
        else:
            raise TypeError(f"not an atomlib.events event: {type(event).__name__}")

    def _episode(self, s: LiveState, e: EpisodeEnded) -> dict[str, Any]:
        success = (*s.success, bool(e.success))
        error = (*s.error_nm, float(e.error_nm))
        spm = (*s.scans_per_manipulation, e.scans / e.manipulations if e.manipulations else math.nan)
        rate, err = rolling_metrics(success, error, self.window)
        return {"episodes": s.episodes + 1, "success": success, "error_nm": error, "scans_per_manipulation": spm,
                "rolling_success": (*s.rolling_success, float(rate[-1])),
                "rolling_error_nm": (*s.rolling_error_nm, float(err[-1])),
                "rolling_scans_per_manipulation": (*s.rolling_scans_per_manipulation,
                                                   _nanmean(spm[max(0, len(spm) - self.window):]))}

    # -- the view's side --------------------------------------------------------------------------------------
    def set_mode(self, mode: str) -> None:
        """Set the command mode (one of :data:`MODES`); only an explicit arm step should call this."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        self._update(False, lambda s: {"mode": mode})

    def set_status(self, status: str, error: str = "") -> None:
        """Set the run's status (one of :data:`STATUSES`) and, for ``failed``, the error."""
        if status not in STATUSES:
            raise ValueError(f"status must be one of {', '.join(STATUSES)}, got {status!r}")
        self._update(False, lambda s: {"status": status, "error": error})

    def begin_run(self) -> None:
        """A new run starts: status ``running``, its episodes counted afresh; the frames go on counting and the
        last scan, target, plan and manipulation stay until the new run's events replace them."""
        fresh = LiveState()
        restart = ("episodes", "success", "error_nm", "scans_per_manipulation", "rolling_success", "rolling_error_nm",
                "rolling_scans_per_manipulation")
        self._update(True, lambda s: {"status": "running", "error": "", "ended": "", "result": None, "what": "",
                                      **{k: getattr(fresh, k) for k in restart}})

    def snapshot(self) -> LiveState:
        """A consistent copy of everything shown."""
        with self._lock:
            return self._state

    def _update(self, figure: bool, changes: Callable[[LiveState], dict[str, Any]]) -> None:
        """Apply ``changes(state)`` (computed under the lock, so concurrent updates never lose one)."""
        with self._lock:
            s = self._state
            self._state = replace(s, version=s.version + 1, figure_version=s.figure_version + int(figure),
                                  **changes(s))
        if self.on_change is not None:
            self.on_change()


def _nanmean(values: tuple[float, ...]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else math.nan
