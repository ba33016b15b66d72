"""BatchedLaneSampler: uniform draws and backward chains of every lane of an ``ndim=2`` storage at once.

Library module: imports torch, tensordict, torchrl and numpy only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torchrl.data.replay_buffers.samplers import RandomSampler, Sampler
from torchrl.data.replay_buffers.samplers import prioritized as _torchrl_prioritized
from torchrl.data.replay_buffers.storages import Storage

from torchrl_dqbs import _compat
from torchrl_dqbs.samplers._chains import (
    _RESTART_ROUNDS,
    _positions,
    _state_of_another_type,
    _step_numbers,
    _Trajectories,
)
from torchrl_dqbs.samplers.backward import BackwardSampler
from torchrl_dqbs.samplers.lanes import LaneSampler
from torchrl_dqbs.samplers.prioritized import (
    PrioritizedBackwardSampler,
    _chain_sums,
    _check_index,
)

__all__ = ["BatchedLaneSampler"]

_PRIORITY_STATE = ("newest", "beta", "generators", "priorities")  # prioritized lanes' state_dict


class BatchedLaneSampler(LaneSampler):
    """Samples every lane of an ``ndim=2`` storage at once, all lanes in one draw from one generator.

    The storage holds ``[time, lanes]`` data, one lane per independent run, as for
    :class:`LaneSampler`. A sample of ``batch_size`` rows holds ``batch_size // lanes`` rows of
    each lane, lane-major, drawn from the lane's own column only. Where :class:`LaneSampler`
    draws each lane with its own sampler and generator (so that a lane reads the rows its own
    buffer would, bit for bit), this sampler draws all lanes with one draw from one generator,
    and walks and restarts the chains of all lanes at once: each lane's rows have the
    distribution its own sampler's would have, not the same values.

    - Lanes of TorchRL's :class:`~torchrl.data.RandomSampler` (or ``BackwardSampler(backward_steps=1)``): rows
      uniform over each lane's written slots, with replacement.
    - Lanes of :class:`BackwardSampler` (``backward_steps > 1``): one chain per lane. Step 0 is
      uniform over the lane's slots; row ``c`` of step ``j >= 1`` is the predecessor, in its own
      episode, of row ``c`` of step ``j - 1``. A chain that meets a transition without a
      predecessor restarts at a fresh anchor drawn uniformly among the lane's transitions that
      have one, and its row is that anchor's predecessor (flagged in ``"chain_restart"``), as
      :class:`BackwardSampler` restarts; the chains' per-row keys are :class:`BackwardSampler`'s.
    - Lanes of :class:`PrioritizedBackwardSampler` (any ``backward_steps``): the same, with
      step 0 and the restart anchors drawn with probability ``P(i) ~ p_i ** alpha`` among the
      lane's own transitions, each row weighted ``(p_i / p_min) ** -beta`` by its lane's
      minimum (``"priority_weight"``). Priority updates (``rb.update_priority``, Algorithm 4
      for chains) and new transitions (their lane's maximum priority) are set for all lanes at
      once. The priorities of all lanes live in one of TorchRL's sum trees (float64) and one
      min tree, lane by lane (lane ``l``'s slot ``t`` at ``l * max_capacity + t``), so a lane's
      draw is one search of its own segment: each lane's rows have the distribution its own
      sampler's would have. The lane samplers' own trees are not used. Their settings must be
      alike, on the CPU, with ``max_priority_within_buffer=False``.

    Uniform lanes' checkpoints are :class:`LaneSampler`'s (the generator's state included);
    prioritized lanes' hold this sampler's trees, deltas, maxima, beta and generator instead.

    Args:
        samplers (list of Sampler): one per lane, all ``RandomSampler``, all
            :class:`BackwardSampler` or all :class:`PrioritizedBackwardSampler`, of the same
            settings; the first records the writes, which are the same slots in every lane.
        generator (torch.Generator, optional): the generator of every lane's draws. Defaults
            to the global RNG.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_dqbs import BackwardSampler, PrioritizedBackwardSampler
        >>> from torchrl_dqbs.samplers.batched import BatchedLaneSampler
        >>> rb = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(2 * 50, ndim=2),  # 50 steps of 2 lanes
        ...     sampler=BatchedLaneSampler([BackwardSampler(backward_steps=2) for _ in range(2)],
        ...                                torch.Generator().manual_seed(0)),
        ...     dim_extend=0,
        ... )
        >>> for t in range(10):  # one step of both lanes at a time: [1, lanes]
        ...     _ = rb.extend(TensorDict({"action": torch.tensor([[t, 100 + t]]),
        ...                               ("next", "done"): torch.zeros(1, 2, 1, dtype=torch.bool)},
        ...                              batch_size=[1, 2]))
        >>> chains = rb.sample(2 * 4).reshape(2, 2, 2)  # lanes x steps x rows
        >>> bool((chains[1]["action"] >= 100).all())  # lane 1 reads only its own column
        True
        >>> # a backward row's next action is its successor's (here: its own action + 1)
        >>> bool((chains[:, 1]["next", "action"] == chains[:, 1]["action"] + 1).all())
        True
        >>> prioritized = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(2 * 50, ndim=2),
        ...     sampler=BatchedLaneSampler(
        ...         [PrioritizedBackwardSampler(50, alpha=1.0, beta=0.5, backward_steps=2)
        ...          for _ in range(2)], torch.Generator().manual_seed(0)),
        ...     dim_extend=0,
        ... )
        >>> _ = prioritized.extend(rb[:10])
        >>> chains = prioritized.sample(2 * 4)
        >>> chains["priority_weight"].shape
        torch.Size([8])
        >>> chains["td_error"] = torch.full((8,), 4.0)  # squared |delta| = 2
        >>> prioritized.update_tensordict_priority(chains)
    """

    def __init__(self, samplers: list[Sampler], generator: torch.Generator | None = None):
        samplers = list(samplers)
        kinds = {type(s) for s in samplers}
        if len(kinds) != 1 or not kinds <= {
            RandomSampler,
            BackwardSampler,
            PrioritizedBackwardSampler,
        }:
            raise ValueError(
                "BatchedLaneSampler batches lanes of one sampler class: pass one RandomSampler, "
                "BackwardSampler or PrioritizedBackwardSampler per lane, got "
                f"{sorted(k.__name__ for k in kinds) or 'none'}."
            )
        super().__init__(samplers)
        first = samplers[0]
        self._priorities = isinstance(first, PrioritizedBackwardSampler)
        if (getattr(first, "backward_steps", 1) > 1 and not self._chains) or (
            self._priorities and len({_priority_settings(s) for s in samplers}) > 1
        ):
            raise ValueError("BatchedLaneSampler needs lane samplers of the same settings.")
        self.generator = generator
        if self._priorities:
            if _compat.max_priority_within_buffer(first):
                raise ValueError(
                    "BatchedLaneSampler sets new transitions to their lane's maximum priority "
                    "so far: pass lane samplers with max_priority_within_buffer=False."
                )
            if first.device.type != "cpu":
                raise ValueError(
                    "BatchedLaneSampler keeps its priority trees on the CPU: pass lane samplers "
                    f"on the CPU (got device={first.device}), or use LaneSampler."
                )
            self._init_trees()

    # -- writes ------------------------------------------------------------------------

    # A [time, lanes] storage is written a whole time row at a time (its writer extends along
    # time), so every lane's writes are the same slots: the first lane's sampler records them
    # for all (the write seam and the time order that chains need).
    @property
    def _recorders(self) -> list[Sampler]:
        return self.samplers[:1]

    def extend(self, index) -> None:
        time, lane = _positions(index, 2)
        self.samplers[0].extend(time[lane == 0])

    def mark_update(self, index, *, storage: Storage | None = None) -> None:
        if storage is not None:  # at the first write, before any of it is recorded
            self._check_storage(storage)
        if self._priorities:  # new transitions: their lane's maximum priority
            if storage is not None:  # before a slot past max_capacity reaches another lane's
                self._check_slots(storage)
            time, lane, _ = self._valid(index)
            if self.samplers[0].backward_steps > 1:  # no known delta yet
                self._delta[self._tree_positions(lane, time)] = 0.0
            self._set_priorities(lane, time, self._max_priority[lane.cpu()])
        # uniform lanes' samplers (RandomSampler, BackwardSampler) mark nothing

    # -- draws -----------------------------------------------------------------------

    def _randint(self, high: int, shape: tuple[int, ...], device: torch.device) -> torch.Tensor:
        # on the generator's device (the global CPU one without a generator), moved to the data
        drawn = torch.randint(high, shape, generator=self.generator, device=self._draw_device())
        return drawn.to(device)

    def _draw_device(self) -> torch.device | None:
        return self.generator.device if self.generator is not None else None

    def _draw_times(self, lane: torch.Tensor, written: int) -> torch.Tensor:
        """A time slot of each entry's lane (``lane`` of any shape) among its ``written`` slots,
        by the lanes' base rule: uniform, or by the lane's priorities."""
        if not self._priorities:
            return self._randint(written, tuple(lane.shape), lane.device)
        own = lane.reshape(-1).cpu()
        totals = self._lane_sums()
        if not bool((totals > 0).all()):
            raise RuntimeError(
                "BatchedLaneSampler: a lane holds no priority; write the data through this "
                "buffer (its writer gives new transitions their priorities)."
            )
        before = torch.cumsum(totals, 0) - totals  # the mass of the lanes ahead in the tree
        draws = torch.rand(
            own.shape, dtype=torch.float64, generator=self.generator, device=self._draw_device()
        ).cpu()
        found = torch.as_tensor(self._sum_tree.scan_lower_bound(before[own] + draws * totals[own]))
        first = own * self.slots
        # a float rounding at a segment's edge stays within the lane's written slots
        time = torch.minimum(torch.maximum(found.long(), first), first + written - 1) - first
        return time.reshape(lane.shape).to(lane.device)

    def sample(
        self, storage: Storage, batch_size: int
    ) -> tuple[tuple[torch.Tensor, torch.Tensor], dict]:
        if batch_size % self.lanes:
            raise ValueError(
                f"batch_size ({batch_size}) must be a multiple of the lanes ({self.lanes})."
            )
        rows = batch_size // self.lanes
        if len(storage) == 0:
            raise RuntimeError("Cannot sample from an empty storage: extend the buffer first.")
        self._check_storage(storage)
        if self._priorities:
            self._check_slots(storage)
        if self._chains:
            first = self.samplers[0]
            joint = self._joint_trajectories(storage, first.action_key)
            flat, info = self._batched_chains(joint, first._rows_per_step(rows))
            if self._priorities:
                info["priority_weight"] = self._weights(flat % self.lanes, flat // self.lanes)
            return joint.storage_index(flat), info
        lane = torch.arange(self.lanes).repeat_interleave(rows)
        time = self._draw_times(lane, _compat.storage_time_len(storage))
        info = {"priority_weight": self._weights(lane, time)} if self._priorities else {}
        return (time, lane), info

    def _batched_chains(self, joint: _Trajectories, b: int) -> tuple[torch.Tensor, dict]:
        """One chain of ``b`` rows a step per lane: flat positions of ``joint``, lane-major and
        step-major within a lane, and the chains' info (as ``_sample_chains`` returns them)."""
        sampler = self.samplers[0]
        n, k, device = joint.lanes, sampler.backward_steps, joint.device
        slots = joint.size // n  # each lane's written time slots
        lane = torch.arange(n, device=device)
        start = self._draw_times(lane[:, None].expand(n, b), slots) * n + lane[:, None]
        rows, ends = joint.walk(start, back=k - 1)  # [n, k, b]
        # A chain's first break: the first step j >= 1 that is not step j - 1's predecessor.
        broken = _first_break(ends)
        restart = torch.zeros_like(ends)
        rounds = 0
        while (pending := (broken < k).nonzero()).numel():
            lanes, chains = pending.unbind(-1)
            step = broken[lanes, chains]
            rounds += 1
            if rounds <= _RESTART_ROUNDS:
                anchor = self._draw_times(lanes, slots) * n + lanes
            else:  # anchors with a predecessor are rare: draw among them exactly
                anchor = self._draw_with_predecessor(joint, lanes)
            walk, walk_ends = joint.walk(anchor, back=k - 1)  # [k, m]
            length = _first_break(walk_ends)  # the rows of the anchor's walk that are a chain
            taken = length > 1  # an anchor without a predecessor is drawn again
            # the anchor's steps 1.. (its predecessors) become the chain's steps step..
            for back in range(1, k):
                into = step + back - 1
                fill = taken & (back < length) & (into < k)
                rows[lanes[fill], into[fill], chains[fill]] = walk[back, fill]
            restart[lanes[taken], step[taken], chains[taken]] = True
            broken[lanes[taken], chains[taken]] = step[taken] + length[taken] - 1
        # Step 0's successors are only read, never trained on by a backward step; where step 0
        # has none, its next action repeats its own.
        successor_valid = torch.ones_like(ends)
        successor_valid[:, 0] = ~ends[:, 0]
        rows, successor_valid = rows.reshape(-1), successor_valid.reshape(-1)
        following = (rows + successor_valid * n) % joint.size
        info = {("next", sampler.action_key): joint.action_at(following)}
        if sampler.chain_keys:
            info["backward_step"] = _step_numbers(n, k, b, device).clone()
            info["successor_valid"] = successor_valid
            info["chain_restart"] = restart.reshape(-1)
        return rows, info

    def _draw_with_predecessor(self, joint: _Trajectories, lanes: torch.Tensor) -> torch.Tensor:
        """One flat position per entry of ``lanes``, by the base rule among that lane's
        transitions that have a predecessor (an O(storage) pass)."""
        every = torch.arange(joint.size, device=joint.device)
        _, ends = joint.walk(every, back=1)
        candidates = (~ends[1]).reshape(-1, joint.lanes).T.float()  # [lanes, time slots]
        if self._priorities:
            written = candidates.shape[1]
            time = torch.arange(written).repeat(self.lanes)
            lane = torch.arange(self.lanes).repeat_interleave(written)
            values = self._tree_values(lane, time).reshape(self.lanes, written)
            candidates = candidates * values.to(candidates.device)
        if not candidates[lanes].sum(-1).all():
            raise ValueError(
                "a lane holds no transition with a predecessor in its episode, so no backward "
                "step can be sampled: store longer episodes or use backward_steps=1."
            )
        time = torch.multinomial(candidates[lanes], 1, generator=self.generator).squeeze(-1)
        return time * joint.lanes + lanes

    # -- priorities ----------------------------------------------------------------------

    def _init_trees(self) -> None:
        """Empty trees for all lanes' priorities (lane ``l``'s slot ``t`` at ``l * slots + t``),
        each slot's stored |delta| (Algorithm 4) and each lane's maximum priority (1 before any:
        TorchRL's default priority)."""
        first = self.samplers[0]
        self.slots = first.max_size
        size = self.lanes * self.slots
        # float64 sums: a lane's draw searches the whole tree, offset by the lanes before it
        self._sum_tree = _torchrl_prioritized.SumSegmentTreeFp64(size)
        minimum = "MinSegmentTreeFp64" if first.dtype == torch.float64 else "MinSegmentTreeFp32"
        self._min_tree = getattr(_torchrl_prioritized, minimum)(size)
        self._delta = torch.zeros(size, dtype=torch.float64)
        self._max_priority = torch.ones(self.lanes, dtype=first.dtype)

    def _check_slots(self, storage: Storage) -> None:
        time_slots = storage.max_size // self.lanes
        if time_slots > self.slots:
            raise ValueError(
                f"BatchedLaneSampler: lane samplers of max_capacity={self.slots} over a storage "
                f"of {time_slots} time slots a lane: pass max_capacity={time_slots}."
            )

    def _tree_positions(self, lane: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        return (lane.cpu() * self.slots + time.cpu()).long()

    def _tree_values(self, lane: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        """The trees' values, ``(p + eps) ** alpha``, of rows, in the lane samplers' dtype."""
        values = torch.as_tensor(self._sum_tree[self._tree_positions(lane, time)])
        return values.reshape(-1).to(self.samplers[0].dtype)

    def _lane_sums(self) -> torch.Tensor:
        start = torch.arange(self.lanes) * self.slots
        return torch.as_tensor(self._sum_tree.query(start, start + self.slots)).reshape(-1)

    def _weights(self, lane: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        """Importance weights of rows: ``(p_i / p_min) ** -beta``, ``p_min`` the row's lane's."""
        start = torch.arange(self.lanes) * self.slots
        lowest = torch.as_tensor(self._min_tree.query(start, start + self.slots)).reshape(-1)
        weight = torch.pow(self._tree_values(lane, time) / lowest[lane.cpu()], -self.beta)
        return weight.to(lane.device)

    def _set_priorities(self, lane: torch.Tensor, time: torch.Tensor, priority: torch.Tensor):
        """Rows' priorities set as TorchRL's ``PrioritizedSampler.update_priority`` sets them:
        each lane's maximum first, then ``(priority + eps) ** alpha`` in both trees."""
        if not lane.numel():
            return
        first = self.samplers[0]
        priority = priority.to(self._max_priority.dtype).cpu()
        self._max_priority.scatter_reduce_(0, lane.cpu(), priority, "amax")
        value = torch.pow(priority + _compat.priority_eps(first), first.alpha)
        position = self._tree_positions(lane, time)
        self._sum_tree[position] = value.double()
        self._min_tree[position] = value

    def _valid(self, index) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        time, lane = _positions(index, 2)
        valid = (time >= 0) & (lane >= 0)  # MaxValueWriter marks skipped rows with -1
        return time[valid], lane[valid], valid

    @torch.no_grad()
    def update_priority(self, index, priority, *, storage: Storage | None = None) -> None:
        if not self._priorities:
            return super().update_priority(index, priority, storage=storage)
        _check_index(type(self).__name__, index)
        first = self.samplers[0]
        time, lane, valid = self._valid(index)
        delta = first._new_deltas(priority, valid).cpu()  # |delta| (see the sampler's Convention)
        if storage is not None:
            self._check_slots(storage)
        if first.backward_steps == 1:
            return self._set_priorities(lane, time, delta.float())
        self._delta[self._tree_positions(lane, time)] = delta  # all of them before any sum
        joint = self._joint_trajectories(storage, None)
        walk, ends = joint.walk(
            (time * self.lanes + lane).to(joint.device), back=first.backward_steps - 1
        )
        walk, ends = walk.cpu(), ends.cpu()
        deltas = self._delta[self._tree_positions(walk % self.lanes, walk // self.lanes)]
        self._set_priorities(lane, time, _chain_sums(deltas, ends))

    def _empty(self) -> None:
        super()._empty()
        if self._priorities:
            self._init_trees()

    # -- state -------------------------------------------------------------------------

    # One generator for every lane: a checkpoint carries its state.
    def _generator_states(self) -> list[torch.Tensor | None]:
        return [None if self.generator is None else self.generator.get_state()]

    def _set_generator_states(self, states: list[torch.Tensor | None]) -> None:
        (state,) = states
        if self.generator is not None and state is not None:
            self.generator.set_state(state)

    def _priority_state(self) -> dict[str, Any]:
        size = self.lanes * self.slots
        return {
            "sum_tree": torch.as_tensor(self._sum_tree[torch.arange(size)]),
            "min_tree": torch.as_tensor(self._min_tree[torch.arange(size)]),
            "delta": self._delta.clone(),
            "max_priority": self._max_priority.clone(),
        }

    def _load_priority_state(self, state: dict[str, Any]) -> None:
        size = self.lanes * self.slots
        if state["sum_tree"].numel() != size:
            raise ValueError(
                f"the saved priorities are of {state['sum_tree'].numel()} slots, this sampler's "
                f"of {size} ({self.lanes} lanes of {self.slots})."
            )
        self._init_trees()
        every = torch.arange(size)
        self._sum_tree[every] = state["sum_tree"].double()
        self._min_tree[every] = state["min_tree"]
        self._delta = state["delta"].clone()
        self._max_priority = state["max_priority"].clone()

    # Prioritized lanes' state is this sampler's trees and each lane's newest slot (the lane
    # samplers' own trees are not used); uniform lanes' is LaneSampler's.
    def state_dict(self) -> dict[str, Any]:
        if not self._priorities:
            return super().state_dict()
        return {
            "newest": self.samplers[0]._newest,  # every lane's (see _recorders)
            "beta": self.beta,  # e.g. annealed by a scheduler: the weights' exponent now
            "generators": self._generator_states(),
            "priorities": self._priority_state(),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if not self._priorities:
            return super().load_state_dict(state_dict)
        if set(state_dict) != set(_PRIORITY_STATE):
            raise _state_of_another_type(type(self).__name__, state_dict, _PRIORITY_STATE)
        self._load_priority_state(state_dict["priorities"])
        for sampler in self.samplers:
            sampler._newest = state_dict["newest"]
            sampler._forget_writes()
        self.beta = state_dict["beta"]
        self._set_generator_states(state_dict["generators"])

    def dumps(self, path) -> None:
        if not self._priorities:
            return super().dumps(path)
        Path(path).mkdir(parents=True, exist_ok=True)
        torch.save(self.state_dict(), Path(path) / "sampler.pt")  # tensors, ints and None

    def loads(self, path) -> None:
        if not self._priorities:
            return super().loads(path)
        self.load_state_dict(torch.load(Path(path) / "sampler.pt", weights_only=True))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(lanes={self.lanes}, sampler={self.samplers[0]!r})"


def _priority_settings(sampler: PrioritizedBackwardSampler) -> tuple:
    """What makes two prioritized lane samplers draw and update alike."""
    return (
        sampler._chain_settings,
        sampler.alpha,
        _compat.priority_eps(sampler),
        sampler.squared_td_error,
        sampler.dtype,
        sampler.max_size,
        sampler.reduction,
        _compat.max_priority_within_buffer(sampler),
    )


def _first_break(ends: torch.Tensor) -> torch.Tensor:
    """For walks' ``ends`` ``[..., k, b]``: per walk the first step ``j >= 1`` where ``ends`` is
    true (where the walk stops being a chain of predecessors), ``k`` where there is none."""
    k = ends.shape[-2]
    later = ends[..., 1:, :]
    return torch.where(later.any(-2), later.int().argmax(-2) + 1, k)
