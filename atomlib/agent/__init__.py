"""The learning agent: soft actor-critic with Hindsight Experience Replay and Emphasizing Recent Experience.

``sac`` holds the configuration and the agent (``networks`` its MLPs, ``frame`` the aligned action frame,
``sac_reference`` the same update through autograd), ``replay`` the buffer with HER and ERE, ``train`` the loop,
checkpoints and resume, ``reexplore`` the reaction to a drop in success, ``curves`` the
rolling success and whether a learnt task was kept, ``checkpoint`` the file format.
"""

from atomlib.agent.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from atomlib.agent.curves import episodes_to_threshold, learnt_stability, rolling_metrics
from atomlib.agent.replay import Batch, ReplayBuffer, ere_window_sizes, her_future_offsets, recent_indices
from atomlib.agent.sac import SACAgent, SACConfig
from atomlib.agent.train import Trainer, load_agent, train

__all__ = [
    "Batch",
    "CheckpointError",
    "ReplayBuffer",
    "SACAgent",
    "SACConfig",
    "Trainer",
    "episodes_to_threshold",
    "ere_window_sizes",
    "her_future_offsets",
    "learnt_stability",
    "load_agent",
    "load_checkpoint",
    "recent_indices",
    "rolling_metrics",
    "save_checkpoint",
    "train",
]
