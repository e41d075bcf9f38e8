"""atomlib: autonomous atom manipulation with deep reinforcement learning.

A calibrated simulated STM (the default backend), a goal-conditioned gymnasium environment, reference
policies, and (in later modules) SAC + HER + ERE, the current-trace classifier, planners and microscope drivers.
"""

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

if "atomlib/AtomManipulation-v0" not in registry:
    register(id="atomlib/AtomManipulation-v0", entry_point="atomlib.env:AtomManipulationEnv", max_episode_steps=None)
