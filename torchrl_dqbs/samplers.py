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
dimension 0; further dimensions (``ndim=2`` storages, filled with
``[lanes, time]`` data along ``dim_extend=1`` or ``[time, lanes]`` along
``dim_extend=0``) are independent lanes.

A chain handles a few hundred positions, so its cost is per-call overhead,
not arithmetic: positions are numpy arrays (a numpy call costs a fraction of
a torch one), the storage must live on the CPU, and its columns are read
through views, never copied.
"""
from __future__ import annotations

import functools
import itertools
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import is_tensor_collection
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers.sample_units import Sequence
from torchrl.data.replay_buffers.samplers import PrioritizedSampler, Sampler
from torchrl.data.replay_buffers.storages import Storage, TensorStorage

__all__ = ["BackwardSampler", "LaneSampler", "PrioritizedBackwardSampler"]

# Rounds of fresh draws for restart anchors before falling back to an exact draw
# over all transitions that have a predecessor (an O(N) pass, only reached
# when such transitions are rare).
_RESTART_ROUNDS = 16


def _normalize_key(key: NestedKey | None) -> NestedKey | None:
    # Hydra/omegaconf hands nested keys over as lists.
    if key is None or isinstance(key, str):
        return key
    return tuple(key)


@functools.lru_cache(maxsize=64)
def _offsets(back: int, lanes: int) -> np.ndarray:
    """Flat offsets of the ring slots ``0..back`` steps back, as a column."""
    offsets = (np.arange(back + 1) * lanes)[:, None]
    offsets.flags.writeable = False  # shared by every call
    return offsets


@functools.lru_cache(maxsize=64)
def _step_numbers(lanes: int, steps: int, rows: int) -> np.ndarray:
    # Copied into each sample: a user may modify a sample in place.
    numbers = np.tile(np.arange(steps).repeat(rows), lanes)
    numbers.flags.writeable = False
    return numbers


def _per_position(column: torch.Tensor, ndim: int) -> torch.Tensor:
    """A view of ``column`` with one row per flat position: ``[positions, *features]``."""
    if not column.is_cpu:
        raise NotImplementedError(
            "backward sampling reads the storage with numpy: keep the replay "
            f"buffer's storage on the CPU (got a column on {column.device})."
        )
    if type(column) is not torch.Tensor:
        # e.g. a MemoryMappedTensor: the same memory, without its per-op overhead.
        column = column.as_subclass(torch.Tensor)
    # ``view``, not ``reshape``: a column is never copied (it may be huge).
    return column if ndim == 1 else column.view(-1, *column.shape[ndim:])


def _first_element(column: torch.Tensor) -> np.ndarray:
    """A 1-D numpy view of the first feature of each position (flags, trajectory ids)."""
    column = column.numpy()
    while column.ndim > 1:
        column = column[..., 0]
    return column


class _Trajectories:
    """Episode adjacency of the transitions in a storage, at one instant.

    Positions are flat numpy indices, ``time * lanes + lane`` (row-major, as
    TorchRL's priority trees number them), so the ring slot before a position
    is ``lanes`` positions earlier, modulo the written size. Holds views of
    the storage's columns (no copies); every query costs O(positions asked),
    whatever the storage size.
    """

    def __init__(
        self,
        storage: Storage,
        end_key: NestedKey | None,
        traj_key: NestedKey | None,
        action_key: NestedKey | None = None,
        newest: int | None = None,
    ):
        if len(storage) == 0:  # first: a lazy storage allocates nothing before its first write
            raise RuntimeError(
                "Cannot sample from an empty storage: extend the buffer first."
            )
        if not isinstance(storage, TensorStorage) or not is_tensor_collection(
            getattr(storage, "_storage", None)
        ):
            raise TypeError(
                "backward sampling needs a TensorStorage holding a TensorDict "
                "(LazyTensorStorage or LazyMemmapStorage filled with TensorDicts) "
                f"to read episode boundaries; got {type(storage).__name__}."
            )
        # storage.shape and storage._is_full each call len(storage), which goes
        # through torch.compile's disable wrapper (several us): read the length
        # once, and derive them as TorchRL does.
        length = storage._len
        data = storage._storage
        self.ndim = storage.ndim
        lanes = data.batch_size[1 : self.ndim]
        self.lanes = math.prod(lanes)
        written = -(-length // self.lanes)  # time slots
        self.shape = (written, *lanes)  # the written part
        self.size = written * self.lanes  # flat positions wrap modulo this
        full = length == storage.max_size
        if newest is None:
            if full and storage._last_cursor_index is None:
                raise RuntimeError(
                    "cannot locate the write seam of this full storage: it was loaded "
                    "without the sampler's state. Load the whole buffer (rb.loads / "
                    "rb.load_state_dict) so the sampler knows the newest slot."
                )
            newest = Sequence._newest_index(storage, written)
        oldest = (newest + 1) % written if full else 0
        # The time slot that nothing follows: the ring slot after it is the oldest.
        self.last = (oldest - 1) % written

        def column(key):
            value = None if key is None else data.get(key, None)
            return None if value is None else _per_position(value, self.ndim)

        end, traj = column(end_key), column(traj_key)
        self.end = None if end is None else _first_element(end)
        self.traj = None if traj is None else _first_element(traj)
        self.action = column(action_key)
        if action_key is not None and self.action is None:
            raise KeyError(
                f"backward sampling reads the successor's action from key "
                f"{action_key!r}, which the storage does not hold; set action_key "
                "to the key your data stores actions under."
            )

    def walk(self, pos: np.ndarray, back: int) -> tuple[np.ndarray, np.ndarray]:
        """The ring positions from ``pos`` back ``back`` slots, and where they end.

        For flat positions ``pos`` of shape ``[..., n]``, returns ``walk``,
        ``[..., back + 1, n]``, whose row ``r`` lies ``r`` slots before
        ``pos``, and ``ends``, the same shape: true where the slot after a
        position does not hold its successor (the position is the newest slot,
        ended an episode, or the next slot holds another trajectory). So for
        ``r >= 1``, ``ends[r]`` tells where ``walk[r]`` is *not* the
        predecessor of ``walk[r - 1]``.
        """
        walk = (pos[..., None, :] - _offsets(back, self.lanes)) % self.size
        time = walk if self.lanes == 1 else walk // self.lanes
        ends = time == self.last  # the write seam
        if self.end is not None:
            np.logical_or(ends, self.end[walk], out=ends)
        if self.traj is not None:
            ids = self.traj[walk]
            ends[..., 1:, :] |= ids[..., 1:, :] != ids[..., :-1, :]
            ends[..., 0, :] |= ids[..., 0, :] != self.traj[(pos + self.lanes) % self.size]
        return walk, ends

    def action_at(self, flat: np.ndarray) -> torch.Tensor:
        """The actions stored at flat positions, as a new tensor."""
        try:
            # At a few hundred rows, numpy's gather costs half of torch's. ``take`` first
            # copies a strided array whole (a lane's column): index that one instead.
            column = self.action.numpy()
            return torch.from_numpy(column.take(flat, axis=0) if column.flags.c_contiguous
                                    else column[flat])
        except TypeError:  # a dtype numpy lacks, e.g. bfloat16
            return self.action.index_select(0, torch.from_numpy(flat))

    def flat(self, pos: tuple[torch.Tensor, ...]) -> np.ndarray:
        """Flat positions of coordinate tuples."""
        coordinates = [torch.as_tensor(c).numpy() for c in pos]
        return coordinates[0] if self.ndim == 1 else np.ravel_multi_index(coordinates, self.shape)

    def coordinates(self, flat: np.ndarray) -> tuple[torch.Tensor, ...]:
        if self.ndim == 1:
            return (torch.from_numpy(flat),)
        return tuple(map(torch.from_numpy, np.unravel_index(flat, self.shape)))

    def storage_index(self, flat: np.ndarray):
        """The index ``storage.get`` takes: flat for 1-D storages, coordinates else."""
        return torch.from_numpy(flat) if self.ndim == 1 else self.coordinates(flat)


class _LaneTrajectories:
    """One lane of a ``[time, lanes]`` :class:`_Trajectories`, as the lane's own storage would see it.

    Position ``p`` is the lane's time slot, ``joint``'s position ``p * lanes + lane``. It answers
    what a base rule and a restart ask (``size``, ``lanes``, ``flat``, ``walk``) through ``joint``,
    without reading the storage again.
    """

    def __init__(self, joint: _Trajectories, lane: int):
        self.joint, self.lane = joint, lane
        self.size, self.lanes = joint.size // joint.lanes, 1

    @staticmethod
    def flat(pos: tuple[torch.Tensor, ...]) -> np.ndarray:
        return torch.as_tensor(pos[0]).numpy()

    def walk(self, pos: np.ndarray, back: int) -> tuple[np.ndarray, np.ndarray]:
        walk, ends = self.joint.walk(pos * self.joint.lanes + self.lane, back)
        return walk // self.joint.lanes, ends


def _positions(index: Any, ndim: int) -> tuple[torch.Tensor, ...]:
    """Any TorchRL index form (int, flat tensor, tuple, [n, ndim]) -> coordinate tuple."""
    if isinstance(index, tuple):
        return tuple(torch.as_tensor(i, dtype=torch.long).reshape(-1) for i in index)
    index = torch.as_tensor(index, dtype=torch.long)
    if ndim > 1 and index.ndim >= 2 and index.shape[-1] == ndim:
        return tuple(index.reshape(-1, ndim).unbind(-1))
    return (index.reshape(-1),)


def _lengths(ends: np.ndarray) -> dict[int, int]:
    """The walks that break, with how many steps each lasts.

    ``ends`` is :meth:`_Trajectories.walk`'s, ``[blocks, steps, n]``: walk
    ``c`` of block ``i`` is numbered ``i * n + c``. Walks that never break
    are left out.
    """
    steps, n = ends.shape[-2:]
    lengths = {}
    # Row-major order, so each walk's first break comes first. Row 0 would
    # only say that a walk's start has no successor.
    for flat in ends.ravel().nonzero()[0].tolist():
        block, step = divmod(flat, steps * n)
        step, column = divmod(step, n)
        if step:
            lengths.setdefault(block * n + column, step)
    return lengths


def _sample_chains(
    lanes: list[tuple[Any, Storage, _Trajectories]], joint: _Trajectories, b: int
) -> tuple[np.ndarray, dict[str, Any]]:
    """One chain of ``b`` rows a step for each lane, walked at once over ``joint``.

    ``lanes`` holds ``(sampler, storage, trajectories)`` per lane: its sampler's base rule,
    generator and restarts act on its own storage and trajectories, whose position ``p`` is
    ``joint``'s position ``p * len(lanes) + lane`` (one lane: ``joint`` itself). Returns the
    rows' positions in ``joint``, lane-major and step-major within a lane, and their info.
    """
    sampler = lanes[0][0]
    k, n = sampler.backward_steps, len(lanes)
    # One draw by the base rule gives step 0 of the b chains and, when there are backward
    # steps, b spare anchors for the chains that break (about one per episode length).
    blocks = 1 if k == 1 else 2
    start = [s._draw_base(storage, trajectories, blocks * b) for s, storage, trajectories in lanes]
    start = start[0][None] if n == 1 else np.stack(start)
    anchors = start if n == 1 else start * n + np.arange(n)[:, None]
    walk, ends = joint.walk(anchors.reshape(n * blocks, b), back=k - 1)
    # walk[lane * blocks] holds step j of the lane's chains in row j; the rest, its spares' walks.
    walk, ends = walk.reshape(n, blocks, k, b), ends.reshape(n, blocks, k, b)
    rows = walk[:, 0].reshape(n, k * b)
    restart = np.zeros((n, k * b), dtype=bool)
    per_lane = [{} for _ in lanes]  # lane -> {its walk number: length}, as _lengths numbers them
    for walk_number, length in _lengths(ends.reshape(n * blocks, k, b)).items():
        i, own = divmod(walk_number, blocks * b)
        per_lane[i][own] = length
    for i, ((s, storage, trajectories), own) in enumerate(zip(lanes, per_lane)):
        broken_chains = [chain for chain in own if chain < b]
        if broken_chains:  # restarts are the lane's own, in its own positions
            own_rows = (rows[i] - i) // n
            s._restart(storage, trajectories, start[i], own, broken_chains, own_rows, restart[i])
            rows[i] = own_rows * n + i
    # Step 0's successors are only read, never trained on by a backward step.
    successor_valid = np.ones((n, k * b), dtype=bool)
    np.logical_not(ends[:, 0, 0], out=successor_valid[:, :b])
    # One slot later where the successor is valid; where step 0 has none,
    # its next action repeats its own.
    rows, successor_valid = rows.reshape(-1), successor_valid.reshape(-1)
    following = (rows + successor_valid * joint.lanes) % joint.size
    info = {
        "backward_step": torch.from_numpy(_step_numbers(n, k, b).copy()),
        ("next", sampler.action_key): joint.action_at(following),
        "successor_valid": torch.from_numpy(successor_valid),
        "chain_restart": torch.from_numpy(restart.reshape(-1)),
    }
    return rows, info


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
    def _draw_base(
        self, storage: Storage, trajectories: _Trajectories, n: int
    ) -> np.ndarray:
        """``n`` flat positions drawn by the base rule."""
        raise NotImplementedError

    def _draw_exact(
        self, trajectories: _Trajectories, candidates: np.ndarray, n: int
    ) -> np.ndarray:
        """Indices into the flat positions ``candidates`` of ``n`` draws by the base rule."""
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

    def _sample_chain(
        self, storage: Storage, batch_size: int
    ) -> tuple[np.ndarray, dict[str, Any], _Trajectories]:
        """Flat positions of one chain, step-major, and its per-row info."""
        trajectories = self._trajectories(storage, self.action_key)
        rows, info = _sample_chains([(self, storage, trajectories)], trajectories,
                                    self._rows_per_step(batch_size))
        return rows, info, trajectories

    def _restart(
        self,
        storage: Storage,
        trajectories: _Trajectories,
        start: np.ndarray,
        lengths: dict[int, int],
        broken_chains: list[int],
        rows: np.ndarray,
        restart: np.ndarray,
    ) -> None:
        """Restarts the chains that break (in place in ``rows`` and ``restart``).

        A chain whose walk breaks at step ``s`` takes the next spare anchor that
        has a predecessor: step ``s`` becomes that predecessor and the chain goes
        on down the anchor's walk, restarting again where that one breaks.
        Breaks are rare, so this is plain Python on a few numbers.
        """
        k, lanes, size = self.backward_steps, trajectories.lanes, trajectories.size
        b = rows.size // k
        spares = self._spares(storage, trajectories, start, lengths, first=b)
        for chain in broken_chains:
            step = lengths[chain]
            while step < k:
                anchor, length = next(spares)
                restart[step * b + chain] = True
                # The anchor's steps 1.. (its predecessors) become steps step..
                for back in range(1, min(length, k - step + 1)):
                    rows[(step + back - 1) * b + chain] = (anchor - back * lanes) % size
                step += length - 1

    def _spares(
        self,
        storage: Storage,
        trajectories: _Trajectories,
        anchors: np.ndarray,
        lengths: dict[int, int],
        first: int,
    ) -> Iterator[tuple[int, int]]:
        """Fresh base-rule anchors that have a predecessor, with their walks' lengths.

        First ``anchors[first:]`` (their walks' ``lengths`` as
        :func:`_lengths` gives them), then fresh draws of ``first`` anchors at
        a time; after ``_RESTART_ROUNDS`` of those, exact draws among the
        transitions that have a predecessor.
        """
        k, n = self.backward_steps, first
        for round in itertools.count(1):
            for column in range(first, len(anchors)):
                length = lengths.get(column, k)
                if length > 1:
                    yield int(anchors[column]), length
            if round <= _RESTART_ROUNDS:
                fresh = self._draw_base(storage, trajectories, n)
            else:
                fresh = self._draw_with_predecessor(trajectories, n)
            _, ends = trajectories.walk(fresh.reshape(1, n), back=k - 1)
            anchors, lengths, first = fresh, _lengths(ends), 0

    def _draw_with_predecessor(self, trajectories: _Trajectories, n: int) -> np.ndarray:
        """``n`` base-rule draws among the transitions that have a predecessor (O(N))."""
        every = np.arange(trajectories.size)
        _, ends = trajectories.walk(every, back=1)
        candidates = every[~ends[1]]
        if not candidates.size:
            raise ValueError(
                "no stored transition has a predecessor in its episode, so no backward "
                "step can be sampled: every stored episode has length 1, or end_key "
                f"({self.end_key!r}) / traj_key ({self.traj_key!r}) mark every "
                "transition as a boundary. Store longer episodes or use backward_steps=1."
            )
        return candidates[self._draw_exact(trajectories, candidates, n)]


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

    def _draw_base(self, storage, trajectories, n):
        # Uniform over every written position, lanes included.
        return torch.randint(trajectories.size, (n,), generator=self._rng).numpy()

    def _draw_exact(self, trajectories, candidates, n):
        return torch.randint(candidates.size, (n,), generator=self._rng).numpy()

    def sample(self, storage: Storage, batch_size: int) -> tuple[Any, dict]:
        rows, info, trajectories = self._sample_chain(storage, batch_size)
        return trajectories.storage_index(rows), info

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
    def _draw_base(self, storage, trajectories, n):
        index, _ = PrioritizedSampler.sample(self, storage, n)
        return trajectories.flat(index if isinstance(index, tuple) else (index,))

    def _draw_exact(self, trajectories, candidates, n):
        weight = torch.as_tensor(self._sum_tree[candidates], dtype=torch.float64)
        return torch.multinomial(weight, n, replacement=True, generator=self._rng).numpy()

    def sample(self, storage: Storage, batch_size: int) -> tuple[Any, dict]:
        rows, info, trajectories = self._sample_chain(storage, batch_size)
        info["priority_weight"] = self._weights(storage, rows)
        return trajectories.storage_index(rows), info

    def _weights(self, storage: Storage, rows: np.ndarray) -> torch.Tensor:
        """Importance weights of flat positions: ``(p_i / p_min) ** -beta``."""
        p_min = self._min_tree.query(0, len(storage))
        priority = torch.as_tensor(self._sum_tree[rows])
        return torch.pow(priority / p_min, -self._beta)

    # -- priorities (Algorithm 4) -------------------------------------------
    def _flat_valid(self, index, storage: Storage | None) -> tuple[np.ndarray, np.ndarray]:
        """Flat positions of the valid indices, and which indices are valid (numpy: a few
        rows per call, where a torch op costs several times a numpy one)."""
        coordinates = [p.numpy() for p in _positions(index, 1 if storage is None else storage.ndim)]
        valid = coordinates[0] >= 0  # MaxValueWriter marks skipped rows with -1
        for c in coordinates[1:]:
            valid &= c >= 0
        coordinates = [c[valid] for c in coordinates]
        if len(coordinates) == 1:
            return coordinates[0], valid
        # the numbering of TorchRL's priority trees and of _Trajectories.flat
        return np.ravel_multi_index(coordinates, tuple(storage.shape)), valid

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
        flat, valid = self._flat_valid(index, storage)
        priority = torch.as_tensor(priority, dtype=torch.float64).detach().cpu().numpy().reshape(-1)
        if priority.size == 1:
            priority = np.broadcast_to(priority, valid.shape)
        if priority.size != valid.size:
            raise ValueError(
                f"priority has {priority.size} values for {valid.size} indices."
            )
        priority = priority[valid]
        if not flat.size:
            return
        if not np.isfinite(priority).all():
            raise ValueError(
                "non-finite priority (NaN or inf TD error): the value estimates diverged."
            )
        delta = np.sqrt(np.maximum(priority, 0.0)) if self.squared_td_error else np.abs(priority)
        stored = self._delta.numpy()
        stored[flat] = delta
        trajectories = self._trajectories(storage)
        walk, ends = trajectories.walk(flat, back=self.backward_steps - 1)
        # Predecessors count until the walk back first leaves the episode.
        inside = ~np.logical_or.accumulate(ends[1:], axis=0)
        deltas = stored[walk]
        total = deltas[0] + np.where(inside, deltas[1:], 0.0).sum(0)
        PrioritizedSampler.update_priority(
            self, torch.from_numpy(flat), torch.from_numpy(total).float()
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

    def mark_update(self, index, *, storage: Storage | None = None) -> None:
        # Newly written transitions: no known delta yet, maximum priority.
        flat, _ = self._flat_valid(index, storage)
        self._delta.numpy()[flat] = 0.0
        PrioritizedSampler.update_priority(self, torch.from_numpy(flat), self.default_priority)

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
    checkpoints are routed to each lane's sampler the same way.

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
        ...     sampler=LaneSampler([BackwardSampler(2), BackwardSampler(2)],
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
        self.generators = list(generators) if generators is not None else [None] * len(self.samplers)
        if len(self.generators) != len(self.samplers):
            raise ValueError(f"{len(self.generators)} generators for {len(self.samplers)} lanes.")
        for sampler, generator in zip(self.samplers, self.generators):
            sampler._rng = generator
        self._views, self._viewed = None, None
        # chain samplers alike (one class, steps and keys) walk all lanes at once
        first = self.samplers[0]
        self._chains = isinstance(first, _ChainSampling) and all(
            type(s) is type(first) and (s.backward_steps, s.end_key, s.traj_key, s.action_key)
            == (first.backward_steps, first.end_key, first.traj_key, first.action_key)
            for s in self.samplers)

    @property
    def lanes(self) -> int:
        return len(self.samplers)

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

    def _lane_views(self, storage: Storage) -> list[TensorStorage]:
        """Each lane's column as a storage of its own (views: nothing is copied)."""
        data = getattr(storage, "_storage", None)
        if storage.ndim != 2 or not is_tensor_collection(data) or data.batch_size[1] != self.lanes:
            raise ValueError(
                f"LaneSampler reads an ndim=2 TensorStorage of [time, {self.lanes}] "
                f"TensorDicts (one column per lane); got ndim={storage.ndim}"
                + (f" with batch size {tuple(data.batch_size)}." if is_tensor_collection(data) else ".")
            )
        if self._viewed is not data:  # first use, or a buffer loaded into new memory
            self._views = []
            for lane, generator in enumerate(self.generators):
                view = TensorStorage(data[:, lane], device="auto")
                view._rng = generator  # RandomSampler draws with the storage's generator
                self._views.append(view)
            self._viewed = data
        length = storage._len_along_dim0
        for view in self._views:
            view._len = length
        return self._views

    def _per_lane(self, index) -> Iterator[tuple[Sampler, torch.Tensor]]:
        time, lane = _positions(index, 2)
        for i, sampler in enumerate(self.samplers):
            yield sampler, time[lane == i]

    def sample(self, storage: Storage, batch_size: int) -> tuple[tuple[torch.Tensor, torch.Tensor], dict]:
        if batch_size % self.lanes:
            raise ValueError(f"batch_size ({batch_size}) must be a multiple of the lanes ({self.lanes}).")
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

    def _sample_chains(self, storage: Storage, views: list[TensorStorage], rows: int):
        """Every lane's chain walked at once over the whole storage (one pass, not one per lane);
        each lane's base draws and restarts are its own sampler's, on its own column."""
        first = self.samplers[0]
        joint = _Trajectories(storage, first.end_key, first.traj_key, first.action_key, newest=first._newest)
        lanes = [(sampler, view, _LaneTrajectories(joint, lane))
                 for lane, (sampler, view) in enumerate(zip(self.samplers, views))]
        flat, info = _sample_chains(lanes, joint, first._rows_per_step(rows))
        if isinstance(first, PrioritizedBackwardSampler):
            own = flat.reshape(self.lanes, -1) // self.lanes  # each lane's rows in its own column
            info["priority_weight"] = torch.cat([
                sampler._weights(view, lane_rows) for sampler, view, lane_rows in zip(self.samplers, views, own)])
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
        for i, (sampler, view) in enumerate(zip(self.samplers, self._lane_views(storage))):
            mine = lane == i
            sampler.update_priority(time[mine], priority[mine], storage=view)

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
        return {"lanes": [sampler.state_dict() for sampler in self.samplers],
                "generators": self._generator_states()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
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
        self._set_generator_states(torch.load(Path(path) / "generators.pt"))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(lanes={self.lanes}, sampler={self.samplers[0]!r})"
