"""Stable-Baselines3's SAC with its HerReplayBuffer on atomlib's env: the honest peer of atomlib's own agent.

Same env (:class:`~atomlib.env.AtomManipulationEnv`, fast mode), same episode budget, updates at the end of each
episode, the hyper-parameters of a :class:`~atomlib.agent.sac.SACConfig` (the pipeline gives it the paper's
Table 1, :meth:`SACConfig.paper`: what a user of SB3 would start from). What SB3's SAC has no counterpart for is
left out: atomlib's action frame, one α per action component (SB3 tunes one α to the sum of their targets), the
averaged actor of the deterministic policy, ERE and the re-exploration after a drop in success.

SB3 needs the step infos to relabel rewards (``copy_info_dict=True``); a thin wrapper hands it only the keys
``compute_reward`` and the success count read, so SB3 does not deep-copy a current trace with every sampled
transition (in SB3's favour). SB3 is imported only when a peer is built (it is in the project's lock).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from atomlib.agent.sac import SACConfig
from atomlib.env import AtomManipulationEnv

__all__ = ["SB3Peer"]

_INFO_KEYS = ("prev_achieved_goal", "is_success", "error_nm")
"""The step-info keys SB3's HER relabelling and the episode count read."""


class _SlimInfo(gym.Wrapper):
    """The env with step infos cut to :data:`_INFO_KEYS` (see the module)."""

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        return obs, r, term, trunc, {k: info[k] for k in _INFO_KEYS}

    def compute_reward(self, achieved_goal, desired_goal, info):
        return self.env.unwrapped.compute_reward(achieved_goal, desired_goal, info)


class SB3Peer:
    """SB3 SAC + HER ('future', ``config.her_goals`` goals) trained on ``tip`` (sim seed and agent seed ``seed``).

    :meth:`train_to` trains until a number of episodes in total; :meth:`policy` is its deterministic policy
    (``obs -> action``) for :func:`atomlib.policies.evaluate_policy`; :attr:`history` holds each training
    episode's success, error and manipulations (``steps``); :attr:`updates` counts SB3's gradient steps.
    """

    def __init__(self, tip: str, seed: int, config: SACConfig | None = None) -> None:
        import torch
        from stable_baselines3 import SAC, HerReplayBuffer

        torch.set_num_threads(1)
        cfg = config if config is not None else SACConfig.paper()
        ups = int(cfg.updates_per_step)

        class SACPerStep(SAC):
            """SB3 SAC doing ``ups`` gradient steps per collected env step (gradient_steps=-1 gives one)."""

            def train(self, gradient_steps: int, batch_size: int = 64) -> None:
                super().train(gradient_steps * ups, batch_size)

        target = (sum(cfg.target_entropy_per_dim) if cfg.target_entropy_per_dim is not None
                  else cfg.target_entropy if cfg.target_entropy is not None else "auto")
        self.env = _SlimInfo(AtomManipulationEnv(tip=tip, sim_seed=int(seed), fast=True))
        self.env.reset(seed=int(seed))
        self.model = SACPerStep(
            "MultiInputPolicy", self.env, learning_rate=cfg.learning_rate, buffer_size=cfg.buffer_size,
            batch_size=cfg.batch_size, gamma=cfg.gamma, tau=cfg.tau, ent_coef=f"auto_{cfg.init_alpha}",
            target_entropy=target, train_freq=(1, "episode"), gradient_steps=-1, learning_starts=0,
            replay_buffer_class=HerReplayBuffer,
            replay_buffer_kwargs={"n_sampled_goal": cfg.her_goals, "goal_selection_strategy": "future",
                                  "copy_info_dict": True},
            policy_kwargs={"net_arch": list(cfg.hidden_sizes)}, seed=int(seed), verbose=0, device="cpu")
        # A logger of no outputs, set before learn(): SB3's default one makes an empty SB3-<date> folder in the
        # temporary directory at every learn() call.
        from stable_baselines3.common.logger import Logger

        self.model.set_logger(Logger(folder=None, output_formats=[]))
        self.history: dict[str, list] = {"success": [], "error_nm": [], "steps": []}

    @property
    def updates(self) -> int:
        """Gradient steps done."""
        return int(self.model._n_updates)

    @property
    def episodes(self) -> int:
        """Training episodes done."""
        return len(self.history["success"])

    def train_to(self, episodes: int) -> None:
        """Train until ``episodes`` episodes in total (nothing when as many are done).

        One ``learn()`` call per episode: with updates at each episode's end, a call of one timestep collects one
        whole episode, stores it and runs its updates. A callback that stops ``learn()`` in the middle instead
        returns before SB3 stores the step it stopped on and before that episode's updates, and leaves SB3's
        last observation behind the env's: each stretch would then cost the peer a transition and an episode of
        updates and start from a stale observation. So training in stretches is the same as in one go.
        """
        from stable_baselines3.common.callbacks import BaseCallback

        history = self.history

        class Episodes(BaseCallback):
            def _on_training_start(self) -> None:
                self.n_steps = 0

            def _on_step(self) -> bool:
                self.n_steps += 1
                for done, info in zip(self.locals["dones"], self.locals["infos"]):
                    if done:
                        history["success"].append(bool(info["is_success"]))
                        history["error_nm"].append(float(info["error_nm"]))
                        history["steps"].append(self.n_steps)
                        self.n_steps = 0
                return True

        while self.episodes < int(episodes):
            self.model.learn(total_timesteps=1, callback=Episodes(), reset_num_timesteps=False)

    def policy(self):
        """The deterministic policy, ``obs -> action``."""
        model = self.model

        def act(obs: dict[str, Any]) -> np.ndarray:
            return model.predict(obs, deterministic=True)[0]

        return act

    def close(self) -> None:
        self.env.close()
