"""SARSA loss for the backward steps of DQBS, shaped like TorchRL's ``DQNLoss``.

Library module: imports torch, tensordict, torchrl and numpy only.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data.tensor_specs import TensorSpec
from torchrl.envs.utils import step_mdp
from torchrl.modules.tensordict_module.actors import QValueActor
from torchrl.modules.tensordict_module.common import ensure_tensordict_compatible
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, dispatch_value_estimator, distance_loss
from torchrl.objectives.value import ValueEstimatorBase

from torchrl_dqbs import _compat

__all__ = ["SARSALoss", "sarsa_loss"]

_LOSS_FUNCTIONS = ("l2", "l1", "smooth_l1")
_REDUCTIONS = ("none", "mean", "sum")
# Canonical names, as returned by torchrl's action-space lookup (_compat.find_action_space).
_ACTION_SPACES = ("one_hot", "categorical")


def _check_gamma(owner: str, hyperparams: dict) -> None:
    """Refuses a discount outside (0, 1], which TorchRL's value estimators take silently."""
    gamma = hyperparams.get("gamma")
    if gamma is not None and not 0 < float(gamma) <= 1:
        raise ValueError(f"{owner}: gamma must be in (0, 1], got gamma={gamma}.")


def _check_loss_function(owner: str, loss_function: str) -> None:
    """Refuses a loss function TorchRL's distance_loss would refuse only in the forward pass."""
    if loss_function not in _LOSS_FUNCTIONS:
        raise ValueError(
            f"{owner}: unknown loss_function={loss_function!r}; "
            f"allowed values are {', '.join(map(repr, _LOSS_FUNCTIONS))}."
        )


def _key_str(key: NestedKey) -> str:
    return repr(key if isinstance(key, str) else tuple(key))


class SARSALoss(LossModule):
    r"""The SARSA loss used by the backward steps of DQBS.

    Like :class:`~torchrl.objectives.DQNLoss`, but the target bootstraps on
    the action that was actually taken next instead of the greedy one:

    .. math::

        y = r + \gamma (1 - \text{terminated}) Q(s', a'), \qquad
        \mathcal{L} = \ell(Q(s, a), y),

    where :math:`a'` is read from ``("next", "action")`` (the
    :class:`~torchrl_dqbs.BackwardSampler` and
    :class:`~torchrl_dqbs.PrioritizedBackwardSampler` write it) and
    :math:`\ell` is ``loss_function``. Only ``terminated`` stops
    bootstrapping: a truncated step still bootstraps on :math:`Q(s', a')`.
    The target carries no gradient. :math:`\gamma` is set with
    :meth:`make_value_estimator` (``loss.make_value_estimator(gamma=0.9)``);
    the default is a :class:`~torchrl.objectives.value.TD0Estimator`.

    Args:
        value_network (QValueActor or nn.Module): a Q value operator.

    Keyword Args:
        loss_function (str, optional): loss function for the value discrepancy.
            One of ``"l2"``, ``"l1"`` or ``"smooth_l1"``. Defaults to ``"l2"``.
        delay_value (bool, optional): whether :math:`Q(s', a')` comes from a
            copy of the parameters (a target network, kept up to date with
            :class:`~torchrl.objectives.HardUpdate` or
            :class:`~torchrl.objectives.SoftUpdate`). Defaults to ``False``:
            as in the paper, the online parameters, detached, evaluate the
            target.
        action_space (str or TensorSpec, optional): ``"one-hot"`` or
            ``"categorical"``, or an instance of :class:`~torchrl.data.OneHot`
            or :class:`~torchrl.data.Categorical`. If not provided, it is
            retrieved from the value network. ``"action"`` and
            ``("next", "action")`` must both use this space.
        reduction (str, optional): ``"none"`` | ``"mean"`` | ``"sum"``.
            Defaults to ``"mean"``.
        use_prioritized_weights (str or bool, optional): whether to weight the
            per-sample losses by the importance weights found at
            ``"priority_weight"``. ``"auto"`` (default) and ``True`` use them
            when present, ``False`` ignores them. As in TorchRL, the weighted
            ``"mean"`` is :math:`\sum_i w_i \ell_i / \sum_i w_i` and the
            weighted ``"sum"`` is :math:`\sum_i w_i \ell_i`.

    Priorities:
        The loss writes the **squared** TD error :math:`\delta^2 = (Q(s, a) - y)^2`,
        detached and of shape ``[*batch, 1]``, to ``"td_error"`` (the
        ``priority`` key) in the input tensordict, exactly as
        :class:`~torchrl.objectives.DQNLoss` does.
        :class:`~torchrl_dqbs.PrioritizedBackwardSampler` (with its default
        ``squared_td_error=True``) takes the square root itself, so its
        priorities are :math:`|\delta|`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import OneHot
        >>> from torchrl.modules import MLP, QValueActor
        >>> from torchrl_dqbs.objectives import SARSALoss
        >>> _ = torch.manual_seed(0)
        >>> n_obs, n_act = 4, 3
        >>> value_net = MLP(in_features=n_obs, out_features=n_act, num_cells=[32])
        >>> spec = OneHot(n_act)
        >>> actor = QValueActor(value_net, in_keys=["observation"], spec=spec)
        >>> loss = SARSALoss(actor, action_space=spec)
        >>> loss.make_value_estimator(gamma=0.9)
        >>> batch = [10]
        >>> data = TensorDict({
        ...     "observation": torch.randn(*batch, n_obs),
        ...     "action": spec.rand(batch),
        ...     ("next", "observation"): torch.randn(*batch, n_obs),
        ...     ("next", "action"): spec.rand(batch),
        ...     ("next", "done"): torch.zeros(*batch, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(*batch, 1, dtype=torch.bool),
        ...     ("next", "reward"): torch.randn(*batch, 1),
        ... }, batch)
        >>> loss(data)
        TensorDict(
            fields={
                loss: Tensor(shape=torch.Size([]), device=cpu, dtype=torch.float32, is_shared=False)},
            batch_size=torch.Size([]),
            device=None,
            is_shared=False)
        >>> data["td_error"].shape  # squared TD error, for the sampler
        torch.Size([10, 1])
    """

    @dataclass
    class _AcceptedKeys:
        """Maintains default values for all configurable tensordict keys.

        This class defines which tensordict keys can be set using
        ``.set_keys(key_name=key_value)`` and their default values.

        Attributes:
            advantage (NestedKey): The input tensordict key where the advantage is expected.
                Will be used for the underlying value estimator. Defaults to ``"advantage"``.
            value_target (NestedKey): The input tensordict key where the target state value is expected.
                Will be used for the underlying value estimator. Defaults to ``"value_target"``.
            value (NestedKey): The input tensordict key where the chosen action value is expected.
                Will be used for the underlying value estimator. Defaults to ``"chosen_action_value"``.
            action_value (NestedKey): The input tensordict key where the action value is expected.
                Defaults to ``"action_value"``.
            action (NestedKey): The input tensordict key where the action is expected;
                the next action is read at ``("next", action)``. Defaults to ``"action"``.
            priority (NestedKey): The input tensordict key where the target priority
                (the squared TD error) is written to. Defaults to ``"td_error"``.
            reward (NestedKey): The input tensordict key where the reward is expected.
                Will be used for the underlying value estimator. Defaults to ``"reward"``.
            done (NestedKey): The key in the input TensorDict that indicates
                whether a trajectory is done. Will be used for the underlying value estimator.
                Defaults to ``"done"``.
            terminated (NestedKey): The key in the input TensorDict that indicates
                whether a trajectory is terminated. Will be used for the underlying value estimator.
                Defaults to ``"terminated"``.
            priority_weight (NestedKey): The input tensordict key where the importance
                weights of a prioritized sampler are expected. Defaults to ``"priority_weight"``.
        """

        advantage: NestedKey = "advantage"
        value_target: NestedKey = "value_target"
        value: NestedKey = "chosen_action_value"
        action_value: NestedKey = "action_value"
        action: NestedKey = "action"
        priority: NestedKey = "td_error"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        priority_weight: NestedKey = "priority_weight"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    out_keys = ["loss"]
    # A multi-step estimator would treat the batch as a trajectory; SARSA
    # batches are not one.
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0,)

    value_network: TensorDictModule
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(
        self,
        value_network: QValueActor | nn.Module,
        *,
        loss_function: str = "l2",
        delay_value: bool = False,
        gamma: float | None = None,
        action_space: str | TensorSpec | None = None,
        reduction: str | None = None,
        use_prioritized_weights: str | bool = "auto",
    ) -> None:
        name = type(self).__name__
        if gamma is not None:
            raise TypeError(_compat.GAMMA_DEPRECATION_ERROR)
        if reduction is None:
            reduction = "mean"
        _check_loss_function(name, loss_function)
        if reduction not in _REDUCTIONS:
            raise ValueError(
                f"{name}: unknown reduction={reduction!r}; "
                f"allowed values are {', '.join(map(repr, _REDUCTIONS))}."
            )
        if use_prioritized_weights not in (True, False, "auto"):
            raise ValueError(
                f"{name}: use_prioritized_weights must be True, False or 'auto', "
                f"got {use_prioritized_weights!r}."
            )
        super().__init__()
        self.use_prioritized_weights = use_prioritized_weights
        self._in_keys = None
        self.delay_value = delay_value
        value_network = ensure_tensordict_compatible(
            module=value_network,
            wrapper_type=QValueActor,
            action_space=action_space,
        )
        # Without delay_value the "target" params are a detached view of the
        # online ones, so the target follows every optimizer step.
        self.convert_to_functional(
            value_network,
            "value_network",
            create_target_params=self.delay_value,
        )
        self.value_network_in_keys = value_network.in_keys

        self.loss_function = loss_function
        if action_space is None:
            try:
                action_space = value_network.spec
            except AttributeError:
                try:
                    action_space = value_network.action_space
                except AttributeError:
                    raise ValueError(
                        "The action space could not be retrieved from the value_network. "
                        f"Pass action_space='one-hot' or 'categorical' to {name}."
                    ) from None
        if action_space is None:
            warnings.warn(
                f"action_space was not specified. {name} will default to 'one-hot'. "
                "Pass action_space='one-hot' or 'categorical' to silence this warning.",
                stacklevel=2,
            )
            action_space = "one-hot"
        self.action_space = _compat.find_action_space(action_space)
        if self.action_space not in _ACTION_SPACES:
            raise ValueError(
                f"{name} supports the action spaces 'one-hot' and 'categorical', "
                f"got {self.action_space!r}."
            )
        self.reduction = reduction

    def _set_in_keys(self):
        keys = [
            self.tensor_keys.action,
            ("next", self.tensor_keys.action),
            ("next", self.tensor_keys.reward),
            ("next", self.tensor_keys.done),
            ("next", self.tensor_keys.terminated),
            *self.value_network.in_keys,
            *[("next", key) for key in self.value_network.in_keys],
        ]
        # dict.fromkeys: deduplicate but keep a stable order (dispatch uses it).
        self._in_keys = list(dict.fromkeys(keys))

    @property
    def in_keys(self):
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """Builds the value estimator that holds gamma (TD(0) only).

        Examples:
            >>> loss.make_value_estimator(gamma=0.99)  # doctest: +SKIP
        """
        _check_gamma(type(self).__name__, hyperparams)
        if value_type is None:
            value_type = self.default_value_estimator
        if isinstance(value_type, ValueEstimatorBase) or (
            isinstance(value_type, type) and issubclass(value_type, ValueEstimatorBase)
        ):
            return LossModule.make_value_estimator(self, value_type, **hyperparams)
        dispatch_value_estimator(
            self,
            value_type,
            supported=self.SUPPORTED_VALUE_ESTIMATORS,
            tensor_keys={
                "advantage": self.tensor_keys.advantage,
                "value_target": self.tensor_keys.value_target,
                "value": self.tensor_keys.value,
                "reward": self.tensor_keys.reward,
                "done": self.tensor_keys.done,
                "terminated": self.tensor_keys.terminated,
            },
            **hyperparams,
        )

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Computes the SARSA loss given a tensordict sampled from the replay buffer.

        Also writes the squared TD error to ``"td_error"`` (the priority key)
        in ``tensordict``, shaped ``[*batch, 1]``, for prioritized samplers.

        Args:
            tensordict (TensorDictBase): a tensordict with ``"action"``,
                ``("next", "action")`` and the in_keys of the value network,
                at the root and in ``"next"`` (along with ``"reward"``,
                ``"done"`` and ``"terminated"`` in ``"next"``).

        Returns:
            a tensordict with the ``"loss"`` entry.
        """
        return sarsa_loss(self, tensordict, self.target_value_network_params)


def sarsa_loss(
    loss: LossModule, tensordict: TensorDictBase, next_params: TensorDictBase
) -> TensorDict:
    """The SARSA loss of a batch, for :class:`SARSALoss` and the backward steps of
    :class:`~torchrl_dqbs.DQBSLoss`: ``loss`` carries the keys, value network, estimator,
    loss function and reduction (as ``DQNLoss`` names them), ``next_params`` the parameters
    Q(s', a') is read with (online or target; no gradient flows through them).
    """
    values = action_values(
        loss, tensordict, next_params, "BackwardSampler / PrioritizedBackwardSampler"
    )
    next_action_key = ("next", loss.tensor_keys.action)
    with torch.no_grad():
        next_value = _chosen_value(
            loss, values.next_action_values, values.next_action, next_action_key
        ).unsqueeze(-1)
    # TD0 with next_value given: r + gamma * (1 - terminated) * next_value.
    target_value = loss.value_estimator.value_estimate(values.td_copy, next_value=next_value)
    target_value = target_value.squeeze(-1).detach()
    return td_loss(loss, tensordict, values.chosen, target_value, values.weights)


class ActionValues(NamedTuple):
    """What :func:`action_values` reads from a batch."""

    chosen: torch.Tensor  # Q(s, a), online parameters, with gradient: [*batch]
    next_action_values: torch.Tensor  # Q(s', .) with next_params, no gradient: [*batch, actions]
    next_action: torch.Tensor  # ("next", action), checked
    weights: torch.Tensor | None  # the importance weights, where the loss uses them
    td_copy: TensorDictBase  # the batch with the online network's outputs


def action_values(
    loss: LossModule, tensordict: TensorDictBase, next_params: TensorDictBase, samplers: str
) -> ActionValues:
    """The batch's actions and weights, checked (one line naming the key), Q(s, a) with the
    online parameters and Q(s', .) with ``next_params``; ``samplers`` names the samplers that
    write ``("next", action)``, for the error where it is missing."""
    name = type(loss).__name__
    action_key = loss.tensor_keys.action
    next_action_key = ("next", action_key)
    action = tensordict.get(action_key, default=None)
    if action is None:
        raise KeyError(
            f"{name}: the input tensordict has no {_key_str(action_key)} entry (the action taken)."
        )
    next_action = tensordict.get(next_action_key, default=None)
    if next_action is None:
        raise KeyError(
            f"{name}: the input tensordict has no {_key_str(next_action_key)} "
            "entry, the action taken at the next step that the target "
            f"bootstraps on. {samplers} provide "
            "it; sample with one of them, or set it yourself."
        )
    if next_action.shape != action.shape:
        raise ValueError(
            f"{name}: {_key_str(next_action_key)} has shape "
            f"{tuple(next_action.shape)} but {_key_str(action_key)} has shape "
            f"{tuple(action.shape)}; they must match."
        )
    if not action.numel():
        raise ValueError(
            f"{name}: empty batch: {_key_str(action_key)} has shape {tuple(action.shape)}, "
            "and a batch of no rows has no loss (its mean is NaN)."
        )
    weight_key = loss.tensor_keys.priority_weight
    weights = None
    if loss.use_prioritized_weights in (True, "auto"):
        weights = tensordict.get(weight_key, default=None)
    if not torch.compiler.is_compiling():  # compiled, their host reads would break the graph
        _check_values(loss, action, next_action, weights)

    # The actor overwrites "action" with its greedy choice, hence the copy
    # and reading both actions from the original tensordict.
    td_copy = tensordict.clone(False)
    with loss.value_network_params.to_module(loss.value_network, preserve_module_state=False):
        loss.value_network(td_copy)
    pred_val = td_copy.get(loss.tensor_keys.action_value)
    pred_val_index = _chosen_value(loss, pred_val, action, action_key)

    target_shape = (*pred_val_index.shape, 1)
    for entry in ("reward", "done", "terminated"):
        _check_next_entry(loss, tensordict, entry, target_shape)

    next_td = step_mdp(tensordict, keep_other=False)
    with torch.no_grad(), next_params.to_module(loss.value_network, preserve_module_state=False):
        loss.value_network(next_td)
        next_pred_val = next_td.get(loss.tensor_keys.action_value)
    return ActionValues(pred_val_index, next_pred_val, next_action, weights, td_copy)


def td_loss(
    loss: LossModule,
    tensordict: TensorDictBase,
    value: torch.Tensor,
    target: torch.Tensor,
    weights: torch.Tensor | None,
) -> TensorDict:
    """The loss of Q(s, a) ``value`` against its ``target`` (detached) as ``DQNLoss`` forms it:
    the squared TD error written to the priority key, ``loss.loss_function``, the importance
    ``weights`` (or None) and ``loss.reduction``."""
    name = type(loss).__name__
    weight_key = loss.tensor_keys.priority_weight
    with torch.no_grad():
        priority_tensor = (value - target).pow(2).unsqueeze(-1)
    if tensordict.device is not None:
        priority_tensor = priority_tensor.to(tensordict.device)
    tensordict.set(loss.tensor_keys.priority, priority_tensor, inplace=True)

    value = distance_loss(value, target, loss.loss_function)
    if weights is not None:
        # Accept [*batch, 1] weights as well as the samplers' [*batch].
        if weights.shape == (*value.shape, 1):
            weights = weights.squeeze(-1)
        if weights.shape != value.shape:
            raise ValueError(
                f"{name}: {_key_str(weight_key)} has shape "
                f"{tuple(weights.shape)}, expected {tuple(value.shape)}."
            )
        weights = weights.to(value.dtype)
    td_out = TensorDict(loss=_compat.reduce_loss(loss, value, tensordict, weights))

    _compat.clear_weakrefs(
        loss,
        tensordict,
        td_out,
        "value_network_params",
        "target_value_network_params",
    )
    return td_out


def _check_values(
    loss: LossModule,
    action: torch.Tensor,
    next_action: torch.Tensor,
    weights: torch.Tensor | None,
) -> None:
    """Refuses one-hot actions with a row that is not one-hot (Q(s, a) would sum several action
    values, or none) and importance weights without a positive sum (the weighted mean divides
    by it): two reductions, each read on the host (cheaper on the CPU than a third op)."""
    name = type(loss).__name__
    if loss.action_space == "one_hot" and not _one_hot(torch.stack([action, next_action])):
        action_key = loss.tensor_keys.action
        for key, value in ((action_key, action), (("next", action_key), next_action)):
            if not _one_hot(value):
                raise ValueError(
                    f"{name}: {_key_str(key)} has a row that is not one-hot (shape "
                    f"{tuple(value.shape)}): a one-hot action holds a single 1 per row, zeros "
                    "elsewhere (TorchRL's QValueModule marks every tied maximum: store the "
                    "first, the one the env takes, or use categorical actions)."
                )
    if weights is not None and (total := float(weights.sum())) <= 0:
        raise ValueError(
            f"{name}: {_key_str(loss.tensor_keys.priority_weight)} sums to {total:g} over the "
            "batch; importance weights need a positive sum (the weighted mean divides by it)."
        )


def _one_hot(action: torch.Tensor) -> bool:
    """Whether every row (the last dimension) of ``action`` is one-hot."""
    ones = action.sum(-1) == 1
    if action.dtype != torch.bool:  # a single nonzero entry, so that entry is 1
        ones &= action.count_nonzero(-1) == 1
    return bool(ones.all())


def _chosen_value(
    loss: LossModule, action_value: torch.Tensor, action: torch.Tensor, key: NestedKey
) -> torch.Tensor:
    """Q(s, a) of shape ``action_value.shape[:-1]``."""
    name = type(loss).__name__
    n_act = action_value.shape[-1]
    batch = action_value.shape[:-1]
    if loss.action_space == "categorical":
        if action.shape == batch:
            action = action.unsqueeze(-1)
        if action.shape != (*batch, 1):
            raise ValueError(
                f"{name}: {_key_str(key)} has shape {tuple(action.shape)}; a "
                f"categorical action must have shape {tuple(batch)} or "
                f"{(*batch, 1)} to match the action values {tuple(action_value.shape)}."
            )
        if action.dtype.is_floating_point or action.dtype == torch.bool:
            raise ValueError(
                f"{name}: {_key_str(key)} has dtype {action.dtype}; a categorical "
                "action must hold integer indices (is the action space one-hot?)."
            )
        return torch.gather(action_value, -1, index=action.long()).squeeze(-1)
    if action.shape != action_value.shape:
        raise ValueError(
            f"{name}: {_key_str(key)} has shape {tuple(action.shape)}; a one-hot "
            f"action must have the shape of the action values {tuple(action_value.shape)} "
            f"({n_act} actions)."
        )
    return (action_value * action.to(action_value.dtype)).sum(-1)


def _check_next_entry(loss: LossModule, tensordict: TensorDictBase, entry: str, shape) -> None:
    key = ("next", getattr(loss.tensor_keys, entry))
    value = tensordict.get(key, default=None)
    if value is not None and value.shape != shape:
        raise ValueError(
            f"{type(loss).__name__}: {_key_str(key)} has shape {tuple(value.shape)}, expected "
            f"{tuple(shape)} (one entry per sample, trailing dimension of 1)."
        )
