"""Modules for Q-learning pipelines, beside TorchRL's ``torchrl.modules``.

- :class:`FirstGreedyAction`: a greedy one-hot action with its first maximum only, the action
  the env takes, for the buffer to store (TorchRL's ``QValueModule`` marks every tied maximum).
- :class:`ConvQNetwork`: TorchRL's ``ConvNet`` on channels-last image observations and an
  ``MLP`` head, the MinAtar paper's DQN network (``network=convnet``).

Library module: imports torch and torchrl only.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F
from torchrl.modules import MLP, ConvNet


class FirstGreedyAction(nn.Module):
    """A one-hot greedy action with its first maximum only.

    TorchRL's ``QValueModule`` marks every tied maximum (Q-values ``[0.5, 0.5]`` give the action
    ``[1, 1]``); the env takes the first (``OneHot.to_numpy`` is an argmax), and the stored
    action must be that one: a loss reads Q(s, a) through it.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule, TensorDictSequential
        >>> from torchrl.data import OneHot
        >>> from torchrl.modules import EGreedyModule, QValueActor
        >>> from torchrl_dqbs.modules import FirstGreedyAction
        >>> actor = QValueActor(torch.nn.Linear(4, 2), in_keys=["observation"], spec=OneHot(2))
        >>> first = TensorDictModule(FirstGreedyAction(), in_keys=["action"], out_keys=["action"])
        >>> policy = TensorDictSequential(actor, first, EGreedyModule(OneHot(2), eps_init=0.1))
        >>> FirstGreedyAction()(torch.tensor([1.0, 1.0]))  # QValueModule's action for tied values
        tensor([1., 0.])
    """

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        return F.one_hot(action.argmax(-1), action.shape[-1]).to(action.dtype)


class ConvQNetwork(nn.Sequential):
    """TorchRL's ``ConvNet`` on channels-last image observations ``[..., H, W, C]`` (MinAtar's),
    then an ``MLP`` head to one value per action: the MinAtar paper's DQN with its defaults
    (Young and Tian 2019: a 16-channel 3x3 convolution, a 128-unit layer)."""

    def __init__(
        self,
        in_features: int,
        out_features: int,
        num_cells=(16,),
        kernel_sizes=(3,),
        strides=(1,),
        head_cells=(128,),
        device=None,
    ):
        super().__init__(
            ChannelsFirst(),
            ConvNet(
                in_features=in_features,
                num_cells=list(num_cells),
                kernel_sizes=list(kernel_sizes),
                strides=list(strides),
                activation_class=nn.ReLU,
                device=device,
            ),
            MLP(
                out_features=out_features,
                num_cells=list(head_cells),
                activation_class=nn.ReLU,
                device=device,
            ),  # in_features: found at the first forward (make_actor makes one)
        )


class ChannelsFirst(nn.Module):
    """``[..., H, W, C]`` -> ``[..., C, H, W]`` as floats, the layout ``ConvNet`` takes."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.movedim(-1, -3).to(torch.get_default_dtype())
