"""LaneSampler: each lane of an ``ndim=2`` storage of independent runs drawn by a sampler of its own.

Library module: imports torch, tensordict, torchrl and numpy only.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from tensordict import is_tensor_collection
from torchrl.data.replay_buffers.samplers import PrioritizedSampler, Sampler
from torchrl.data.replay_buffers.storages import Storage, TensorStorage

from torchrl_dqbs import _compat
from torchrl_dqbs.samplers._chains import (
    _ChainSampling,
    _check_batch_size,
    _positions,
    _sample_chains,
    _state_of_another_type,
    _Trajectories,
)
from torchrl_dqbs.samplers.prioritized import PrioritizedBackwardSampler, _chain_sums

__all__ = ["LaneSampler"]


class _LaneTrajectories:
    """One lane of a ``[time, lanes]`` :class:`_Trajectories`, as the lane's own storage would see it.

    Position ``p`` is the lane's time slot, ``joint``'s position ``p * lanes + lane``. It answers
    what a base rule and a restart ask (``size``, ``lanes``, ``flat``, ``walk``) through ``joint``,
    without reading the storage again.
    """

    def __init__(self, joint: _Trajectories, lane: int):
        self.joint, self.lane = joint, lane
        self.size, self.lanes, self.device = joint.size // joint.lanes, 1, joint.device
        self.host = joint.host

    @staticmethod
    def flat(pos: tuple[torch.Tensor, ...]) -> torch.Tensor:
        return torch.as_tensor(pos[0])

    before = _Trajectories.before  # the lane's own ring: lanes = 1, size = its time slots

    def walk(self, pos: torch.Tensor, back: int) -> tuple[torch.Tensor, torch.Tensor]:
        walk, ends = self.joint.walk(pos * self.joint.lanes + self.lane, back)
        return walk // self.joint.lanes, ends


class LaneSampler(Sampler):
    """Samples every lane of an ``ndim=2`` storage with a sampler (and generator) of its own.

    The storage holds ``[time, lanes]`` data, one lane per independent run (e.g.
    one per seed, written one step of all lanes at a time along ``dim_extend=0``).
    Lane ``i`` is drawn by ``samplers[i]`` from its own column, with its own
    generator, exactly as that sampler would draw from a storage holding the
    column alone: so a run that is a lane of a shared buffer reads the same rows
    as the run with a buffer of its own. A sample of ``batch_size`` rows holds
    ``batch_size // lanes`` rows of each lane, lane-major, with the lane
    samplers' per-row info concatenated in the same order. Writes, priority
    updates (``rb.update_priority``, which reaches every kind of sampler) and
    checkpoints are routed to each lane's sampler the same way. When every lane
    holds a :class:`PrioritizedBackwardSampler` of one class and settings, a
    priority update takes one pass over all lanes (one walk back to the
    predecessors, one sum) and sets each lane's values in its own sampler: the
    priorities its own ``update_priority`` would set, at a fraction of the cost.

    Args:
        samplers (list of Sampler): one per lane, e.g. :class:`BackwardSampler` or
            :class:`PrioritizedBackwardSampler`, or TorchRL's ``RandomSampler``.
        generators (list of torch.Generator, optional): one per lane; the buffer's
            own generator is not used.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_dqbs import BackwardSampler, LaneSampler
        >>> rb = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(2 * 50, ndim=2),  # 50 steps of 2 lanes
        ...     sampler=LaneSampler([BackwardSampler(backward_steps=2) for _ in range(2)],
        ...                         [torch.Generator().manual_seed(s) for s in (1, 2)]),
        ...     dim_extend=0,
        ... )
        >>> for t in range(10):  # one step of both lanes at a time: [1, lanes]
        ...     _ = rb.extend(TensorDict({"action": torch.tensor([[t, 100 + t]]),
        ...                               ("next", "done"): torch.zeros(1, 2, 1, dtype=torch.bool)},
        ...                              batch_size=[1, 2]))
        >>> chains = rb.sample(2 * 4).reshape(2, 2, 2)  # lanes x steps x rows
        >>> bool((chains[1]["action"] >= 100).all())  # lane 1 reads only its own column
        True
    """

    def __init__(self, samplers: list[Sampler], generators: list[torch.Generator] | None = None):
        self.samplers = list(samplers)
        if not self.samplers:
            raise ValueError("LaneSampler needs one sampler per lane, got none.")
        if len({id(s) for s in self.samplers}) < len(self.samplers):
            raise ValueError(
                "LaneSampler: samplers holds one sampler object for several lanes; each lane "
                "needs a sampler of its own (e.g. [BackwardSampler() for _ in range(lanes)])."
            )
        self.generators = (
            list(generators) if generators is not None else [None] * len(self.samplers)
        )
        if len(self.generators) != len(self.samplers):
            raise ValueError(f"{len(self.generators)} generators for {len(self.samplers)} lanes.")
        for sampler, generator in zip(self.samplers, self.generators):
            _compat.set_rng(sampler, generator)
        self._views, self._viewed = None, None
        if any(getattr(s, "stepwise", False) for s in self.samplers):
            raise ValueError(
                "LaneSampler draws whole chains: pass lane samplers with stepwise=False."
            )
        for s in self.samplers:  # a lane's chains walk its column's ring order
            chains = isinstance(s, _ChainSampling) and s.backward_steps > 1
            if chains and type(s)._trajectories is not _ChainSampling._trajectories:
                raise ValueError(
                    f"LaneSampler walks each lane's ring order; {type(s).__name__} walks "
                    "trajectories of its own (e.g. its writer's pointers): give it a buffer of "
                    "its own."
                )
        # chain samplers alike (one class, steps and keys) walk all lanes at once ...
        first = self.samplers[0]
        alike = isinstance(first, _ChainSampling) and all(
            type(s) is type(first) and s._chain_settings == first._chain_settings
            for s in self.samplers
        )
        self._chains = alike and first.backward_steps > 1
        # ... and, prioritized by this library's rule (Algorithm 4), update all lanes at once
        self._joint_rule = (
            alike
            and isinstance(first, PrioritizedBackwardSampler)
            and (first.backward_steps > 1 or first.squared_td_error)  # else TorchRL's update
            and all(s.squared_td_error == first.squared_td_error for s in self.samplers)
        )

    @property
    def lanes(self) -> int:
        return len(self.samplers)

    @property
    def _recorders(self) -> list[Sampler]:
        """The lane samplers whose write records (newest slot, time order) are checked."""
        return self.samplers

    @property
    def prioritized(self) -> bool:
        return all(isinstance(s, PrioritizedSampler) for s in self.samplers)

    @property
    def beta(self) -> float:
        return self.samplers[0].beta

    @beta.setter
    def beta(self, value: float) -> None:  # TorchRL's schedulers set rb.sampler.beta
        for sampler in self.samplers:
            sampler.beta = value

    def _check_storage(self, storage: Storage):
        """The storage's TensorDict, refusing a storage that is not ``[time, lanes]`` data of as
        many lanes as this sampler has samplers."""
        data = _compat.storage_data(storage)
        if storage.ndim != 2 or not is_tensor_collection(data) or data.batch_size[1] != self.lanes:
            raise ValueError(
                f"{type(self).__name__} reads an ndim=2 TensorStorage of [time, {self.lanes}] "
                f"TensorDicts (one column per lane sampler); got ndim={storage.ndim}"
                + (
                    f" with batch size {tuple(data.batch_size)}."
                    if is_tensor_collection(data)
                    else "."
                )
            )
        return data

    def _lane_views(self, storage: Storage) -> list[TensorStorage]:
        """Each lane's column as a storage of its own (views: nothing is copied)."""
        data = self._check_storage(storage)
        if self._viewed is not data:  # first use, or a buffer loaded into new memory
            self._views = []
            for lane, generator in enumerate(self.generators):
                view = TensorStorage(data[:, lane], device="auto")
                _compat.set_rng(view, generator)  # RandomSampler draws with the storage's generator
                self._views.append(view)
            self._viewed = data
        length = _compat.storage_time_len(storage)  # a view counts its length itself
        for view in self._views:
            _compat.set_storage_len(view, length)
        return self._views

    def _per_lane(self, index) -> Iterator[tuple[Sampler, torch.Tensor]]:
        time, lane = _positions(index, 2)
        for i, sampler in enumerate(self.samplers):
            yield sampler, time[lane == i]

    def sample(
        self, storage: Storage, batch_size: int
    ) -> tuple[tuple[torch.Tensor, torch.Tensor], dict]:
        _check_batch_size(type(self).__name__, batch_size)
        if batch_size % self.lanes:
            raise ValueError(
                f"batch_size ({batch_size}) must be a multiple of the lanes ({self.lanes})."
            )
        rows = batch_size // self.lanes
        views = self._lane_views(storage)
        if self._chains:
            return self._sample_chains(storage, views, rows)
        times, infos = [], []
        for sampler, view in zip(self.samplers, views):
            index, info = sampler.sample(view, rows)
            times.append(_positions(index, 1)[0])
            infos.append(info)
        lane = torch.arange(self.lanes).repeat_interleave(rows)
        info = {key: torch.cat([i[key] for i in infos]) for key in infos[0]}
        return (torch.cat(times), lane), info

    def _joint_trajectories(self, storage: Storage, action_key) -> _Trajectories:
        """All lanes' trajectories at once, over the whole storage, every lane's writes checked
        (the lanes' samplers are alike, so the first one's columns serve them all)."""
        first = self.samplers[0]
        joint = _Trajectories(storage, first._columns(storage, action_key), newest=first._newest)
        for sampler in self._recorders:
            sampler._check_writes(joint)
        return joint

    def _sample_chains(self, storage: Storage, views: list[TensorStorage], rows: int):
        """Every lane's chain walked at once over the whole storage (one pass, not one per lane);
        each lane's base draws and restarts are its own sampler's, on its own column."""
        first = self.samplers[0]
        joint = self._joint_trajectories(storage, first.action_key)
        lanes = [
            (sampler, view, _LaneTrajectories(joint, lane))
            for lane, (sampler, view) in enumerate(zip(self.samplers, views))
        ]
        flat, info = _sample_chains(lanes, joint, first._rows_per_step(rows))
        if isinstance(first, PrioritizedBackwardSampler):
            own = flat.reshape(self.lanes, -1) // self.lanes  # each lane's rows in its own column
            info["priority_weight"] = torch.cat(
                [
                    sampler._weights(view, lane_rows)
                    for sampler, view, lane_rows in zip(self.samplers, views, own)
                ]
            )
        return joint.storage_index(flat), info

    def extend(self, index) -> None:
        for sampler, time in self._per_lane(index):
            sampler.extend(time)

    def add(self, index) -> None:
        self.extend(index)

    def mark_update(self, index, *, storage: Storage | None = None) -> None:
        views = self._lane_views(storage)
        for (sampler, time), view in zip(self._per_lane(index), views):
            sampler.mark_update(time, storage=view)

    def update_priority(self, index, priority, *, storage: Storage | None = None) -> None:
        time, lane = _positions(index, 2)
        priority = torch.as_tensor(priority).reshape(-1)
        if priority.numel() == 1:  # one priority for all, as TorchRL's samplers take it
            priority = priority.expand(time.shape)
        if priority.numel() != time.numel():
            raise ValueError(f"priority has {priority.numel()} values for {time.numel()} indices.")
        views = self._lane_views(storage)
        # each lane past its storage's initial priorities (it has recorded a write)
        if self._joint_rule and all(s._newest is not None for s in self.samplers):
            return self._update_chain_priorities(storage, time, lane, priority)
        for i, (sampler, view) in enumerate(zip(self.samplers, views)):
            mine = lane == i
            sampler.update_priority(time[mine], priority[mine], storage=view)

    def _update_chain_priorities(self, storage, time, lane, priority) -> None:
        """Every lane's update at once: the walks back over the whole storage in one pass (as
        :meth:`_sample_chains`), each lane's deltas and priorities set in its own sampler,
        in the order its rows came (as its own ``update_priority`` would set them)."""
        first = self.samplers[0]
        time, lane = time.to(first.device), lane.to(first.device)
        valid = (time >= 0) & (lane >= 0)  # MaxValueWriter marks skipped rows with -1
        delta = first._new_deltas(priority, valid)
        time, lane = time[valid], lane[valid]
        order = torch.argsort(lane, stable=True)  # lane by lane, each lane's rows in order
        counts = torch.bincount(lane, minlength=self.lanes).tolist()
        rows = time[order].split(counts)
        if first.backward_steps > 1:
            joint = self._joint_trajectories(storage, None)
            walk, ends = joint.walk(time * self.lanes + lane, back=first.backward_steps - 1)
            walks, ends = (walk[:, order] // self.lanes).split(counts, dim=-1), ends[:, order]
        else:
            walks, ends = [own[None] for own in rows], None
        for sampler, own, new in zip(self.samplers, rows, delta[order].split(counts)):
            sampler._store_deltas(own, new)  # all of them before any sum is formed
        deltas = torch.cat([s._delta[w] for s, w in zip(self.samplers, walks)], dim=-1)
        for sampler, own, total in zip(
            self.samplers, rows, _chain_sums(deltas, ends).split(counts)
        ):
            if own.numel():
                PrioritizedSampler.update_priority(sampler, own, total)

    def _empty(self) -> None:
        for sampler in self.samplers:
            sampler._empty()

    # The lanes' generators are the sampler's own (the buffer's, which TorchRL saves, is
    # not used): a checkpoint carries them, so a loaded buffer draws what the saved one would.
    def _generator_states(self) -> list[torch.Tensor | None]:
        return [None if g is None else g.get_state() for g in self.generators]

    def _set_generator_states(self, states: list[torch.Tensor | None]) -> None:
        for generator, state in zip(self.generators, states, strict=True):
            if generator is not None and state is not None:
                generator.set_state(state)

    def state_dict(self) -> dict[str, Any]:
        return {
            "lanes": [sampler.state_dict() for sampler in self.samplers],
            "generators": self._generator_states(),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if set(state_dict) != {"lanes", "generators"}:
            raise _state_of_another_type(type(self).__name__, state_dict, ("lanes", "generators"))
        for sampler, state in zip(self.samplers, state_dict["lanes"], strict=True):
            sampler.load_state_dict(state)
        self._set_generator_states(state_dict["generators"])

    def dumps(self, path) -> None:
        for lane, sampler in enumerate(self.samplers):
            (Path(path) / f"lane_{lane}").mkdir(parents=True, exist_ok=True)
            sampler.dumps(Path(path) / f"lane_{lane}")
        torch.save(self._generator_states(), Path(path) / "generators.pt")

    def loads(self, path) -> None:
        for lane, sampler in enumerate(self.samplers):
            sampler.loads(Path(path) / f"lane_{lane}")
        self._set_generator_states(torch.load(Path(path) / "generators.pt", weights_only=True))

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        state["_views"], state["_viewed"] = None, None  # views of this storage's memory
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        for sampler, generator in zip(self.samplers, self.generators):
            _compat.set_rng(sampler, generator)  # a pickled sampler drops it (TorchRL's rule)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(lanes={self.lanes}, sampler={self.samplers[0]!r})"
