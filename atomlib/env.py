"""AtomManipulationEnv: the paper's goal-conditioned atom-manipulation task as a gymnasium environment."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from atomlib import rewards
from atomlib.events import ManipulationDone, RunObserver, ScanTaken, TargetSet, emit, observers_of
from atomlib.instrument import GroundTruth, Microscope, ScanRegion, SeedableBackend
from atomlib.lattice import success_threshold_nm
from atomlib.render import scan_frame_rgb
from atomlib.scan_policy import ScanDecision, ScanPolicyProtocol
from atomlib.sim.microscope import SimulatedMicroscope
from atomlib.sim.presets import SpeciesPreset, get_species
from atomlib.vision import VisionError, locate_adatom

__all__ = ["ENV_ID", "AtomManipulationEnv"]

ENV_ID = "atomlib/AtomManipulation-v0"
OBS_BOUND_NM = 15.0
RENDER_UPSCALE = 3
"""Rendered frames have RENDER_UPSCALE × RENDER_UPSCALE screen pixels per scan pixel."""


def set_episode_geometry(env: Any, *, max_steps, min_target_nm, max_target_nm, start_range_nm, end_range_nm,
                         fast_noise_nm, directional_weight) -> None:
    """Check the episode settings both envs (this one and :class:`~atomlib.vector_env.AtomManipulationVectorEnv`)
    share and set them on ``env``: steps per episode, the target distance range (``min_target_nm`` None is one
    lattice constant, ``env.a_nm``), the start/end ranges of actions, the fast mode's position noise and the
    directional reward's weight. Raises ``ValueError`` naming the value and what is allowed."""
    if isinstance(max_steps, bool) or int(max_steps) != max_steps or max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
    lo = env.a_nm if min_target_nm is None else float(min_target_nm)
    hi = float(max_target_nm)
    if not (0 < lo < hi):
        raise ValueError(f"need 0 < min_target_nm < max_target_nm, got {lo}, {hi}")
    for name, v in (("start_range_nm", start_range_nm), ("end_range_nm", end_range_nm)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be > 0, got {v!r}")
    if not (math.isfinite(fast_noise_nm) and fast_noise_nm >= 0):
        raise ValueError(f"fast_noise_nm must be >= 0, got {fast_noise_nm!r}")
    w = directional_weight
    if isinstance(w, bool) or not (isinstance(w, (int, float)) and math.isfinite(w) and w >= 0):
        raise ValueError(f"directional_weight must be a finite number >= 0, got {directional_weight!r}")
    env.max_steps, env.min_target_nm, env.max_target_nm = int(max_steps), lo, hi
    env.start_range_nm, env.end_range_nm = float(start_range_nm), float(end_range_nm)
    env.fast_noise_nm, env.directional_weight = float(fast_noise_nm), float(w)


class AtomManipulationEnv(gym.Env):
    """Move one adatom to a target with lateral STM manipulation (Chen et al., the paper's Fig. 1a).

    The env drives any :class:`~atomlib.instrument.Microscope` backend (the calibrated simulator by default).
    It sees the surface only through scans: after every manipulation it scans and locates the adatom with
    :mod:`atomlib.vision` (or, given a ``scan_policy``, only when the policy asks; see "Scans" below). Ground
    truth from a simulated backend goes into ``info`` for evaluation only.

    ## Observation space (``Dict``, all nm, relative to the adatom's position at reset)

    | key | shape | meaning | min | max |
    | --- | --- | --- | --- | --- |
    | ``observation`` | (2,) | adatom position seen in the last scan | −15 | 15 |
    | ``achieved_goal`` | (2,) | the same (the goal is a position) | −15 | 15 |
    | ``desired_goal`` | (2,) | target position | −15 | 15 |

    ## Action space (``Box(-1, 1, (6,), float32)``, normalised; physical values in ``info``)

    | index | meaning | physical range |
    | --- | --- | --- |
    | 0, 1 | tip start x, y relative to the observed adatom, nm | ±``start_range_nm`` (0.4 nm) |
    | 2, 3 | tip end x, y relative to the observed adatom, nm | ±``end_range_nm`` (2 nm) |
    | 4 | bias, mV | the species preset's range (Ag: 5–15 mV), linear |
    | 5 | conductance, µA/V | the preset's range (Ag: 3–6 µA/V), linear |

    Actions outside [−1, 1] (or non-finite) raise ``ValueError``: clipping would hide a policy bug.

    ## Rewards (:mod:`atomlib.rewards`)

    With ε = |adatom − target| in nm and a the species' lattice constant (Ag: 0.288 nm):

    - after a manipulation whose outcome was observed: the paper's Eq. 1,
      r = −(ε_{t+1} − ε_t)/a + (+1 if ε_{t+1} < a/√3 else −1);
    - with ``directional_weight`` w > 0 (the alternative reward of the paper's Fig. S10) Eq. 1 + w·r',
      r' = (x_{t+1} − x_t)·x̂_target/a, x̂_target the direction from the episode's start to the target;
    - after a manipulation without a scan (a ``scan_policy`` said none): the adatom is taken to be where it
      was, so Eq. 1 on the unchanged ε: no shaping, −1;
    - when the adatom is not found any more (``info["adatom_lost"]``): ``rewards.LOST_REWARD`` = −2, whatever
      the goal (no ε to measure).

    ``compute_reward(achieved_goal, desired_goal, info)`` gives the same reward for batches (HER relabelling);
    it needs ``info["prev_achieved_goal"]`` (each step's info carries it) for the shaping term and honours
    ``info["adatom_lost"]`` where present, so ``compute_reward`` of a step's goals and info is its reward.

    ## Episode end

    ``terminated`` on success: ε < a/√3 in a scan (or a success a landing predictor declares, see "Scans").
    ``truncated`` after ``max_steps`` manipulations (N = 5) or when the adatom cannot be found in the scan any
    more (``info["adatom_lost"]``).

    ## Scans

    Without a ``scan_policy`` the env scans after every manipulation. With one (a
    :class:`~atomlib.scan_policy.ScanPolicyProtocol`, e.g. :class:`~atomlib.scan_policy.ScanPolicy`, the paper's
    rule) it asks the policy after each manipulation,
    passing the recorded current trace and ``episode_end=True`` on the N-th step; when the policy says no
    scan, the adatom is taken to be where it was (observation unchanged, reward −1 + 0, never a success:
    success is only declared from a scan), unless the policy predicts its new site (below). ``info`` then carries ``scanned``, ``classifier_prob``,
    ``scan_reason`` and ``formula_moved``. With the policy's ``learn``, every scan that follows a scanned
    state labels the trace (moved if the observed displacement > 0.1 nm) for the classifier's continued
    training. With its ``reuse_end_scan``, an unseeded reset right after an episode that ended with a scan
    takes the adatom position from that scan instead of scanning again.

    The policy also gets the commanded tip path, the target and the success threshold; one with a landing
    predictor (:mod:`atomlib.landing`) may answer "no scan, the adatom is at this
    site": the env then observes the predicted site (``info["predicted"]`` True, ``info["predicted_nm"]``, and
    the predictor's ``info["p_success"]``, None where it gave none) and, when the policy declares a predicted
    success within the threshold, ends the episode as a success without a scan. Every adatom position found in a
    scan (reset included) goes to ``scan_policy.observe_position`` and every scan-to-scan outcome to
    ``scan_policy.record_outcome``, so the predictor learns online. ``info["true_*"]`` keeps the simulator's
    truth, which is what evaluations of a predicted success must use.

    ## Start state

    At reset the env scans a frame centred on the adatom's last known position, locates it and draws a target
    at a distance uniform in [``min_target_nm``, ``max_target_nm``) = [a, 2 nm) in a uniformly random
    direction.

    ## Seeding

    ``reset(seed=s)`` seeds everything random in the episode: the env's own generator (targets, the fast
    mode's noise), the backend's (through :class:`SeedableBackend`) and the scan policy's. A simulator the env
    built restarts from its state after construction, so the same seed gives the same episode: on the sample
    that ``sim_seed`` fixed, or, with ``sim_seed=None``, on a sample drawn from ``s``. A seedable backend the
    caller passed keeps its sample (adatoms, tip) and gets only its random stream re-seeded; a real instrument
    has no randomness to seed. ``reset()`` without a seed continues all the streams.

    ## Rendering

    ``render_mode="rgb_array"``: ``render()`` returns the last scan (forward image, ``afmhot``-like colours,
    +y up) as an ``(RENDER_UPSCALE·scan_pixels, RENDER_UPSCALE·scan_pixels, 3)`` uint8 array, with the adatom
    seen (a cyan cross) and the target with its success circle of radius a/√3 (green) drawn on it
    (:func:`atomlib.render.scan_frame_rgb`). In fast mode, or before the first scan, the background is black.

    ## Arguments

    backend : a Microscope, or ``None`` for a new :class:`~atomlib.sim.microscope.SimulatedMicroscope`
        (``species``/``tip``/``sim_seed`` go to it).
    species : species/regime preset key (``ag``, ``co_close``, ``co_highbias``) or a SpeciesPreset: the action
        ranges, lattice constant and scan bias come from it.
    tip : simulator tip (``tip1``, ``tip2``, ``tip3``, ``random``), only when ``backend`` is None.
    sim_seed : seed of the simulator the env builds (its sample: lattice, drift, tip; and its first stream);
        None: drawn from the first ``reset(seed=...)``, or from fresh entropy until then.
    max_steps : N, manipulations per episode.
    min_target_nm, max_target_nm : target distance range, nm (default [a, 2 nm)).
    start_range_nm, end_range_nm : half-widths of the tip start and end boxes around the adatom, nm.
    scan_size_nm, scan_pixels : the scan frame (the paper's: 7 nm, 128 px).
    scan_bias_mV : imaging bias, mV; default the species preset's.
    initial_frame_nm : centre of the first scan (where the adatom is), nm; later frames follow the adatom.
    fast : skip rendering and vision and observe the true position plus Gaussian noise; only for sweeps on a
        backend that knows the truth. Off by default.
    fast_noise_nm : standard deviation of that noise per axis, nm (the default is about vision's error).
    scan_policy : when to scan after a manipulation (:class:`~atomlib.scan_policy.ScanPolicyProtocol`); None
        (default): after every one.
    directional_weight : weight w of the alternative reward's term r' (see "Rewards"); 0 (default): Eq. 1.
    render_mode : None (default) or ``"rgb_array"`` (see "Rendering").
    observers : callables given every scan, target and manipulation as :mod:`atomlib.events` events (the
        attribute ``observers`` may be changed between calls; the loops add theirs for a run). They are left
        out of a pickle of the env (a checkpoint) and change no number of an episode.

    ## Version history

    * v0: the paper's task (Eq. 1 reward, 6-D action, N = 5). Additions under the same id, each leaving the
      episodes of an env with a ``sim_seed`` as they were:

      - the optional ``scan_policy`` (without one, a scan after every manipulation as before); a scan policy
        with a landing predictor may replace a scan by a predicted site and declare a predicted success;
      - ``directional_weight`` replaces the former ``DirectionalRewardEnv`` subclass (same rewards);
      - seeding: with ``sim_seed=None``, ``reset(seed=s)`` draws the simulator's sample from ``s`` (before:
        from fresh entropy at construction, so two envs made alike gave different episodes for one seed), and
        it re-seeds a seedable backend the caller passed (before: not at all);
      - ``render_mode="rgb_array"``;
      - ``observers`` (:mod:`atomlib.events`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}  # noqa: RUF012 - gymnasium's convention

    def __init__(
        self,
        backend: Microscope | None = None,
        *,
        species: str | SpeciesPreset = "ag",
        tip: str = "tip1",
        sim_seed: int | None = None,
        max_steps: int = 5,
        min_target_nm: float | None = None,
        max_target_nm: float = 2.0,
        start_range_nm: float = 0.4,
        end_range_nm: float = 2.0,
        scan_size_nm: float = 7.0,
        scan_pixels: int = 128,
        scan_bias_mV: float | None = None,
        initial_frame_nm=(0.0, 0.0),
        fast: bool = False,
        fast_noise_nm: float = 0.01,
        scan_policy: ScanPolicyProtocol | None = None,
        directional_weight: float = 0.0,
        render_mode: str | None = None,
        observers: RunObserver | tuple[RunObserver, ...] | None = None,
    ) -> None:
        super().__init__()
        self.observers = observers_of(observers)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.species = get_species(species)
        self._tip, self._sim_seed = tip, sim_seed
        self._owns_backend = backend is None
        if backend is None:
            backend = self._new_simulator(sim_seed)
        if not isinstance(backend, Microscope):
            raise TypeError(f"backend must implement the Microscope protocol (scan, lateral_manipulation, close), got {type(backend).__name__}")
        self.backend = backend
        self.a_nm = self.species.a_nm
        set_episode_geometry(self, max_steps=max_steps, min_target_nm=min_target_nm, max_target_nm=max_target_nm,
                             start_range_nm=start_range_nm, end_range_nm=end_range_nm,
                             fast_noise_nm=fast_noise_nm, directional_weight=directional_weight)
        if not (math.isfinite(scan_size_nm) and scan_size_nm > 0):
            raise ValueError(f"scan_size_nm must be > 0, got {scan_size_nm!r}")
        self.scan_size_nm = float(scan_size_nm)
        self.scan_pixels = int(scan_pixels)
        self.scan_bias_mV = self.species.scan_bias_mV if scan_bias_mV is None else float(scan_bias_mV)
        self.initial_frame_nm = np.asarray(initial_frame_nm, dtype=float).reshape(2)
        self.fast = bool(fast)
        if self.fast and not isinstance(backend, GroundTruth):
            raise ValueError("fast=True needs a backend that knows the truth (the simulator)")
        self.threshold_nm = success_threshold_nm(self.a_nm)
        b = OBS_BOUND_NM
        box = spaces.Box(-b, b, shape=(2,), dtype=np.float64)
        self.observation_space = spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        self.action_space = spaces.Box(-1.0, 1.0, shape=(6,), dtype=np.float32)
        self._origin = None
        self._atom = None
        self._target = None
        self._frame_center = None
        self._steps = 0
        self._last_scan = None  # the last scan taken, for render()
        if scan_policy is not None and not isinstance(scan_policy, ScanPolicyProtocol):
            raise TypeError(
                "scan_policy must implement ScanPolicyProtocol (decide, reseed, observe_position, "
                "record_outcome, reuse_end_scan; ScanPolicyBase has no-op defaults for all but decide), "
                f"got {type(scan_policy).__name__}"
            )
        self.scan_policy = scan_policy
        self._fresh = False  # the current observation comes from a scan after the last manipulation (or reset)
        self._end_scanned = False  # the last episode ended with a scan that found the adatom

    # -- helpers ------------------------------------------------------------------------------------------
    def _new_simulator(self, seed: int | None) -> SimulatedMicroscope:
        return SimulatedMicroscope(species=self.species, tip=self._tip, seed=seed)

    def _seed_backend(self) -> bool:
        """Seed the backend from the env's generator on a seeded reset; True if it restarted (adatom unknown).

        A simulator the env built restarts from its state after construction (rebuilt from the seed when no
        ``sim_seed`` fixed its sample); a seedable backend the caller passed keeps its sample and is
        re-seeded. An unseedable backend (an instrument) takes no draw from the env's stream.
        """
        if not isinstance(self.backend, SeedableBackend):
            return False
        backend_seed = int(self.np_random.integers(2**63))
        if not self._owns_backend:
            self.backend.seed(backend_seed)
            return False
        if self._sim_seed is None:
            self.backend.close()
            self.backend = self._new_simulator(backend_seed)
        else:
            self.backend.restart(backend_seed)
        return True

    def action_to_physical(self, action) -> dict[str, Any]:
        """Map a normalised action to tip start/end (relative to the adatom, nm), bias (mV), conductance (µA/V)."""
        raw = np.asarray(action)
        if not (np.issubdtype(raw.dtype, np.floating) or np.issubdtype(raw.dtype, np.integer)):
            raise ValueError(f"action must be real numbers, got dtype {raw.dtype} (a complex or object action "
                             "would lose its imaginary part or fail later)")
        a = raw.astype(float)
        if a.shape != (6,):
            raise ValueError(f"action must have shape (6,), got {a.shape}")
        if not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1.0 + 1e-6):
            raise ValueError(f"action {np.round(a, 4).tolist()} is outside the allowed range [-1, 1]^6")
        a = np.clip(a, -1.0, 1.0)
        (vlo, vhi), (glo, ghi) = self.species.bias_mV, self.species.conductance_uA_per_V
        return {
            "start_rel_nm": a[0:2] * self.start_range_nm,
            "end_rel_nm": a[2:4] * self.end_range_nm,
            "bias_mV": float(vlo + (a[4] + 1) / 2 * (vhi - vlo)),
            "conductance_uA_per_V": float(glo + (a[5] + 1) / 2 * (ghi - glo)),
        }

    def physical_to_action(self, start_rel_nm, end_rel_nm, bias_mV: float, conductance_uA_per_V: float) -> np.ndarray:
        """Inverse of :meth:`action_to_physical` (for reference policies); raises if outside the ranges."""
        (vlo, vhi), (glo, ghi) = self.species.bias_mV, self.species.conductance_uA_per_V
        a = np.concatenate([
            np.asarray(start_rel_nm, float) / self.start_range_nm,
            np.asarray(end_rel_nm, float) / self.end_range_nm,
            [2 * (bias_mV - vlo) / (vhi - vlo) - 1, 2 * (conductance_uA_per_V - glo) / (ghi - glo) - 1],
        ])
        if np.any(np.abs(a) > 1 + 1e-9):
            raise ValueError(f"physical action maps to {np.round(a, 3).tolist()}, outside [-1, 1]")
        return a.astype(np.float32)

    def _observe(self, near_nm: np.ndarray, extra_centers: list[np.ndarray]) -> tuple[np.ndarray | None, int]:
        """Locate the adatom nearest to ``near_nm``: scan the frame, else re-scan centred on the other guesses."""
        if self.fast:
            truth = self.backend.true_adatom_positions_nm()
            if len(truth) == 0:
                return None, 0
            i = int(np.argmin(np.linalg.norm(truth - near_nm, axis=1)))
            return truth[i] + self.np_random.normal(0, self.fast_noise_nm, 2), 0
        n_scans = 0
        for center in [self._frame_center, *extra_centers]:
            region = ScanRegion(tuple(center), self.scan_size_nm, self.scan_pixels)
            scan = self.backend.scan(region, self.scan_bias_mV)
            self._last_scan = scan
            n_scans += 1
            try:
                pos = locate_adatom(scan, near_nm, max_distance_nm=self.scan_size_nm)
            except VisionError:
                emit(self.observers, ScanTaken(scan, np.zeros((0, 2)), "env"))
                continue
            emit(self.observers, ScanTaken(scan, pos.reshape(1, 2), "env"))
            if region.contains(pos, margin_nm=0.8):
                return pos, n_scans
            self._frame_center = pos.copy()  # adatom near the edge: re-centre and look again
        return None, n_scans

    def _rel(self, p: np.ndarray) -> np.ndarray:
        return np.clip(p - self._origin, -OBS_BOUND_NM, OBS_BOUND_NM)

    def _obs(self) -> dict[str, np.ndarray]:
        ach = self._rel(self._atom)
        return {"observation": ach.copy(), "achieved_goal": ach.copy(), "desired_goal": self._rel(self._target)}

    def _truth_info(self) -> dict[str, Any]:
        if not isinstance(self.backend, GroundTruth):
            return {}
        truth = self.backend.true_adatom_positions_nm()
        if len(truth) == 0:
            return {"true_adatom_nm": None}
        ref = self._atom if self._atom is not None else self._frame_center
        t = truth[int(np.argmin(np.linalg.norm(truth - ref, axis=1)))]
        info = {"true_adatom_nm": t, "true_error_nm": float(np.linalg.norm(t - self._target))}
        nearest = getattr(self.backend, "true_nearest_site_nm", None)
        if nearest is not None:
            info["true_on_nearest_site"] = bool(np.linalg.norm(nearest(self._target) - t) < 1e-6)
        return info

    # -- gymnasium API ----------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Scan, locate the adatom, draw a new target. ``options``: ``target_rel_nm`` fixes the target."""
        super().reset(seed=seed)
        reuse = bool(self.scan_policy is not None and self.scan_policy.reuse_end_scan
                     and self._end_scanned and self._atom is not None)
        self._end_scanned = False
        if seed is not None and self._seed_backend():
            # The env restarted its simulator (same seed, same episode): the adatom is unknown again.
            self._atom = None
            reuse = False
        if seed is not None and self.scan_policy is not None:
            # Same seed, same random verification scans; derived from the seed itself, so the env's own
            # stream (targets, restarts) is consumed exactly as without a scan policy.
            self.scan_policy.reseed(np.random.SeedSequence([int(seed), 0x5CA9]))
        if self._atom is None:
            self._frame_center = self.initial_frame_nm.copy()
        else:
            self._frame_center = self._atom.copy()
        near = self._frame_center.copy()
        if reuse:
            # Nothing happened since the episode-end scan: its adatom position is as good as a new scan's.
            atom, n_scans = self._atom.copy(), 0
        else:
            atom, n_scans = self._observe(near, [])
            if atom is not None and self.scan_policy is not None:
                self.scan_policy.observe_position(atom)
        if atom is None:
            raise RuntimeError(
                f"no adatom found in the {self.scan_size_nm} nm frame at {self._frame_center.tolist()} nm; "
                "deposit one or move the frame"
            )
        self._atom = atom
        self._frame_center = atom.copy()
        self._origin = atom.copy()
        opts = options or {}
        if "target_rel_nm" in opts:
            rel = np.asarray(opts["target_rel_nm"], dtype=float)
            if rel.shape != (2,) or not np.all(np.isfinite(rel)) or np.linalg.norm(rel) > OBS_BOUND_NM:
                raise ValueError(f"options['target_rel_nm'] must be a finite (x, y) within {OBS_BOUND_NM} nm, got {rel!r}")
        else:
            d = self.np_random.uniform(self.min_target_nm, self.max_target_nm)
            th = self.np_random.uniform(0, 2 * math.pi)
            rel = d * np.array([math.cos(th), math.sin(th)])
        self._target = self._origin + rel
        self._steps = 0
        self._error = float(np.linalg.norm(self._atom - self._target))
        info = {"error_nm": self._error, "scans": n_scans, "target_nm": self._target.copy(),
                "adatom_nm": self._atom.copy(), **self._truth_info()}
        if self.scan_policy is not None:
            info["reused_end_scan"] = reuse
        self._fresh = True
        emit(self.observers, TargetSet(self._target.copy(), self._atom.copy()))
        return self._obs(), info

    def step(self, action):
        if self._target is None:
            raise RuntimeError("call reset() before step()")
        phys = self.action_to_physical(action)
        start = self._atom + phys["start_rel_nm"]
        end = self._atom + phys["end_rel_nm"]
        prev_achieved = self._rel(self._atom)
        manip = self.backend.lateral_manipulation(start, end, phys["bias_mV"], phys["conductance_uA_per_V"])
        self._steps += 1
        emit(self.observers, ManipulationDone(manip, self._steps - 1))
        decision: ScanDecision | None = None
        # A driver may not send a drag whose ends fall on the same instrument pixel (metadata "skipped"): the
        # tip did not move, the trace is empty, so there is nothing for the scan policy to judge; the adatom is
        # where it was, unless the episode ends here (the outcome is then measured, as always).
        skipped = bool(manip.metadata.get("skipped"))
        if self.scan_policy is None:
            do_scan = True
        elif skipped:
            do_scan = self._steps >= self.max_steps
        else:
            # The N-th step ends the episode whatever the trace says: scan, so the outcome is measured.
            # The tip path and the target are for a landing predictor, the action for a context classifier.
            decision = self.scan_policy.decide(manip.current_A, episode_end=self._steps >= self.max_steps,
                                               start_nm=start, end_nm=end, target_nm=self._target,
                                               threshold_nm=self.threshold_nm, bias_mV=phys["bias_mV"],
                                               conductance_uA_per_V=phys["conductance_uA_per_V"])
            do_scan = bool(decision.scan)
        before = self._atom.copy()
        predicted = False
        if do_scan:
            atom, n_scans = self._observe(self._atom, [end])
            lost = atom is None
            if not lost:
                self._atom = atom
                if decision is not None:
                    self.scan_policy.observe_position(atom)
                    if self._fresh:
                        # An outcome (and a movement label) only when the position before came from a scan
                        # too: after a skipped scan the displacement may belong to an earlier manipulation.
                        self.scan_policy.record_outcome(decision, manip.current_A, start, end, before, atom)
        elif decision is not None and decision.predicted_nm is not None:
            # the policy predicted where the move left the adatom: observe the prediction
            self._atom = np.asarray(decision.predicted_nm, dtype=float).copy()
            atom, n_scans, lost, predicted = self._atom, 0, False, True
        else:
            atom, n_scans, lost = before, 0, False  # the paper's rule: the state is taken as unchanged
        self._error = float(np.linalg.norm(self._atom - self._target))
        obs = self._obs()
        declared = bool(predicted and decision.predicted_success and self._error < self.threshold_nm)
        info = {
            "prev_achieved_goal": prev_achieved,
            "error_nm": self._error,
            "is_success": bool((do_scan and self._error < self.threshold_nm and not lost) or declared),
            "adatom_lost": lost,
            "scans": n_scans,
            # whether the adatom was looked at after this manipulation; fast mode looks without rendering a frame
            # (so "scans" stays 0 there)
            "scanned": do_scan,
            "tip_start_nm": start, "tip_end_nm": end,
            "bias_mV": phys["bias_mV"], "conductance_uA_per_V": phys["conductance_uA_per_V"],
            "target_nm": self._target.copy(), "adatom_nm": self._atom.copy(),
            "current_A": manip.current_A,
            "manipulation_metadata": {k: v for k, v in manip.metadata.items()
                                      if k in ("n_hops", "events", "tip", "skipped")},
            **self._truth_info(),
        }
        if decision is not None:
            # NaN, not None, where there is no CNN verdict: the episode log's float column (data/schema.py)
            info["classifier_prob"] = math.nan if decision.probability is None else float(decision.probability)
            info["scan_reason"] = decision.reason
            info["formula_moved"] = decision.formula_moved
            # the observation is the landing predictor's site, not a scan (is_success then rests on it)
            info["predicted"] = predicted
            info["predicted_nm"] = self._atom.copy() if predicted else None
            info["p_success"] = None if decision.p_success is None else float(decision.p_success)
        # Through compute_reward on the observed (relative) goals and this info (adatom_lost included), so a
        # replayed transition gets the very same float (SB3's check_env compares them exactly; absolute and
        # relative coordinates differ by rounding).
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        terminated = bool(info["is_success"])
        truncated = bool(not terminated and (self._steps >= self.max_steps or lost))
        self._fresh = do_scan and not lost
        self._end_scanned = bool((terminated or truncated) and do_scan and not lost)
        return obs, reward, terminated, truncated, info

    def compute_reward(self, achieved_goal, desired_goal, info):
        """The step reward of one or a batch of goals (:func:`~atomlib.rewards.compute_reward`).

        ``info``: one step's info, a list of them or a dict of arrays, with ``prev_achieved_goal`` and
        optionally ``adatom_lost``. Returns a float for one transition, a float64 array for a batch.
        """
        return rewards.compute_reward(achieved_goal, desired_goal, info, a_nm=self.a_nm,
                                      directional_weight=self.directional_weight)

    def render(self):
        """The last scan with the adatom and the target drawn, an RGB uint8 array (see "Rendering"); None
        without a render mode."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; make the env with "
                            "render_mode='rgb_array'")
            return None
        scan = self._last_scan
        if scan is None:
            # fast mode (no scans) or before the first one: a black frame where the adatom is thought to be
            center = next(c for c in (self._atom, self._frame_center, self.initial_frame_nm) if c is not None)
            region, image = ScanRegion(tuple(center), self.scan_size_nm, self.scan_pixels), None
        else:
            region, image = scan.region, scan.forward_nm
        return scan_frame_rgb(image, region.origin_nm, region.size_nm, region.pixels, adatom_nm=self._atom,
                              target_nm=self._target, threshold_nm=self.threshold_nm, upscale=RENDER_UPSCALE)

    def __getstate__(self) -> dict[str, Any]:
        # Observers (a live view's widgets, a notebook's callbacks) are not the env's state: a checkpoint
        # leaves them out, and a restored env keeps those of the env it is restored into.
        return {**self.__dict__, "observers": ()}

    def close(self) -> None:
        if self._owns_backend:
            self.backend.close()
        super().close()
