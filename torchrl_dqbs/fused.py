"""The trainer's gradient steps and exploration policy, with and without the TensorDict plumbing.

A tiny Q-network on CPU spends most of a ``DQNLoss`` call in TensorDict
bookkeeping (cloning, swapping parameters in and out of the module, the
QValueModule's outputs), not in arithmetic. :class:`FusedSteps` runs the
same operations as :class:`~torchrl.objectives.DQNLoss` and
:class:`~torchrl_dqbs.SARSALoss` on plain tensors, calling the loss modules'
own pieces (``distance_loss``, ``_reduce_loss``, TD(0), the chosen-value
rules) in the same order, so that losses, gradients and ``"td_error"`` are
bitwise the same (``tests/test_fused.py``). It reads every setting from the
loss modules, which stay the single source of configuration.
:class:`FusedEGreedyPolicy` does the same for the collector's
``TensorDictSequential(QValueActor, EGreedyModule)``: the same actions from the
same random draws.
"""
from __future__ import annotations

import copy

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import OneHot
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import EGreedyModule
from torchrl.modules.tensordict_module.actors import QValueModule
from torchrl.objectives import DQNLoss, LossModule
from torchrl.objectives.utils import distance_loss
from torchrl.objectives.value.functional import td0_return_estimate

from torchrl_dqbs.objectives import SARSALoss


def loss_steps(optimizer: torch.optim.Optimizer):
    """Gradient steps through the loss modules themselves (the reference path)."""

    def step(loss_module: LossModule, batch: TensorDictBase) -> torch.Tensor:
        loss = loss_module(batch)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return loss.detach()

    return step


class FusedSteps:
    """Gradient steps of a ``DQNLoss`` (Bellman) and a ``SARSALoss`` on plain tensors.

    Args:
        bellman (DQNLoss): ``delay_value=True``, not double DQN, one-hot actions.
        sarsa (SARSALoss): on the same value network, ``delay_value=False``.
        net (nn.Module): the Q-network inside both losses' ``QValueActor``,
            mapping ``"observation"`` to action values.
        optimizer: over ``net``'s parameters.
    """

    def __init__(self, bellman: DQNLoss, sarsa: SARSALoss, net: nn.Module, optimizer):
        supported = (
            bellman.delay_value and not bellman.double_dqn and not sarsa.delay_value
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
        bellman.target_value_network_params.get(tuple(path.split("."))).to_module(self.target_net)
        self.parameters = [p for group in optimizer.param_groups for p in group["params"]]

    def _next_value(self, loss_module: LossModule, batch: TensorDictBase) -> torch.Tensor:
        next_obs = batch.get(("next", "observation"))
        with torch.no_grad():
            if loss_module is self.sarsa:  # Q(s', a') with the online network, detached
                q = self.net(next_obs)
                key = ("next", self.sarsa.tensor_keys.action)
                return self.sarsa._chosen_value(q, batch.get(key), key).unsqueeze(-1)
            q = self.target_net(next_obs)  # max_a' Q_target(s', a') as QValueModule picks it
            return QValueModule._default_action_value(q, QValueModule._one_hot(q))

    def __call__(self, loss_module: LossModule, batch: TensorDictBase) -> torch.Tensor:
        keys = loss_module.tensor_keys
        action = batch.get(keys.action)
        q = self.net(batch.get("observation"))
        if loss_module is self.sarsa:
            chosen = self.sarsa._chosen_value(q, action, keys.action)
        else:
            chosen = (q * action.to(torch.float)).sum(-1)
        target = td0_return_estimate(
            gamma=loss_module.value_estimator.gamma,
            next_state_value=self._next_value(loss_module, batch),
            reward=batch.get(("next", keys.reward)),
            terminated=batch.get(("next", keys.terminated)),
        ).squeeze(-1)
        if loss_module is self.sarsa:
            target = target.detach()
        with torch.no_grad():
            batch.set(keys.priority, (chosen - target).pow(2).unsqueeze(-1))
        loss = distance_loss(chosen, target, loss_module.loss_function)
        weights = batch.get(keys.priority_weight, None)
        if loss_module.use_prioritized_weights is False:
            weights = None
        loss = loss_module._reduce_loss(loss, weights=weights)
        for parameter in self.parameters:  # zero_grad(set_to_none=True) without its hooks
            parameter.grad = None
        loss.backward()
        self.optimizer.step()
        return loss.detach()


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
            raise ValueError("FusedEGreedyPolicy covers a one-hot action spec without an action "
                             "mask; use TensorDictSequential(QValueActor, EGreedyModule) otherwise.")
        # not "spec": the collector reads a policy's spec through TensorDictModule
        self.net, self.exploration, self.action_spec = net, exploration, spec

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        action = QValueModule._one_hot(self.net(observation))
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return action
        eps = self.exploration.eps
        explore = torch.rand(observation.shape[:-1], device=eps.device) < eps
        spec = self.action_spec
        spec = spec if spec.shape == action.shape else spec.expand(action.shape)
        return torch.where(explore.unsqueeze(-1), spec.rand(), action)
