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

Positions are int64 tensors on the storage's device, so a storage may live on
any device: the index arithmetic runs where the data is, and a chain reads the
host once (the list of the walks that break, which the restarts need). On the
CPU it runs on numpy arrays that share the tensors' memory: at a chain's few
hundred positions a numpy operation costs a fraction of a torch one's dispatch,
and the integer arithmetic is the same. The storage's columns are read through
views, never copied.

Library module: imports torch, tensordict, torchrl and numpy only.
"""

from __future__ import annotations

import functools
import itertools
import math
import numbers
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import is_tensor_collection
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers.storages import Storage, TensorStorage

from torchrl_dqbs import _compat

# Rounds of fresh draws for restart anchors before falling back to an exact draw
# over all transitions that have a predecessor (an O(N) pass, only reached
# when such transitions are rare).
_RESTART_ROUNDS = 16


class _DefaultEndKey(tuple):
    """``("next", "done")`` as the samplers' default ``end_key``: an object of its own, so that an
    ``end_key`` passed beside ``end_keys``, even ``("next", "done")``, is told from it."""


DEFAULT_END_KEY = _DefaultEndKey(("next", "done"))
_CHAIN_FILE = "chain.pt"  # a dump's chain in progress (tensors: torch.save, not JSON)


def _last(key: NestedKey) -> str:
    return key if isinstance(key, str) else key[-1]


def _replace_last(key: NestedKey, name: str) -> NestedKey:
    return name if isinstance(key, str) else (*key[:-1], name)


def _few(values) -> str:
    values = [int(v) for v in values]
    return ", ".join(map(str, values[:6])) + (", ..." if len(values) > 6 else "")


def _check_batch_size(owner: str, batch_size: Any) -> None:
    """Refuses a batch size that is not a positive integer (``rb.sample(3.0)``)."""
    if isinstance(batch_size, bool) or not isinstance(batch_size, numbers.Integral):
        raise TypeError(f"{owner}.sample: batch_size must be an int >= 1, got {batch_size!r}.")
    if batch_size < 1:
        raise ValueError(f"{owner}.sample: batch_size must be an int >= 1, got {batch_size}.")


def _state_of_another_type(owner: str, state_dict: dict, reads: Iterable[str]) -> ValueError:
    """The error for a state_dict that another sampler type wrote (its keys are not ``owner``'s)."""
    return ValueError(
        f"{owner}.load_state_dict: the state is of another sampler type: it holds "
        f"{sorted(map(str, state_dict))}, where {owner} reads {sorted(reads)}."
    )


def _copy_chain(chain: dict[str, Any] | None) -> dict[str, Any] | None:
    """A chain in progress (stepwise: its storage index, info and next step), tensors cloned."""
    if chain is None:
        return None
    return {
        "index": [part.clone() for part in chain["index"]],
        "info": {key: value.clone() for key, value in chain["info"].items()},
        "step": int(chain["step"]),
    }


def _normalize_key(key: NestedKey | None) -> NestedKey | None:
    # Hydra/omegaconf hands nested keys over as lists.
    if key is None or isinstance(key, str):
        return key
    return tuple(key)


@functools.lru_cache(maxsize=64)
def _offsets(back: int, lanes: int, device: torch.device | None) -> torch.Tensor | np.ndarray:
    """Flat offsets of the ring slots ``0..back`` steps back, as a column (shared: read only);
    a numpy array for ``device=None``."""
    if device is None:
        return np.arange(back + 1)[:, None] * lanes
    return (torch.arange(back + 1, device=device) * lanes)[:, None]


def _host(values: torch.Tensor) -> np.ndarray | None:
    """A numpy array sharing ``values``' memory, or None where numpy cannot hold it (another
    device, a dtype numpy lacks)."""
    if values.device.type != "cpu":
        return None
    try:
        return values.numpy()
    except TypeError:
        return None


def _tensor(values: torch.Tensor | np.ndarray) -> torch.Tensor:
    """A tensor of host positions or flags (sharing their memory), tensors as they are."""
    return torch.from_numpy(values) if isinstance(values, np.ndarray) else values


def _flags(like: torch.Tensor | np.ndarray, shape: tuple[int, ...], value: bool):
    """A bool array of ``shape`` filled with ``value``, of ``like``'s kind (and device)."""
    if isinstance(like, np.ndarray):
        return np.full(shape, value)
    return torch.full(shape, value, dtype=torch.bool, device=like.device)


_HOST_BOOL = np.dtype(bool)  # one object: a dtype is compared by identity in walks


@functools.lru_cache(maxsize=64)
def _step_numbers(lanes: int, steps: int, rows: int, device: torch.device) -> torch.Tensor:
    # Cloned into each sample: a user may modify a sample in place.
    return torch.arange(steps, device=device).repeat_interleave(rows).repeat(lanes)


def _per_position(column: torch.Tensor, ndim: int) -> torch.Tensor:
    """A view of ``column`` with one row per flat position: ``[positions, *features]``."""
    if type(column) is not torch.Tensor:
        # e.g. a MemoryMappedTensor: the same memory, without its per-op overhead.
        column = column.as_subclass(torch.Tensor)
    # ``view``, not ``reshape``: a column is never copied (it may be huge).
    return column if ndim == 1 else column.view(-1, *column.shape[ndim:])


def _first_element(column: torch.Tensor) -> torch.Tensor:
    """A 1-D view of the first feature of each position (flags, trajectory ids)."""
    while column.ndim > 1:
        column = column[..., 0]
    return column


class _Columns:
    """Views of the columns a chain reads in one storage's TensorDict (built once per storage:
    reading them costs more than a chain's arithmetic)."""

    def __init__(
        self,
        data,
        ndim: int,
        end_key_groups: tuple[tuple[NestedKey, ...], ...],
        traj_key: NestedKey | None,
        action_key: NestedKey | None,
    ):
        def column(key):
            value = None if key is None else data.get(key, None)
            return None if value is None else _per_position(value, ndim)

        if "steps_to_next_obs" in data.keys():
            raise ValueError(
                "the storage holds n-step data (MultiStepTransform's 'steps_to_next_obs'): "
                "a row's ('next', ...) entries are n steps ahead, so the SARSA target of "
                "its predecessor would bootstrap on the wrong state. Store 1-step "
                "transitions for backward_steps > 1, or use backward_steps=1."
            )
        # The end flags of the first group the storage holds any of, OR-ed per query.
        self.ends = []
        for group in end_key_groups:
            self.ends = [_first_element(c) for c in map(column, group) if c is not None]
            if self.ends:
                break
        traj = column(traj_key)
        self.traj = None if traj is None else _first_element(traj)
        # No end signal at all: one trajectory, bounded by the write seam only.
        self.unbounded = not self.ends and self.traj is None
        self.action = column(action_key)
        if action_key is not None and self.action is None:
            raise KeyError(
                f"backward sampling reads the successor's action from key "
                f"{action_key!r}, which the storage does not hold; set action_key "
                "to the key your data stores actions under."
            )
        # Where positions live: the storage's device (the columns', for a device-less one).
        read = [*self.ends, self.traj, self.action]
        self.device = data.device or next(
            (c.device for c in read if c is not None), torch.device("cpu")
        )
        if self.device.type == "meta":
            raise ValueError(
                "backward sampling reads the storage's episode ends and actions, which a storage "
                "on device 'meta' does not hold (shapes, no data): store the data on a device "
                "that holds it, or use backward_steps=1."
            )
        # The end flags and trajectory ids as numpy views, where numpy can hold them all; the
        # actions too, where it can (a torch gather otherwise).
        host = [_host(c) for c in self.ends] + ([] if self.traj is None else [_host(self.traj)])
        self.host = None
        if all(view is not None for view in host):
            self.host = (host[: len(self.ends)], None if self.traj is None else host[-1])
        self.host_action = None if self.action is None else _host(self.action)


class _Trajectories:
    """Episode adjacency of the transitions in a storage, at one instant.

    Positions are flat indices, ``time * lanes + lane`` (row-major, as
    TorchRL's priority trees number them), so the ring slot before a position
    is ``lanes`` positions earlier, modulo the written size. Holds views of
    the storage's columns (no copies); every query costs O(positions asked),
    whatever the storage size.
    """

    @staticmethod
    def check_storage(storage: Storage) -> None:
        if len(storage) == 0:  # first: a lazy storage allocates nothing before its first write
            raise RuntimeError("Cannot sample from an empty storage: extend the buffer first.")
        if not isinstance(storage, TensorStorage) or not is_tensor_collection(
            _compat.storage_data(storage)
        ):
            raise TypeError(
                "backward sampling needs a TensorStorage holding a TensorDict "
                "(LazyTensorStorage or LazyMemmapStorage filled with TensorDicts) "
                f"to read episode boundaries; got {type(storage).__name__}."
            )

    def __init__(self, storage: Storage, columns: _Columns, newest: int | None = None):
        # The length is read once and the shape and fullness derived from it as TorchRL does
        # (storage.shape would read it twice more); the seam is found as TorchRL's Sequence
        # finds it.
        length = _compat.storage_len(storage)
        data = _compat.storage_data(storage)
        self.ndim = storage.ndim
        lanes = data.batch_size[1 : self.ndim]
        self.lanes = math.prod(lanes)
        written = -(-length // self.lanes)  # time slots
        self.shape = (written, *lanes)  # the written part
        self.size = written * self.lanes  # flat positions wrap modulo this
        self.full = full = length == storage.max_size
        if newest is None:
            if full and _compat.last_cursor(storage) is None:
                raise RuntimeError(
                    "cannot locate the write seam of this full storage: it was loaded "
                    "without the sampler's state. Load the whole buffer (rb.loads / "
                    "rb.load_state_dict) so the sampler knows the newest slot."
                )
            newest = _compat.newest_slot(storage, written)
        oldest = (newest + 1) % written if full else 0
        # The time slot that nothing follows: the ring slot after it is the oldest.
        self.last = (oldest - 1) % written

        self.ends, self.traj, self.action = columns.ends, columns.traj, columns.action
        self.unbounded, self.device = columns.unbounded, columns.device
        # Whether chains over it run their index arithmetic on numpy arrays (module docstring).
        self.host = columns.host is not None
        self._host_columns, self._host_action = columns.host, columns.host_action

    def walk(self, pos, back: int):
        """The ring positions from ``pos`` back ``back`` slots, and where they end.

        For flat positions ``pos`` of shape ``[..., n]``, returns ``walk``,
        ``[..., back + 1, n]``, whose row ``r`` lies ``r`` slots before
        ``pos``, and ``ends``, the same shape: true where the slot after a
        position does not hold its successor (the position is the newest slot,
        ended an episode, or the next slot holds another trajectory). So for
        ``r >= 1``, ``ends[r]`` tells where ``walk[r]`` is *not* the
        predecessor of ``walk[r - 1]``. Tensors in, tensors out; numpy arrays
        (``host`` trajectories) in, numpy arrays out.
        """
        if isinstance(pos, np.ndarray):
            end_columns, traj = self._host_columns
            offsets, flags = _offsets(back, self.lanes, None), _HOST_BOOL
        elif self.host and pos.device.type == "cpu":
            walk, ends = self.walk(pos.numpy(), back)
            return torch.from_numpy(walk), torch.from_numpy(ends)
        else:
            end_columns, traj = self.ends, self.traj
            offsets, flags = _offsets(back, self.lanes, pos.device), torch.bool
        walk = (pos[..., None, :] - offsets) % self.size
        time = walk if self.lanes == 1 else walk // self.lanes
        ends = time == self.last  # the write seam
        for end in end_columns:
            flag = end[walk]
            ends |= flag if flag.dtype is flags else flag != 0
        if traj is not None:
            ids = traj[walk]
            ends[..., 1:, :] |= ids[..., 1:, :] != ids[..., :-1, :]
            ends[..., 0, :] |= ids[..., 0, :] != traj[(pos + self.lanes) % self.size]
        return walk, ends

    def before(self, anchors: list[int], backs: list[int]) -> list[int]:
        """The positions ``backs`` steps before ``anchors`` (walks known not to break there)."""
        return [(a - back * self.lanes) % self.size for a, back in zip(anchors, backs)]

    def action_at(self, flat) -> torch.Tensor:
        """The actions stored at flat positions (a tensor, or a numpy array for ``host``
        trajectories), as a new tensor."""
        if isinstance(flat, np.ndarray):
            if self._host_action is not None:
                return torch.from_numpy(self._host_action[flat])
            flat = torch.from_numpy(flat)
        return self.action.index_select(0, flat)

    def flat(self, pos: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """Flat positions of coordinate tuples, on this storage's device."""
        return _ravel([torch.as_tensor(c, device=self.device) for c in pos], self.shape)

    def storage_index(self, flat: torch.Tensor):
        """The index ``storage.get`` takes: flat for 1-D storages, coordinates else."""
        return flat if self.ndim == 1 else torch.unravel_index(flat, self.shape)


def _ravel(coordinates: list[torch.Tensor], shape: tuple[int, ...]) -> torch.Tensor:
    """Row-major flat positions of coordinates (TorchRL's priority trees number them so)."""
    flat = coordinates[0]
    for c, size in zip(coordinates[1:], shape[1:]):
        flat = flat * size + c
    return flat


def _positions(index: Any, ndim: int) -> tuple[torch.Tensor, ...]:
    """Any TorchRL index form (int, flat tensor, tuple, [n, ndim]) -> coordinate tuple."""
    if isinstance(index, tuple):
        return tuple(torch.as_tensor(i, dtype=torch.long).reshape(-1) for i in index)
    index = torch.as_tensor(index, dtype=torch.long)
    if ndim > 1 and index.ndim >= 2 and index.shape[-1] == ndim:
        return tuple(index.reshape(-1, ndim).unbind(-1))
    return (index.reshape(-1),)


def _lengths(ends: torch.Tensor) -> dict[int, int]:
    """The walks that break, with how many steps each lasts.

    ``ends`` is :meth:`_Trajectories.walk`'s, ``[blocks, steps, n]``: walk
    ``c`` of block ``i`` is numbered ``i * n + c``. Walks that never break
    are left out.
    """
    steps, n = ends.shape[-2:]
    lengths = {}
    # Row-major order, so each walk's first break comes first. Row 0 would
    # only say that a walk's start has no successor.
    if isinstance(ends, np.ndarray):
        broken = np.flatnonzero(ends)
    else:
        broken = ends.reshape(-1).nonzero().squeeze(-1)
    for flat in broken.tolist():  # the chain's one host read
        block, step = divmod(flat, steps * n)
        step, column = divmod(step, n)
        if step:
            lengths.setdefault(block * n + column, step)
    return lengths


def _sample_chains(
    lanes: list[tuple[Any, Storage, _Trajectories]], joint: _Trajectories, b: int
) -> tuple[torch.Tensor, dict[str, Any]]:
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
    if joint.host:  # the index arithmetic on numpy views (module docstring)
        start = [drawn.numpy() for drawn in start]
    if n == 1:
        start = anchors = start[0][None]
    else:
        start = np.stack(start) if joint.host else torch.stack(start)
        lane = np.arange(n) if joint.host else torch.arange(n, device=start.device)
        anchors = start * n + lane[:, None]
    walk, ends = joint.walk(anchors.reshape(n * blocks, b), back=k - 1)
    # walk[lane * blocks] holds step j of the lane's chains in row j; the rest, its spares' walks.
    walk, ends = walk.reshape(n, blocks, k, b), ends.reshape(n, blocks, k, b)
    rows = walk[:, 0].reshape(n, k * b)
    restart = _flags(rows, (n, k * b), False)
    per_lane = [{} for _ in lanes]  # lane -> {its walk number: length}, as _lengths numbers them
    for walk_number, length in _lengths(ends.reshape(n * blocks, k, b)).items():
        i, own = divmod(walk_number, blocks * b)
        per_lane[i][own] = length
    for i, ((s, storage, trajectories), own) in enumerate(zip(lanes, per_lane)):
        broken_chains = [chain for chain in own if chain < b]
        if broken_chains and n == 1:
            s._restart(storage, trajectories, start[0], own, broken_chains, rows[0], restart[0])
        elif broken_chains:  # restarts are the lane's own, in its own positions
            own_rows = (rows[i] - i) // n
            s._restart(storage, trajectories, start[i], own, broken_chains, own_rows, restart[i])
            rows[i] = own_rows * n + i
    # Step 0's successors are only read, never trained on by a backward step.
    successor_valid = _flags(rows, (n, k * b), True)
    successor_valid[:, :b] = ~ends[:, 0, 0]
    # One slot later where the successor is valid; where step 0 has none,
    # its next action repeats its own.
    rows, successor_valid = rows.reshape(-1), successor_valid.reshape(-1)
    following = (rows + successor_valid * joint.lanes) % joint.size
    info = {("next", sampler.action_key): joint.action_at(following)}
    rows = _tensor(rows)
    if sampler.chain_keys:
        info["backward_step"] = _step_numbers(n, k, b, rows.device).clone()
        info["successor_valid"] = _tensor(successor_valid)
        info["chain_restart"] = _tensor(restart.reshape(-1))
    return rows, info


class _ChainSampling:
    """Walks chains backwards from base anchors; the base rule is the subclass's.

    With ``backward_steps=1`` there is no chain: a subclass samples, updates and writes exactly
    as its stock TorchRL sampler (``_stock_sample``), so that it is a drop-in for it.
    """

    def _init_chain(
        self,
        backward_steps: int,
        end_key: NestedKey | None,
        end_keys: Iterable[NestedKey] | None,
        traj_key: NestedKey | None,
        action_key: NestedKey,
        chain_keys: bool,
        stepwise: bool,
    ) -> None:
        if isinstance(backward_steps, bool) or not isinstance(backward_steps, int):
            raise TypeError(f"backward_steps must be an int >= 1, got {backward_steps!r}.")
        if backward_steps < 1:
            raise ValueError(
                f"backward_steps must be >= 1 (1 is plain DQN sampling), got {backward_steps}."
            )
        if end_keys is not None and end_key is not DEFAULT_END_KEY:
            raise ValueError("end_key and end_keys are exclusive: pass one of them.")
        self.backward_steps = backward_steps
        # Time index of the newest write. TorchRL storages forget their cursor
        # when loaded, so the sampler keeps (and saves) it to find the write seam.
        self._newest = None
        self.end_key = _normalize_key(end_key)
        self.end_keys = None if end_keys is None else tuple(map(_normalize_key, end_keys))
        self.traj_key = _normalize_key(traj_key)
        self.action_key = _normalize_key(action_key)
        self.chain_keys = chain_keys
        self.stepwise = stepwise
        self._forget_writes()
        self._warned_unbounded = False

    def _forget_writes(self) -> None:
        # Why the writes so far are not in time order (None while they are), and the newest
        # slots at which they wrapped to slot 0 (checked against the capacity when sampling).
        self._unordered, self._wrap_points = None, set()
        self._chain = None  # stepwise: the chain being handed out, and its next step (_copy_chain)
        self._columns_cache = {}  # action key -> (the storage's TensorDict, its _Columns)

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()  # TorchRL's: without the generator, which the buffer sets
        # The cached columns are views of this storage's memory; a copy's must be of the copy's
        # (it would otherwise read the original's end flags and miss its own writes).
        state["_columns_cache"] = {}
        return state

    @property
    def _chain_settings(self) -> tuple:
        """What makes two samplers walk the same chains over the same storage."""
        return (
            self.backward_steps,
            self._end_key_groups,
            self.traj_key,
            self.action_key,
            self.chain_keys,
        )

    @property
    def _end_key_groups(self) -> tuple[tuple[NestedKey, ...], ...]:
        """Where episode ends are read: the first group the storage holds any key of."""
        if self.end_keys is not None:  # a union, as SliceSampler's end_keys
            return (self.end_keys,)
        if self.end_key is None:
            return ()
        groups = ((self.end_key,),)
        if _last(self.end_key) == "done":  # no "done": terminated | truncated
            groups += (
                tuple(_replace_last(self.end_key, flag) for flag in ("terminated", "truncated")),
            )
        return groups

    @property
    def _reads_ring_order(self) -> bool:
        """Whether samples read the ring slot before a transition as the step before it (then
        writes out of time order are refused)."""
        return self.backward_steps > 1

    def _record_write(self, index) -> np.ndarray:
        """Records a write's time slots (returned, in write order, on the host)."""
        if isinstance(index, tuple):
            time = index[0]
        else:
            index = torch.as_tensor(index)
            time = index[..., 0] if index.ndim == 2 else index
        time = torch.as_tensor(time).reshape(-1).cpu().numpy()  # a writer's index: host side
        if not time.size:
            return time
        self._chain = None  # a write may overwrite the rows of a chain being handed out
        # the common write, one slot after the newest (a collector's step): in order, no check
        continues = time.size == 1 and self._newest is not None and time[0] == self._newest + 1
        if self._reads_ring_order and self._unordered is None and not continues:
            self._unordered = self._out_of_order(time)
        self._newest = int(time[-1])
        return time

    def _out_of_order(self, time: np.ndarray) -> str | None:
        """Why the time slots of one write do not continue the ring in order (None if they do).

        ``time`` is in write order (TorchRL's writers index time-major, a slot once per lane).
        A round-robin writer steps one slot at a time and wraps to slot 0 after the last
        slot; where it wrapped is checked against the storage's size when sampling.
        """
        if (time < 0).any():
            return "it skipped rows (index -1)"
        slots = time[np.r_[True, time[1:] != time[:-1]]]
        if self._newest is not None:
            slots = np.r_[self._newest, slots]
        jumps = np.flatnonzero(np.diff(slots) != 1)
        wrong = jumps[slots[jumps + 1] != 0]
        if wrong.size:
            return f"it wrote slot {slots[wrong[0] + 1]} after slot {slots[wrong[0]]}"
        self._wrap_points.update(slots[jumps].tolist())
        if len(self._wrap_points) > 1:
            return f"it wrapped to slot 0 after slots {_few(sorted(self._wrap_points))}"
        return None

    def _check_writes(self, trajectories: _Trajectories) -> None:
        """Refuses chains over writes that were not in time order ("slot before = step before")."""
        last = trajectories.shape[0] - 1  # a round-robin writer wraps after the last slot only
        if self._unordered is None and self._wrap_points - {last}:
            self._unordered = f"it wrapped to slot 0 after slot {min(self._wrap_points - {last})}"
        if self._unordered is not None:
            raise RuntimeError(
                f"{type(self).__name__} reads the ring slot before a transition as the step "
                "before it, which needs a writer that writes in time order (TorchRL's default "
                "RoundRobinWriter / TensorDictRoundRobinWriter). This buffer's writer does not "
                f"({self._unordered}), e.g. a TensorDictMaxValueWriter: use a round-robin writer, "
                "or backward_steps=1."
            )
        self._wrap_points.clear()

    def _columns(self, storage: Storage, action_key: NestedKey | None) -> _Columns:
        """The storage's columns, read again only when its TensorDict is another (a load)."""
        _Trajectories.check_storage(storage)
        data = _compat.storage_data(storage)
        cached = self._columns_cache.get(action_key)
        if cached is None or cached[0] is not data:
            columns = _Columns(data, storage.ndim, self._end_key_groups, self.traj_key, action_key)
            self._columns_cache[action_key] = cached = (data, columns)
        return cached[1]

    def _trajectories(self, storage: Storage, action_key=None) -> _Trajectories:
        trajectories = _Trajectories(
            storage, self._columns(storage, action_key), newest=self._newest
        )
        self._check_writes(trajectories)
        looked_for = self._end_key_groups or self.traj_key is not None
        if trajectories.unbounded and looked_for and not self._warned_unbounded:
            self._warned_unbounded = True
            keys = self.end_keys or (self.end_key,)
            warnings.warn(
                f"{type(self).__name__}: the storage holds none of the end keys {keys} "
                f"(nor traj_key {self.traj_key!r}), so it is chained as one trajectory bounded "
                "by the write seam only: chains cross episode boundaries wherever the data has "
                "them. Pass end_key / end_keys / traj_key naming your data's episode ends, or "
                "end_key=None and traj_key=None to say the data has none.",
                stacklevel=3,
            )
        return trajectories

    # -- the base rule, per subclass -------------------------------------
    def _draw_base(self, storage: Storage, trajectories: _Trajectories, n: int) -> torch.Tensor:
        """``n`` flat positions drawn by the base rule."""
        raise NotImplementedError

    def _draw_exact(
        self, trajectories: _Trajectories, candidates: torch.Tensor, n: int
    ) -> torch.Tensor:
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

    def sample(self, storage: Storage, batch_size: int) -> tuple[Any, dict]:
        _check_batch_size(type(self).__name__, batch_size)
        if self.backward_steps == 1:
            return self._stock_sample(storage, batch_size)
        if not self.stepwise:
            rows, info, trajectories = self._sample_chain(storage, batch_size)
            return trajectories.storage_index(rows), info
        # One step a call: a new chain of batch_size rows a step, or the next step of this one.
        chain = self._chain
        if chain is None or chain["index"][0].numel() != batch_size * self.backward_steps:
            rows, info, trajectories = self._sample_chain(storage, batch_size * self.backward_steps)
            index = trajectories.storage_index(rows)  # kept as plain tensors: see state_dict
            index = list(index) if isinstance(index, tuple) else [index]
            self._chain = chain = {"index": index, "info": info, "step": 0}
        step = chain["step"]
        chain["step"] = step + 1
        if step + 1 == self.backward_steps:
            self._chain = None
        part = slice(step * batch_size, (step + 1) * batch_size)
        index = [coordinate[part] for coordinate in chain["index"]]
        info = {key: v[part] for key, v in chain["info"].items()}
        return (index[0] if len(index) == 1 else tuple(index)), info

    def _dump_chain(self, path) -> None:
        torch.save(self._chain, Path(path) / _CHAIN_FILE)

    def _load_chain(self, path) -> None:
        file = Path(path) / _CHAIN_FILE  # absent from dumps taken before chains were kept
        self._chain = torch.load(file, weights_only=True) if file.exists() else None

    def _sample_chain(
        self, storage: Storage, batch_size: int
    ) -> tuple[torch.Tensor, dict[str, Any], _Trajectories]:
        """Flat positions of one chain, step-major, and its per-row info."""
        trajectories = self._trajectories(storage, self.action_key)
        rows, info = _sample_chains(
            [(self, storage, trajectories)], trajectories, self._rows_per_step(batch_size)
        )
        return rows, self._chain_info(storage, rows, info), trajectories

    def _chain_info(
        self, storage: Storage, rows: torch.Tensor, info: dict[str, Any]
    ) -> dict[str, Any]:
        """The sample's info: the chain's, and the subclass's per-row additions."""
        return info

    def _restart(
        self,
        storage: Storage,
        trajectories: _Trajectories,
        start: torch.Tensor | np.ndarray,
        lengths: dict[int, int],
        broken_chains: list[int],
        rows: torch.Tensor | np.ndarray,
        restart: torch.Tensor | np.ndarray,
    ) -> None:
        """Restarts the chains that break (in place in ``rows`` and ``restart``).

        A chain whose walk breaks at step ``s`` takes the next spare anchor that
        has a predecessor: step ``s`` becomes that predecessor and the chain goes
        on down the anchor's walk, restarting again where that one breaks.
        Breaks are rare, so this is plain Python on a few numbers, written in one go.
        """
        k = self.backward_steps
        b = len(rows) // k
        spares = self._spares(storage, trajectories, start, lengths, first=b)
        restarted, moved, anchors, backs = [], [], [], []
        for chain in broken_chains:
            step = lengths[chain]
            while step < k:
                anchor, length = next(spares)
                restarted.append(step * b + chain)
                # The anchor's steps 1.. (its predecessors) become steps step..
                for back in range(1, min(length, k - step + 1)):
                    moved.append((step + back - 1) * b + chain)
                    anchors.append(anchor)
                    backs.append(back)
                step += length - 1
        positions = trajectories.before(anchors, backs)
        if not isinstance(rows, np.ndarray) and rows.is_cpu:
            rows, restart = rows.numpy(), restart.numpy()  # written through the same memory
        if isinstance(rows, np.ndarray):  # a numpy write costs a fraction of torch's
            restart[restarted] = True
            rows[moved] = positions
        else:
            restart[torch.tensor(restarted, dtype=torch.long, device=restart.device)] = True
            rows[torch.tensor(moved, dtype=torch.long, device=rows.device)] = torch.tensor(
                positions, dtype=torch.long, device=rows.device
            )

    def _spares(
        self,
        storage: Storage,
        trajectories: _Trajectories,
        anchors: torch.Tensor,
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
            for column, anchor in enumerate(anchors[first:].tolist(), first):
                length = lengths.get(column, k)
                if length > 1:
                    yield anchor, length
            if round <= _RESTART_ROUNDS:
                fresh = self._draw_base(storage, trajectories, n)
            else:
                fresh = self._draw_with_predecessor(trajectories, n)
            _, ends = trajectories.walk(fresh.reshape(1, n), back=k - 1)
            anchors, lengths, first = fresh, _lengths(ends), 0

    def _draw_with_predecessor(self, trajectories: _Trajectories, n: int) -> torch.Tensor:
        """``n`` base-rule draws among the transitions that have a predecessor (O(N))."""
        every = torch.arange(trajectories.size, device=trajectories.device)
        _, ends = trajectories.walk(every, back=1)
        candidates = every[~ends[1]]
        if not candidates.numel():
            raise ValueError(
                "no stored transition has a predecessor in its episode, so no backward "
                "step can be sampled: every stored episode has length 1, or end_key "
                f"({self.end_key!r}) / traj_key ({self.traj_key!r}) mark every "
                "transition as a boundary. Store longer episodes or use backward_steps=1."
            )
        return candidates[self._draw_exact(trajectories, candidates, n)]
