"""AtomManipulationVectorEnv: many fast-mode atom-manipulation envs in one numpy batch (gymnasium's vector API)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from atomlib import rewards
from atomlib.env import OBS_BOUND_NM, set_episode_geometry
from atomlib.lattice import success_threshold_nm
from atomlib.sim.physics import DEFAULT_CONSTANTS, PhysicsConstants
from atomlib.sim.presets import SpeciesPreset, TipCondition, get_species
from atomlib.sim.vector import SimulatedMicroscopeBatch

__all__ = ["AtomManipulationVectorEnv", "evaluate_vector", "fixed_actions"]

_STEP_KEYS = ("prev_achieved_goal", "is_success", "adatom_lost", "tip_start_nm", "tip_end_nm", "bias_mV",
              "conductance_uA_per_V", "n_hops", "captured", "chain_broken", "picked_up", "tip_crash")
"""Info keys only a manipulation gives (masked off for a sample that reset in that step)."""


class AtomManipulationVectorEnv(VectorEnv):
    """``num_envs`` copies of :class:`~atomlib.env.AtomManipulationEnv` in its fast mode, stepped as one batch.

    Each sub-env is the single env with ``fast=True`` on a simulator of its own: the observation is the true
    adatom position plus Gaussian noise (``fast_noise_nm`` per axis), no scan is rendered, no vision runs. The
    physics is :mod:`atomlib.sim.vector`, the single simulator's model batched in numpy, so success rates and
    error distributions match the single env's within statistical error (tested), without matching it draw for
    draw. The current trace is not simulated here (``info`` has no ``current_A``): the fast mode never reads
    it, and a scan policy (which does) needs the single env.

    ## Spaces

    ``single_observation_space`` and ``single_action_space`` are the single env's (a ``Dict`` of
    ``observation``, ``achieved_goal``, ``desired_goal``, each ``Box(−15, 15, (2,))`` nm relative to the adatom at
    reset; ``Box(−1, 1, (6,), float32)``: tip start, tip end, bias, conductance); ``observation_space`` and
    ``action_space`` are their batches (a Dict of (num_envs, 2) arrays; (num_envs, 6)). Actions outside
    [−1, 1] or non-finite raise ``ValueError`` naming the sub-env.

    ## Rewards, episode end

    As the single env's (:mod:`atomlib.rewards`): Eq. 1 (+ ``directional_weight``·r'); ``terminated`` when the
    observed error is below a/√3, ``truncated`` after ``max_steps`` manipulations. ``compute_reward`` relabels
    batches (HER) as the single env's does.

    ## Autoreset (gymnasium 1.x, ``metadata["autoreset_mode"]``)

    ``next_step`` (default): the step after a sub-env ended resets it (its action is ignored, reward 0,
    ``terminated`` and ``truncated`` False, the reset's observation); ``same_step``: a sub-env that ends is reset
    in the same step, its last observation and info in ``info["final_obs"]`` (an object array of per-env Dict
    observations, None elsewhere) and ``info["final_info"]`` (a dict of arrays), with masks ``_final_obs`` and
    ``_final_info``; ``disabled``: the caller resets ended sub-envs with ``reset(options={"reset_mask": m})``.
    A reset keeps each adatom where it is and draws a new target, as the single env's reset without a seed.

    ## Info

    A dict of (num_envs, ...) arrays, each key ``k`` with a boolean mask ``_k`` (gymnasium's convention):
    ``error_nm``, ``target_nm``, ``adatom_nm``, ``true_adatom_nm``, ``true_error_nm``, ``true_on_nearest_site``
    from every step and reset; ``prev_achieved_goal``, ``is_success``, ``adatom_lost`` (always False: one
    adatom, no frame to leave), ``tip_start_nm``, ``tip_end_nm``, ``bias_mV``, ``conductance_uA_per_V`` and
    the physics' ``n_hops``, ``captured``, ``chain_broken``, ``picked_up``, ``tip_crash`` from sub-envs that
    manipulated in this step.

    ## Seeding

    ``reset(seed=s)`` (an int) seeds the env's generator (targets, observation noise) and restarts the batched
    simulator from a seed drawn from it: on the samples ``sim_seed`` fixed, or with ``sim_seed=None`` on
    samples drawn from ``s``; the same seed gives the same episodes for the same ``num_envs``. ``reset()``
    continues the streams.

    ## Arguments

    num_envs : number of sub-envs.
    species : species/regime preset key or a SpeciesPreset (all sub-envs).
    tip : one tip for all sub-envs or a sequence of ``num_envs`` (preset names, ``prior:K``, TipConditions, or
        ``random``: each such sub-env draws its own from the prior).
    sim_seed : seed of the batched simulator's samples (lattices, drifts, random tips); None: from the first
        ``reset(seed=...)``, or fresh entropy until then.
    max_steps, min_target_nm, max_target_nm, start_range_nm, end_range_nm, fast_noise_nm, directional_weight :
        as the single env's.
    hazards : tip crashes, pick-ups, spontaneous tip changes (the single simulator's default: on).
    autoreset_mode : ``next_step`` (default), ``same_step`` or ``disabled`` (or an :class:`AutoresetMode`, or
        its value ``"NextStep"``, …).
    """

    def __init__(
        self,
        num_envs: int,
        *,
        species: str | SpeciesPreset = "ag",
        tip: str | TipCondition | Sequence[str | TipCondition] = "tip1",
        sim_seed: int | None = None,
        max_steps: int = 5,
        min_target_nm: float | None = None,
        max_target_nm: float = 2.0,
        start_range_nm: float = 0.4,
        end_range_nm: float = 2.0,
        fast_noise_nm: float = 0.01,
        directional_weight: float = 0.0,
        hazards: bool = True,
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
        constants: PhysicsConstants = DEFAULT_CONSTANTS,
    ) -> None:
        self.species = get_species(species)
        self.a_nm = self.species.a_nm
        self._sim_args = {"species": self.species, "tip": tip, "hazards": hazards, "constants": constants}
        self.sim = SimulatedMicroscopeBatch(num_envs, seed=sim_seed, **self._sim_args)
        self._sim_seed = sim_seed
        self.num_envs = self.sim.n
        set_episode_geometry(self, max_steps=max_steps, min_target_nm=min_target_nm, max_target_nm=max_target_nm,
                             start_range_nm=start_range_nm, end_range_nm=end_range_nm,
                             fast_noise_nm=fast_noise_nm, directional_weight=directional_weight)
        self.threshold_nm = success_threshold_nm(self.a_nm)
        self.autoreset_mode = _autoreset_mode(autoreset_mode)
        self.metadata = {"autoreset_mode": self.autoreset_mode}
        box = spaces.Box(-OBS_BOUND_NM, OBS_BOUND_NM, shape=(2,), dtype=np.float64)
        self.single_observation_space = spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(6,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        n = self.num_envs
        self._atom = np.zeros((n, 2))
        self._origin = np.zeros((n, 2))
        self._target = np.zeros((n, 2))
        self._steps = np.zeros(n, dtype=int)
        self._done = np.zeros(n, dtype=bool)  # ended in the last step: next_step autoreset resets it now
        self._started = False

    # -- helpers ------------------------------------------------------------------------------------------
    def _rel(self, p: np.ndarray, idx=slice(None)) -> np.ndarray:
        return np.clip(p - self._origin[idx], -OBS_BOUND_NM, OBS_BOUND_NM)

    def _obs(self) -> dict[str, np.ndarray]:
        ach = self._rel(self._atom)
        return {"observation": ach, "achieved_goal": ach.copy(), "desired_goal": self._rel(self._target)}

    def _observe(self, idx: np.ndarray) -> None:
        """The fast mode's observation: the true position plus Gaussian noise."""
        self._atom[idx] = (self.sim.true_adatom_positions_nm(idx)
                           + self.np_random.normal(0.0, self.fast_noise_nm, (idx.size, 2)))

    def _reset_envs(self, idx: np.ndarray, target_rel_nm=None) -> None:
        self._observe(idx)
        self._origin[idx] = self._atom[idx]
        if target_rel_nm is None:
            d = self.np_random.uniform(self.min_target_nm, self.max_target_nm, idx.size)
            th = self.np_random.uniform(0, 2 * math.pi, idx.size)
            rel = d[:, None] * np.stack([np.cos(th), np.sin(th)], axis=1)
        else:
            rel = target_rel_nm
        self._target[idx] = self._origin[idx] + rel
        self._steps[idx] = 0
        self._done[idx] = False

    def _state_info(self) -> dict[str, np.ndarray]:
        truth = self.sim.true_adatom_positions_nm()
        nearest = self.sim.true_nearest_site_nm(None, self._target)
        return {"error_nm": np.linalg.norm(self._atom - self._target, axis=1), "target_nm": self._target.copy(),
                "adatom_nm": self._atom.copy(), "true_adatom_nm": truth,
                "true_error_nm": np.linalg.norm(truth - self._target, axis=1),
                "true_on_nearest_site": np.linalg.norm(nearest - truth, axis=1) < 1e-6}

    @staticmethod
    def _with_masks(info: dict[str, np.ndarray], masks: dict[str, np.ndarray]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in info.items():
            out[k] = v
            out[f"_{k}"] = masks[k]
        return out

    def action_to_physical(self, actions) -> dict[str, np.ndarray]:
        """Normalised actions (num_envs, 6) → tip start/end relative to the adatom (nm), bias (mV),
        conductance (µA/V), as the single env's; raises ``ValueError`` naming a sub-env outside [−1, 1]."""
        raw = np.asarray(actions)
        if not (np.issubdtype(raw.dtype, np.floating) or np.issubdtype(raw.dtype, np.integer)):
            raise ValueError(f"actions must be real numbers, got dtype {raw.dtype}")
        a = raw.astype(float)
        if a.shape != (self.num_envs, 6):
            raise ValueError(f"actions must have shape ({self.num_envs}, 6), got {a.shape}")
        bad = ~np.isfinite(a).all(axis=1) | (np.abs(a) > 1.0 + 1e-6).any(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"action of sub-env {i}, {np.round(a[i], 4).tolist()}, is outside the allowed range "
                             f"[-1, 1]^6 ({int(bad.sum())} sub-envs out of range)")
        a = np.clip(a, -1.0, 1.0)
        (vlo, vhi), (glo, ghi) = self.species.bias_mV, self.species.conductance_uA_per_V
        return {"start_rel_nm": a[:, 0:2] * self.start_range_nm, "end_rel_nm": a[:, 2:4] * self.end_range_nm,
                "bias_mV": vlo + (a[:, 4] + 1) / 2 * (vhi - vlo),
                "conductance_uA_per_V": glo + (a[:, 5] + 1) / 2 * (ghi - glo)}

    def physical_to_action(self, start_rel_nm, end_rel_nm, bias_mV, conductance_uA_per_V) -> np.ndarray:
        """Inverse of :meth:`action_to_physical` for (num_envs, ...) arrays (for reference policies)."""
        (vlo, vhi), (glo, ghi) = self.species.bias_mV, self.species.conductance_uA_per_V
        n = self.num_envs
        a = np.concatenate([
            np.broadcast_to(np.asarray(start_rel_nm, float), (n, 2)) / self.start_range_nm,
            np.broadcast_to(np.asarray(end_rel_nm, float), (n, 2)) / self.end_range_nm,
            np.broadcast_to(2 * (np.asarray(bias_mV, float) - vlo) / (vhi - vlo) - 1, (n,))[:, None],
            np.broadcast_to(2 * (np.asarray(conductance_uA_per_V, float) - glo) / (ghi - glo) - 1, (n,))[:, None],
        ], axis=1)
        if np.any(np.abs(a) > 1 + 1e-9):
            raise ValueError(f"physical actions map outside [-1, 1] (largest |a| {np.abs(a).max():.3f})")
        return a.astype(np.float32)

    # -- gymnasium vector API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset all sub-envs (or, with ``options["reset_mask"]``, those where it is True): observe the adatom,
        draw new targets. ``options["target_rel_nm"]`` ((num_envs, 2) nm) fixes the targets."""
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
            raise TypeError(f"seed must be an int or None (one seed seeds the whole batch), got {seed!r}")
        super().reset(seed=None if seed is None else int(seed))
        opts = dict(options or {})
        mask = opts.pop("reset_mask", None)
        if mask is None:
            mask = np.ones(self.num_envs, dtype=bool)
        mask = np.asarray(mask)
        if mask.dtype != np.bool_ or mask.shape != (self.num_envs,) or not mask.any():
            raise ValueError(f"options['reset_mask'] must be a bool array of shape ({self.num_envs},) with a True, "
                             f"got {mask!r}")
        if seed is not None:
            sim_seed = int(self.np_random.integers(2**63))
            if self._sim_seed is None:
                self.sim = SimulatedMicroscopeBatch(self.num_envs, seed=sim_seed, **self._sim_args)
            else:
                self.sim.restart(sim_seed)
        target = opts.pop("target_rel_nm", None)
        if target is not None:
            target = np.asarray(target, dtype=float)
            if (target.shape != (self.num_envs, 2) or not np.isfinite(target).all()
                    or (np.linalg.norm(target, axis=1) > OBS_BOUND_NM).any()):
                raise ValueError(f"options['target_rel_nm'] must be finite (num_envs, 2) = ({self.num_envs}, 2) "
                                 f"within {OBS_BOUND_NM} nm, got shape {target.shape}")
            target = target[mask]
        if opts:
            raise ValueError(f"unknown reset options {sorted(opts)}; allowed: reset_mask, target_rel_nm")
        if not self._started and not mask.all():
            raise ValueError("the first reset must reset every sub-env (no reset_mask)")
        self._started = True
        self._reset_envs(np.flatnonzero(mask), target)
        info = self._state_info()
        return self._obs(), self._with_masks(info, {k: mask for k in info})

    def step(self, actions):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        phys = self.action_to_physical(actions)
        n = self.num_envs
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            resetting = self._done.copy()
        elif self._done.any() and self.autoreset_mode == AutoresetMode.DISABLED:
            raise RuntimeError(f"sub-envs {np.flatnonzero(self._done)[:8].tolist()} ended; with autoreset disabled, "
                               "reset them with reset(options={'reset_mask': ...}) before stepping")
        else:
            resetting = np.zeros(n, dtype=bool)
        act = np.flatnonzero(~resetting)
        if resetting.any():
            self._reset_envs(np.flatnonzero(resetting))
        prev = self._rel(self._atom)
        start = self._atom[act] + phys["start_rel_nm"][act]
        end = self._atom[act] + phys["end_rel_nm"][act]
        out = self.sim.lateral_manipulations(act, start, end, phys["bias_mV"][act], phys["conductance_uA_per_V"][act])
        self._observe(act)
        self._steps[act] += 1
        obs = self._obs()
        error = np.linalg.norm(self._atom - self._target, axis=1)
        success = np.zeros(n, dtype=bool)
        success[act] = error[act] < self.threshold_nm
        lost = np.zeros(n, dtype=bool)
        reward = np.zeros(n)
        reward[act] = self.compute_reward(obs["achieved_goal"][act], obs["desired_goal"][act],
                                          {"prev_achieved_goal": prev[act], "adatom_lost": lost[act]})
        terminated = success.copy()
        truncated = ~terminated & ~resetting & (self._steps >= self.max_steps)
        manipulated = ~resetting
        step_info: dict[str, np.ndarray] = {
            "prev_achieved_goal": prev, "is_success": success, "adatom_lost": lost,
            "tip_start_nm": _scatter(start, act, (n, 2)), "tip_end_nm": _scatter(end, act, (n, 2)),
            "bias_mV": np.where(manipulated, phys["bias_mV"], 0.0),
            "conductance_uA_per_V": np.where(manipulated, phys["conductance_uA_per_V"], 0.0),
            "n_hops": _scatter(out.n_hops, act, (n,)), "captured": _scatter(out.captured, act, (n,)),
            "chain_broken": _scatter(out.chain_broken, act, (n,)), "picked_up": _scatter(out.picked_up, act, (n,)),
            "tip_crash": _scatter(out.tip_crash, act, (n,)),
        }
        info = {**self._state_info(), **step_info}
        every = np.ones(n, dtype=bool)
        masks = {k: (manipulated if k in _STEP_KEYS else every) for k in info}
        ended = terminated | truncated
        self._done = ended.copy()  # (a same-step reset below clears its entries)
        if self.autoreset_mode == AutoresetMode.SAME_STEP and ended.any():
            idx = np.flatnonzero(ended)
            final_obs = np.full(n, None, dtype=object)
            last = {k: v[idx].copy() for k, v in obs.items()}
            for j, i in enumerate(idx):
                final_obs[i] = {k: v[j] for k, v in last.items()}
            final_info = self._with_masks({k: v.copy() for k, v in info.items()},
                                          {k: masks[k] & ended for k in info})
            self._reset_envs(idx)
            obs = self._obs()
            info = {**info, **self._state_info()}  # the state keys now describe the new episodes
            info = self._with_masks(info, masks)
            info.update({"final_obs": final_obs, "_final_obs": ended.copy(), "final_info": final_info,
                         "_final_info": ended.copy()})
        else:
            info = self._with_masks(info, masks)
        return obs, reward, terminated, truncated, info

    def compute_reward(self, achieved_goal, desired_goal, info):
        """The step reward of one or a batch of goals (:func:`~atomlib.rewards.compute_reward`), as the single
        env's."""
        return rewards.compute_reward(achieved_goal, desired_goal, info, a_nm=self.a_nm,
                                      directional_weight=self.directional_weight)


def fixed_actions(venv: AtomManipulationVectorEnv, obs: dict[str, np.ndarray], *, bias_mV: float = 10.0,
                  conductance_uA_per_V: float = 6.0, scale: float = 1.0, overshoot_nm: float = 0.1) -> np.ndarray:
    """The actions of fixed manipulation parameters for a batch of observations: tip from the adatom to
    ``scale``·target + ``overshoot_nm`` along it (clipped to the action box), bias and conductance clipped to the
    species' ranges. The vector form of :class:`atomlib.policies.FixedPolicy` (the defaults: the paper's baseline);
    ``fixed_actions(venv, obs, **dataclasses.asdict(policy))`` applies one."""
    v = np.asarray(obs["desired_goal"], float) - np.asarray(obs["achieved_goal"], float)
    d = np.linalg.norm(v, axis=1, keepdims=True)
    u = np.divide(v, d, out=np.zeros_like(v), where=d > 1e-12)
    end = np.clip(scale * v + overshoot_nm * u, -venv.end_range_nm, venv.end_range_nm)
    (vlo, vhi), (glo, ghi) = venv.species.bias_mV, venv.species.conductance_uA_per_V
    return venv.physical_to_action(np.zeros(2), end, float(np.clip(bias_mV, vlo, vhi)),
                                   float(np.clip(conductance_uA_per_V, glo, ghi)))


def evaluate_vector(act, venv: AtomManipulationVectorEnv, episodes: int, seed: int | None = 0) -> dict[str, Any]:
    """Run ``episodes`` episodes on the vector env and summarise them as :func:`atomlib.policies.evaluate_policy`.

    ``act(venv, obs) -> actions`` maps a batch of observations to (num_envs, 6) actions. The episodes run in
    waves: reset every sub-env (seeded with ``seed`` the first time), step until each has ended one episode,
    keep that episode (in the last wave, those of the first sub-envs only, whatever their outcome). Returns
    ``success_rate``, ``success_stderr``, ``mean_error_nm`` (observed, successes), ``mean_steps``,
    ``nearest_site_rate``, ``true_mean_error_nm``, ``episodes`` and the per-episode arrays ``success``,
    ``error_nm`` (observed at the end), ``true_error_nm``, ``steps`` and ``on_nearest_site`` (truth: the adatom
    ended on the site nearest the target).
    """
    if isinstance(episodes, bool) or int(episodes) != episodes or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    n = venv.num_envs
    cols: dict[str, list[np.ndarray]] = {"success": [], "error_nm": [], "true_error_nm": [], "steps": [],
                                         "nearest": []}
    done_total, first = 0, True
    while done_total < episodes:
        obs, _ = venv.reset(seed=seed if first else None)
        first = False
        ended = np.zeros(n, dtype=bool)
        res = {k: np.zeros(n) for k in cols}
        for t in range(1, venv.max_steps + 1):
            obs, _, term, trunc, info = venv.step(act(venv, obs))
            final = info.get("final_info", info)  # same-step autoreset: the ended episodes' info
            new = (term | trunc) & ~ended
            for key, src in (("error_nm", "error_nm"), ("true_error_nm", "true_error_nm"),
                             ("nearest", "true_on_nearest_site")):
                res[key][new] = final[src][new]
            res["success"][new] = term[new]
            res["steps"][new] = t
            ended |= new
            if ended.all():
                break
        take = min(n, episodes - done_total)
        for k, col in cols.items():
            col.append(res[k][:take])
        done_total += take
    out = {k: np.concatenate(v) for k, v in cols.items()}
    succ = out["success"].astype(bool)
    p = float(succ.mean())
    return {
        "episodes": int(episodes), "success_rate": p, "success_stderr": float(np.sqrt(p * (1 - p) / episodes)),
        "mean_error_nm": float(out["error_nm"][succ].mean()) if succ.any() else None,
        "mean_steps": float(out["steps"].mean()),
        "nearest_site_rate": float(out["nearest"][succ].mean()) if succ.any() else None,
        "true_mean_error_nm": float(out["true_error_nm"][succ].mean()) if succ.any() else None,
        "success": succ, "error_nm": out["error_nm"], "true_error_nm": out["true_error_nm"],
        "steps": out["steps"].astype(int), "on_nearest_site": out["nearest"].astype(bool),
    }


def _autoreset_mode(mode: str | AutoresetMode) -> AutoresetMode:
    """An AutoresetMode from itself, its value (``"NextStep"``) or its name (``"next_step"``)."""
    if isinstance(mode, AutoresetMode):
        return mode
    for m in AutoresetMode:
        if mode in (m.value, m.name, m.name.lower()):
            return m
    allowed = [m.name.lower() for m in AutoresetMode]
    raise ValueError(f"autoreset_mode must be an AutoresetMode or one of {allowed}, got {mode!r}")


def _scatter(values: np.ndarray, idx: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``values`` of the sub-envs ``idx`` in a zero array of the full ``shape``."""
    full = np.zeros(shape, dtype=np.asarray(values).dtype)
    full[idx] = values
    return full
