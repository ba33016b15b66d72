"""DQBS (Deep Q-Learning with Backward SARSA) as TorchRL components.

- :class:`BackwardSampler`: chains of ``backward_steps`` batches, each the
  in-episode predecessors of the previous one, for a stock TorchRL buffer.
- :class:`PrioritizedBackwardSampler`: the same with a prioritized base batch
  and the paper's sub-trajectory priority update (Algorithm 4).
- :class:`SARSALoss`: the backward steps' loss, next to TorchRL's ``DQNLoss``.
"""
from torchrl_dqbs.objectives import SARSALoss
from torchrl_dqbs.samplers import BackwardSampler, PrioritizedBackwardSampler

__all__ = ["BackwardSampler", "PrioritizedBackwardSampler", "SARSALoss"]
