"""Samplers for TorchRL replay buffers: backward chains (the paper's Algorithms 2-4).

One public sampler family per module, as in ``torchrl.data.replay_buffers.samplers``;
``_chains`` is the chain engine they share. Imports torch, tensordict and torchrl only.
"""

from torchrl_dqbs.samplers.backward import BackwardSampler
from torchrl_dqbs.samplers.episode import EpisodeBackwardSampler
from torchrl_dqbs.samplers.lanes import LaneSampler
from torchrl_dqbs.samplers.prioritized import PrioritizedBackwardSampler

__all__ = [
    "BackwardSampler",
    "EpisodeBackwardSampler",
    "LaneSampler",
    "PrioritizedBackwardSampler",
]
