"""PrioritizedBackwardSampler: backward chains over a prioritized base batch (Algorithms 3-4).

Library module: imports torch, tensordict, torchrl and numpy only.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers.samplers import PrioritizedSampler
from torchrl.data.replay_buffers.storages import Storage

from torchrl_dqbs import _compat
from torchrl_dqbs.samplers._chains import (
    DEFAULT_END_KEY,
    _ChainSampling,
    _copy_chain,
    _host,
    _positions,
    _ravel,
    _state_of_another_type,
)
from torchrl_dqbs.samplers._extension import require_sum_trees

__all__ = ["PrioritizedBackwardSampler"]

# What TorchRL's PrioritizedSampler.load_state_dict reads: a state without it is another type's.
_PRIORITIZED_STATE = ("_alpha", "_beta", "_eps", "_max_priority", "_sum_tree", "_min_tree")


def _check_index(owner: str, index) -> None:
    """Refuses float and negative indices, which TorchRL's update truncates or drops silently
    (-1 stays allowed: it is how TensorDictMaxValueWriter marks the rows it skipped)."""
    for part in index if isinstance(index, tuple) else (index,):
        part = torch.as_tensor(part)
        if part.is_floating_point() or part.is_complex() or part.dtype == torch.bool:
            raise TypeError(
                f"{owner}.update_priority: index must hold integers (storage positions), "
                f"got {part.dtype}."
            )
        if part.numel() and int(part.min()) < -1:
            raise ValueError(
                f"{owner}.update_priority: index must be >= 0 (or -1, a row the writer "
                f"skipped), got {int(part.min())}."
            )


def _chain_sums(deltas, ends) -> torch.Tensor:
    """Algorithm 4's priorities: each walk's first delta plus those of its predecessors until
    the walk back first leaves the episode (``walk``'s ``[back + 1, n]`` deltas and ends, as
    tensors or as numpy arrays), summed in order, one step back at a time; a float tensor, the
    trees' dtype."""
    xp = np if isinstance(deltas, np.ndarray) else torch
    total = deltas[0]
    if ends is not None:
        if xp is np:
            inside = ~np.logical_or.accumulate(ends[1:], axis=0)
        else:
            inside = torch.cumsum(ends[1:], 0) == 0
        behind = xp.where(inside[0], deltas[1], 0.0)
        for back in range(2, len(deltas)):
            behind = behind + xp.where(inside[back - 1], deltas[back], 0.0)
        total = total + behind
    return torch.from_numpy(total.astype(np.float32)) if xp is np else total.float()


class PrioritizedBackwardSampler(_ChainSampling, PrioritizedSampler):
    r"""Backward chains whose base batch is drawn by priority (Algorithms 3-4).

    A :class:`~torchrl.data.PrioritizedSampler` (so that
    :meth:`~torchrl.data.TensorDictReplayBuffer.update_tensordict_priority`
    reaches it) whose :meth:`sample` returns a chain as
    :class:`BackwardSampler` does, with step 0 and restart anchors drawn with
    probability :math:`P(i) \propto p_i^\alpha`. Every row carries its own
    importance weight :math:`(p_i / p_{min})^{-\beta}` in ``"priority_weight"``.

    :meth:`update_priority` implements the paper's Algorithm 4: it stores the
    new :math:`|\delta|` of every updated transition, then sets the priority of
    each updated transition ``t`` to its :math:`|\delta|` plus the stored
    :math:`|\delta|` of its ``backward_steps - 1`` predecessors in its episode
    (the sub-trajectory a chain anchored at ``t`` would repair). All deltas of
    one call are stored before the sums are formed. Newly written transitions
    get the maximum priority seen so far and a stored delta of 0; a storage filled
    before the sampler was attached starts at priority 1, as with
    :class:`~torchrl.data.PrioritizedSampler`.

    As with :class:`BackwardSampler`, the loss makes the algorithm: with
    :class:`~torchrl_dqbs.DQBSLoss` it is prioritized DQBS; with TorchRL's
    :class:`~torchrl.objectives.DQNLoss` every step is a Bellman step (BackwardDQN).

    With ``backward_steps=1`` it is TorchRL's :class:`~torchrl.data.PrioritizedSampler`
    (its positional arguments and defaults, any storage and data, its keys, ``update_priority``
    without a storage, a ``PrioritizedSampler``'s ``state_dict``), but for the convention
    below: pass ``squared_td_error=False`` for TorchRL's own behaviour. Chains
    (``backward_steps > 1``) need ``max_capacity`` to cover the storage.

    **Convention.** Priorities are :math:`|\delta|` (plus ``eps``), as in PER and
    the paper. TorchRL's :class:`~torchrl.objectives.DQNLoss` and
    :class:`~torchrl_dqbs.SARSALoss` write the *squared* TD error to
    ``"td_error"``; with ``squared_td_error=True`` (default) this sampler takes
    the square root of what it receives, so that the stock
    ``rb.update_tensordict_priority(sample)`` yields :math:`|\delta|`. Pass
    ``squared_td_error=False`` when feeding :math:`|\delta|` yourself.

    Args:
        max_capacity (int): capacity of the storage, in transitions.
        alpha (float): priority exponent, finite and >= 0.
        beta (float): importance-sampling exponent, finite and >= 0.
        eps (float, optional): added to priorities, > 0. Defaults to ``1e-8``.
        dtype, reduction, max_priority_within_buffer, device: as for
            :class:`~torchrl.data.PrioritizedSampler`, in its order.

    Keyword Args:
        backward_steps (int, optional): steps per chain. Defaults to 3.
        end_key, end_keys, traj_key, action_key, chain_keys, stepwise: as for
            :class:`BackwardSampler`.
        squared_td_error (bool, optional): see *Convention*. Defaults to ``True``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_dqbs import PrioritizedBackwardSampler
        >>> rb = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(10),
        ...     sampler=PrioritizedBackwardSampler(10, alpha=1.0, beta=0.5, backward_steps=2),
        ...     batch_size=4,
        ... )
        >>> _ = rb.extend(TensorDict({
        ...     "action": torch.arange(10),
        ...     ("next", "done"): torch.zeros(10, 1, dtype=torch.bool),
        ... }, batch_size=[10]))
        >>> chain = rb.sample()
        >>> chain["priority_weight"].shape
        torch.Size([4])
        >>> chain["td_error"] = torch.full((4,), 4.0)  # squared |delta| = 2
        >>> rb.update_tensordict_priority(chain)
    """

    def __init__(
        self,
        max_capacity: int,
        alpha: float,
        beta: float,
        eps: float = 1e-8,
        dtype: torch.dtype = torch.float,
        reduction: str = "max",
        max_priority_within_buffer: bool = False,
        device: torch.device | str | None = None,
        *,
        backward_steps: int = 3,
        end_key: NestedKey | None = DEFAULT_END_KEY,
        end_keys: list[NestedKey] | None = None,
        traj_key: NestedKey | None = ("collector", "traj_ids"),
        action_key: NestedKey = "action",
        chain_keys: bool = True,
        stepwise: bool = False,
        squared_td_error: bool = True,
    ) -> None:
        require_sum_trees(type(self).__name__)
        self._init_chain(
            backward_steps, end_key, end_keys, traj_key, action_key, chain_keys, stepwise
        )
        if max_capacity < 1:
            raise ValueError(f"max_capacity must be >= 1, got {max_capacity}.")
        # TorchRL checks alpha, beta >= 0 only: NaN and inf would fail later, far from here.
        for name, value in (("alpha", alpha), ("beta", beta)):
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {name}={value}.")
        if not math.isfinite(eps) or eps <= 0:
            raise ValueError(
                f"eps must be a finite number > 0 (it keeps every priority positive), got eps={eps}."
            )
        super().__init__(
            max_capacity,
            alpha,
            beta,
            eps=eps,
            dtype=dtype,
            reduction=reduction,
            max_priority_within_buffer=max_priority_within_buffer,
            device=device,
        )
        self.squared_td_error = squared_td_error

    def _init(self) -> None:
        super()._init()
        # The paper's "delta dict": the newest |delta| of every slot.
        self._delta = torch.zeros(self.max_size, dtype=torch.float64)

    # -- sampling ----------------------------------------------------------
    def _draw_base(self, storage, trajectories, n):
        self._check_capacity(storage)
        index, _ = PrioritizedSampler.sample(self, storage, n)
        return trajectories.flat(index if isinstance(index, tuple) else (index,))

    def _draw_exact(self, trajectories, candidates, n):
        weight = torch.as_tensor(_compat.sum_tree(self)[candidates], dtype=torch.float64)
        weight = weight.reshape(-1)
        generator = _compat.rng(self)
        if generator is not None:
            weight = weight.to(generator.device)
        drawn = torch.multinomial(weight, n, replacement=True, generator=generator)
        return drawn.to(candidates.device)

    def _stock_sample(self, storage, batch_size):
        return PrioritizedSampler.sample(self, storage, batch_size)

    def _chain_info(self, storage, rows, info):
        info["priority_weight"] = self._weights(storage, rows)
        return info

    def _weights(self, storage: Storage, rows: torch.Tensor) -> torch.Tensor:
        """Importance weights of flat positions: ``(p_i / p_min) ** -beta``."""
        lowest = self._query(_compat.min_tree(self), storage)
        return torch.pow(self._tree_values(rows) / lowest, -self.beta)

    def _tree_values(self, rows: torch.Tensor) -> torch.Tensor:
        """The sum tree's values, ``(p + eps) ** alpha``, of flat positions."""
        tree = _compat.sum_tree(self)
        host = _host(rows) if self.device.type == "cpu" else None
        if host is not None:  # a CPU tree reads numpy positions at a fraction of a tensor's cost
            return torch.from_numpy(tree[host.reshape(-1)])
        return torch.as_tensor(tree[rows.to(self.device)], device=self.device).reshape(-1)

    def _query(self, tree, storage: Storage):
        """``tree``'s reduction (the sum, or the minimum) over the stored transitions."""
        if self.device.type == "cuda":  # a CUDA tree is queried with tensors, as TorchRL does
            return tree.query(
                torch.zeros((), dtype=torch.long, device=self.device),
                torch.full((), len(storage), device=self.device),
            )
        return tree.query(0, len(storage))

    def _check_capacity(self, storage: Storage, written: bool = False) -> None:
        """Chains reach every slot of the storage, so the trees must have one per slot; a write
        (``written``) is refused once the storage holds more transitions than the trees."""
        if (len(storage) if written else storage.max_size) > self.max_size:
            raise ValueError(
                f"{type(self).__name__}(max_capacity={self.max_size}) over a storage of "
                f"max_size={storage.max_size} ({len(storage)} transitions written): with "
                "backward_steps > 1 max_capacity must be >= the storage's max_size; pass "
                f"max_capacity={storage.max_size}."
            )

    # -- priorities (Algorithm 4) -------------------------------------------
    def _flat_valid(self, index, storage: Storage | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat positions (on the trees' device) of the valid indices, and which are valid."""
        if storage is None and (isinstance(index, tuple) or torch.as_tensor(index).ndim > 1):
            raise RuntimeError(
                f"{type(self).__name__}.update_priority needs the storage to number a "
                "multi-dimensional index: pass storage=, or call it through the replay buffer."
            )
        coordinates = [
            c.to(self.device) for c in _positions(index, 1 if storage is None else storage.ndim)
        ]
        valid = coordinates[0] >= 0  # MaxValueWriter marks skipped rows with -1
        for c in coordinates[1:]:
            valid &= c >= 0
        if not bool(valid.all()):  # (a boolean mask costs more than the check)
            coordinates = [c[valid] for c in coordinates]
        # the numbering of TorchRL's priority trees and of _Trajectories.flat
        flat = (
            coordinates[0] if len(coordinates) == 1 else _ravel(coordinates, tuple(storage.shape))
        )
        return flat, valid

    def _stored_deltas(self, device: torch.device) -> torch.Tensor:
        if self._delta.device != device:  # the trees moved to the storage's device
            self._delta = self._delta.to(device)
        return self._delta

    @torch.no_grad()
    def update_priority(
        self,
        index: int | torch.Tensor,
        priority: float | torch.Tensor,
        *,
        storage: Storage | None = None,
    ) -> None:
        """Stores the new deltas, then sets each priority to a sub-trajectory sum.

        ``priority`` is the squared TD error (``squared_td_error=True``) or
        :math:`|\\delta|`, one per index (or a scalar for all). With ``backward_steps=1`` this
        is TorchRL's update, of the square root with ``squared_td_error=True``.
        """
        _check_index(type(self).__name__, index)
        if self.backward_steps > 1 and storage is not None:
            self._check_capacity(storage)
        if self._initial_priorities(index, storage):
            return PrioritizedSampler.update_priority(self, index, priority, storage=storage)
        if self.backward_steps == 1:  # TorchRL's update (nothing sums the stored deltas)
            if self.squared_td_error:  # |delta| as the sums form it (float64, then float)
                priority = torch.as_tensor(priority, dtype=torch.float64).detach()
                priority = self._magnitudes(priority).float()
            return PrioritizedSampler.update_priority(self, index, priority, storage=storage)
        if storage is None:
            raise RuntimeError(
                f"{type(self).__name__}.update_priority needs the storage to find "
                "predecessors; call it through the replay buffer "
                "(rb.update_priority / rb.update_tensordict_priority)."
            )
        flat, valid = self._flat_valid(index, storage)
        delta = self._new_deltas(priority, valid)
        if not flat.numel():
            return
        self._store_deltas(flat, delta)
        trajectories = self._trajectories(storage)
        if trajectories.host and flat.device.type == "cpu":  # numpy views, as chains are walked
            walk, ends = trajectories.walk(flat.numpy(), back=self.backward_steps - 1)
            deltas = self._delta.numpy()[walk]
        else:
            walk, ends = trajectories.walk(flat, back=self.backward_steps - 1)
            deltas = self._delta[walk]
        PrioritizedSampler.update_priority(self, flat, _chain_sums(deltas, ends))

    def _new_deltas(self, priority: float | torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """The new :math:`|\\delta|` of the valid indices, from ``update_priority``'s ``priority``."""
        priority = (
            torch.as_tensor(priority, dtype=torch.float64, device=valid.device).detach().reshape(-1)
        )
        if priority.numel() == 1:
            priority = priority.expand(valid.shape)
        if priority.numel() != valid.numel():
            raise ValueError(f"priority has {priority.numel()} values for {valid.numel()} indices.")
        priority = priority if bool(valid.all()) else priority[valid]
        host = _host(priority)  # on the CPU through numpy, as the chains' arithmetic
        return (
            self._magnitudes(priority) if host is None else torch.from_numpy(self._magnitudes(host))
        )

    def _magnitudes(self, priority):
        """:math:`|\\delta|` from what ``update_priority`` received (see *Convention*), a
        tensor or a numpy array."""
        xp = np if isinstance(priority, np.ndarray) else torch
        if not xp.isfinite(priority).all():
            raise ValueError(
                "non-finite priority (NaN or inf TD error): the value estimates diverged."
            )
        if not self.squared_td_error:
            return abs(priority)
        return np.sqrt(np.maximum(priority, 0)) if xp is np else priority.clamp_min(0).sqrt()

    def _store_deltas(self, flat: torch.Tensor, delta: torch.Tensor) -> None:
        stored = self._stored_deltas(flat.device)
        host = _host(stored)
        if host is not None:  # a numpy write through the same memory, as the chains' arithmetic
            host[flat.numpy()] = delta.numpy()  # a row sampled twice keeps its last delta
        else:
            stored[flat] = delta

    def _initial_priorities(self, index, storage: Storage | None) -> bool:
        """Whether this is the buffer giving every transition of a storage filled before this
        sampler was attached its default priority: nothing was written or prioritized through
        this sampler yet. They are set as TorchRL's PrioritizedSampler sets them."""
        return (
            self._newest is None
            and _compat.max_priority(self) is None
            and storage is not None
            and torch.as_tensor(index).numel() == len(storage) > 0
        )

    def add(self, index) -> None:
        super().add(index)
        self._record_write(index)

    def extend(self, index) -> None:
        super().extend(index)
        self._record_write(index)

    def _empty(self) -> None:
        super()._empty()
        self._newest = None
        self._forget_writes()

    def mark_update(self, index, *, storage: Storage | None = None) -> None:
        if self.backward_steps == 1:
            # TorchRL's mark_update, without this class's update_priority (which would take
            # the default priority for a squared TD error)
            return PrioritizedSampler.update_priority(
                self, index, self.default_priority, storage=storage
            )
        if storage is not None:  # at the write past max_capacity, before its slots are set
            self._check_capacity(storage, written=True)
        # Newly written transitions: no known delta yet, maximum priority.
        flat, _ = self._flat_valid(index, storage)
        self._stored_deltas(flat.device)[flat] = 0.0
        PrioritizedSampler.update_priority(self, flat, self.default_priority)

    # -- persistence -------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state["_delta"] = self._delta.clone()
        state["_newest"] = self._newest
        state["chain"] = _copy_chain(self._chain)
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if not set(_PRIORITIZED_STATE) <= set(state_dict):
            reads = (*_PRIORITIZED_STATE, "_delta", "_newest", "chain")
            raise _state_of_another_type(type(self).__name__, state_dict, reads)
        super().load_state_dict(state_dict)
        # A PrioritizedSampler's state has neither: its transitions get a stored delta of 0, as
        # new writes do, and the newest slot is read from the storage's cursor.
        delta = state_dict.get("_delta")
        self._delta = (
            torch.zeros(self.max_size, dtype=torch.float64) if delta is None else delta.clone()
        )
        self._newest = state_dict.get("_newest")
        self._forget_writes()
        self._chain = _copy_chain(state_dict.get("chain"))

    def dumps(self, path) -> None:
        super().dumps(path)
        path = Path(path).absolute()
        torch.save(self._delta, path / "delta.pt")
        with open(path / "backward_metadata.json", "w") as file:
            json.dump({"backward_steps": self.backward_steps, "_newest": self._newest}, file)
        self._dump_chain(path)

    def loads(self, path) -> None:
        super().loads(path)
        path = Path(path).absolute()
        with open(path / "backward_metadata.json") as file:
            metadata = json.load(file)
        saved = metadata["backward_steps"]
        self._newest = metadata["_newest"]
        if saved != self.backward_steps:
            raise ValueError(
                f"the saved sampler used backward_steps={saved}, this one "
                f"{self.backward_steps}: priorities sum over backward_steps deltas."
            )
        self._delta = torch.load(path / "delta.pt", weights_only=True)
        self._load_chain(path)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(backward_steps={self.backward_steps}, "
            f"alpha={self.alpha}, beta={self.beta}, eps={_compat.priority_eps(self)})"
        )
