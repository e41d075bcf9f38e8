"""A build on the simulated microscope from randomly deposited adatoms: the CLI's ``build`` command.

The simulator stands in for the physical sample: with an output folder it is pickled after every manipulation
(``microscope.pkl``, read back admitting only the simulator's classes), as the sample on a real instrument survives a crash of the controlling process, so that
``run_build(..., resume=True)`` continues from the episode log, the plan and the sample as they were.
"""

from __future__ import annotations

import math
import os
import pickle
from pathlib import Path
from typing import Any

from atomlib.data.safeload import UnsafeFileError, read_regular_file, restricted_loads
from atomlib.data.store import EpisodeLog, atomic_write
from atomlib.planning.builder import Builder
from atomlib.planning.designs import BuildError, Design, get_design
from atomlib.planning.records import BuildConfig, BuildResult, BuildState
from atomlib.sim.microscope import SimulatedMicroscope

__all__ = ["SimulatedCrash", "run_build"]


def run_build(design: str | Design = "kagome42", policy: Any = "baseline", tip: str = "tip1", seed: int = 0, *,
              out_dir: str | os.PathLike | None = None, resume: bool = False, n_atoms: int | None = None,
              config: BuildConfig | None = None, progress: bool = True, deposit_margin_nm: float = 2.0,
              return_result: bool = False, crash_after: int | None = None, observer: Any = None,
              stop: Any = None) -> dict[str, Any] | BuildResult:
    """Build a design on the simulated microscope from randomly deposited adatoms; the CLI's ``build`` command.

    ``n_atoms`` adatoms (default 1.5 × the design's sites) are deposited uniformly over the design's bounding box
    enlarged by ``deposit_margin_nm`` on each side (``SimulatedMicroscope.deposit_random``), then the design is
    built with ``policy`` (``baseline``, ``tuned``, a checkpoint path or a policy object) on tip ``tip``.
    With ``out_dir`` the episode log, the plan and a pickle of the simulator (standing in for the physical
    sample, which survives a crash) are written after every manipulation; ``resume=True`` continues from them.
    ``crash_after`` raises :class:`SimulatedCrash` after that many manipulations, to test resuming.
    ``observer`` and ``stop`` go to the :class:`Builder` (:mod:`atomlib.events`; a stopped build resumes too).

    Returns the JSON summary (or the :class:`BuildResult` with ``return_result``).
    """
    d = get_design(design)
    cfg = config or BuildConfig()
    out = Path(out_dir) if out_dir is not None else None
    sim_path = out / "microscope.pkl" if out is not None else None
    if resume:
        if sim_path is None or not sim_path.exists():
            raise BuildError(f"nothing to resume in {out_dir!r}: no microscope.pkl")
        mic, done = _read_sample(sim_path)
        log = EpisodeLog(out / "log")
        if len(log) > done:
            # The sample's pickle lags the log by the manipulation in flight: that row never happened for it.
            log.supersede(done)
            st = BuildState.read(out / BuildState.FILE)
            st.manipulations = min(st.manipulations, done)
            st.moves = st.moves[:done]
            st.write(out / BuildState.FILE)
    else:
        mic = SimulatedMicroscope(tip=tip, seed=seed)
        n = int(n_atoms) if n_atoms is not None else math.ceil(1.5 * d.n_sites)
        lo, hi = d.bounding_box_nm()
        mic.deposit_random(n, lo - deposit_margin_nm, hi + deposit_margin_nm)

    def checkpoint(k: int) -> None:
        if sim_path is not None:
            atomic_write(sim_path, lambda f: pickle.dump({"microscope": mic, "manipulations": k}, f))
        if crash_after is not None and k >= crash_after:
            raise SimulatedCrash(f"injected crash after {k} manipulations")

    if out is not None and not resume:
        out.mkdir(parents=True, exist_ok=True)
    b = Builder(mic, d, policy, cfg, out_dir=out, resume=resume, progress=progress, checkpoint_fn=checkpoint,
                tip=tip, seed=seed, observer=observer, stop=stop)
    if out is not None and not resume:
        checkpoint(0)
    res = b.run()
    res.summary.update({"policy": policy if isinstance(policy, str) else type(policy).__name__, "tip": tip,
                        "seed": seed, "adatoms_deposited": int(n_atoms if n_atoms is not None else math.ceil(1.5 * d.n_sites))})
    return res if return_result else res.summary


SAMPLE_MAX_BYTES = 256 * 2**20
"""Largest ``microscope.pkl`` read (bytes)."""
SAMPLE_MODULES = ("atomlib.sim.", "atomlib.instrument", "atomlib.lattice")
"""Where the classes of a saved simulated microscope live (a name ending in "." admits that package)."""


def _read_sample(path: Path) -> tuple[SimulatedMicroscope, int]:
    """The saved simulator and manipulation count of a build folder, unpickled admitting only the simulator's
    classes, numpy and plain data; ``BuildError`` naming the file otherwise."""
    try:
        payload = restricted_loads(read_regular_file(path, SAMPLE_MAX_BYTES, "saved sample"), str(path),
                                   SAMPLE_MODULES)
    except (UnsafeFileError, OSError) as exc:
        raise BuildError(f"cannot resume: {exc}") from None
    if not (isinstance(payload, dict) and isinstance(payload.get("microscope"), SimulatedMicroscope)
            and type(payload.get("manipulations")) is int and payload["manipulations"] >= 0):
        raise BuildError(f"cannot resume: {path} does not hold a saved SimulatedMicroscope and a manipulation count")
    return payload["microscope"], payload["manipulations"]


class SimulatedCrash(BaseException):
    """Raised by ``run_build(crash_after=...)`` to stand for a crash mid-build (not caught like an error)."""
