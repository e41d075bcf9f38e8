"""The training loop: episodes on any backend, SAC updates at the end of each episode, the episode log,
checkpoints, resume, and tip schedules.

One episode (the paper's Methods):

1. at a scheduled episode, switch the simulated tip (``backend.set_tip``) without touching the agent;
2. reset the env, act with the stochastic policy until success, N manipulations, or a lost adatom;
3. write the episode to the log (append-only, atomic: a killed process loses at most this episode);
4. store the episode in the replay buffer and run ``updates_per_step`` rounds of K = (episode length) SAC
   updates, the k-th of each round on a minibatch from the ERE window c_k, with HER relabellings added;
5. with ``SACConfig.reexplore_drop`` > 0, watch the rolling success: when it drops, re-explore
   (:mod:`atomlib.agent.reexplore`: α raised, optionally sampling only what came after the drop began); with
   ``SACConfig.settled_lr_scale`` < 1, once the success holds at ``settled_success`` the updates take smaller
   steps until the next re-exploration;
6. every ``checkpoint_every`` episodes (and at the end), write the checkpoint atomically.

``Trainer(..., out_dir=D, resume=True)`` continues from ``D/checkpoint.pt``: the episodes logged after it are
moved aside (``log/superseded/``) and run again; on the simulator they come out exactly as in an uninterrupted
run, since every random state and the simulator itself are in the checkpoint.

``run(..., stop=token)`` (an :class:`~atomlib.events.StopToken`, e.g. a live view's Stop button) ends the run
after the manipulation in flight: an episode it cuts short is neither logged nor learnt from, and the
checkpoint written then holds the state from before that episode (the env, the sample of a simulator and every
random state as they were when it began), so a resume runs it again: every episode is logged exactly once,
and on the simulator the resumed run repeats the uninterrupted one. ``run(..., observer=f)`` hands ``f`` the
run's :mod:`atomlib.events` (the env's scans, targets and manipulations, and each episode's end).
"""

from __future__ import annotations

import json
import math
import os
import pickle
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from atomlib.agent.checkpoint import (
    CheckpointError,
    arrays_to_tensors,
    checkpoint_path,
    load_checkpoint,
    load_env_state,
    save_checkpoint,
    tensors_to_arrays,
)
from atomlib.agent.curves import episodes_to_threshold, learnt_stability, rolling_metrics
from atomlib.agent.reexplore import Reexploration
from atomlib.agent.replay import ReplayBuffer, ere_window_sizes
from atomlib.agent.sac import SACAgent, SACConfig
from atomlib.data.safeload import read_regular_file
from atomlib.data.schema import row_from_step, wall_clock_s
from atomlib.data.store import EpisodeLog, atomic_write_bytes
from atomlib.events import (
    EpisodeEnded,
    RunEnded,
    RunObserver,
    StopToken,
    attached,
    check_stop,
    emit,
    observers_of,
)
from atomlib.sim.presets import parse_tip_schedule

__all__ = [
    "RUN_FILE",
    "Trainer",
    "episodes_to_threshold",
    "learnt_stability",
    "load_agent",
    "rolling_metrics",
    "train",
]

RUN_FILE = "run.json"
RUN_FILE_MAX_BYTES = 2**20
"""Largest run.json read (bytes)."""
LOG_DIR = "log"


# -- the trainer --------------------------------------------------------------------------------------------
@dataclass
class EpisodeResult:
    """What one training episode did."""

    episode: int
    steps: int
    success: bool
    error_nm: float
    episode_return: float
    tip: str
    updates: int


def _diff(a: Any, b: Any, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """(key, a value, b value) for every leaf where two JSON-like dicts differ; keys dotted."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [(prefix[:-1], a, b)]


def _tip_name(backend: Any) -> str:
    tip = getattr(backend, "tip", None)
    return str(getattr(tip, "name", "unknown")) if tip is not None else "unknown"


class Trainer:
    """SAC + HER + ERE training on an :class:`~atomlib.env.AtomManipulationEnv` (or any env of its contract).

    Parameters
    ----------
    env : the environment (any backend; tip schedules need a backend with ``set_tip``, the simulator's).
    config : the hyper-parameters; None means :meth:`SACConfig.recommended` (``SACConfig()`` is the paper's).
    seed : seeds the agent and the env's first reset.
    out_dir : run folder (``run.json``, ``checkpoint.pt``, ``log/``); None keeps nothing on disk.
    resume : continue from ``out_dir/checkpoint.pt`` (a fresh start if there is none yet).
    tip_schedule : [(episode, tip), ...] or ``"0:tip1,800:tip2"``; the tip is switched before that episode.
    run_info : extra run parameters (e.g. the CLI's tip, species, fast) stored in ``run.json`` and required to
        match on resume.
    durable : fsync log files and checkpoints (see :class:`~atomlib.data.store.EpisodeLog`).
    checkpoint_every : write the checkpoint every this many episodes (and at the end of :meth:`run`).
    torch_threads : ``torch.set_num_threads`` value (1: deterministic and polite on a shared machine); None
        leaves it.
    """

    def __init__(
        self,
        env,
        config: SACConfig | None = None,
        *,
        seed: int = 0,
        out_dir: str | os.PathLike | None = None,
        resume: bool = False,
        tip_schedule: str | Sequence[tuple[int, str]] | None = None,
        run_info: dict[str, Any] | None = None,
        durable: bool = True,
        torch_threads: int | None = 1,
        checkpoint_every: int = 50,
    ) -> None:
        self.config = config if config is not None else SACConfig.recommended()
        if not isinstance(self.config, SACConfig):
            raise TypeError(f"config must be a SACConfig, got {type(self.config).__name__}")
        if isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, int) or checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be a positive integer (episodes), got {checkpoint_every!r}")
        self.checkpoint_every = checkpoint_every
        if torch_threads is not None:
            torch.set_num_threads(int(torch_threads))
        self.env = env
        self.base = env.unwrapped
        self.seed = int(seed)
        # Nothing of the run draws from torch's global generator (the agent has its own), but the checkpoint keeps
        # its state for an exact resume: seeded, that state (and so the checkpoint file) is the same for a seed.
        torch.manual_seed(self.seed)
        self.tip_schedule = parse_tip_schedule(tip_schedule)
        self.backend = getattr(self.base, "backend", None)
        if self.tip_schedule and not callable(getattr(self.backend, "set_tip", None)):
            raise ValueError("a tip schedule needs a backend that can change its tip (set_tip), i.e. the simulator")
        obs_space = env.observation_space
        self.obs_dim = int(np.prod(obs_space["observation"].shape))
        self.goal_dim = int(np.prod(obs_space["desired_goal"].shape))
        self.action_dim = int(np.prod(env.action_space.shape))
        end_range_nm = getattr(self.base, "end_range_nm", None)
        if self.config.action_frame != "env" and end_range_nm is None:
            raise ValueError(f"action_frame={self.config.action_frame!r} needs an env with a tip-end range "
                             f"(end_range_nm); {type(self.base).__name__} has none")
        start_range_nm = getattr(self.base, "start_range_nm", None)
        if self.config.landing_model and start_range_nm is None:
            raise ValueError(f"landing_model needs an env with a tip-start range (start_range_nm); "
                             f"{type(self.base).__name__} has none")
        self.agent = SACAgent(self.config, self.obs_dim, self.goal_dim, self.action_dim, seed=self.seed,
                              end_range_nm=end_range_nm, start_range_nm=start_range_nm)
        self.buffer = ReplayBuffer(self.config.buffer_size, self.obs_dim, self.goal_dim, self.action_dim)
        self.reward_fn = self.base.compute_reward
        self.terminal_fn = self._make_terminal_fn()
        self.episode = 0
        self.history: dict[str, list] = {"success": [], "error_nm": [], "steps": [], "return": [], "tip": []}
        self.durable = bool(durable)
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.run_info = {
            "seed": self.seed,
            "config": self.config.to_dict(),
            "tip_schedule": [list(x) for x in self.tip_schedule],
            "env": self._env_description(),
            **(run_info or {}),
        }
        self.reexploration = Reexploration.from_config(self.config)
        self.log: EpisodeLog | None = None
        self.resumed_from: int | None = None
        self._episode_start: dict[str, Any] | None = None
        if self.out_dir is not None:
            self._open_run_dir(resume)

    # -- setup --------------------------------------------------------------------------------------------
    def _make_terminal_fn(self) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        f = getattr(self.base, "compute_terminated", None)
        if callable(f):
            return lambda ach, des: np.asarray(f(ach, des, {}), dtype=bool)
        thr = float(self.base.threshold_nm)
        # The env's success test (error < a/√3), applied to relabelled goals.
        return lambda ach, des: np.linalg.norm(np.asarray(ach, float) - np.asarray(des, float), axis=-1) < thr

    def _env_description(self) -> dict[str, Any]:
        b = self.base
        return {"class": type(b).__name__, "species": getattr(getattr(b, "species", None), "key", None),
                "max_steps": getattr(b, "max_steps", None), "fast": getattr(b, "fast", None),
                "obs_dim": self.obs_dim, "goal_dim": self.goal_dim, "action_dim": self.action_dim}

    def _open_run_dir(self, resume: bool) -> None:
        d = self.out_dir
        d.mkdir(parents=True, exist_ok=True)
        ck = checkpoint_path(d)
        run_file = d / RUN_FILE
        has_log = (d / LOG_DIR / "rows").is_dir() and any((d / LOG_DIR / "rows").glob("ep-*.parquet"))
        if not resume and (ck.exists() or has_log or run_file.exists()):
            raise ValueError(f"{d} already holds a training run; pass resume=True (--resume) or choose another folder")
        # A checkpoint write killed before its rename leaves a partial temporary: never read, removed here.
        for tmp in d.glob(f".{ck.name}.tmp-*"):
            tmp.unlink(missing_ok=True)
        if run_file.exists():
            try:
                saved = json.loads(read_regular_file(run_file, RUN_FILE_MAX_BYTES, "run file").decode())
            except (OSError, ValueError) as exc:  # UnsafeFileError, JSONDecodeError, UnicodeDecodeError
                raise CheckpointError(f"{run_file} is unreadable: {str(exc)[:300]}") from None
            if not isinstance(saved, dict):
                raise CheckpointError(f"{run_file} must hold a JSON object, got {type(saved).__name__}")
            self._check_run_matches(saved, str(run_file))
        else:
            atomic_write_bytes(run_file, (json.dumps(self.run_info, indent=1) + "\n").encode(), self.durable)
        self.log = EpisodeLog(d / LOG_DIR, durable=self.durable)
        if resume and ck.exists():
            self.load(ck)
        # Episodes logged after the checkpoint are run again: keep their first record aside, not in the log.
        moved = self.log.supersede(self.episode)
        if moved:
            print(f"resume: episodes {moved[0]}–{moved[-1]} were logged after the last checkpoint (episode "
                  f"{self.episode}); moved to {self.log.root / 'superseded'} and run again", file=sys.stderr)

    def _check_run_matches(self, saved: dict[str, Any], where: str) -> None:
        now = json.loads(json.dumps(self.run_info))
        if isinstance(saved.get("config"), dict):  # an earlier version's fields, dropped or refused (from_dict)
            try:
                saved = {**saved, "config": SACConfig.from_dict(saved["config"]).to_dict()}
            except (TypeError, ValueError) as exc:
                raise CheckpointError(f"the run in {where} holds an invalid config: {exc}") from None
        diff = _diff(saved, now)
        if diff:
            detail = "; ".join(f"{k}: saved {a!r}, now {b!r}" for k, a, b in diff)
            raise CheckpointError(f"the run in {where} does not match this one ({detail}); "
                                  "pass the same options as the original run")

    # -- one episode --------------------------------------------------------------------------------------
    def _apply_schedule(self, episode: int) -> None:
        for ep, tip in self.tip_schedule:
            if ep == episode:
                self.backend.set_tip(tip)

    def run_episode(self, *, observers: tuple[RunObserver, ...] = (),
                    stop: StopToken | None = None) -> EpisodeResult | None:
        """Run one episode, log it, learn from it, checkpoint if due.

        With ``stop``: None when a stop came before the episode ended (it is then dropped, see the module
        docstring). ``observers`` get the episode's end (:class:`~atomlib.events.EpisodeEnded`).
        """
        e = self.episode
        if stop is not None:
            # The state a checkpoint must hold if this episode is cut short; cheap (< 1 ms on the simulator).
            self._episode_start = self._start_state()
        if e > 0:
            self._apply_schedule(e)
        obs, info = self.env.reset(seed=self.seed if e == 0 else None)
        scans = int(info.get("scans", 0))
        if e == 0:
            # Episode 0's entry applies after the seeded reset, which restarts a simulator the env owns.
            self._apply_schedule(0)
        T_max = int(getattr(self.base, "max_steps", 1000))
        O, A, D, ACT, R, O2, A2, TERM = ([] for _ in range(8))
        rows, traces = [], []
        before_obs = info.get("adatom_nm")
        before_true = info.get("true_adatom_nm")
        tip = _tip_name(self.backend)
        source = "sim" if hasattr(self.backend, "true_adatom_positions_nm") else type(self.backend).__name__.lower()
        ret = 0.0
        for t in range(T_max):
            a = self.agent.act(obs["observation"], obs["desired_goal"])
            nobs, r, term, trunc, info = self.env.step(a)
            O.append(obs["observation"]), A.append(obs["achieved_goal"]), D.append(obs["desired_goal"])
            ACT.append(a), R.append(r), O2.append(nobs["observation"]), A2.append(nobs["achieved_goal"])
            TERM.append(float(term))
            ret += float(r)
            if self.log is not None:
                rows.append(self._row(e, t, tip, source, a, r, term, trunc, info, before_obs, before_true))
                traces.append(info.get("current_A"))
            before_obs, before_true = info.get("adatom_nm"), info.get("true_adatom_nm")
            obs = nobs
            scans += int(info.get("scans", 0))
            if term or trunc:
                break
            if stop is not None and stop.requested:
                return None
        steps = t + 1
        success = bool(info.get("is_success", False))
        if self.log is not None:
            self.log.append_episode(rows, traces)
        self.buffer.add_episode(O, A, D, ACT, R, O2, A2, TERM)
        if self.config.landing_model:
            self._fit_landing_model(steps)
        n_upd = self._learn(steps)
        self.history["success"].append(success)
        self.history["error_nm"].append(float(info.get("error_nm", math.nan)))
        self.history["steps"].append(steps)
        self.history["return"].append(ret)
        self.history["tip"].append(tip)
        self.episode += 1
        scale = self.reexploration.lr_scale
        if self.reexploration.after_episode(self.history["success"], self.episode):
            self.agent.reexplore()
        if self.reexploration.lr_scale != scale:
            self.agent.scale_learning_rate(self.reexploration.lr_scale)
        if self.out_dir is not None and self.episode % self.checkpoint_every == 0:
            self.save()
        emit(observers, EpisodeEnded(e, success, self.history["error_nm"][-1], steps, scans))
        return EpisodeResult(e, steps, success, self.history["error_nm"][-1], ret, tip, n_upd)

    def _row(self, e, t, tip, source, a, r, term, trunc, info, before_obs, before_true) -> dict[str, Any]:
        meta = info.get("manipulation_metadata") or {}
        return row_from_step(
            source, e, t, tip=tip, target_nm=info.get("target_nm"), atom_before_nm=before_obs,
            atom_after_nm=info.get("adatom_nm"), true_atom_before_nm=before_true,
            true_atom_after_nm=info.get("true_adatom_nm"), tip_start_nm=info.get("tip_start_nm"),
            tip_end_nm=info.get("tip_end_nm"), bias_mV=info.get("bias_mV", math.nan),
            conductance_uA_per_V=info.get("conductance_uA_per_V", math.nan), action=a, reward=float(r),
            success=bool(info.get("is_success", False)), error_nm=info.get("error_nm", math.nan),
            true_error_nm=info.get("true_error_nm", math.nan), terminated=bool(term), truncated=bool(trunc),
            adatom_lost=bool(info.get("adatom_lost", False)), scanned=bool(info.get("scanned", True)),
            n_scans=int(info.get("scans", -1)), classifier_prob=info.get("classifier_prob", math.nan),
            true_n_hops=int(meta.get("n_hops", -1)), timestamp_s=wall_clock_s())

    def _fit_landing_model(self, episode_length: int) -> dict[str, float] | None:
        """Refit the agent's landing model (``SACConfig.landing_model``) to the manipulations in the window the
        updates sample (after a re-exploration that forgets, the new tip's only) and hand it to the agent.

        Each stored transition is a drag: commanded start s and end e (relative to the observed adatom), the
        adatom's observed displacement D. Along the path û = (e − s)/|e − s| the simulator's adatom ends at
        s + (e − s)/k − ℓû when it follows the tip, so (D − s)·û = |e − s|/k − ℓ is fitted to the drags that
        followed (:func:`atomlib.policies.fit_landing_model`: windows about moved = travel, or with
        ``SACConfig.landing_prior`` the posterior mean from the first drag on, its windows about the prior's
        prediction). The agent keeps its last model when fewer than 20 drags fit without a prior (at the start,
        the offset from the target). The model is a function of the buffer, the window and nothing else; the
        checkpoint holds it with the agent."""
        from atomlib.policies import drags_along_path, fit_landing_model

        b = self.buffer
        n = self.reexploration.sample_window(len(b), self.history["steps"], episode_length)
        if self.config.landing_window == "tip":
            n = min(n, self._tip_window(episode_length))
        idx = (b.ptr - 1 - np.arange(n)) % b.capacity
        a = b.action[idx].astype(np.float64)
        travel, moved = drags_along_path(a[:, 0:2] * self.agent.start_range_nm, a[:, 2:4] * self.agent.end_range_nm,
                                         b.next_achieved_goal[idx] - b.achieved_goal[idx])
        fit = fit_landing_model(travel, moved, prior=self.config.landing_prior)
        if fit is not None:
            self.agent.set_geometry(fit)
        return fit

    def _tip_window(self, episode_length: int) -> int:
        """How many of the most recent transitions this run stored on the tip in use: the current episode's and
        those of the trailing episodes of the history on a tip of the same name (a fine-tuning's history starts
        empty: its own episodes only, whatever the loaded buffer holds)."""
        tip, tips = _tip_name(self.backend), self.history["tip"]
        first = len(tips)
        while first > 0 and tips[first - 1] == tip:
            first -= 1
        return min(len(self.buffer), int(sum(self.history["steps"][first:])) + episode_length)

    def _learn(self, episode_length: int) -> int:
        """K = updates_per_step × episode length SAC updates after an episode, each from an ERE window.

        The paper's ERE schedule has K = T windows c_k = max(N·η^(k·1000/T), c_min), k = 0 … T − 1, for an episode
        of T manipulations. With ``updates_per_step`` m > 1 the agent runs m rounds of exactly those T windows, so
        that the emphasis on recent experience stays the paper's: stretching the exponent over m·T updates instead
        would send most updates to the newest c_min transitions and overfit them (measured: worse precision).
        """
        c = self.config
        n = len(self.buffer)
        if n == 0 or n < c.learning_starts:
            return 0
        n = self.reexploration.sample_window(n, self.history["steps"], episode_length)
        m = c.updates_per_step
        if c.ere:
            windows = np.tile(ere_window_sizes(n, episode_length, c.ere_eta, c.ere_c_min), m)
        else:
            windows = np.full(m * episode_length, n)
        her_goals = c.her_goals if c.her else 0
        recent = None
        if c.recent_share > 0:
            recent = (int(round(c.recent_share * c.batch_size)), min(n, self._tip_window(episode_length)))
        for w in windows:
            batch = self.buffer.sample(c.batch_size, self.agent.rng, window=int(w), recent=recent,
                                       her_goals=her_goals, reward_fn=self.reward_fn, terminal_fn=self.terminal_fn)
            self.agent.update(batch)
        return len(windows)

    # -- running ------------------------------------------------------------------------------------------
    def run(self, episodes: int, *, progress: bool = True, callback: Callable[[EpisodeResult], Any] | None = None,
            observer: RunObserver | Sequence[RunObserver] | None = None, stop: StopToken | None = None) -> dict[str, Any]:
        """Train until ``episodes`` episodes in total are done (counting those before a resume); returns the summary.

        ``observer``: one or more callables given the run's :mod:`atomlib.events` (attached to the env for the
        run). ``stop``: a :class:`~atomlib.events.StopToken` ending the run after the manipulation in flight;
        the summary then says ``stopped`` (True or False).
        """
        if int(episodes) != episodes or episodes < 1:
            raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
        observers, stop = observers_of(observer), check_stop(stop)
        t0 = time.perf_counter()
        start = self.episode
        bar = tqdm(total=int(episodes), initial=start, desc="train", file=sys.stderr, disable=not progress,
                   mininterval=1.0, dynamic_ncols=True)
        cut_short = stopped = False
        try:
            with attached(self.base, observers):
                while self.episode < episodes:
                    if stop is not None and stop.requested:
                        stopped = True
                        break
                    res = self.run_episode(observers=observers, stop=stop)
                    if res is None:
                        stopped = cut_short = True
                        break
                    bar.update()
                    if progress and self.episode % 20 == 0:
                        s = self.summary()
                        bar.set_postfix(success=f"{s['rolling100_success']:.2f}",
                                        err=f"{s['rolling100_mean_error_nm'] or float('nan'):.3f}", tip=res.tip,
                                        refresh=False)
                    if callback is not None:
                        callback(res)
        finally:
            bar.close()
        if self.out_dir is not None and cut_short:
            self._save_episode_start()
        elif self.out_dir is not None and self.episode % self.checkpoint_every != 0:
            self.save()
        out = self.summary()
        out["episodes_this_run"] = self.episode - start
        out["wall_s"] = round(time.perf_counter() - t0, 3)
        if stop is not None:
            out["stopped"] = stopped
        emit(observers, RunEnded("stopped" if stopped else "finished", "train", out))
        return out

    def _env_blob(self) -> bytes | None:
        """The env pickled (a simulator's sample with it), or None where it holds sockets or handles."""
        try:
            return pickle.dumps(self.base, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception:  # noqa: BLE001 - a hardware backend holds sockets/handles: keep only its env's RNG
            return None

    def _start_state(self) -> dict[str, Any]:
        """What an episode changes before it ends: the env (with a simulator's sample) and the random states."""
        return {"env_pickle": self._env_blob(), "env_np_random": self.base.np_random.bit_generator.state,
                "torch_global_rng": torch.get_rng_state(), "agent_np_rng": self.agent.rng.bit_generator.state}

    def _save_episode_start(self) -> Path:
        """The checkpoint of a run stopped inside an episode: this trainer's state as the episode began.

        The agent, the replay buffer and the history change only at an episode's end, so they are the
        current ones; the env and the random states come from :meth:`_start_state`.
        """
        snap = self._episode_start
        state = self.state_dict()
        state["agent"]["np_rng"] = snap["agent_np_rng"]
        state.update({k: snap[k] for k in ("env_pickle", "env_np_random", "torch_global_rng")})
        return save_checkpoint(self.out_dir, state, self.durable)

    def summary(self) -> dict[str, Any]:
        """Episodes so far, final rolling-100 success and mean error (nm), updates, α, the run folder."""
        h = self.history
        rate, err = rolling_metrics(h["success"], h["error_nm"]) if h["success"] else (np.array([math.nan]), np.array([math.nan]))
        e = float(err[-1])
        return {
            "episodes": self.episode,
            "rolling100_success": float(rate[-1]),
            "rolling100_mean_error_nm": None if math.isnan(e) else e,
            "updates": self.agent.n_updates,
            "transitions": len(self.buffer),
            "alpha": self.agent.alpha,
            "reexplorations": list(self.reexploration.starts),
            "settled": list(self.reexploration.settles),
            "tip": h["tip"][-1] if h["tip"] else _tip_name(self.backend),
            "resumed_from": self.resumed_from,
            "out": str(self.out_dir) if self.out_dir is not None else None,
        }

    # -- checkpoints --------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly (see :mod:`atomlib.agent.checkpoint`)."""
        return {
            "config": self.config.to_dict(),
            "run": json.loads(json.dumps(self.run_info)),
            "episodes_done": self.episode,
            "agent": self.agent.state_dict(),
            "replay": arrays_to_tensors(self.buffer.state_dict()),
            "history": {k: list(v) for k, v in self.history.items()},
            "reexplore": self.reexploration.state_dict(),
            "env_pickle": self._env_blob(),
            "env_np_random": self.base.np_random.bit_generator.state,
            "torch_global_rng": torch.get_rng_state(),
        }

    def save(self, path: str | os.PathLike | None = None) -> Path:
        """Write the checkpoint (default: ``out_dir/checkpoint.pt``) atomically."""
        if path is None:
            if self.out_dir is None:
                raise ValueError("no out_dir: pass a checkpoint path")
            path = self.out_dir
        return save_checkpoint(path, self.state_dict(), self.durable)

    def load(self, path: str | os.PathLike) -> None:
        """Continue from a checkpoint written by :meth:`save`; ``CheckpointError`` if it does not fit this run."""
        ck = load_checkpoint(path)
        where = str(checkpoint_path(path))
        try:
            saved_cfg = SACConfig.from_dict(ck["config"])
        except (TypeError, ValueError) as exc:
            raise CheckpointError(f"checkpoint {where} holds an invalid config: {exc}") from None
        if saved_cfg != self.config:
            detail = "; ".join(f"{k}: saved {a!r}, now {b!r}" for k, a, b in _diff(saved_cfg.to_dict(), self.config.to_dict()))
            raise CheckpointError(f"checkpoint {where} was trained with another config ({detail}); "
                                  "pass the same options as the original run")
        if "run" in ck:
            self._check_run_matches(ck["run"], where)
        try:
            self.agent.load_state_dict(ck["agent"])
            self.buffer.load_state_dict(tensors_to_arrays(ck["replay"]))
        except (KeyError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"checkpoint {where} does not fit this agent: {exc}") from None
        restored = load_env_state(ck, where, type(self.base).__module__)
        if restored is not None:
            if type(restored) is not type(self.base):
                raise CheckpointError(f"checkpoint {where} holds a {type(restored).__name__} env, this run has "
                                      f"{type(self.base).__name__}")
            # Restore in place: callers (and wrappers) keep their reference to this env object, and its observers.
            self.base.__dict__.update({k: v for k, v in restored.__dict__.items() if k != "observers"})
            self.backend = getattr(self.base, "backend", None)
        else:
            self.base.np_random.bit_generator.state = ck["env_np_random"]
        torch.set_rng_state(ck["torch_global_rng"])
        self.history = {k: list(v) for k, v in ck["history"].items()}
        self.episode = int(ck["episodes_done"])
        self.reexploration.load_state_dict(ck.get("reexplore", {"starts": [], "active": False}))
        self.agent.scale_learning_rate(self.reexploration.lr_scale)
        self.resumed_from = self.episode


def train(
    env,
    config: SACConfig | None = None,
    *,
    episodes: int,
    seed: int = 0,
    out_dir: str | os.PathLike | None = None,
    resume: bool = False,
    tip_schedule: str | Sequence[tuple[int, str]] | None = None,
    progress: bool = True,
    run_info: dict[str, Any] | None = None,
    durable: bool = True,
    checkpoint_every: int = 50,
    observer: RunObserver | Sequence[RunObserver] | None = None,
    stop: StopToken | None = None,
) -> dict[str, Any]:
    """Train a SAC + HER + ERE agent for ``episodes`` episodes in total and return the summary dict.

    See :class:`Trainer` for the arguments and :meth:`Trainer.run` for ``observer`` and ``stop``; the summary
    holds ``episodes``, ``rolling100_success``, ``rolling100_mean_error_nm``, ``wall_s``, ``updates``,
    ``alpha`` and ``out`` (and ``stopped`` when given a ``stop``).
    """
    tr = Trainer(env, config, seed=seed, out_dir=out_dir, resume=resume, tip_schedule=tip_schedule,
                 run_info=run_info, durable=durable, checkpoint_every=checkpoint_every)
    return tr.run(episodes, progress=progress, observer=observer, stop=stop)


def load_agent(path: str | os.PathLike) -> tuple[SACAgent, dict[str, Any]]:
    """The agent of a checkpoint (file or run folder) and the checkpoint's run parameters.

    Raises ``CheckpointError`` when the file is missing, damaged or does not hold a fitting agent.
    """
    ck = load_checkpoint(path)
    where = str(checkpoint_path(path))
    try:
        cfg = SACConfig.from_dict(ck["config"])
        dims = [int(d) for d in ck["agent"]["dims"]]
        # the env's tip-end range; checkpoints of earlier versions held it in the config (2 nm unless changed)
        end_range_nm = ck["agent"].get("end_range_nm", ck["config"].get("end_range_nm", 2.0))
        agent = SACAgent(cfg, *dims, seed=0, end_range_nm=end_range_nm,
                         start_range_nm=ck["agent"].get("start_range_nm"))
        agent.load_state_dict(ck["agent"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint {where} does not hold a usable agent: {exc}") from None
    return agent, {"episodes_done": int(ck["episodes_done"]), **ck.get("run", {})}
