"""REPRODUCTION: the paper code's prioritized buffer rule, as TorchRL parts (``buffer=paper_prioritized``).

A REPRODUCTION of what the paper's code did (its ``core/replay_buffer.py``,
``PrioritizedExperienceReplayBuffer``), so that its effect can be measured. It is not a
recommendation: the project's prioritized replay is standard PER (``buffer=prioritized``:
TorchRL's sum tree with FIFO eviction), and docs/design.md ("Where we differ from the
paper's code") says why.

What the paper's buffer does, and what is reproduced here:

- **Eviction.** Until the buffer is full, transitions fill it in order. Once full, a new
  transition (which gets the maximum priority) overwrites the transition of the *lowest*
  priority, the first such slot on a tie (numpy's ``argmin``), and is dropped instead when
  its priority is not above that lowest one (every stored priority equals the maximum).
  Reproduced by :class:`LowestPriorityWriter`, reading the priorities from the sampler's
  sum tree (an O(N) pass per write, as in the paper's code).
- **Sampling.** ``P(i) = p_i^alpha / sum_j p_j^alpha`` over the whole buffer: the same
  distribution as TorchRL's sum tree, which :class:`PaperPrioritizedSampler` keeps.
- **Predecessors.** Each transition stores a pointer to the slot of the transition before
  it in its episode; pointers into an overwritten slot are cleared. Here every write has a
  serial number, and a pointer carries the serial of the write it points to, so a pointer
  into an overwritten slot no longer matches and is not followed (the paper clears them
  with an O(N) scan instead: the same effect).
- **New transitions** get the largest priority stored (``max_priority_within_buffer``), where
  standard PER gives the largest priority ever set.
- **Importance weights, as the paper's loss applies them.** Its sample returns
  ``w_i = (N P(i))^-beta`` divided by the largest ``w`` of the batch (of the step, for a
  backward step), and its loss is ``mean((w_i * delta_i) ** 2)``: the weights enter squared,
  and unnormalized, so that as ``beta`` grows the loss shrinks with them. Standard PER weights
  ``(p_i / p_min)^-beta`` enter once, and TorchRL's losses take the weighted mean
  ``sum(w l) / sum(w)``, which keeps the loss's scale. :class:`PaperPrioritizedSampler` writes
  each row's factor ``w_i ** 2 / n`` (``n`` rows in its step) to ``"priority_weight"``, and the
  trainer builds its losses with ``reduction="sum"``, so that the loss is the paper's.

What is *not* copied (the paper code's mistakes, docs/design.md): its pointers link an
episode's first transition to the previous episode's last one (here they start at -1), and
its Algorithm 4 sum is never applied (here it is, as in ``PrioritizedBackwardSampler``).

Storage layout: :class:`LowestPriorityWriter` adds the ``"paper_buffer"`` entries below to
every transition it stores (the trainer's ``data.select(...)`` runs before the writer, so
it needs no change), and samples carry them too.

Library module (imports torch, tensordict and torchrl only), kept out of
``torchrl_dqbs.samplers``'s names: import it as ``torchrl_dqbs.samplers.paper`` to reproduce the
paper's code, never as the default.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase, is_tensor_collection
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers.samplers import PrioritizedSampler
from torchrl.data.replay_buffers.storages import Storage
from torchrl.data.replay_buffers.writers import Writer

from torchrl_dqbs import _compat
from torchrl_dqbs.samplers._chains import (
    DEFAULT_END_KEY,
    _first_element,
    _last,
    _normalize_key,
    _per_position,
    _replace_last,
)
from torchrl_dqbs.samplers.prioritized import PrioritizedBackwardSampler

__all__ = [
    "LowestPriorityWriter",
    "PaperPrioritizedSampler",
    "PaperWeightedSampler",
    "POINTER_KEYS",
]

# Per stored transition (int64, one value each):
WRITE_ID = ("paper_buffer", "write_id")  # the serial number of the write that stored it
PREDECESSOR = (
    "paper_buffer",
    "predecessor",
)  # slot of the previous transition of its episode, or -1
PREDECESSOR_ID = ("paper_buffer", "predecessor_id")  # the write_id that slot had when linked
SUCCESSOR = ("paper_buffer", "successor")  # slot of the next transition of its episode, or -1
POINTER_KEYS = (WRITE_ID, PREDECESSOR, PREDECESSOR_ID, SUCCESSOR)
_POINTERS = object()  # the sampler's cache entry for the pointer columns (beside its action keys')


class LowestPriorityWriter(Writer):
    """Fills the storage in order, then overwrites the lowest-priority transition.

    The paper code's eviction rule (see the module docstring); a reproduction, not a
    recommendation. Once the storage is full, each new transition goes to the slot whose
    priority in ``sampler``'s sum tree is the lowest (the first such slot on a tie), or is
    dropped (index ``-1``, as :class:`~torchrl.data.TensorDictMaxValueWriter` marks skipped
    rows) when its own priority, the sampler's ``default_priority``, is not above it. An
    ``extend`` of ``m`` rows takes the ``m`` lowest slots at once, which is what ``m`` writes
    one by one would do: each new transition gets the largest priority, so no later row of
    the same extend picks it.

    It records, for every transition it stores, the slot of the previous transition of the
    same episode (:data:`PREDECESSOR`, ``-1`` at an episode start, or where that transition
    was dropped or overwritten) and links that transition forward (:data:`SUCCESSOR`). The
    previous transition of a row is the last one this writer received for the same
    trajectory (``traj_key``, where the data has it; else all rows form one stream), unless
    that one ended an episode (``end_key``; where the data has no ``"done"``, its
    ``"terminated"`` and ``"truncated"`` siblings). Rows of one extend are in time order.

    Args:
        sampler (PrioritizedSampler): the buffer's sampler, whose sum tree holds the
            priorities (a :class:`PaperPrioritizedSampler` for backward chains).

    Keyword Args:
        end_key (NestedKey, optional): a stored transition's end-of-episode flag. Defaults
            to ``("next", "done")``.
        traj_key (NestedKey, optional): trajectory ids, used where the data holds them.
            Defaults to ``("collector", "traj_ids")``.
    """

    def __init__(
        self,
        sampler: PrioritizedSampler,
        *,
        end_key: NestedKey | None = DEFAULT_END_KEY,
        traj_key: NestedKey | None = ("collector", "traj_ids"),
    ) -> None:
        if not isinstance(sampler, PrioritizedSampler):
            raise TypeError(
                f"{type(self).__name__} evicts by the priorities of a PrioritizedSampler; got "
                f"{type(sampler).__name__}."
            )
        super().__init__()
        self.sampler = sampler
        self.end_key = _normalize_key(end_key)
        self.traj_key = _normalize_key(traj_key)
        self._serial = 0  # write ids handed out (never reset: ids stay unique)
        self._write_count = 0  # TorchRL's count of written transitions
        # trajectory id (None: the one stream) -> (slot, write id) of its last stored
        # transition, while that transition did not end its episode
        self._open: dict[Any, tuple[int, int]] = {}
        self._slots = None  # arange over the tree's slots, cached

    def register_storage(self, storage: Storage) -> None:
        if storage.ndim > 1:
            raise ValueError(
                f"{type(self).__name__} evicts single transitions: it needs a 1-D storage "
                f"(ndim=1), got ndim={storage.ndim}."
            )
        if storage.max_size > self.sampler.max_size:
            raise ValueError(
                f"the sampler holds priorities for {self.sampler.max_size} transitions, the "
                f"storage {storage.max_size}: give them the same capacity."
            )
        super().register_storage(storage)

    # -- where rows go ---------------------------------------------------------
    def _end_flags(self, data: TensorDictBase) -> torch.Tensor:
        keys = () if self.end_key is None else (self.end_key,)
        if (
            self.end_key is not None
            and _last(self.end_key) == "done"
            and data.get(self.end_key, None) is None
        ):
            keys = tuple(_replace_last(self.end_key, flag) for flag in ("terminated", "truncated"))
        ends = torch.zeros(data.shape[0], dtype=torch.bool)
        for key in keys:
            flag = data.get(key, None)
            if flag is not None:
                ends |= _first_element(flag).reshape(-1).bool().cpu()
        return ends

    def _trajectory_ids(self, data: TensorDictBase) -> list:
        ids = None if self.traj_key is None else data.get(self.traj_key, None)
        if ids is None:
            return [None] * data.shape[0]
        return _first_element(ids).reshape(-1).tolist()

    def _lowest(self, m: int) -> tuple[torch.Tensor, int]:
        """The ``m`` slots of the lowest priorities, ascending, and how many of them a new
        transition may take (those strictly below its priority)."""
        sampler, n = self.sampler, len(_compat.writer_storage(self))
        if self._slots is None or self._slots.numel() != n or self._slots.device != sampler.device:
            self._slots = torch.arange(n, device=sampler.device)
        # O(n), as the paper's argmin: the tree's leaves, (p + eps) ** alpha, are monotone in p
        values = torch.as_tensor(_compat.sum_tree(sampler)[self._slots], device=sampler.device)
        if m == 1:
            lowest = values.argmin().reshape(1)  # the first minimum, as numpy's argmin
        else:
            lowest = torch.sort(values, stable=True).indices[:m]
        # the new transition's tree value, computed as PrioritizedSampler.update_priority does
        new = torch.pow(
            torch.as_tensor(sampler.default_priority, device=sampler.device)
            + _compat.priority_eps(sampler),
            sampler.alpha,
        ).to(values.dtype)
        taken = int((values[lowest] < new).sum())  # ascending: a prefix
        return lowest[:taken], taken

    def add(self, data: TensorDictBase) -> int:
        index = self.extend(data.unsqueeze(0))
        return int(index[0])

    def extend(self, data: TensorDictBase) -> torch.Tensor:
        if not is_tensor_collection(data) or data.batch_dims != 1:
            raise RuntimeError(
                f"{type(self).__name__} writes a TensorDict of transitions with one batch "
                f"dimension; got {type(data).__name__} of batch size "
                f"{getattr(data, 'batch_size', None)}."
            )
        n = data.shape[0]
        if n == 0:
            raise RuntimeError(f"Expected at least one element in extend. Got {data=}")
        device = data.device or torch.device("cpu")
        ends, trajectories = self._end_flags(data), self._trajectory_ids(data)
        index = torch.full((n,), -1, dtype=torch.long, device=device)
        storage = _compat.writer_storage(self)
        start, capacity = 0, storage.max_size
        while start < n:
            length = len(storage)
            if length < capacity:  # fill in order
                take = min(n - start, capacity - length)
                slots, kept = torch.arange(length, length + take, device=device), take
            else:
                take = min(n - start, capacity)
                slots, kept = self._lowest(take)
                slots = slots.to(device)
            self._write(
                data[start : start + kept],
                slots,
                ends[start : start + take],
                trajectories[start : start + take],
            )
            index[start : start + kept] = slots
            start += take
            if kept:
                # the priorities of the new rows: the next part's lowest slots are not these
                self._mark_update_entities(slots)
        return index

    def _write(
        self, rows: TensorDictBase, slots: torch.Tensor, ends: torch.Tensor, trajectories: list
    ) -> None:
        """Stores ``rows`` at ``slots``, linked to their predecessors; the rows of
        ``ends`` / ``trajectories`` beyond ``len(rows)`` were dropped."""
        kept = rows.shape[0]
        device = slots.device
        ids = torch.arange(self._serial, self._serial + kept, dtype=torch.long, device=device)
        self._serial += kept
        self._write_count += kept
        predecessor = [-1] * kept
        predecessor_id = [-1] * kept
        slot_list, id_list, end_list = slots.tolist(), ids.tolist(), ends.tolist()
        for row, (trajectory, ended) in enumerate(zip(trajectories, end_list)):
            if row >= kept:  # dropped: its successor has no stored predecessor
                self._open.pop(trajectory, None)
                continue
            previous = self._open.pop(trajectory, None)
            if previous is not None:
                predecessor[row], predecessor_id[row] = previous
            if not ended:
                self._open[trajectory] = (slot_list[row], id_list[row])
        if not kept:
            return
        rows = rows.exclude("paper_buffer")  # a new TensorDict: the caller's is left as it is
        rows.set(WRITE_ID, ids)
        predecessor = torch.tensor(predecessor, dtype=torch.long, device=device)
        predecessor_id = torch.tensor(predecessor_id, dtype=torch.long, device=device)
        rows.set(PREDECESSOR, predecessor)
        rows.set(PREDECESSOR_ID, predecessor_id)
        rows.set(SUCCESSOR, torch.full((kept,), -1, dtype=torch.long, device=device))
        storage = _compat.writer_storage(self)
        storage.set(slots, rows)
        # Link each predecessor that still holds its write (this write may have overwritten it).
        stored = _compat.storage_data(storage)
        write_id, successor = stored.get(WRITE_ID), stored.get(SUCCESSOR)
        linked = predecessor >= 0
        alive = linked.clone()
        alive[linked] = write_id[predecessor[linked]] == predecessor_id[linked]
        successor[predecessor[alive]] = slots[alive]

    # -- TorchRL's Writer contract -------------------------------------------------
    def _empty(self, empty_write_count: bool = True) -> None:
        self._open = {}
        if empty_write_count:
            self._write_count = 0

    def _mark_update_entities(self, index: torch.Tensor) -> None:
        for entity in _compat.attached_entities(_compat.writer_storage(self)):
            entity.mark_update(index)

    def state_dict(self) -> dict[str, Any]:
        return {
            "serial": self._serial,
            "write_count": self._write_count,
            "open": [[key, slot, write] for key, (slot, write) in self._open.items()],
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._serial = int(state_dict["serial"])
        self._write_count = int(state_dict["write_count"])
        self._open = {key: (int(slot), int(write)) for key, slot, write in state_dict["open"]}

    def dumps(self, path) -> None:
        path = Path(path).absolute()
        path.mkdir(parents=True, exist_ok=True)
        with open(path / "lowest_priority_writer.json", "w") as file:
            json.dump(self.state_dict(), file)

    def loads(self, path) -> None:
        with open(Path(path).absolute() / "lowest_priority_writer.json") as file:
            self.load_state_dict(json.load(file))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(writes={self._write_count}, end_key={self.end_key!r})"


class _PointerTrajectories:
    """Episode adjacency read from the pointers :class:`LowestPriorityWriter` stores.

    The interface of the chain engine's ``_Trajectories`` for a 1-D
    storage (positions are slots), so the library's chain engine, restarts and Algorithm 4
    run on it unchanged: :meth:`walk` follows predecessor pointers instead of ring slots.
    """

    lanes = 1
    ndim = 1
    unbounded = False
    host = False  # its walks follow pointers with torch ops

    def __init__(self, storage: Storage, columns, pointers: dict):
        self.size = len(storage)
        self.shape = (self.size,)
        self.device = columns.device
        self.action = columns.action
        self.write_id, self.predecessor_slot = pointers[WRITE_ID], pointers[PREDECESSOR]
        self.predecessor_id, self.successor_slot = pointers[PREDECESSOR_ID], pointers[SUCCESSOR]

    def predecessor(self, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Each position's predecessor (itself where it has none), and where it has one."""
        before = self.predecessor_slot[pos]
        safe = before.clamp_min(0)
        valid = (before >= 0) & (self.write_id[safe] == self.predecessor_id[pos])
        return torch.where(valid, before, pos), valid

    def successor(self, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Each position's successor (itself where it has none), and where it has one: the
        successor's own pointer must lead back to this write."""
        after = self.successor_slot[pos]
        safe = after.clamp_min(0)
        valid = (
            (after >= 0)
            & (self.predecessor_slot[safe] == pos)
            & (self.predecessor_id[safe] == self.write_id[pos])
        )
        return torch.where(valid, after, pos), valid

    def walk(self, pos: torch.Tensor, back: int) -> tuple[torch.Tensor, torch.Tensor]:
        """As :meth:`_Trajectories.walk`: row ``r`` is ``r`` predecessors before ``pos``;
        ``ends[r]`` (``r >= 1``) is true where it is not the predecessor of row ``r - 1``
        (past a break the rows repeat the last position reached), ``ends[0]`` where ``pos``
        has no successor."""
        rows, ends = [pos], [~self.successor(pos)[1]]
        for _ in range(back):
            pos, valid = self.predecessor(pos)
            rows.append(pos)
            ends.append(~valid)
        return torch.stack(rows, -2), torch.stack(ends, -2)

    def before(self, anchors: list[int], backs: list[int]) -> list[int]:
        """The positions ``backs`` predecessors before ``anchors``, through the pointers."""
        walk, _ = self.walk(torch.tensor(anchors, dtype=torch.long, device=self.device), max(backs))
        return walk[
            torch.tensor(backs, device=self.device), torch.arange(len(anchors), device=self.device)
        ].tolist()

    def action_at(self, flat: torch.Tensor) -> torch.Tensor:
        return self.action.index_select(0, flat)

    def flat(self, pos: tuple[torch.Tensor, ...]) -> torch.Tensor:
        return torch.as_tensor(pos[0], device=self.device).reshape(-1)

    def storage_index(self, flat: torch.Tensor) -> torch.Tensor:
        return flat


class PaperWeightedSampler(PrioritizedBackwardSampler):
    r"""The paper code's importance weights and new-transition priority, over ring-order chains.

    A :class:`~torchrl_dqbs.PrioritizedBackwardSampler` (so ``rb.update_tensordict_priority``
    reaches it, priorities are :math:`|\delta|` from squared TD errors, rows carry
    ``"priority_weight"``, ``"backward_step"``, ``"successor_valid"``, ``"chain_restart"`` and
    ``("next", action_key)``) whose ``"priority_weight"`` is the paper code's: each row's
    factor ``w_i ** 2 / n`` on its squared TD error, ``w_i = (N P(i)) ** -beta`` over the
    largest ``w`` of its step's ``n`` rows, for losses with ``reduction="sum"`` (module
    docstring). New transitions get the largest priority stored
    (``max_priority_within_buffer=True``).

    Its chains follow the ring, as the library's do: it is :class:`PaperPrioritizedSampler`
    for a buffer that never fills, where the paper code's eviction never acts and the
    predecessor pointers are the ring's order. The trainer's lanes use it, and refuse a run
    long enough to fill the buffer. A reproduction, not a recommendation.

    Args and keywords: as :class:`~torchrl_dqbs.PrioritizedBackwardSampler`.
    """

    def __init__(self, *args, max_priority_within_buffer: bool = True, **kwargs) -> None:
        super().__init__(*args, max_priority_within_buffer=max_priority_within_buffer, **kwargs)

    def _stock_sample(self, storage: Storage, batch_size: int):
        index, info = super()._stock_sample(storage, batch_size)
        info["priority_weight"] = self._paper_weights(storage, torch.as_tensor(index), 1)
        return index, info

    def _weights(self, storage: Storage, rows: torch.Tensor) -> torch.Tensor:
        # a chain's rows, step-major (LaneSampler asks a lane's sampler for them too)
        return self._paper_weights(storage, rows, self.backward_steps)

    def _paper_weights(self, storage: Storage, rows: torch.Tensor, steps: int) -> torch.Tensor:
        """Each row's factor on its squared TD error in the paper code's loss, ``w ** 2 / n``:
        ``w = (N P(i)) ** -beta`` over its step's largest, ``n`` rows a step (step-major)."""
        values = self._tree_values(rows)
        probability = values.double() / float(self._query(_compat.sum_tree(self), storage))
        weight = (len(storage) * probability).pow(-self.beta).reshape(steps, -1)
        weight = weight / weight.amax(-1, keepdim=True)
        return (weight.square() / weight.shape[-1]).reshape(-1).to(values.dtype)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(backward_steps={self.backward_steps}, alpha={self.alpha}, "
            f"beta={self.beta}, eps={_compat.priority_eps(self)}; the paper code's rule, "
            "a reproduction)"
        )


class PaperPrioritizedSampler(PaperWeightedSampler):
    r"""Backward chains over a :class:`LowestPriorityWriter`'s buffer (the paper code's rule).

    A :class:`PaperWeightedSampler` (the paper code's importance weights and new-transition
    priority) whose chains and Algorithm 4 sums follow the predecessor pointers the writer
    stores instead of the ring order, which eviction by priority breaks. Where a row has no
    valid predecessor (an episode start, an overwritten or dropped one) the chain restarts at
    a fresh priority-drawn anchor, as in the library.

    With ``backward_steps=1`` it draws as TorchRL's ``PrioritizedSampler`` (with this
    project's priority convention) and reads no pointers: with the writer, DQN with the
    paper's buffer. A reproduction, not a recommendation (module docstring).

    Args and keywords: as :class:`PaperWeightedSampler`, without ``end_key`` / ``end_keys`` /
    ``traj_key``: episodes are the writer's (it reads them when it links a transition to its
    predecessor).
    """

    def __init__(
        self,
        max_capacity: int,
        alpha: float,
        beta: float,
        eps: float = 1e-6,
        backward_steps: int = 3,
        *,
        action_key: NestedKey = "action",
        chain_keys: bool = True,
        stepwise: bool = False,
        squared_td_error: bool = True,
        dtype: torch.dtype = torch.float,
        reduction: str = "max",
        max_priority_within_buffer: bool = True,
        device: torch.device | str | None = None,
    ) -> None:
        if alpha <= 0:
            raise ValueError(
                f"{type(self).__name__} needs alpha > 0, got {alpha}: its writer finds the "
                "lowest priority in the sum tree, which holds p ** alpha (all 1 at alpha=0)."
            )
        super().__init__(
            max_capacity,
            alpha,
            beta,
            eps,
            backward_steps=backward_steps,
            end_key=None,
            traj_key=None,
            action_key=action_key,
            chain_keys=chain_keys,
            stepwise=stepwise,
            squared_td_error=squared_td_error,
            dtype=dtype,
            reduction=reduction,
            max_priority_within_buffer=max_priority_within_buffer,
            device=device,
        )

    def _record_write(self, index) -> None:
        # Writes land anywhere: there is no ring order to check, only a chain to end.
        index = torch.as_tensor(index).reshape(-1)
        written = index[index >= 0]
        if written.numel():
            self._chain = None  # a write may overwrite the rows of a chain being handed out
            self._newest = int(written[-1])

    def _trajectories(self, storage: Storage, action_key=None) -> _PointerTrajectories:
        columns = self._columns(storage, action_key)  # checks the storage, reads the actions
        data = _compat.storage_data(storage)
        cached = self._columns_cache.get(_POINTERS)
        if cached is None or cached[0] is not data:
            missing = [key for key in POINTER_KEYS if data.get(key, None) is None]
            if missing:
                raise RuntimeError(
                    f"{type(self).__name__} walks the predecessor pointers that "
                    f"LowestPriorityWriter stores, and the storage has none ({missing[0]!r}): "
                    "build the buffer with writer=LowestPriorityWriter(sampler)."
                )
            pointers = {key: _per_position(data.get(key), 1) for key in POINTER_KEYS}
            self._columns_cache[_POINTERS] = cached = (data, pointers)
        return _PointerTrajectories(storage, columns, cached[1])

    def _sample_chain(self, storage: Storage, batch_size: int):
        rows, info, trajectories = super()._sample_chain(storage, batch_size)
        # The engine reads a row's successor from the ring slot after it; here it is the
        # slot the pointers name (always valid for backward steps, by construction).
        following, valid = trajectories.successor(rows)
        info[("next", self.action_key)] = trajectories.action_at(following)
        if self.chain_keys:
            info["successor_valid"] = valid
        return rows, info, trajectories
