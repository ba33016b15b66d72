"""EpisodeBackwardSampler: whole stored episodes, last transition first (Episodic Backward Update).

Library module: imports torch, tensordict, torchrl and numpy only.
"""

from __future__ import annotations

import json
import numbers
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

from torchrl_dqbs import _compat
from torchrl_dqbs.samplers._chains import (
    DEFAULT_END_KEY,
    _ChainSampling,
    _check_batch_size,
    _state_of_another_type,
    _Trajectories,
)

__all__ = ["EpisodeBackwardSampler"]

_EPISODE_KEYS = ("lane", "end", "length", "done", "ring")
_STATE_KEYS = ("_newest", "episode", "stream")


class EpisodeBackwardSampler(_ChainSampling, Sampler):
    """Hands out stored episodes whole, each from its last transition back to its first.

    The sampler's rows form one stream: an episode drawn uniformly among the finished episodes
    the storage holds, in backward order, then the next drawn episode, and so on. Each
    :meth:`sample` call returns the next ``batch_size`` rows of that stream, so successive
    calls continue the same episode, and a minibatch that reaches an episode's first
    transition goes on with the last transition of a newly drawn one (the official EBU code
    fills its last minibatch with the end of another episode too). This is the sampling of
    Episodic Backward Update (Lee, Choi and Chung, NeurIPS 2019); its loss is
    :class:`~torchrl_dqbs.objectives.EBULoss`.

    A *finished* episode ends with a transition flagged by the end keys, and begins where the
    transition before it ended the previous episode (or at slot 0 of a storage that has not
    wrapped yet). So an episode whose beginning was overwritten by the ring buffer, and the
    episode still being collected, are never drawn as whole. While the storage holds no
    finished episode (the first one is still running), the sampler draws among the stored
    pieces of episodes instead, each from its newest stored transition. A write that
    overwrites a row of the episode being handed out ends that episode: the stream goes on
    with a fresh draw, so no row is ever read after it was overwritten.

    Every row carries:

    - ``("next", action_key)``: the action stored at the row's successor, the action a
      backward update mixes the successor's target into (the row's own action where it is
      its episode's last transition);
    - ``"backward_start"``: ``True`` on an episode's last transition, where a backward pass
      (and the loss's recursion) starts;
    - ``"stream_index"``: the row's place in the stream (0, 1, 2, ... over all calls), by which
      the loss checks that a minibatch continues the one before.

    Episodes are read from the storage as :class:`~torchrl_dqbs.BackwardSampler` reads them
    (``end_key`` / ``end_keys``, ``traj_key``, the write seam, ``ndim=2`` storages of
    independent lanes), which must be written in time order (TorchRL's round-robin writers).
    A draw reads every stored position once (O(storage size) per episode drawn); handing out
    its rows costs O(batch_size). ``state_dict`` carries the episode being handed out, so a
    loaded buffer continues it exactly.

    Keyword Args:
        backward_steps (int): must be 1. The trainer builds every sampler with it; the rows of
            an episode are spread over successive calls, not over the steps of one chain
            (an algorithm of this sampler sets ``chain: false``). Defaults to 1.
        end_key (NestedKey, optional): the end-of-episode flag of a stored transition.
            Defaults to ``("next", "done")``; where the storage has no ``"done"``, its
            ``"terminated"`` and ``"truncated"`` siblings are read instead (OR-ed).
        end_keys (list of NestedKey, optional): flags OR-ed into the end signal; exclusive
            with ``end_key``.
        traj_key (NestedKey, optional): trajectory ids, used where the storage holds them.
            Defaults to ``("collector", "traj_ids")``.
        action_key (NestedKey, optional): the action key. Defaults to ``"action"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_dqbs.samplers import EpisodeBackwardSampler
        >>> rb = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(100), sampler=EpisodeBackwardSampler(), batch_size=4
        ... )
        >>> done = torch.zeros(6, 1, dtype=torch.bool)
        >>> done[5] = True  # one episode of 6 steps
        >>> _ = rb.extend(TensorDict({
        ...     "action": torch.arange(6),
        ...     ("next", "done"): done,
        ... }, batch_size=[6]))
        >>> rb.sample()["index"].tolist()  # its last 4 transitions, last first
        [5, 4, 3, 2]
        >>> batch = rb.sample()  # the rest of it, then the episode again (the only one)
        >>> batch["index"].tolist(), batch["backward_start"].tolist()
        ([1, 0, 5, 4], [False, False, True, False])
        >>> batch["next", "action"].tolist()  # each row's successor's action
        [2, 1, 5, 5]
    """

    def __init__(
        self,
        *,
        backward_steps: int = 1,
        end_key: NestedKey | None = DEFAULT_END_KEY,
        end_keys: list[NestedKey] | None = None,
        traj_key: NestedKey | None = ("collector", "traj_ids"),
        action_key: NestedKey = "action",
    ) -> None:
        if (
            isinstance(backward_steps, bool)
            or not isinstance(backward_steps, numbers.Integral)
            or backward_steps != 1
        ):
            raise ValueError(
                f"EpisodeBackwardSampler: backward_steps must be 1, got {backward_steps!r}: it "
                "hands out an episode over successive sample() calls, not as the steps of one "
                "chain (set chain: false in the algorithm's yaml)."
            )
        if end_key is None and end_keys is None:
            raise ValueError(
                "EpisodeBackwardSampler: end_key=None leaves no episode end to start a backward "
                "pass from: name the data's end flag (end_key or end_keys)."
            )
        self._init_chain(1, end_key, end_keys, traj_key, action_key, True, True)
        self._episode = None  # the episode being handed out (_EPISODE_KEYS), or None
        self._stream = 0  # rows handed out so far

    @property
    def _reads_ring_order(self) -> bool:
        return True  # an episode is the run of slots before its last transition

    # -- writes ----------------------------------------------------------------------

    def add(self, index) -> None:
        self._drop_overwritten(self._record_write(index))

    def extend(self, index) -> None:
        self._drop_overwritten(self._record_write(index))

    def _drop_overwritten(self, time: np.ndarray) -> None:
        """Ends the episode being handed out if the write overwrote a row not handed out yet."""
        episode = self._episode
        if episode is None or not time.size:
            return
        # Slots at or past the episode's ring were not written when it was drawn (the storage
        # was still growing), so they hold none of its rows; below it, its rows not handed out
        # yet are those `done .. length - 1` slots before its end.
        before_end = (episode["end"] - time) % episode["ring"]
        hit = (time < episode["ring"]) & (before_end >= episode["done"])
        if (hit & (before_end < episode["length"])).any():
            self._episode = None

    def _empty(self) -> None:
        self._newest = None
        self._forget_writes()
        self._episode = None

    # -- sampling --------------------------------------------------------------------

    def sample(self, storage: Storage, batch_size: int) -> tuple[Any, dict]:
        _check_batch_size(type(self).__name__, batch_size)
        trajectories = self._trajectories(storage, self.action_key)
        if not trajectories.ends:
            keys = self.end_keys or (self.end_key,)
            raise ValueError(
                f"EpisodeBackwardSampler: the storage holds none of the end keys {keys}, so it "
                "has no episode end to start a backward pass from: pass end_key / end_keys "
                "naming the data's end flag."
            )
        device, lanes = trajectories.device, trajectories.lanes
        parts, starts, needed, stored = [], [], batch_size, None
        while needed:
            if self._episode is None:
                stored = self._stored_episodes(trajectories) if stored is None else stored
                self._episode = self._draw(*stored)
            episode = self._episode
            take = min(needed, episode["length"] - episode["done"])
            back = torch.arange(episode["done"], episode["done"] + take, device=device)
            parts.append(((episode["end"] - back) % episode["ring"]) * lanes + episode["lane"])
            starts.append(back == 0)
            episode["done"] += take
            if episode["done"] == episode["length"]:
                self._episode = None
            needed -= take
        rows, start = torch.cat(parts), torch.cat(starts)
        # A row's successor is one slot later, except where the row ends its episode.
        following = torch.where(start, rows, (rows + lanes) % trajectories.size)
        info = {
            ("next", self.action_key): trajectories.action_at(following),
            "backward_start": start,
            "stream_index": torch.arange(self._stream, self._stream + batch_size, device=device),
        }
        self._stream += batch_size
        return trajectories.storage_index(rows), info

    def _stored_episodes(self, trajectories: _Trajectories) -> tuple:
        """The stored runs of an episode's transitions: their lanes, lengths and last time
        slots, the runs to draw from (the finished episodes; all runs where none is finished)
        and the ring's time slots. One pass over the storage's end flags (and trajectory ids),
        on the host: numpy's elementwise operations cost a fraction of torch's there."""
        written, lanes, size = trajectories.shape[0], trajectories.lanes, trajectories.size

        def host(column: torch.Tensor) -> np.ndarray:
            return column[:size].cpu().numpy().reshape(written, lanes)

        flagged = np.zeros((written, lanes), dtype=bool)
        for column in trajectories.ends:
            flagged |= host(column) != 0
        closes = flagged.copy()  # where a run ends: an end flag, another trajectory next, or
        if trajectories.traj is not None:  # the newest slot
            ids = host(trajectories.traj)
            closes |= ids != np.roll(ids, -1, 0)
        closes[trajectories.last] = True
        oldest = (trajectories.last + 1) % written
        time, lane = np.nonzero(closes)
        place = (time - oldest) % written  # 0: the lane's oldest slot
        order = np.lexsort((place, lane))
        time, lane, place = time[order], lane[order], place[order]
        # A lane's first run begins at its oldest slot; the others one slot after the run before.
        opens_lane = np.r_[True, lane[1:] != lane[:-1]]
        first_place = np.where(opens_lane, 0, np.r_[0, place[:-1] + 1])
        # The oldest slot of a full storage follows an overwritten transition: its episode may
        # have begun before it.
        known_start = ~opens_lane | (not trajectories.full)
        finished = np.flatnonzero(known_start & flagged[time, lane])
        candidates = finished if finished.size else np.arange(time.size)
        return lane, place - first_place + 1, time, candidates, written

    def _draw(self, lane, length, end, candidates, written) -> dict[str, int]:
        """One of the ``candidates`` of :meth:`_stored_episodes`, drawn uniformly."""
        generator = _compat.rng(self)
        pick = torch.randint(
            candidates.size,
            (1,),
            generator=generator,
            device=generator.device if generator is not None else None,
        )
        pick = int(candidates[int(pick)])
        return {
            "lane": int(lane[pick]),
            "end": int(end[pick]),
            "length": int(length[pick]),
            "done": 0,
            "ring": written,
        }

    # -- state -----------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        episode = None if self._episode is None else dict(self._episode)
        return {"_newest": self._newest, "episode": episode, "stream": self._stream}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if set(state_dict) != set(_STATE_KEYS):
            raise _state_of_another_type(type(self).__name__, state_dict, _STATE_KEYS)
        episode = state_dict["episode"]
        if episode is not None and set(episode) != set(_EPISODE_KEYS):
            raise ValueError(
                f"EpisodeBackwardSampler.load_state_dict: its episode holds {sorted(episode)}, "
                f"where the sampler reads {sorted(_EPISODE_KEYS)}."
            )
        self._newest = state_dict["_newest"]
        self._forget_writes()
        self._episode = None if episode is None else {k: int(episode[k]) for k in _EPISODE_KEYS}
        self._stream = int(state_dict["stream"])

    def dumps(self, path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        with open(path / "episode_sampler.json", "w") as file:
            json.dump(self.state_dict(), file)

    def loads(self, path) -> None:
        with open(Path(path) / "episode_sampler.json") as file:
            self.load_state_dict(json.load(file))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(end_key={self.end_key!r}, traj_key={self.traj_key!r})"
