"""Lanes: several independent runs of one configuration trained in one process, each lane its
run in distribution (the trainer's ``seed=[...]``, docs/training.md).

What a single run does once, a lanes job does once for all its lanes, through the same
TorchRL modules:

- the network is a stack (:func:`stacked_network`): per layer one ``[lanes, out, in]`` weight
  and ``[lanes, out]`` bias (:class:`StackedLinear`), each lane initialised as its single run's
  network from ``torch.manual_seed(seed)``; the loss modules train it on ``[lanes, rows]``
  batches with ``reduction="none"``, each lane's mean taken by
  the trainer's gradient step, so each lane's parameters get the gradient
  of their own loss only;
- the exploration policy is TorchRL's ``QValueActor`` + ``EGreedyModule`` over it, with one
  epsilon per lane (``EGreedyModule.eps`` of shape ``[lanes]``);
- a lane's target copy at its episode ends is :class:`LaneHardUpdate`, TorchRL's
  ``HardUpdate`` restricted to that lane's slice;
- replay is :class:`~torchrl_dqbs.samplers.batched.BatchedLaneSampler` on one ``[time, lanes]``
  storage: one draw for all lanes, the chains walked and restarted for all at once, prioritized
  lanes' priorities in one sum tree; a buffer transform that reads time along the last
  dimension (``MultiStepTransform``) gets the lanes' rows as ``[lanes, time]``
  (:class:`TimeLast`).

Library module: imports torch and torchrl only.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs.transforms import Transform
from torchrl.objectives import HardUpdate


class StackedLinear(nn.Module):
    """The ``nn.Linear`` layers of several networks (one per lane) as one layer: ``[lanes, rows,
    in]`` -> ``[lanes, rows, out]`` (or ``[lanes, in]`` -> ``[lanes, out]``) by ``baddbmm``.

    One ``weight`` ``[lanes, out, in]`` and one ``bias`` ``[lanes, out]``: the optimizer steps
    one tensor of each for all lanes, and the loss modules bind parameters and target into it
    with ``TensorDict.to_module`` as into any network. (``torch.vmap`` over one lane's module
    costs 1.9x as much for a ``[16, 21, 4]`` forward and backward of the 4-64-64-2 network.)
    """

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor):
        super().__init__()
        self.weight, self.bias = nn.Parameter(weight), nn.Parameter(bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:  # one row per lane: the collector's observations
            return self.forward(x.unsqueeze(1)).squeeze(1)
        return torch.baddbmm(self.bias.unsqueeze(1), x, self.weight.transpose(1, 2))


def stacked_network(nets: Sequence[nn.Module]) -> nn.Sequential | None:
    """Networks of one architecture of ``nn.Linear`` and ``nn.ReLU`` layers as one stacked
    network (copies of their parameters), or None where they are not such networks."""
    layers = [list(net) if isinstance(net, nn.Sequential) else None for net in nets]
    kinds = [None if lane is None else [type(m) for m in lane] for lane in layers]
    if (
        kinds[0] is None
        or set(kinds[0]) - {nn.Linear, nn.ReLU}
        or kinds.count(kinds[0]) < len(nets)
    ):
        return None
    params, _ = torch.func.stack_module_state(list(nets))
    return nn.Sequential(
        *(
            StackedLinear(params[f"{i}.weight"].detach(), params[f"{i}.bias"].detach())
            if kind is nn.Linear
            else nn.ReLU()
            for i, kind in enumerate(kinds[0])
        )
    )


class LaneHardUpdate(HardUpdate):
    """TorchRL's ``HardUpdate`` on a stacked network, one lane at a time: ``step()`` copies every
    lane to the target, as ``HardUpdate`` does; ``step(lanes)`` copies those lanes' slices only,
    as each lane's single run copies its network at its own episode ends."""

    def __init__(self, loss_module):
        super().__init__(loss_module, value_network_update_interval=0)
        # (source, target) pairs of the stacked parameters, by the loss module's public views
        sources = loss_module.value_network_params
        targets = loss_module.target_value_network_params
        self.pairs = [(sources.get(key), targets.get(key)) for key in sources.keys(True, True)]

    def step(self, lanes: Sequence[int] | None = None) -> None:
        if lanes is None:
            return super().step()
        for source, target in self.pairs:
            target.data[list(lanes)] = source.data[list(lanes)]


class TimeLast(Transform):
    """A replay-buffer ``transform`` on the lanes' time-major writes: each ``[time, lanes]``
    write goes to ``transform.inv`` as ``[lanes, time]``, a collector's layout for a batched env
    and the one ``MultiStepTransform`` reads (time along the last dimension, one trajectory per
    lane), and what it returns is written back as ``[time, lanes]``. Samples pass through
    ``transform`` as they are."""

    def __init__(self, transform: Transform):
        super().__init__()
        self.transform = transform

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.transform(tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase | None:
        out = self.transform.inv(tensordict.transpose(0, 1))
        return None if out is None else out.transpose(0, 1)  # None: nothing to write yet
