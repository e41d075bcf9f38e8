"""The builder's records: its configuration, its plan and progress on disk (resumable), its result.

``build_state.json`` (:class:`BuildState`, version 1) is rewritten after every manipulation next to the episode
log; a build resumes from the two. Move records stay plain dicts (surface frame, nm): they are written to that
file and read by the figures as they are.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Self

import numpy as np

from atomlib.data.store import write_json
from atomlib.planning.designs import Design
from atomlib.planning.paths import PlannedPath
from atomlib.planning.registry import RegistryEstimate
from atomlib.vision import BlobReference

__all__ = ["BuildConfig", "BuildResult", "BuildState", "PlannedMove", "PlanningClock"]


@dataclass(frozen=True)
class BuildConfig:
    """How the builder plans and moves. Lengths in nm."""

    max_segment_nm: float = 2.0
    """Longest single move handed to the policy (the agent's training range), nm."""
    safety_radius_nm: float = 0.6
    """Planned paths keep this far from other adatoms: a (dimer) + a/√3 (side jump) + zig-zag and vision, nm."""
    clearance_nm: float = 0.55
    """Each straight move keeps at least this far from other adatoms (chords may cut the planned path's corners), nm."""
    planner: str = "exact"
    """``exact`` (any-angle shortest path among discs, default) or ``rrt`` (the paper's)."""
    cost: str = "manipulations"
    """Assignment cost: ``manipulations`` (⌈d/max_segment⌉ + distance tie-break) or ``distance`` (the paper's)."""
    registry: str = "lattice"
    """``lattice``: estimate the lattice and place the design commensurately (every site an adsorption site);
    ``snap``: place the design freely and snap each site to its nearest adsorption site; ``none``: no registry
    (the paper's: sites anywhere, success within a/√3)."""
    align: bool = True
    """Search the design's placement (translation, and the lattice's 60° rotations) to minimise manipulations;
    False: keep the nominal placement (the paper's)."""
    search_nm: float = 2.5
    """Placement search range around the nominal centre, ± nm."""
    keep_clear_nm: float = 1.0
    """Spare adatoms closer than this to the design's footprint (the convex hull of its sites,
    :mod:`atomlib.planning.footprint`) are moved out of the way: 1 nm leaves the structure clean, nm."""
    max_manipulations: int | None = None
    """Budget; default 3 × the number of sites. The build stops (partial) when it is spent."""
    pixel_nm: float = 7.0 / 128
    """Scan pixel pitch, nm (the paper's 7 nm / 128 px)."""
    max_pixels: int = 1024
    """Largest scan frame in pixels; larger areas are tiled."""
    local_scan_nm: float = 8.0
    """Edge of the scan taken after each manipulation (centred on the move), nm."""
    survey_margin_nm: float = 2.7
    """The survey covers the design's box enlarged by this, nm (deposit box + 2 nm, plus the edge margin)."""
    edge_margin_nm: float = 0.7
    """Detections closer than this to a frame edge are ignored (bumps cut by the edge fit badly), nm."""
    scan_bias_mV: float | None = None
    """Imaging bias, mV; default the microscope species' (500 mV)."""
    rrt_seed: int = 0
    """Seed of the RRT planner (each planning call derives its own stream from it)."""
    max_stuck: int = 3
    """Give up (partial build) after this many consecutive iterations without a plannable move."""
    max_attempts_per_site: int = 8
    """Final moves onto one site before the builder leaves it as it is (e.g. a site that no adsorption site lies
    within the tolerance of, without a registry) instead of spending the budget on it."""

    aim_correction: bool = True
    """Hand the policy a target shifted against the landing offset it has shown in this build (the offset of its
    moves of about the same length, along and across the move, :class:`~atomlib.planning.aim.AimModel`); False:
    the target itself."""

    def __post_init__(self) -> None:
        if not isinstance(self.aim_correction, bool):
            raise TypeError(f"BuildConfig.aim_correction must be True or False, got {self.aim_correction!r}")
        for name in ("max_segment_nm", "safety_radius_nm", "clearance_nm", "search_nm", "keep_clear_nm", "pixel_nm",
                     "local_scan_nm", "survey_margin_nm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"BuildConfig.{name} must be a finite number > 0, got {v!r}")
        if self.clearance_nm > self.safety_radius_nm:
            raise ValueError(f"BuildConfig.clearance_nm ({self.clearance_nm}) must not exceed safety_radius_nm "
                             f"({self.safety_radius_nm})")
        if self.planner not in ("exact", "rrt"):
            raise ValueError(f"BuildConfig.planner must be 'exact' or 'rrt', got {self.planner!r}")
        if self.cost not in ("manipulations", "distance"):
            raise ValueError(f"BuildConfig.cost must be 'manipulations' or 'distance', got {self.cost!r}")
        if self.registry not in ("lattice", "snap", "none"):
            raise ValueError(f"BuildConfig.registry must be 'lattice', 'snap' or 'none', got {self.registry!r}")
        if self.max_manipulations is not None and int(self.max_manipulations) < 1:
            raise ValueError(f"BuildConfig.max_manipulations must be >= 1, got {self.max_manipulations!r}")


@dataclass
class BuildResult:
    """What a build did: the JSON summary plus the data the figures need (``fig3c_build``, ``fig_s9_units``)."""

    summary: dict[str, Any]
    """The JSON summary (see :meth:`Builder.summary`)."""
    before_scans: list = field(default_factory=list)
    """Survey scans before the first manipulation (empty after a resume)."""
    after_scans: list = field(default_factory=list)
    """Survey scans after the build."""
    moves: list[dict[str, Any]] = field(default_factory=list)
    """One record per manipulation (surface frame, nm)."""
    sites_nm: np.ndarray | None = None
    """Design sites in the surface frame (the instrument frame at the first survey), nm."""
    drift_nm: np.ndarray | None = None
    """Drift at the end: instrument = surface + drift, nm."""
    design: Design | None = None
    """The design built."""


class PlanningClock:
    """Adds up planning time two ways: CPU time of this thread (what planning costs, whatever else the machine
    runs) and wall-clock time."""

    def __init__(self, cpu_s: float = 0.0, wall_s: float = 0.0) -> None:
        self.cpu_s, self.wall_s = cpu_s, wall_s

    def __enter__(self) -> Self:
        self._c, self._w = time.thread_time(), time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        self.cpu_s += time.thread_time() - self._c
        self.wall_s += time.perf_counter() - self._w


@dataclass(frozen=True)
class PlannedMove:
    """The next move the builder chose (not yet done): a whole planned path, of which one segment is moved."""

    atom: int
    """Index of the adatom in the builder's list."""
    goal: np.ndarray
    """Where it goes (a design site, or a parking spot), surface frame, nm."""
    path: PlannedPath
    """The planned path around the other adatoms."""
    kind: str
    """``site`` (onto a design site) or ``park`` (a spare adatom out of the structure's keep-clear zone)."""
    site: int
    """The design site's index (−1 for parking)."""


@dataclass
class BuildState:
    """Everything a restart needs besides the episode log: the plan and the progress (``build_state.json``).

    Arrays are in the surface frame, nm; the JSON keys are the field names, in this order.
    """

    FILE: ClassVar[str] = "build_state.json"

    design: str
    center_nm: list[float]
    config: dict[str, Any]
    """The :class:`BuildConfig` as a dict."""
    sites_nm: np.ndarray
    ideal_sites_nm: np.ndarray
    atoms_nm: np.ndarray
    clusters_nm: np.ndarray
    drift_nm: np.ndarray
    blob_reference: BlobReference | None
    registry: RegistryEstimate | None
    manipulations: int
    scans: int
    planning_s: float
    planning_wall_s: float
    placement: dict[str, Any]
    moves: list[dict[str, Any]]
    events: list[str]
    status: str
    site_attempts: np.ndarray
    error: str | None = None
    error_traceback: str | None = None
    version: int = 1

    def to_json(self) -> dict[str, Any]:
        """The JSON object (version first)."""
        return {
            "version": self.version, "design": self.design, "center_nm": self.center_nm, "config": self.config,
            "sites_nm": self.sites_nm.tolist(), "ideal_sites_nm": self.ideal_sites_nm.tolist(),
            "atoms_nm": self.atoms_nm.tolist(), "clusters_nm": self.clusters_nm.tolist(),
            "drift_nm": self.drift_nm.tolist(),
            "blob_reference": asdict(self.blob_reference) if self.blob_reference is not None else None,
            "registry": self.registry.to_dict() if self.registry is not None else None,
            "manipulations": self.manipulations, "scans": self.scans, "planning_s": self.planning_s,
            "planning_wall_s": self.planning_wall_s,
            "placement": self.placement, "moves": self.moves, "events": self.events, "status": self.status,
            "site_attempts": self.site_attempts.tolist(),
            "error": self.error, "error_traceback": self.error_traceback,
        }

    @classmethod
    def from_json(cls, st: dict[str, Any]) -> Self:
        """Inverse of :meth:`to_json`; keys that older files lack get their defaults."""
        sites = np.asarray(st["sites_nm"], float).reshape(-1, 2)
        return cls(
            design=st.get("design"), center_nm=list(st["center_nm"]), config=dict(st["config"]), sites_nm=sites,
            ideal_sites_nm=np.asarray(st["ideal_sites_nm"], float).reshape(-1, 2),
            atoms_nm=np.asarray(st["atoms_nm"], float).reshape(-1, 2),
            clusters_nm=np.asarray(st.get("clusters_nm", []), float).reshape(-1, 2),
            drift_nm=np.asarray(st["drift_nm"], float),
            blob_reference=BlobReference(**st["blob_reference"]) if st.get("blob_reference") else None,
            registry=RegistryEstimate.from_dict(st["registry"]) if st.get("registry") else None,
            manipulations=int(st["manipulations"]), scans=int(st["scans"]), planning_s=float(st["planning_s"]),
            planning_wall_s=float(st.get("planning_wall_s", st["planning_s"])), placement=dict(st["placement"]),
            moves=list(st["moves"]), events=list(st["events"]), status=st.get("status", "new"),
            site_attempts=np.asarray(st.get("site_attempts", np.zeros(len(sites))), dtype=int),
            error=st.get("error"), error_traceback=st.get("error_traceback"), version=int(st.get("version", 1)))

    def write(self, path: str | os.PathLike) -> None:
        """Write atomically (a reader never sees half a file)."""
        write_json(path, self.to_json(), indent=1)

    @classmethod
    def read(cls, path: str | os.PathLike) -> Self:
        """Read a file written by :meth:`write`."""
        return cls.from_json(json.loads(Path(path).read_text()))
