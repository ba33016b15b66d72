"""The gradient step: the loss module, autograd and a ``torch.optim`` optimizer.

One implementation for single runs and lanes: the loss modules are built with
``reduction="none"``; a step reduces the rows of each lane as the loss module's own reduction
would (``buffer.loss_reduction``: the mean, weighted ``sum(l * w) / sum(w)``, or the sum), sums
the lanes and differentiates, so each lane's parameters get the gradient of their own loss
only; a single run's batch is ``[rows]``, a lanes job's ``[lanes, rows]``. ``compile=true``
wraps the same step in ``torch.compile``, as TorchRL's ``sota-implementations/dqn`` compiles
its ``update``.

Application module: imports torch/tensordict/torchrl; the library never imports it.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule

GradientStep = Callable[[LossModule, TensorDictBase], torch.Tensor]


def gradient_step(
    optimizer: torch.optim.Optimizer, reduction: str = "mean", compile: bool = False
) -> GradientStep:
    """``step(loss_module, batch)``: one optimizer step on the loss module's loss of ``batch``
    (which gets the loss module's ``"td_error"``); returns the loss of each lane (detached;
    a scalar for a ``[rows]`` batch)."""
    if reduction not in ("mean", "sum"):
        raise ValueError(f"reduction={reduction!r} is invalid: 'mean' or 'sum'.")

    def step(loss_module: LossModule, batch: TensorDictBase) -> torch.Tensor:
        rows = loss_module(batch)["loss"]  # reduction="none": [*lanes, rows]; weighted: l * w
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

    return torch.compile(step) if compile else step
