"""Backward chains over TorchRL storages (the paper's Algorithms 2-4).

A *chain* is what one DQBS iteration trains on: ``backward_steps`` batches of
``b`` rows each, step-major. Step 0 is drawn by the base rule (uniform here,
by priority in :class:`PrioritizedBackwardSampler`); row ``c`` of step ``j``
is the *predecessor* of row ``c`` of step ``j - 1``: the transition stored for
the step before it in the same episode.

Trajectory structure is read from the storage itself, in O(rows) per query:
the ring-buffer slot before a transition holds its predecessor unless that
transition is the oldest one stored (the write seam, or slot 0 of a storage
that is not full yet), the slot before it ended an episode (``end_key``), or it
belongs to another trajectory (``traj_key``, when the storage has it). Time is
dimension 0; further dimensions (``ndim=2`` storages filled with
``dim_extend=1``) are independent lanes.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from tensordict import is_tensor_collection
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers.sample_units import Sequence
from torchrl.data.replay_buffers.samplers import PrioritizedSampler, Sampler
from torchrl.data.replay_buffers.storages import Storage, TensorStorage

__all__ = ["BackwardSampler", "PrioritizedBackwardSampler"]

# Rejection rounds for restart anchors before falling back to an exact draw
# over all transitions that have a predecessor (an O(N) pass, only reached
# when such transitions are rare).
_RESTART_ROUNDS = 16


def _normalize_key(key: NestedKey | None) -> NestedKey | None:
    # Hydra/omegaconf hands nested keys over as lists.
    if key is None or isinstance(key, str):
        return key
    return tuple(key)


class _Trajectories:
    """Episode adjacency of the transitions in a storage, at one instant.

    Holds references to the storage's columns (no copies); every query costs
    O(rows asked), whatever the storage size.
    """

    def __init__(
        self,
        storage: Storage,
        end_key: NestedKey | None,
        traj_key: NestedKey | None,
        action_key: NestedKey | None = None,
        newest: int | None = None,
    ):
        if not isinstance(storage, TensorStorage) or not is_tensor_collection(
            getattr(storage, "_storage", None)
        ):
            raise TypeError(
                "backward sampling needs a TensorStorage holding a TensorDict "
                "(LazyTensorStorage or LazyMemmapStorage filled with TensorDicts) "
                f"to read episode boundaries; got {type(storage).__name__}."
            )
        if len(storage) == 0:
            raise RuntimeError(
                "Cannot sample from an empty storage: extend the buffer first."
            )
        data = storage._storage
        self.ndim = storage.ndim
        self.shape = storage.shape  # the written part: (time, *lanes)
        self.written = self.shape[0]
        if newest is None:
            if storage._is_full and storage._last_cursor_index is None:
                raise RuntimeError(
                    "cannot locate the write seam of this full storage: it was loaded "
                    "without the sampler's state. Load the whole buffer (rb.loads / "
                    "rb.load_state_dict) so the sampler knows the newest slot."
                )
            newest = Sequence._newest_index(storage, self.written)
        self.newest = newest
        self.oldest = (newest + 1) % self.written if storage._is_full else 0
        self.end = None if end_key is None else data.get(end_key, None)
        self.traj = None if traj_key is None else data.get(traj_key, None)
        self.action = None if action_key is None else data.get(action_key, None)
        if action_key is not None and self.action is None:
            raise KeyError(
                f"backward sampling reads the successor's action from key "
                f"{action_key!r}, which the storage does not hold; set action_key "
                "to the key your data stores actions under."
            )

    def _flag(self, column: torch.Tensor, pos: tuple[torch.Tensor, ...]) -> torch.Tensor:
        value = column[pos]
        return value.reshape(value.shape[0], -1)[:, 0]

    def _linked(
        self, earlier: tuple[torch.Tensor, ...], later: tuple[torch.Tensor, ...]
    ) -> torch.Tensor:
        """Whether ``earlier`` and ``later`` (adjacent ring slots) share an episode."""
        linked = torch.ones(earlier[0].shape, dtype=torch.bool, device=earlier[0].device)
        if self.end is not None:
            linked &= ~self._flag(self.end, earlier).bool()
        if self.traj is not None:
            linked &= self._flag(self.traj, earlier) == self._flag(self.traj, later)
        return linked

    def predecessor(
        self, pos: tuple[torch.Tensor, ...]
    ) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
        """Position of each transition's predecessor, and whether it has one."""
        time = pos[0]
        prev = ((time - 1) % self.written,) + pos[1:]
        valid = (time != self.oldest) & self._linked(prev, pos)
        return prev, valid

    def successor(
        self, pos: tuple[torch.Tensor, ...]
    ) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
        """Position of each transition's successor, and whether it is stored."""
        time = pos[0]
        nxt = ((time + 1) % self.written,) + pos[1:]
        valid = (time != self.newest) & self._linked(pos, nxt)
        return nxt, valid

    def action_at(self, pos: tuple[torch.Tensor, ...]) -> torch.Tensor:
        return self.action[pos]

    def all_positions(self) -> tuple[torch.Tensor, ...]:
        """Every written position (O(N): only for rare fallback paths)."""
        flat = torch.arange(self.shape.numel())
        return tuple(torch.unravel_index(flat, tuple(self.shape)))

    def flat(self, pos: tuple[torch.Tensor, ...]) -> torch.Tensor:
        return pos[0] if self.ndim == 1 else _ravel(pos, tuple(self.shape))


def _ravel(pos: tuple[torch.Tensor, ...], shape: tuple[int, ...]) -> torch.Tensor:
    flat = torch.zeros_like(pos[0])
    for coordinate, size in zip(pos, shape):
        flat = flat * size + coordinate
    return flat


def _positions(index: Any, ndim: int) -> tuple[torch.Tensor, ...]:
    """Any TorchRL index form (int, flat tensor, tuple, [n, ndim]) -> coordinate tuple."""
    if isinstance(index, tuple):
        return tuple(torch.as_tensor(i, dtype=torch.long).reshape(-1) for i in index)
    index = torch.as_tensor(index, dtype=torch.long)
    if ndim > 1 and index.ndim >= 2 and index.shape[-1] == ndim:
        return tuple(index.reshape(-1, ndim).unbind(-1))
    return (index.reshape(-1),)


class _ChainSampling:
    """Walks chains backwards from base anchors; the base rule is the subclass's."""

    def _init_chain(
        self,
        backward_steps: int,
        end_key: NestedKey | None,
        traj_key: NestedKey | None,
        action_key: NestedKey,
    ) -> None:
        if isinstance(backward_steps, bool) or not isinstance(backward_steps, int):
            raise TypeError(
                f"backward_steps must be an int >= 1, got {backward_steps!r}."
            )
        if backward_steps < 1:
            raise ValueError(
                f"backward_steps must be >= 1 (1 is plain DQN sampling), got {backward_steps}."
            )
        self.backward_steps = backward_steps
        # Time index of the newest write. TorchRL storages forget their cursor
        # when loaded, so the sampler keeps (and saves) it to find the write seam.
        self._newest = None
        self.end_key = _normalize_key(end_key)
        self.traj_key = _normalize_key(traj_key)
        self.action_key = _normalize_key(action_key)

    def _record_write(self, index) -> None:
        if isinstance(index, tuple):
            time = index[0]
        else:
            index = torch.as_tensor(index)
            time = index[..., 0] if index.ndim == 2 else index
        time = torch.as_tensor(time).reshape(-1)
        if time.numel():
            self._newest = int(time[-1])

    def _trajectories(self, storage: Storage, action_key=None) -> _Trajectories:
        return _Trajectories(
            storage, self.end_key, self.traj_key, action_key, newest=self._newest
        )

    # -- the base rule, per subclass -------------------------------------
    def _draw_base(self, storage: Storage, n: int) -> tuple[torch.Tensor, ...]:
        raise NotImplementedError

    def _draw_exact(
        self, trajectories: _Trajectories, candidates: tuple[torch.Tensor, ...], n: int
    ) -> torch.Tensor:
        """Indices into ``candidates`` of ``n`` draws by the base rule."""
        raise NotImplementedError

    # -- the chain -------------------------------------------------------
    def _rows_per_step(self, batch_size: int) -> int:
        if batch_size % self.backward_steps or batch_size < self.backward_steps:
            raise ValueError(
                f"batch_size ({batch_size}) must be a positive multiple of "
                f"backward_steps ({self.backward_steps}): one sample is one chain of "
                f"backward_steps steps of batch_size // backward_steps rows each. "
                f"Use batch_size={self.backward_steps * max(1, batch_size // self.backward_steps)}."
            )
        return batch_size // self.backward_steps

    def _anchors_with_predecessor(
        self, storage: Storage, trajectories: _Trajectories, n: int
    ) -> tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]:
        """``n`` fresh anchors (base rule) that have a predecessor, and those predecessors."""
        anchors = [torch.empty(n, dtype=torch.long) for _ in range(trajectories.ndim)]
        preds = [torch.empty(n, dtype=torch.long) for _ in range(trajectories.ndim)]
        todo = torch.arange(n)
        for _ in range(_RESTART_ROUNDS):
            drawn = self._draw_base(storage, todo.numel())
            prev, valid = trajectories.predecessor(drawn)
            hit = todo[valid]
            for d in range(trajectories.ndim):
                anchors[d][hit] = drawn[d][valid]
                preds[d][hit] = prev[d][valid]
            todo = todo[~valid]
            if not todo.numel():
                return tuple(anchors), tuple(preds)
        # Transitions with a predecessor are rare here: draw exactly among them.
        candidates = trajectories.all_positions()
        prev, valid = trajectories.predecessor(candidates)
        if not valid.any():
            raise ValueError(
                "no stored transition has a predecessor in its episode, so no backward "
                "step can be sampled: every stored episode has length 1, or end_key "
                f"({self.end_key!r}) / traj_key ({self.traj_key!r}) mark every "
                "transition as a boundary. Store longer episodes or use backward_steps=1."
            )
        candidates = tuple(c[valid] for c in candidates)
        prev = tuple(p[valid] for p in prev)
        pick = self._draw_exact(trajectories, candidates, todo.numel())
        for d in range(trajectories.ndim):
            anchors[d][todo] = candidates[d][pick]
            preds[d][todo] = prev[d][pick]
        return tuple(anchors), tuple(preds)

    def _sample_chain(
        self, storage: Storage, batch_size: int
    ) -> tuple[tuple[torch.Tensor, ...], dict[str, Any], _Trajectories]:
        b = self._rows_per_step(batch_size)
        trajectories = self._trajectories(storage, self.action_key)
        rows = self._draw_base(storage, b)
        # Step 0's successors are only read, never trained on by a backward step.
        successor, has_successor = trajectories.successor(rows)
        action = trajectories.action_at(rows)
        next_action = trajectories.action_at(successor)
        mask = has_successor.reshape(-1, *([1] * (action.ndim - 1)))
        steps = [rows]
        next_actions = [torch.where(mask, next_action, action)]
        successor_valid = [has_successor]
        restarts = [torch.zeros(b, dtype=torch.bool)]
        for _ in range(1, self.backward_steps):
            successor = rows
            rows, valid = trajectories.predecessor(successor)
            restart = ~valid
            if restart.any():
                anchors, preds = self._anchors_with_predecessor(
                    storage, trajectories, int(restart.sum())
                )
                successor = tuple(s.clone() for s in successor)
                rows = tuple(r.clone() for r in rows)
                for d in range(trajectories.ndim):
                    successor[d][restart] = anchors[d]
                    rows[d][restart] = preds[d]
            steps.append(rows)
            next_actions.append(trajectories.action_at(successor))
            successor_valid.append(torch.ones(b, dtype=torch.bool))
            restarts.append(restart)
        index = tuple(torch.cat([s[d] for s in steps]) for d in range(trajectories.ndim))
        info = {
            "backward_step": torch.arange(self.backward_steps).repeat_interleave(b),
            ("next", self.action_key): torch.cat(next_actions),
            "successor_valid": torch.cat(successor_valid),
            "chain_restart": torch.cat(restarts),
        }
        return index, info, trajectories

    @staticmethod
    def _storage_index(index: tuple[torch.Tensor, ...], storage: Storage):
        return index[0] if storage.ndim == 1 else index


class BackwardSampler(_ChainSampling, Sampler):
    """Samples backward chains: a uniform base batch, then its predecessors.

    One :meth:`sample` returns a whole chain of ``backward_steps`` steps,
    step-major: rows ``[j * b, (j + 1) * b)`` are step ``j``, with
    ``b = batch_size // backward_steps``. Step 0 is drawn uniformly; row ``c``
    of step ``j >= 1`` is the predecessor, in its own episode, of row ``c`` of
    step ``j - 1``. Where that transition has no predecessor (episode start,
    overwritten, across the write seam), the chain is restarted at a fresh
    uniform anchor that has one and the row is that anchor's predecessor; such
    rows are flagged in ``"chain_restart"``. No row is ever paired with a
    successor that is not its true one.

    Every sample carries, per row:

    - ``"backward_step"``: the step ``j`` in ``[0, backward_steps)``;
    - ``("next", action_key)``: the action stored at the row's successor, the
      ``a'`` of a SARSA target. Always valid for ``j >= 1``; for step 0 it is
      valid where ``"successor_valid"`` is ``True`` (elsewhere it repeats the
      row's own action);
    - ``"successor_valid"`` and ``"chain_restart"`` (booleans).

    The cost of a chain is O(batch_size), independent of the storage size.

    Args:
        backward_steps (int): number of steps in a chain, the base step
            included (1 gives plain uniform sampling). Defaults to 3.

    Keyword Args:
        end_key (NestedKey, optional): the end-of-episode flag of a stored
            transition. Defaults to ``("next", "done")``. ``None``, or a key the
            storage does not hold, treats the storage as one trajectory
            bounded by the write seam.
        traj_key (NestedKey, optional): trajectory ids, used where the storage
            holds them (e.g. a collector's). Defaults to
            ``("collector", "traj_ids")``.
        action_key (NestedKey, optional): the action key. Defaults to
            ``"action"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_dqbs import BackwardSampler
        >>> rb = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(100),
        ...     sampler=BackwardSampler(backward_steps=3),
        ...     batch_size=3 * 4,
        ... )
        >>> done = torch.zeros(10, 1, dtype=torch.bool)
        >>> done[4] = done[9] = True  # two episodes of 5 steps
        >>> _ = rb.extend(TensorDict({
        ...     "observation": torch.arange(10.).unsqueeze(-1),
        ...     "action": torch.arange(10),
        ...     ("next", "done"): done,
        ... }, batch_size=[10]))
        >>> chain = rb.sample()
        >>> steps = chain.reshape(3, 4)
        >>> bool((steps[1]["index"] == steps[0]["index"] - 1).any())
        True
        >>> # a backward row's next action is the action of its successor
        >>> bool((steps[1]["next", "action"] == steps[1]["action"] + 1).all())
        True
    """

    def __init__(
        self,
        backward_steps: int = 3,
        *,
        end_key: NestedKey | None = ("next", "done"),
        traj_key: NestedKey | None = ("collector", "traj_ids"),
        action_key: NestedKey = "action",
    ) -> None:
        self._init_chain(backward_steps, end_key, traj_key, action_key)

    def _draw_base(self, storage: Storage, n: int) -> tuple[torch.Tensor, ...]:
        index = storage._rand_given_ndim(n)
        return index if isinstance(index, tuple) else (index,)

    def _draw_exact(self, trajectories, candidates, n):
        return torch.randint(candidates[0].numel(), (n,), generator=self._rng)

    def sample(self, storage: Storage, batch_size: int) -> tuple[Any, dict]:
        index, info, _ = self._sample_chain(storage, batch_size)
        return self._storage_index(index, storage), info

    def add(self, index) -> None:
        self._record_write(index)

    def extend(self, index) -> None:
        self._record_write(index)

    def _empty(self) -> None:
        self._newest = None

    def state_dict(self) -> dict[str, Any]:
        return {"_newest": self._newest}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._newest = state_dict["_newest"]

    def dumps(self, path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        with open(path / "backward_sampler.json", "w") as file:
            json.dump(self.state_dict(), file)

    def loads(self, path) -> None:
        with open(Path(path) / "backward_sampler.json") as file:
            self.load_state_dict(json.load(file))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(backward_steps={self.backward_steps}, "
            f"end_key={self.end_key!r}, traj_key={self.traj_key!r})"
        )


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
    get the maximum priority seen so far and a stored delta of 0.

    **Convention.** Priorities are :math:`|\delta|` (plus ``eps``), as in PER and
    the paper. TorchRL's :class:`~torchrl.objectives.DQNLoss` and
    :class:`~torchrl_dqbs.SARSALoss` write the *squared* TD error to
    ``"td_error"``; with ``squared_td_error=True`` (default) this sampler takes
    the square root of what it receives, so that the stock
    ``rb.update_tensordict_priority(sample)`` yields :math:`|\delta|`. Pass
    ``squared_td_error=False`` when feeding :math:`|\delta|` yourself.

    Args:
        max_capacity (int): capacity of the storage, in transitions.
        alpha (float): priority exponent.
        beta (float): importance-sampling exponent.
        eps (float, optional): added to priorities. Defaults to ``1e-6``.
        backward_steps (int, optional): steps per chain. Defaults to 3.

    Keyword Args:
        end_key, traj_key, action_key: as for :class:`BackwardSampler`.
        squared_td_error (bool, optional): see *Convention*. Defaults to ``True``.
        dtype, reduction, max_priority_within_buffer, device: as for
            :class:`~torchrl.data.PrioritizedSampler`.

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
        eps: float = 1e-6,
        backward_steps: int = 3,
        *,
        end_key: NestedKey | None = ("next", "done"),
        traj_key: NestedKey | None = ("collector", "traj_ids"),
        action_key: NestedKey = "action",
        squared_td_error: bool = True,
        dtype: torch.dtype = torch.float,
        reduction: str = "max",
        max_priority_within_buffer: bool = False,
        device: torch.device | str | None = None,
    ) -> None:
        self._init_chain(backward_steps, end_key, traj_key, action_key)
        if max_capacity < 1:
            raise ValueError(f"max_capacity must be >= 1, got {max_capacity}.")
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
        self._delta = torch.zeros(self._max_capacity, dtype=torch.float64)

    # -- sampling ----------------------------------------------------------
    def _draw_base(self, storage: Storage, n: int) -> tuple[torch.Tensor, ...]:
        index, _ = PrioritizedSampler.sample(self, storage, n)
        return index if isinstance(index, tuple) else (index,)

    def _draw_exact(self, trajectories, candidates, n):
        weight = torch.as_tensor(
            self._sum_tree[trajectories.flat(candidates)], dtype=torch.float64
        )
        return torch.multinomial(weight, n, replacement=True, generator=self._rng)

    def sample(self, storage: Storage, batch_size: int) -> tuple[Any, dict]:
        index, info, trajectories = self._sample_chain(storage, batch_size)
        p_min = self._min_tree.query(0, len(storage))
        priority = torch.as_tensor(self._sum_tree[trajectories.flat(index)])
        info["priority_weight"] = torch.pow(priority / p_min, -self._beta)
        return self._storage_index(index, storage), info

    # -- priorities (Algorithm 4) -------------------------------------------
    def _flat_valid(self, index, storage: Storage | None):
        pos = _positions(index, 1 if storage is None else storage.ndim)
        if len(pos) > 1 and storage is not None:
            flat = _ravel(pos, tuple(storage.shape))
        else:
            flat = pos[0]
        valid = flat >= 0  # MaxValueWriter marks skipped rows with -1
        return tuple(p[valid] for p in pos), flat[valid], valid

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
        :math:`|\\delta|`, one per index (or a scalar for all).
        """
        if storage is None:
            raise RuntimeError(
                f"{type(self).__name__}.update_priority needs the storage to find "
                "predecessors; call it through the replay buffer "
                "(rb.update_priority / rb.update_tensordict_priority)."
            )
        pos, flat, valid = self._flat_valid(index, storage)
        priority = torch.as_tensor(priority, dtype=torch.float64).detach().cpu()
        if priority.numel() == 1:
            priority = priority.reshape(1).expand(valid.numel())
        priority = priority.reshape(-1)
        if priority.numel() != valid.numel():
            raise ValueError(
                f"priority has {priority.numel()} values for {valid.numel()} indices."
            )
        priority = priority[valid]
        if not flat.numel():
            return
        if not torch.isfinite(priority).all():
            raise ValueError(
                "non-finite priority (NaN or inf TD error): the value estimates diverged."
            )
        delta = priority.clamp_min(0).sqrt() if self.squared_td_error else priority.abs()
        self._delta[flat] = delta
        total = self._delta[flat].clone()
        trajectories = self._trajectories(storage)
        alive = torch.ones_like(flat, dtype=torch.bool)
        for _ in range(1, self.backward_steps):
            pos, linked = trajectories.predecessor(pos)
            alive &= linked
            total += torch.where(alive, self._delta[trajectories.flat(pos)], 0.0)
        PrioritizedSampler.update_priority(self, flat, total.to(torch.float))

    def add(self, index) -> None:
        super().add(index)
        self._record_write(index)

    def extend(self, index) -> None:
        super().extend(index)
        self._record_write(index)

    def _empty(self) -> None:
        super()._empty()
        self._newest = None

    def mark_update(self, index, *, storage: Storage | None = None) -> None:
        # Newly written transitions: no known delta yet, maximum priority.
        _, flat, _ = self._flat_valid(index, storage)
        self._delta[flat] = 0.0
        PrioritizedSampler.update_priority(self, flat, self.default_priority)

    # -- persistence -------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state["_delta"] = self._delta.clone()
        state["_newest"] = self._newest
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        self._delta = state_dict["_delta"].clone()
        self._newest = state_dict["_newest"]

    def dumps(self, path) -> None:
        super().dumps(path)
        path = Path(path).absolute()
        torch.save(self._delta, path / "delta.pt")
        with open(path / "backward_metadata.json", "w") as file:
            json.dump({"backward_steps": self.backward_steps, "_newest": self._newest}, file)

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
        self._delta = torch.load(path / "delta.pt")

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(backward_steps={self.backward_steps}, "
            f"alpha={self._alpha}, beta={self._beta}, eps={self._eps})"
        )
