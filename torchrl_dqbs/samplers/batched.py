"""BatchedLaneSampler: uniform draws and backward chains of every lane of an ``ndim=2`` storage at once.

Library module: imports torch, tensordict, torchrl and numpy only.
"""

from __future__ import annotations

import torch
from torchrl.data.replay_buffers.samplers import RandomSampler, Sampler
from torchrl.data.replay_buffers.storages import Storage

from torchrl_dqbs.samplers._chains import _RESTART_ROUNDS, _step_numbers, _Trajectories
from torchrl_dqbs.samplers.backward import BackwardSampler
from torchrl_dqbs.samplers.lanes import LaneSampler

__all__ = ["BatchedLaneSampler"]


class BatchedLaneSampler(LaneSampler):
    """Samples every lane of an ``ndim=2`` storage uniformly, all lanes in one draw from one generator.

    The storage holds ``[time, lanes]`` data, one lane per independent run, as for
    :class:`LaneSampler`. A sample of ``batch_size`` rows holds ``batch_size // lanes`` rows of
    each lane, lane-major, drawn from the lane's own column only. Where :class:`LaneSampler`
    draws each lane with its own sampler and generator (so that a lane reads the rows its own
    buffer would, bit for bit), this sampler draws all lanes with one ``torch.randint`` from
    one generator, and walks and restarts the chains of all lanes at once: each lane's rows
    have the distribution its own sampler's would have, not the same values.

    - Lanes of TorchRL's :class:`~torchrl.data.RandomSampler` (or ``BackwardSampler(backward_steps=1)``): rows
      uniform over each lane's written slots, with replacement.
    - Lanes of :class:`BackwardSampler` (``backward_steps > 1``): one chain per lane. Step 0 is
      uniform over the lane's slots; row ``c`` of step ``j >= 1`` is the predecessor, in its own
      episode, of row ``c`` of step ``j - 1``. A chain that meets a transition without a
      predecessor restarts at a fresh anchor drawn uniformly among the lane's transitions that
      have one, and its row is that anchor's predecessor (flagged in ``"chain_restart"``), as
      :class:`BackwardSampler` restarts; the chains' per-row keys are :class:`BackwardSampler`'s.

    Prioritized samplers are not batched here: draw them with :class:`LaneSampler`.
    Writes, checkpoints (the generator's state included) and the lanes' samplers' own state
    are :class:`LaneSampler`'s.

    Args:
        samplers (list of Sampler): one per lane, all ``RandomSampler`` or all
            :class:`BackwardSampler` of the same settings; they record each lane's writes.
        generator (torch.Generator, optional): the generator of every lane's draws. Defaults
            to the global RNG.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_dqbs import BackwardSampler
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
    """

    def __init__(self, samplers: list[Sampler], generator: torch.Generator | None = None):
        samplers = list(samplers)
        uniform = all(type(s) is RandomSampler for s in samplers)
        chains = all(type(s) is BackwardSampler for s in samplers)
        if not samplers or not (uniform or chains):
            raise ValueError(
                "BatchedLaneSampler batches uniform lanes: pass one RandomSampler or "
                "BackwardSampler per lane (prioritized lanes: LaneSampler), got "
                f"{sorted({type(s).__name__ for s in samplers})}."
            )
        super().__init__(samplers)
        if chains and not self._chains and samplers[0].backward_steps > 1:
            raise ValueError("BatchedLaneSampler needs lane samplers of the same settings.")
        self.generator = generator

    def _randint(self, high: int, shape: tuple[int, ...], device: torch.device) -> torch.Tensor:
        # on the generator's device (the global CPU one without a generator), moved to the data
        device_of_draws = self.generator.device if self.generator is not None else None
        drawn = torch.randint(high, shape, generator=self.generator, device=device_of_draws)
        return drawn.to(device)

    def sample(
        self, storage: Storage, batch_size: int
    ) -> tuple[tuple[torch.Tensor, torch.Tensor], dict]:
        if batch_size % self.lanes:
            raise ValueError(
                f"batch_size ({batch_size}) must be a multiple of the lanes ({self.lanes})."
            )
        rows = batch_size // self.lanes
        if self._chains:
            first = self.samplers[0]
            joint = self._joint_trajectories(storage, first.action_key)
            flat, info = self._batched_chains(joint, first._rows_per_step(rows))
            return joint.storage_index(flat), info
        if len(storage) == 0:
            raise RuntimeError("Cannot sample from an empty storage: extend the buffer first.")
        # Private: the joint storage's time length without len()'s overhead (as LaneSampler)
        time = self._randint(storage._len_along_dim0, (self.lanes * rows,), torch.device("cpu"))
        return (time, torch.arange(self.lanes).repeat_interleave(rows)), {}

    def _batched_chains(self, joint: _Trajectories, b: int) -> tuple[torch.Tensor, dict]:
        """One chain of ``b`` rows a step per lane: flat positions of ``joint``, lane-major and
        step-major within a lane, and the chains' info (as ``_sample_chains`` returns them)."""
        sampler = self.samplers[0]
        n, k, device = joint.lanes, sampler.backward_steps, joint.device
        slots = joint.size // n  # each lane's written time slots
        lane = torch.arange(n, device=device)
        start = self._randint(slots, (n, b), device) * n + lane[:, None]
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
                anchor = self._randint(slots, (len(lanes),), device) * n + lanes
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
        """One flat position per entry of ``lanes``, uniform among that lane's transitions that
        have a predecessor (an O(storage) pass)."""
        every = torch.arange(joint.size, device=joint.device)
        _, ends = joint.walk(every, back=1)
        candidates = (~ends[1]).reshape(-1, joint.lanes).T.float()  # [lanes, time slots]
        if not candidates[lanes].sum(-1).all():
            raise ValueError(
                "a lane holds no transition with a predecessor in its episode, so no backward "
                "step can be sampled: store longer episodes or use backward_steps=1."
            )
        time = torch.multinomial(candidates[lanes], 1, generator=self.generator).squeeze(-1)
        return time * joint.lanes + lanes

    # One generator for every lane: a checkpoint carries its state.
    def _generator_states(self) -> list[torch.Tensor | None]:
        return [None if self.generator is None else self.generator.get_state()]

    def _set_generator_states(self, states: list[torch.Tensor | None]) -> None:
        (state,) = states
        if self.generator is not None and state is not None:
            self.generator.set_state(state)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(lanes={self.lanes}, sampler={self.samplers[0]!r})"


def _first_break(ends: torch.Tensor) -> torch.Tensor:
    """For walks' ``ends`` ``[..., k, b]``: per walk the first step ``j >= 1`` where ``ends`` is
    true (where the walk stops being a chain of predecessors), ``k`` where there is none."""
    k = ends.shape[-2]
    later = ends[..., 1:, :]
    return torch.where(later.any(-2), later.int().argmax(-2) + 1, k)
