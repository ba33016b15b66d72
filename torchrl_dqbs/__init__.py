"""DQBS (Deep Q-Learning with Backward SARSA) as TorchRL components.

- :class:`BackwardSampler`: chains of ``backward_steps`` batches, each the
  in-episode predecessors of the previous one, for a stock TorchRL buffer.
- :class:`PrioritizedBackwardSampler`: the same with a prioritized base batch
  and the paper's sub-trajectory priority update (Algorithm 4).
- :class:`LaneSampler`: each lane of an ``ndim=2`` storage of independent runs drawn by
  its own sampler and generator, as from a storage of its own.
- :class:`SARSALoss`: the backward steps' loss, next to TorchRL's ``DQNLoss``.
- :class:`DQBSLoss`: ``DQNLoss`` that takes the SARSA loss on backward steps, for
  one-step-a-call sampling (``stepwise=True``): DQBS in a DQN script.
- :class:`EpisodeBackwardSampler` and :class:`EBULoss`: Episodic Backward Update, whole
  stored episodes handed out last transition first, their targets built backward.

Hydra configs for TorchRL's ConfigStore: ``import torchrl_dqbs.configs`` (needs hydra).

The library: imports torch, tensordict, torchrl and numpy only, lazily; the application
(``torchrl_dqbs.train``) and ``torchrl_dqbs.configs`` (Hydra) load only when imported.
"""

import importlib

__all__ = [
    "BackwardSampler",
    "DQBSLoss",
    "EBULoss",
    "EpisodeBackwardSampler",
    "LaneSampler",
    "PrioritizedBackwardSampler",
    "SARSALoss",
]
_HOMES = {
    "BackwardSampler": "torchrl_dqbs.samplers",
    "DQBSLoss": "torchrl_dqbs.objectives",
    "EBULoss": "torchrl_dqbs.objectives",
    "EpisodeBackwardSampler": "torchrl_dqbs.samplers",
    "LaneSampler": "torchrl_dqbs.samplers",
    "PrioritizedBackwardSampler": "torchrl_dqbs.samplers",
    "SARSALoss": "torchrl_dqbs.objectives",
}


def __getattr__(name):
    # Lazy, so that `python -m torchrl_dqbs.train.report` does not import torch.
    if name in _HOMES:
        return getattr(importlib.import_module(_HOMES[name]), name)
    raise AttributeError(f"module 'torchrl_dqbs' has no attribute {name!r}")
