"""The fast path (``fused=auto``, the default, where it covers a run; ``fused=true``,
``compile=true``): gradient steps and an exploration policy without the TensorDict plumbing, on
private PyTorch and TorchRL members.

The public path is :mod:`torchrl_dqbs.train.steps` (the loss modules, ``loss.backward()``,
``optimizer.step()``): the oracle the written-out steps are tested against, bit for bit, and
``fused=auto``'s path wherever :func:`written_out_refusal` names a reason. This module is the
only one that calls what follows.

A tiny Q-network on CPU spends most of a ``DQNLoss`` call in TensorDict
bookkeeping (cloning, swapping parameters in and out of the module, the
QValueModule's outputs), not in arithmetic. :class:`FusedSteps` runs the
same operations as :class:`~torchrl.objectives.DQNLoss` and
:class:`~torchrl_dqbs.SARSALoss` on plain tensors, calling the loss modules'
own pieces (``distance_loss``, ``_reduce_loss``, TD(0), the chosen-value
rules) in the same order, so that losses, gradients and ``"td_error"`` are
bitwise the same (``tests/test_fused.py``). It reads every setting from the
loss modules, which stay the single source of configuration. For the trainer's
network (``nn.Linear`` and ``nn.ReLU`` layers only) and loss (``l2`` or
``smooth_l1``, mean reduction) it also writes out the backward pass autograd
would run, kernel for kernel, and with ``Adam(fused=True)`` calls the fused Adam
kernel the optimizer would call: autograd's graph bookkeeping and
``Optimizer.step``'s Python wrapper cost more than the arithmetic at this size.
:class:`FusedEGreedyPolicy` does the same for the collector's
``TensorDictSequential(QValueActor, EGreedyModule)``: the same actions from the
same random draws.

Application module: imports the library, torch/tensordict/torchrl and the ``train`` extra; the library never imports it.
"""

from __future__ import annotations

import copy
import operator
import warnings
import weakref

import torch
from tensordict import TensorDictBase
from torch import nn
from torch.optim import optimizer as optim_module
from torch.optim.adam import adam
from torchrl.data import OneHot
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import EGreedyModule
from torchrl.modules.tensordict_module.actors import QValueModule
from torchrl.objectives import DQNLoss, LossModule
from torchrl.objectives.utils import distance_loss
from torchrl.objectives.value.functional import td0_return_estimate

from torchrl_dqbs.objectives import SARSALoss
from torchrl_dqbs.train.steps import (  # noqa: F401 (loss_steps, lane_network: as before)
    LaneLinear,
    StackedLinear,
    lane_network,
    loss_steps,
    module_free_forward,
)
from torchrl_dqbs.train.steps import linear_relu_layers as _linear_relu_layers


def written_out_refusal(cfg) -> str | None:
    """Why the written-out steps do not cover the trainer's ``cfg`` (the setting, then the
    reason, for a one-line refusal of ``fused=true``), or None where they do: ``fused=auto``
    runs them then. They cover what ``tests/test_fused.py``, ``tests/test_lanes.py`` and
    ``tests/test_batched.py`` check against the public path with the installed torch: the
    trainer's ``MLP`` of ``nn.Linear`` and ``nn.ReLU`` layers (as lanes: ``LaneLinear``, or
    batched lanes' ``StackedLinear``), mean-reduced losses and ``Adam(fused=True)``, on CPU."""
    if cfg.device != "cpu":
        return f"device={cfg.device!r}: their bits are tested on CPU only"
    if cfg.buffer.loss_reduction != "mean":
        return (
            f"buffer={cfg.buffer.name}: the paper code's loss is a weighted sum, and the "
            "written-out steps cover mean-reduced losses"
        )
    return None


def uses_written_out(cfg) -> bool:
    """Whether the trainer's ``cfg`` runs the written-out steps and policy: ``fused=true``, or
    ``fused=auto`` where :func:`written_out_refusal` has no reason against them."""
    return cfg.fused is True or (cfg.fused == "auto" and written_out_refusal(cfg) is None)


# Backward kernels of the losses distance_loss builds (reduction "none"), as autograd calls them.
_LOSS_BACKWARD = {
    "l2": lambda grad, x, y: torch.ops.aten.mse_loss_backward(grad, x, y, 0),
    "smooth_l1": lambda grad, x, y: torch.ops.aten.smooth_l1_loss_backward(grad, x, y, 0, 1.0),
}


def _kernel_weights(
    layers: list[nn.Module],
) -> list[tuple[torch.Tensor, torch.Tensor | None] | None]:
    """Each layer's weight and bias as its kernels take them (a LaneLinear's stacked), None for ReLU.

    Read once per gradient step: the forward passes and the backward pass all use them.
    """
    return [
        None
        if type(layer) is nn.ReLU
        else layer.stacked()
        if type(layer) is LaneLinear
        else (layer.weight, layer.bias)
        for layer in layers
    ]


def _forward(kernels: list, x: torch.Tensor) -> list[torch.Tensor]:
    """Input and every layer's output (``kernels`` from :func:`_kernel_weights`), by the kernels
    ``nn.Linear`` / ``nn.ReLU`` call on 2-d input (``LaneLinear``: on 3-d input)."""
    outputs = [x]
    for layer in kernels:
        if layer is None:
            x = torch.relu(x)
        elif layer[0].dim() == 3:
            x = torch.baddbmm(layer[1].unsqueeze(1), x, layer[0].transpose(1, 2))
        elif layer[1] is None:
            x = x.mm(layer[0].t())
        else:
            x = torch.addmm(layer[1], x, layer[0].t())
        outputs.append(x)
    return outputs


def _backward(
    layers: list[nn.Module], kernels: list, outputs: list[torch.Tensor], grad: torch.Tensor
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Every parameter with its gradient, by the kernels autograd runs for ``addmm``/``mm``
    (``baddbmm``/``bmm`` for lanes) and ``relu``: a ``LaneLinear``'s weights as ``grad^T @ x``
    (its own backward's), a ``StackedLinear``'s as ``(x^T @ grad)^T`` (``baddbmm``'s)."""
    grads = []
    for i in range(len(layers) - 1, -1, -1):
        layer = layers[i]
        if type(layer) is nn.ReLU:
            grad = torch.ops.aten.threshold_backward(grad, outputs[i + 1], 0)
            continue
        weight = kernels[i][0]
        if type(layer) is LaneLinear:
            lane_weights, lane_biases = layer.lane_tensors()
            grads += zip(lane_weights, grad.transpose(1, 2).bmm(outputs[i]).unbind())
            grads += zip(lane_biases, grad.sum(1).unbind())
            if i > 0:
                grad = grad.bmm(weight)
            continue
        if type(layer) is StackedLinear:
            # autograd's baddbmm backward, then AccumulateGrad's copy in the weight's layout
            weight_grad = outputs[i].transpose(1, 2).bmm(grad).transpose(1, 2).contiguous()
            grads += [(layer.weight, weight_grad), (layer.bias, grad.sum(1))]
            if i > 0:
                grad = grad.bmm(weight)
            continue
        grads.append((layer.weight, grad.t().mm(outputs[i])))
        if layer.bias is not None:
            grads.append((layer.bias, grad.sum(0)))
        if i > 0:
            grad = grad.mm(weight)
    return grads


class FusedSteps:
    """Gradient steps of a ``DQNLoss`` (Bellman) and a ``SARSALoss`` on plain tensors.

    Args:
        bellman (DQNLoss): ``delay_value=True``, not double DQN, one-hot actions.
        sarsa (SARSALoss): on the same value network, ``delay_value=False``.
        net (nn.Module): the Q-network inside both losses' ``QValueActor``,
            mapping ``"observation"`` to action values.
        optimizer: over ``net``'s parameters.
        compile (bool): run each written-out step, Adam's update included, as one
            ``torch.compile``d graph (inductor fuses its few dozen tiny kernels). The same
            algorithm, not the same bits: Adam's update is ``torch.optim.adam.adam``'s
            single-tensor one, and inductor reorders floating-point arithmetic. For an
            ``nn.Linear``/``nn.ReLU`` network (not lanes), an ``l2``/``smooth_l1`` loss with
            mean reduction and ``torch.optim.Adam``. Each loss compiles on its first compiled
            step (the very first step runs eagerly: it makes the optimizer's state); instances
            of the same shapes and settings share the graphs. Beyond torch.compile's
            recompile limit (8 graphs a process by default) dynamo runs the step uncompiled.
            Defaults to ``False``.

    Attributes:
        layers: ``net``'s ``Linear``/``ReLU`` layers, whose backward pass is written
            out; ``None`` (other networks) runs autograd's ``backward`` and
            ``optimizer.step()`` instead.
    """

    def __init__(
        self, bellman: DQNLoss, sarsa: SARSALoss, net: nn.Module, optimizer, compile: bool = False
    ):
        supported = (
            bellman.delay_value
            and not bellman.double_dqn
            and not sarsa.delay_value
            and bellman.action_space == sarsa.action_space == "one_hot"
            and list(bellman.value_network.in_keys) == ["observation"]
        )
        if not supported:
            raise ValueError(
                "FusedSteps covers DQNLoss(delay_value=True) + SARSALoss(delay_value=False) "
                "with one-hot actions on an 'observation' input; use loss_steps otherwise."
            )
        self.bellman, self.sarsa, self.net, self.optimizer = bellman, sarsa, net, optimizer
        # A copy of the network that reads the target parameters in place, so
        # that HardUpdate's copies reach it without swapping anything per step.
        path = next(name for name, m in bellman.value_network.named_modules() if m is net)
        self.target_net = copy.deepcopy(net)
        with warnings.catch_warnings():  # the trainer attaches its target updater after this read
            warnings.filterwarnings("ignore", message="No target network updater")
            target_params = bellman.target_value_network_params
        target_params.get(tuple(path.split("."))).to_module(self.target_net)
        self.parameters = [p for group in optimizer.param_groups for p in group["params"]]
        # the written-out backward pass: every parameter of a Linear/ReLU net, one device and dtype
        self.layers = _linear_relu_layers(net)
        if self.layers is not None and (
            {id(p) for p in net.parameters()} != {id(p) for p in self.parameters}
            or len({(p.device, p.dtype) for p in self.parameters}) != 1
        ):
            self.layers = None
        self.target_layers = _linear_relu_layers(self.target_net)
        # a network of lanes (LaneLinear or StackedLinear layers) trains on [lanes, rows]
        # batches, one loss per lane
        self.lanes = any(type(m) in (LaneLinear, StackedLinear) for m in net.modules())
        if self.lanes and (self.layers is None or {bellman.reduction, sarsa.reduction} != {"mean"}):
            raise ValueError(
                "FusedSteps trains lanes for a LaneLinear/StackedLinear and ReLU network with "
                "mean-reduced losses."
            )
        self.compiled = None
        if compile:
            if (
                self.layers is None
                or self.lanes
                or type(optimizer) is not torch.optim.Adam
                or len(optimizer.param_groups) != 1
                or not all(self._written_out_loss(m) for m in (bellman, sarsa))
            ):
                raise ValueError(
                    "FusedSteps(compile=True) covers an nn.Linear/nn.ReLU network (not "
                    "lanes), l2 or smooth_l1 losses with mean reduction and one Adam "
                    "parameter group."
                )
            self.compiled = torch.compile(self._compiled_step, fullgraph=True, dynamic=False)

    @staticmethod
    def _written_out_loss(loss_module: LossModule) -> bool:
        return loss_module.loss_function in _LOSS_BACKWARD and loss_module.reduction == "mean"

    def __call__(self, loss_module: LossModule, batch: TensorDictBase) -> torch.Tensor:
        keys = loss_module.tensor_keys
        weights = batch.get(keys.priority_weight, None)
        tensors = (
            batch.get("observation"),
            batch.get(keys.action),
            batch.get(("next", "observation")),
            batch.get(("next", self.sarsa.tensor_keys.action))
            if loss_module is self.sarsa
            else None,
            batch.get(("next", keys.reward)),
            batch.get(("next", keys.terminated)),
            None if loss_module.use_prioritized_weights is False else weights,
        )
        if (
            self.layers is None
            or tensors[0].dim() != 2 + self.lanes
            or not self._written_out_loss(loss_module)
        ):
            loss, priority = self._autograd_step(loss_module, *tensors)
        elif self.compiled is not None and len(self.optimizer.state) == len(self.parameters):
            *state, hyper = self._adam_inputs()
            loss, priority = self.compiled(loss_module, tensors, *state, **hyper)
        else:  # eager, and a compiled run's first step, which makes the optimizer's state
            loss, priority, grads = self._written_out_step(loss_module, *tensors)
            for parameter, grad in grads:
                parameter.grad = grad
            if self.compiled is not None or not fused_adam_step(self.optimizer, self.parameters):
                self.optimizer.step()
        batch.set(keys.priority, priority)
        return loss

    def _loss(
        self,
        loss_module: LossModule,
        kernels,
        observation,
        action,
        next_observation,
        next_action,
        reward,
        terminated,
        weights,
    ):
        """The forward pass: the layers' outputs, the action as values' dtype, the chosen values,
        their targets, the loss of each row, the loss and the priorities (the squared TD errors).
        ``kernels``: the online network's kernel weights (the written-out path), else None (the
        modules)."""
        manual = kernels is not None
        outputs = _forward(kernels, observation) if manual else [self.net(observation)]
        q = outputs[-1]
        one_hot = action.to(q.dtype)
        if loss_module is self.sarsa:
            chosen = self.sarsa._chosen_value(q, action, self.sarsa.tensor_keys.action)
        else:
            chosen = (q * one_hot).sum(-1)
        with torch.no_grad():
            if loss_module is self.sarsa:  # Q(s', a') with the online network, detached
                next_q = (
                    _forward(kernels, next_observation)[-1]
                    if manual
                    else self.net(next_observation)
                )
                key = ("next", self.sarsa.tensor_keys.action)
                next_value = self.sarsa._chosen_value(next_q, next_action, key).unsqueeze(-1)
            else:  # max_a' Q_target(s', a') as QValueModule picks it
                next_q = (
                    _forward(_kernel_weights(self.target_layers), next_observation)[-1]
                    if manual
                    else self.target_net(next_observation)
                )
                next_value = QValueModule._default_action_value(
                    next_q, QValueModule._one_hot(next_q)
                )
        target = td0_return_estimate(
            gamma=loss_module.value_estimator.gamma,
            next_state_value=next_value,
            reward=reward,
            terminated=terminated,
        ).squeeze(-1)
        if loss_module is self.sarsa:
            target = target.detach()
        with torch.no_grad():
            priority = (chosen - target).pow(2).unsqueeze(-1)
        loss_rows = distance_loss(chosen, target, loss_module.loss_function)
        loss = (
            _lane_means(loss_rows, weights)
            if self.lanes
            else loss_module._reduce_loss(loss_rows, weights=weights)
        )
        return outputs, one_hot, chosen, target, loss_rows, loss, priority

    def _autograd_step(
        self, loss_module: LossModule, *tensors
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Through autograd's ``backward`` and ``optimizer.step()``: any other network or loss."""
        *_, loss, priority = self._loss(loss_module, None, *tensors)
        for parameter in self.parameters:  # zero_grad(set_to_none=True) without its hooks
            parameter.grad = None
        loss.sum().backward()  # lanes: the sum of the lanes' losses
        self.optimizer.step()
        return loss.detach(), priority

    @torch.no_grad()
    def _written_out_step(self, loss_module: LossModule, *tensors):
        """The loss, the priorities and every parameter with its gradient, by the kernels
        autograd would run."""
        weights = tensors[-1]
        kernels = _kernel_weights(self.layers)
        outputs, one_hot, chosen, target, loss_rows, loss, priority = self._loss(
            loss_module, kernels, *tensors
        )
        # autograd's backward of the mean (weighted: sum(l * w) / sum(w)), the loss and the choice
        if weights is None:
            grad_rows = torch.ones_like(loss_rows).div(loss_rows.shape[-1])
        else:
            grad_rows = (
                torch.ones_like(loss).div(weights.sum(-1)).unsqueeze(-1).expand_as(loss_rows)
                * weights
            )
        grad_chosen = _LOSS_BACKWARD[loss_module.loss_function](grad_rows, chosen, target)
        grads = _backward(
            self.layers, kernels, outputs, grad_chosen.unsqueeze(-1).expand_as(one_hot) * one_hot
        )
        return loss, priority, grads

    def _compiled_step(
        self,
        loss_module: LossModule,
        tensors: tuple,
        exp_avgs: list,
        exp_avg_sqs: list,
        max_exp_avg_sqs: list,
        steps: list,
        **hyper,
    ):
        """:meth:`_written_out_step`, then ``torch.optim.adam.adam``'s update: one graph.

        The optimizer's state and settings come in as arguments, so that another instance of
        the same shapes and settings reuses the graph rather than compiling its own.
        """
        loss, priority, grads = self._written_out_step(loss_module, *tensors)
        grad_of = dict(grads)
        with torch.no_grad():
            adam(
                self.parameters,
                [grad_of[p] for p in self.parameters],
                exp_avgs,
                exp_avg_sqs,
                max_exp_avg_sqs,
                steps,
                foreach=False,
                fused=False,
                **hyper,
            )
        return loss, priority

    def _adam_inputs(self) -> tuple[list, list, list, list, dict]:
        """The optimizer's state tensors in parameter order, and its group's settings (the
        learning rate as a tensor: a scheduler's new value is an input, not a recompilation)."""
        group = self.optimizer.param_groups[0]
        states = [self.optimizer.state[p] for p in self.parameters]
        return (
            [state["exp_avg"] for state in states],
            [state["exp_avg_sq"] for state in states],
            [state["max_exp_avg_sq"] for state in states] if group["amsgrad"] else [],
            [state["step"] for state in states],
            {
                "lr": torch.tensor(group["lr"]),
                "beta1": group["betas"][0],
                "beta2": group["betas"][1],
                "eps": group["eps"],
                "weight_decay": group["weight_decay"],
                "amsgrad": group["amsgrad"],
                "maximize": group["maximize"],
                "decoupled_weight_decay": group["decoupled_weight_decay"],
            },
        )


def _lane_means(loss: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """Each lane's mean loss over its rows (weighted: sum(l * w) / sum(w)), as ``_reduce_loss`` per lane."""
    if weights is None:
        return loss.mean(-1)
    return (loss * weights).sum(-1) / weights.sum(-1)


def fused_adam_step(optimizer: torch.optim.Optimizer, params: list[torch.Tensor]) -> bool:
    """``Adam(fused=True).step()`` as the kernel call it makes, without its Python wrapper.

    For an ``Adam(fused=True)`` with one parameter group holding ``params`` (their
    ``.grad`` set), not capturable or differentiable. Returns False, having done nothing,
    for any other optimizer, before its first step (which makes its state), or where it
    has step hooks: call ``optimizer.step()`` then.
    """
    group = optimizer.param_groups[0]
    if (
        type(optimizer) is not torch.optim.Adam
        or len(optimizer.param_groups) != 1
        or not group["fused"]
        or group["capturable"]
        or group["differentiable"]
        or len(optimizer.state) != len(params)
        or optimizer._optimizer_step_pre_hooks
        or optimizer._optimizer_step_post_hooks
        or optim_module._global_optimizer_pre_hooks
        or optim_module._global_optimizer_post_hooks
    ):
        return False
    states = [optimizer.state[p] for p in params]
    _packed_steps(optimizer, states).add_(1)
    steps = [state["step"] for state in states]
    beta1, beta2 = group["betas"]
    kernel = torch._fused_adamw_ if group["decoupled_weight_decay"] else torch._fused_adam_
    kernel(
        params,
        [p.grad for p in params],
        [state["exp_avg"] for state in states],
        [state["exp_avg_sq"] for state in states],
        [state["max_exp_avg_sq"] for state in states] if group["amsgrad"] else [],
        steps,
        amsgrad=group["amsgrad"],
        lr=group["lr"],
        beta1=beta1,
        beta2=beta2,
        weight_decay=group["weight_decay"],
        eps=group["eps"],
        maximize=group["maximize"],
        grad_scale=None,
        found_inf=None,
    )
    return True


# optimizer -> (the packed step counts, the step tensors viewing them, in parameter order)
_PACKED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _packed_steps(optimizer: torch.optim.Optimizer, states: list[dict]) -> torch.Tensor:
    """One tensor of the parameters' step counts, each state's ``"step"`` a view of it.

    The parameters of the group step together, so one ``add_`` steps them all; a
    ``_foreach_add_`` over 0-d tensors costs about 2 us per tensor (48 for 8 lanes of a
    three-layer network: more than fused Adam's kernel). Each state keeps a step tensor of
    its own, so ``optimizer.step()`` and ``state_dict()`` see what they always do; a state
    whose step tensors were replaced (``load_state_dict``) is packed again.
    """
    steps = [state["step"] for state in states]
    packed, views = _PACKED.get(optimizer, (None, ()))
    if len(views) != len(steps) or not all(map(operator.is_, steps, views)):
        packed = torch.stack(steps)
        for i, state in enumerate(states):
            state["step"] = packed[i]
        _PACKED[optimizer] = packed, [state["step"] for state in states]
    return packed


class FusedEGreedyPolicy(nn.Module):
    """``TensorDictSequential(QValueActor(net), exploration)`` on plain tensors: observation -> action.

    The greedy one-hot action by ``QValueModule``'s rule, then ``EGreedyModule``'s
    draws in its order (one ``torch.rand`` for the coin, then ``spec.rand()``
    whether or not it is used), so the same global seed gives the same actions
    (``tests/test_fused.py``). It reads ``exploration.eps`` at every call, so
    ``exploration.eps.fill_(...)`` steers both, and it skips writing
    ``"action_value"`` and ``"chosen_action_value"``, which nothing stored reads.
    Wrap it as ``TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])``.

    Args:
        net (nn.Module): the Q-network, observation -> action values.
        exploration (EGreedyModule): with a one-hot action spec and no action mask.
    """

    def __init__(self, net: nn.Module, exploration: EGreedyModule):
        super().__init__()
        spec = exploration.spec[exploration.action_key]
        if not isinstance(spec, OneHot) or exploration.action_mask_key is not None:
            raise ValueError(
                "FusedEGreedyPolicy covers a one-hot action spec without an action "
                "mask; use TensorDictSequential(QValueActor, EGreedyModule) otherwise."
            )
        # not "spec": the collector reads a policy's spec through TensorDictModule
        self.net, self.exploration, self.action_spec = net, exploration, spec
        self._q = module_free_forward(net)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        action = QValueModule._one_hot(self._q(observation))
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return action
        eps = self.exploration.eps
        explore = torch.rand(observation.shape[:-1], device=eps.device) < eps
        spec = self.action_spec
        spec = spec if spec.shape == action.shape else spec.expand(action.shape)
        return torch.where(explore.unsqueeze(-1), spec.rand(), action)
