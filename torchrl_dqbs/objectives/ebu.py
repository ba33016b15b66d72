"""EBULoss: the loss of Episodic Backward Update (Lee, Choi and Chung, NeurIPS 2019).

Library module: imports torch, tensordict, torchrl and numpy only.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data.tensor_specs import TensorSpec
from torchrl.modules.tensordict_module.actors import QValueActor

from torchrl_dqbs.objectives.sarsa import (
    SARSALoss,
    _chosen_value,
    _key_str,
    action_values,
    td_loss,
)

__all__ = ["EBULoss"]


def _fit_carry(module, state_dict, prefix, *_) -> None:
    """A load_state_dict pre-hook: the carried targets take the saved shape (one per lane)."""
    for name in ("last_target", "last_stream_index"):
        saved, own = state_dict.get(prefix + name), getattr(module, name)
        if saved is not None and saved.shape != own.shape:
            setattr(module, name, torch.empty(saved.shape, dtype=own.dtype, device=own.device))


class EBULoss(SARSALoss):
    r"""The loss of Episodic Backward Update (EBU), on episodes handed out backward.

    Each batch is the next minibatch of an :class:`~torchrl_dqbs.samplers.EpisodeBackwardSampler`'s
    stream: rows of whole episodes, each episode from its last transition to its first. Going
    down the rows, the target of row :math:`t` mixes the target just computed for its
    successor :math:`t + 1` into the successor's action, then takes the max:

    .. math::

        \tilde Q_t = Q^-(s_{t+1}, \cdot), \qquad
        \tilde Q_t[a_{t+1}] \leftarrow \beta\, y_{t+1} + (1 - \beta)\, \tilde Q_t[a_{t+1}],

        y_t = r_t + \gamma\, (1 - \text{terminated}_t) \max_a \tilde Q_t[a], \qquad
        \mathcal{L} = \ell(Q(s_t, a_t), y_t),

    where :math:`Q^-` is the target network (``delay_value=True``, the default; the online
    parameters, detached, otherwise), :math:`a_{t+1}` is read from ``("next", "action")``, and
    on an episode's last transition (``"backward_start"``) nothing is mixed in:
    :math:`y_T = r_T + \gamma (1 - \text{terminated}_T) \max_a Q^-(s_{T+1}, a)`, which is
    :math:`r_T` where the episode terminated and bootstraps where it was truncated.
    ``beta=0`` is the one-step DQN target; ``beta=1`` replaces the successor's action value by
    its target, :math:`y_t = r_t + \gamma \max(y_{t+1}, \max_{a \ne a_{t+1}} \tilde Q_t[a])`.

    The recursion runs on: the target of a minibatch's last row is kept (in the buffer
    ``last_target``, with its ``"stream_index"`` in ``last_stream_index``; one per lane for
    ``[lanes, rows]`` batches) and the next minibatch's first row continues from it, so
    ``state_dict`` carries it. Call the loss once per minibatch, in the order the sampler
    hands them out: a minibatch that continues an episode but does not follow the one before
    (by ``"stream_index"``) is refused. :math:`\tilde Q` of each minibatch comes from the
    target network at that minibatch's time (the official code computes it for the whole
    episode when the episode is drawn; they differ where a target update falls inside an
    episode's minibatches).

    Args:
        value_network (QValueActor or nn.Module): a Q value operator.

    Keyword Args:
        beta (float): the mixing weight :math:`\beta` in [0, 1]. Defaults to 0.5, the
            official code's.
        loss_function, action_space, reduction, use_prioritized_weights: as for
            :class:`~torchrl_dqbs.SARSALoss`.
        delay_value (bool, optional): whether :math:`\tilde Q` comes from a target network
            (kept up to date with :class:`~torchrl.objectives.HardUpdate`). Defaults to
            ``True``, as in EBU.

    The loss writes the squared TD error to ``"td_error"``, as ``DQNLoss`` does. ``gamma`` is
    set with :meth:`make_value_estimator`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import OneHot
        >>> from torchrl.modules import MLP, QValueActor
        >>> from torchrl_dqbs.objectives import EBULoss
        >>> _ = torch.manual_seed(0)
        >>> spec = OneHot(2)
        >>> actor = QValueActor(MLP(in_features=3, out_features=2, num_cells=[8]),
        ...                     in_keys=["observation"], spec=spec)
        >>> loss = EBULoss(actor, beta=0.5, action_space=spec)
        >>> loss.make_value_estimator(gamma=0.9)
        >>> rows = 4  # an episode's last 4 transitions, last first
        >>> batch = TensorDict({
        ...     "observation": torch.randn(rows, 3),
        ...     "action": spec.rand([rows]),
        ...     ("next", "observation"): torch.randn(rows, 3),
        ...     ("next", "action"): spec.rand([rows]),
        ...     ("next", "reward"): torch.ones(rows, 1),
        ...     ("next", "done"): torch.tensor([[True], [False], [False], [False]]),
        ...     ("next", "terminated"): torch.tensor([[True], [False], [False], [False]]),
        ...     "backward_start": torch.tensor([True, False, False, False]),
        ...     "stream_index": torch.arange(rows),
        ... }, [rows])
        >>> loss(batch)["loss"].shape
        torch.Size([])
        >>> batch["td_error"].shape  # squared TD error, as DQNLoss writes it
        torch.Size([4, 1])
        >>> int(loss.last_stream_index)  # the next minibatch continues from row 3's target
        3
    """

    @dataclass
    class _AcceptedKeys(SARSALoss._AcceptedKeys):
        """The keys of :class:`~torchrl_dqbs.SARSALoss`, and:

        Attributes:
            backward_start (NestedKey): where a row is its episode's last transition, the
                start of a backward pass. Defaults to ``"backward_start"``.
            stream_index (NestedKey): a row's place in the sampler's stream of rows.
                Defaults to ``"stream_index"``.
        """

        backward_start: NestedKey = "backward_start"
        stream_index: NestedKey = "stream_index"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        value_network: QValueActor | nn.Module,
        *,
        beta: float = 0.5,
        loss_function: str = "l2",
        delay_value: bool = True,
        gamma: float | None = None,
        action_space: str | TensorSpec | None = None,
        reduction: str | None = None,
        use_prioritized_weights: str | bool = "auto",
    ) -> None:
        if (
            isinstance(beta, bool)
            or not isinstance(beta, numbers.Real)
            or not math.isfinite(beta)
            or not 0 <= beta <= 1
        ):
            raise ValueError(f"EBULoss: beta must be a number in [0, 1], got beta={beta!r}.")
        super().__init__(
            value_network,
            loss_function=loss_function,
            delay_value=delay_value,
            gamma=gamma,
            action_space=action_space,
            reduction=reduction,
            use_prioritized_weights=use_prioritized_weights,
        )
        self.beta = float(beta)
        # The target of the last row seen and its stream index (per lane): the recursion's
        # value at the boundary of two minibatches. -1: none yet.
        self.register_buffer("last_target", torch.full((), math.nan))
        self.register_buffer("last_stream_index", torch.full((), -1, dtype=torch.long))
        self.register_load_state_dict_pre_hook(_fit_carry)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The EBU loss of the next minibatch of the stream (see the class docstring); writes
        the squared TD error to ``"td_error"``.

        Args:
            tensordict (TensorDictBase): a minibatch ``[*lanes, rows]`` of
                :class:`~torchrl_dqbs.samplers.EpisodeBackwardSampler`, with ``"action"``,
                ``("next", "action")``, ``"backward_start"``, ``"stream_index"`` and the in_keys
                of the value network at the root and in ``"next"`` (with ``"reward"``,
                ``"done"`` and ``"terminated"`` in ``"next"``).

        Returns:
            a tensordict with the ``"loss"`` entry.
        """
        values = action_values(
            self, tensordict, self.target_value_network_params, "EpisodeBackwardSampler"
        )
        shape = values.chosen.shape
        start, stream = (
            self._row_entry(tensordict, key, shape) for key in ("backward_start", "stream_index")
        )
        with torch.no_grad():
            target = self._targets(tensordict, values, start.bool(), stream)
        return td_loss(self, tensordict, values.chosen, target, values.weights)

    def _row_entry(self, tensordict: TensorDictBase, name: str, shape) -> torch.Tensor:
        key = getattr(self.tensor_keys, name)
        value = tensordict.get(key, default=None)
        if value is None:
            raise KeyError(
                f"EBULoss: the input tensordict has no {_key_str(key)} entry: EBU trains on the "
                "minibatches of an EpisodeBackwardSampler, which writes it."
            )
        if value.shape == (*shape, 1):
            value = value.squeeze(-1)
        if value.shape != shape:
            raise ValueError(
                f"EBULoss: {_key_str(key)} has shape {tuple(value.shape)}, expected "
                f"{tuple(shape)} (one entry per row)."
            )
        return value

    @staticmethod
    def _next_entry(tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = tensordict.get(("next", key), default=None)
        if value is None:
            raise KeyError(f"EBULoss: the input tensordict has no {_key_str(('next', key))} entry.")
        return value

    # Eager under torch.compile (compile=true): the recursion is a loop over plain floats, which
    # Dynamo would trace anew for every value.
    @torch.compiler.disable
    def _targets(self, tensordict, values, start: torch.Tensor, stream: torch.Tensor):
        """The EBU targets of the rows, in order, from the carried target of the last row seen."""
        shape, keys = values.chosen.shape, self.tensor_keys
        next_values, next_action = values.next_action_values, values.next_action
        taken = _chosen_value(self, next_values, next_action, ("next", keys.action))
        if self.action_space == "categorical":
            index = next_action.reshape(*shape, 1).long()
            mixed = torch.zeros_like(next_values, dtype=torch.bool).scatter_(-1, index, True)
        else:
            mixed = next_action.bool()
        others = next_values.masked_fill(mixed, -math.inf).amax(-1)  # max over a != a'
        reward, terminated = (
            self._next_entry(tensordict, key).reshape(shape)
            for key in (keys.reward, keys.terminated)
        )
        reward = reward.to(taken.dtype)
        discount = self.value_estimator.gamma * (~terminated.bool()).to(taken.dtype)
        # y_t = max(r + g * others, r + g * (1 - beta) * taken + g * beta * y_{t+1}), g = 0
        # where terminated (then y_t = r); at a start, y_{t+1} is taken itself (nothing mixed).
        alone = torch.where(discount == 0, reward, reward + discount * others)
        through = reward + discount * (1 - self.beta) * taken
        weight = discount * self.beta

        lanes = math.prod(shape[:-1])
        rows = shape[-1]
        streams = stream.reshape(lanes, rows)
        if not bool((streams[:, 1:] - streams[:, :-1] == 1).all()):
            raise ValueError(
                "EBULoss: the rows' stream_index do not follow one another: a minibatch is "
                "consecutive rows of an EpisodeBackwardSampler's stream."
            )
        starts = start.reshape(lanes, rows)[:, 0].tolist()
        carried = self.last_target.reshape(-1) if self.last_target.shape == shape[:-1] else None
        previous = None if carried is None else self.last_stream_index.reshape(-1).tolist()
        firsts = streams[:, 0].tolist()
        for lane, (first, fresh) in enumerate(zip(firsts, starts)):
            if not fresh and (previous is None or previous[lane] != first - 1):
                raise ValueError(
                    f"EBULoss: the minibatch continues an episode from stream_index {first}, but "
                    + (
                        "the loss holds no target of the row before it"
                        if previous is None or previous[lane] < 0
                        else f"the last row the loss saw was {previous[lane]}"
                    )
                    + ": call the loss once per minibatch, in the sampler's order (and load its "
                    "state_dict with the sampler's)."
                )
        # Sequential along the rows; plain floats, a few hundred of them per minibatch.
        flat = [t.reshape(lanes, rows).tolist() for t in (alone, through, weight, taken)]
        start_rows = start.reshape(lanes, rows).tolist()
        carried = carried.tolist() if carried is not None else [math.nan] * lanes
        out = []
        for lane in range(lanes):
            alone_l, through_l, weight_l, taken_l = (f[lane] for f in flat)
            y = carried[lane]
            for i in range(rows):
                if start_rows[lane][i]:
                    y = taken_l[i]
                y = max(alone_l[i], through_l[i] + weight_l[i] * y)
                out.append(y)
        target = torch.tensor(out, dtype=taken.dtype, device=taken.device).reshape(shape)
        self.last_target = target[..., -1].clone()
        self.last_stream_index = stream[..., -1].to(torch.long).clone()
        return target
