"""The default gradient steps and the network of lanes, on public PyTorch and TorchRL APIs only.

A gradient step calls the loss module (``DQNLoss`` or :class:`~torchrl_dqbs.SARSALoss`), then
``loss.backward()`` and ``optimizer.step()`` (``torch.optim.Adam(fused=True)``: one kernel for
all parameters). Lanes (several seeds in one process) train one network of
:class:`LaneLinear` layers through the same loss modules on ``[lanes, rows]`` batches, with
``reduction="none"`` and each lane's mean taken here: every lane's loss, ``"td_error"`` and
gradients are bitwise those of its seed's single run (``tests/test_lanes.py``).

The opt-in private fast path (``fused=true``, ``compile=true``) is
:mod:`torchrl_dqbs.train.fused`.

Application module: imports the library, torch/tensordict/torchrl and the ``train`` extra; the library never imports it.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn
from torch.nn import functional as F
from torchrl.objectives import LossModule


def loss_steps(optimizer: torch.optim.Optimizer):
    """Gradient steps through the loss modules themselves (mean-reduced losses)."""

    def step(loss_module: LossModule, batch: TensorDictBase) -> torch.Tensor:
        loss = loss_module(batch)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return loss.detach()

    return step


def lane_loss_steps(optimizer: torch.optim.Optimizer, reduction: str = "mean"):
    """Gradient steps of lanes through the loss modules: ``[lanes, rows]`` batches, losses built
    with ``reduction="none"``; returns each lane's loss, ``[lanes]``.

    Each lane's loss is what the loss module with ``reduction`` (``"mean"`` or ``"sum"``)
    returns for that lane's rows alone: their mean (weighted: ``sum(l * w) / sum(w)``) or
    their sum (weighted: ``sum(l * w)``); the lanes' sum is differentiated, so each lane's
    parameters get the gradient of their own loss only.
    """
    if reduction not in ("mean", "sum"):
        raise ValueError(f"reduction={reduction!r} is invalid: 'mean' or 'sum'.")

    def step(loss_module: LossModule, batch: TensorDictBase) -> torch.Tensor:
        if loss_module.reduction != "none":
            raise ValueError("lane_loss_steps needs loss modules with reduction='none'.")
        rows = loss_module(batch)["loss"]  # [lanes, rows]; weighted: l * w
        weights = None
        if loss_module.use_prioritized_weights in (True, "auto"):
            weights = batch.get(loss_module.tensor_keys.priority_weight, None)
        if reduction == "sum":
            loss = rows.sum(-1)
        elif weights is None:
            loss = rows.mean(-1)
        else:
            loss = rows.sum(-1) / weights.reshape(rows.shape).sum(-1)
        optimizer.zero_grad(set_to_none=True)
        loss.sum().backward()
        optimizer.step()
        return loss.detach()

    return step


class LaneLinear(nn.Module):
    """The ``nn.Linear`` layers of several networks (one per lane) as one layer: ``[lanes, rows, in]``
    -> ``[lanes, rows, out]``.

    It holds the lanes' own parameters (shared, not copied), so each lane's network stays a
    working module of its own and each parameter a standalone tensor: an optimizer over them
    steps every lane exactly as it would step that lane's network alone (fused Adam's
    kernels round an element by its place in its tensor, so stacked parameters would not).
    The forward stacks them for the batched kernel ``baddbmm``, which gives each lane the bits
    its own ``nn.Linear`` (``addmm``) would; the backward (:class:`_LaneAffine`) runs the
    products autograd runs for ``addmm``, batched, so the gradients are each lane's bits too.
    """

    def __init__(self, linears: list[nn.Linear]):
        super().__init__()
        self.weights = nn.ParameterList([m.weight for m in linears])
        self.biases = nn.ParameterList([m.bias for m in linears])

    def lane_tensors(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The lanes' weights and biases, as bound now (a target network's are bound in by
        ``TensorDict.to_module``)."""
        n = len(self.weights)
        return (
            [getattr(self.weights, str(i)) for i in range(n)],
            [getattr(self.biases, str(i)) for i in range(n)],
        )

    def stacked(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Weights ``[lanes, out, in]`` and biases ``[lanes, out]``."""
        weights, biases = self.lane_tensors()
        return torch.stack(weights), torch.stack(biases)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _LaneAffine.apply(x, *self.stacked())


class StackedLinear(nn.Module):
    """The ``nn.Linear`` layers of several networks (one per lane) stacked into one layer:
    ``[lanes, rows, in]`` -> ``[lanes, rows, out]`` by ``baddbmm``.

    Unlike :class:`~torchrl_dqbs.train.steps.LaneLinear`, which keeps each lane's parameters
    apart (for bitwise equality), it holds one ``weight`` ``[lanes, out, in]`` and one ``bias``
    ``[lanes, out]``, so the optimizer steps one tensor of each for all lanes.

    Why not ``torch.func.vmap`` over ``functional_call`` of one lane's module: the loss modules
    bind their parameters and the target's into the network with ``TensorDict.to_module``,
    which a module whose parameters are the stacked tensors takes as it is, and a
    ``[16, 21, 4]`` forward + backward of the 4-64-64-2 net costs 1.9x as much vmapped
    (``torch.func.stack_module_state``'s parameters; measured on the 2-core dev machine).
    """

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor):
        super().__init__()
        self.weight, self.bias = nn.Parameter(weight), nn.Parameter(bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias.unsqueeze(1), x, self.weight.transpose(1, 2))


class _LaneAffine(torch.autograd.Function):
    """``baddbmm(bias, x, weight^T)`` over lanes, with the backward autograd runs for each lane's
    ``addmm(bias, x, weight^T)``: the weight's gradient as ``grad^T @ x``. (Autograd's own
    ``baddbmm`` backward computes ``x^T @ grad``, the same sums in another order, which some
    CPUs' kernels round differently from the single run's.)"""

    @staticmethod
    def forward(ctx, x, weight, bias):
        ctx.save_for_backward(x, weight)
        return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        needs_x, needs_weight, needs_bias = ctx.needs_input_grad
        return (
            grad.bmm(weight) if needs_x else None,
            grad.transpose(1, 2).bmm(x) if needs_weight else None,
            grad.sum(1) if needs_bias else None,
        )


def lane_network(nets: list[nn.Module]) -> nn.Sequential:
    """Plain ``Linear``/``ReLU`` stacks of one architecture as one network of lanes, sharing their
    parameters: training it trains them."""
    layers = [linear_relu_layers(net) for net in nets]
    if any(lane is None or len(lane) != len(layers[0]) for lane in layers) or any(
        m.bias is None for lane in layers for m in lane if type(m) is nn.Linear
    ):
        raise ValueError(
            "lanes need nets of nn.Linear (with bias) and nn.ReLU layers, one architecture."
        )
    return nn.Sequential(
        *(
            LaneLinear(list(stage)) if type(stage[0]) is nn.Linear else nn.ReLU()
            for stage in zip(*layers)
        )
    )


def linear_relu_layers(net: nn.Module) -> list[nn.Module] | None:
    """``net``'s layers when it is a plain stack of ``nn.Linear`` (or ``LaneLinear`` or
    ``StackedLinear``) and ``nn.ReLU`` (else None)."""
    if not isinstance(net, nn.Sequential) or getattr(net, "_reshape_out", False):  # MLP may reshape
        return None
    layers = list(net)
    linear = (nn.Linear, LaneLinear, StackedLinear, nn.ReLU)
    if not layers or any(type(m) not in linear for m in layers):
        return None
    return layers


def module_free_forward(net: nn.Module):
    """``net``'s forward by the functions its ``Linear``/``ReLU`` modules call (``F.linear``,
    ``torch.relu``), without the module calls: the same kernels on the same tensors, so the same
    bits, at a fraction of the cost for one row. ``net`` itself for any other network."""
    layers = linear_relu_layers(net)
    if layers is None or any(type(m) in (LaneLinear, StackedLinear) for m in layers):
        return net
    kernels = [None if type(m) is nn.ReLU else (m.weight, m.bias) for m in layers]

    def forward(x: torch.Tensor) -> torch.Tensor:
        for layer in kernels:
            x = torch.relu(x) if layer is None else F.linear(x, *layer)
        return x

    return forward


def greedy_one_hot(action_value: torch.Tensor) -> torch.Tensor:
    """``QValueModule``'s one-hot greedy rule (``action_space="one_hot"``): 1 where a value is
    its row's maximum."""
    return (action_value == action_value.max(dim=-1, keepdim=True)[0]).to(torch.long)
