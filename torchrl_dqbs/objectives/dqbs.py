"""DQBSLoss: TorchRL's ``DQNLoss`` that switches to a SARSA target on backward steps.

Library module: imports torch, tensordict, torchrl and numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import DQNLoss
from torchrl.objectives.utils import ValueEstimators

from torchrl_dqbs.objectives.sarsa import (
    _check_gamma,
    _check_loss_function,
    _key_str,
    sarsa_loss,
)

__all__ = ["DQBSLoss"]


class DQBSLoss(DQNLoss):
    r"""The loss of DQBS (Deep Q-Learning with Backward SARSA), as a drop-in for ``DQNLoss``.

    A :class:`~torchrl.objectives.DQNLoss` (same constructor, same target network,
    same outputs) that reads each batch's ``"backward_step"``, written by
    :class:`~torchrl_dqbs.BackwardSampler` and
    :class:`~torchrl_dqbs.PrioritizedBackwardSampler`, and picks the loss of that
    step of a DQBS iteration:

    - every row at step 0: the Bellman loss of :class:`~torchrl.objectives.DQNLoss`,
      target network included;
    - every row at a step :math:`> 0`: the SARSA loss of
      :class:`~torchrl_dqbs.SARSALoss`,

      .. math::

          y = r + \gamma (1 - \text{terminated}) Q(s', a'), \qquad
          \mathcal{L} = \ell(Q(s, a), y),

      where :math:`a'` is the action taken at the successor, read from
      ``("next", "action")``, and :math:`Q(s', a')` comes from the online
      parameters, detached (as in the paper; the target network, if any, is
      only used by the Bellman step);
    - a batch that mixes both raises a :class:`ValueError`: sample one step per
      call with ``stepwise=True``;
    - a row with a negative ``"backward_step"`` raises a :class:`ValueError`;
    - a batch without ``"backward_step"`` raises a :class:`ValueError`: it does not come
      from a chain sampler (e.g. TorchRL's ``RandomSampler``, a Hydra config whose
      ``replay_buffer.sampler`` is null, a plain ``ReplayBuffer``), and training on it
      would be plain DQN. Use ``DQNLoss`` for DQN.

    So DQBS in a TorchRL DQN script is
    ``sampler=BackwardSampler(backward_steps=k, stepwise=True)`` and ``DQBSLoss`` in place of ``DQNLoss``: ``k`` consecutive ``rb.sample()`` /
    loss / optimizer steps make one DQBS iteration. ``value_network``,
    ``target_value_network_params`` and :meth:`make_value_estimator` are
    ``DQNLoss``'s, so :class:`~torchrl.objectives.HardUpdate`,
    :class:`~torchrl.objectives.SoftUpdate` and TorchRL's ``DQNTrainer`` work
    unchanged (a target update counts gradient steps, not chains).

    Args:
        value_network (QValueActor or nn.Module): a Q value operator.

    Keyword Args:
        loss_function, delay_value, double_dqn, action_space, priority_key,
        reduction, use_prioritized_weights: as for
            :class:`~torchrl.objectives.DQNLoss`. ``double_dqn`` applies to the
            Bellman step; the SARSA target needs no greedy action. The SARSA step
            supports the ``"one-hot"`` and ``"categorical"`` action spaces.

    Both steps write the **squared** TD error to ``"td_error"`` (the ``priority``
    key), shaped ``[*batch, 1]``, as ``DQNLoss`` does; the prioritized sampler
    (``squared_td_error=True``, its default) turns it into :math:`|\delta|`. Only
    TD(0) value estimators are supported: the rows of a batch are not a
    trajectory.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, OneHot, TensorDictReplayBuffer
        >>> from torchrl.modules import MLP, QValueActor
        >>> from torchrl_dqbs import BackwardSampler, DQBSLoss
        >>> _ = torch.manual_seed(0)
        >>> n_obs, n_act, k = 4, 2, 3
        >>> spec = OneHot(n_act)
        >>> actor = QValueActor(MLP(in_features=n_obs, out_features=n_act, num_cells=[32]),
        ...                     in_keys=["observation"], spec=spec)
        >>> loss = DQBSLoss(actor, delay_value=True, action_space=spec)
        >>> loss.make_value_estimator(gamma=0.99)
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=8,
        ...                             sampler=BackwardSampler(backward_steps=k, stepwise=True))
        >>> done = torch.zeros(50, 1, dtype=torch.bool)
        >>> done[24] = done[49] = True  # two episodes of 25 steps
        >>> _ = rb.extend(TensorDict({
        ...     "observation": torch.randn(50, n_obs),
        ...     "action": spec.rand((50,)),
        ...     ("next", "observation"): torch.randn(50, n_obs),
        ...     ("next", "reward"): torch.ones(50, 1),
        ...     ("next", "done"): done,
        ...     ("next", "terminated"): done,
        ... }, batch_size=[50]))
        >>> optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
        >>> for _ in range(k):  # one DQBS iteration: a Bellman step, then k - 1 SARSA steps
        ...     batch = rb.sample()
        ...     loss_val = loss(batch)["loss"]
        ...     optim.zero_grad()
        ...     loss_val.backward()
        ...     optim.step()
        ...     print(batch["backward_step"].unique().tolist(), batch["td_error"].shape)
        [0] torch.Size([8, 1])
        [1] torch.Size([8, 1])
        [2] torch.Size([8, 1])
    """

    @dataclass
    class _AcceptedKeys(DQNLoss._AcceptedKeys):
        """Maintains default values for all configurable tensordict keys.

        Those of :class:`~torchrl.objectives.DQNLoss`, plus:

        Attributes:
            backward_step (NestedKey): The input tensordict key where the step of
                each row within its chain is expected (0: Bellman, > 0: SARSA).
                Defaults to ``"backward_step"``.

        The SARSA step reads the next action at ``("next", action)``.
        """

        backward_step: NestedKey = "backward_step"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    # A multi-step estimator would treat the batch as a trajectory; it is not one.
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0,)

    def __init__(self, value_network, *, loss_function: str = "l2", **kwargs) -> None:
        # DQNLoss takes any loss_function, and its forward pass fails on an unknown one
        _check_loss_function(type(self).__name__, loss_function)
        super().__init__(value_network, loss_function=loss_function, **kwargs)

    def make_value_estimator(self, value_type=None, **hyperparams):
        _check_gamma(type(self).__name__, hyperparams)
        return super().make_value_estimator(value_type, **hyperparams)

    def _is_backward_batch(self, tensordict: TensorDictBase) -> bool:
        """``True`` for a SARSA batch, ``False`` for a Bellman one; raises on a mix."""
        step = tensordict.get(self.tensor_keys.backward_step, default=None)
        if step is None:
            raise ValueError(
                f"DQBSLoss: the batch has no {_key_str(self.tensor_keys.backward_step)} "
                "entry, so its sampler is not a chain sampler and this would train plain DQN; "
                "sample with BackwardSampler(backward_steps=k, stepwise=True) (or "
                "PrioritizedBackwardSampler) in a TensorDictReplayBuffer, or use DQNLoss."
            )
        if step.numel() == 0:
            return False
        # One host sync per batch.
        backward, negative = torch.stack([(step > 0).sum(), (step < 0).sum()]).tolist()
        if negative:
            raise ValueError(
                f"DQBSLoss: {_key_str(self.tensor_keys.backward_step)} holds {int(step.min())} "
                f"({negative} rows): a row's step in its chain is 0 (Bellman) or more (SARSA)."
            )
        if backward == 0:
            return False
        if backward == step.numel():
            return True
        raise ValueError(
            f"DQBSLoss: the batch mixes Bellman rows ({_key_str(self.tensor_keys.backward_step)} "
            f"== 0) and backward rows (> 0): {step.numel() - backward} and {backward}. A batch "
            "must be one step of a chain: sample with BackwardSampler(..., stepwise=True) or "
            "PrioritizedBackwardSampler(..., stepwise=True), or split a whole chain into its "
            "steps (chain.reshape(backward_steps, -1).unbind(0))."
        )

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Computes the Bellman or the SARSA loss of a batch, by its ``"backward_step"``.

        Also writes the squared TD error to ``"td_error"`` (the priority key) in
        ``tensordict``, shaped ``[*batch, 1]``, for prioritized samplers.

        Args:
            tensordict (TensorDictBase): a batch for
                :class:`~torchrl.objectives.DQNLoss`; a backward batch also has
                ``("next", "action")``.

        Returns:
            a tensordict with the ``"loss"`` entry.
        """
        if not self._is_backward_batch(tensordict):
            return super().forward(tensordict)
        return self._sarsa_forward(tensordict)

    def _sarsa_forward(self, tensordict: TensorDictBase) -> TensorDict:
        if self.action_space not in ("one_hot", "categorical"):
            raise ValueError(
                "DQBSLoss: the SARSA steps support the 'one-hot' and 'categorical' action "
                f"spaces, got {self.action_space!r}."
            )
        # Q(s', a') from the online parameters, detached (not the target network).
        return sarsa_loss(self, tensordict, self.value_network_params.data)
