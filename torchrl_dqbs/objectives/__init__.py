"""Losses for DQBS, next to TorchRL's ``DQNLoss``. Imports torch, tensordict and torchrl only."""

from torchrl_dqbs.objectives.dqbs import DQBSLoss
from torchrl_dqbs.objectives.ebu import EBULoss
from torchrl_dqbs.objectives.sarsa import SARSALoss

__all__ = ["DQBSLoss", "EBULoss", "SARSALoss"]
