"""BackwardSampler: backward chains over a uniform base batch.

Library module: imports torch, tensordict, torchrl and numpy only.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers.samplers import RandomSampler, Sampler

from torchrl_dqbs import _compat
from torchrl_dqbs.samplers._chains import (
    DEFAULT_END_KEY,
    _ChainSampling,
    _copy_chain,
    _state_of_another_type,
)

__all__ = ["BackwardSampler"]


class BackwardSampler(_ChainSampling, Sampler):
    """Samples backward chains: a uniform base batch, then its predecessors.

    One :meth:`sample` returns a whole chain of ``backward_steps`` steps,
    step-major: rows ``[j * b, (j + 1) * b)`` are step ``j``, with
    ``b = batch_size // backward_steps`` (so ``rb.sample(n)`` is ``n`` rows over all the
    steps). With ``stepwise=True`` each call returns one step of ``batch_size`` rows
    instead: the base batch, then its predecessors, one call at a time. Step 0 is drawn
    uniformly; row ``c`` of step ``j >= 1`` is the predecessor, in its own episode, of row
    ``c`` of step ``j - 1``. Where that transition has no predecessor (episode start,
    overwritten, across the write seam), the chain is restarted at a fresh uniform anchor
    that has one and the row is that anchor's predecessor; such rows are flagged in
    ``"chain_restart"``. No row is ever paired with a successor that is not its true one.

    The sampler chooses the rows, not the targets: DQBS is this sampler with
    :class:`~torchrl_dqbs.DQBSLoss`, which trains the steps ``j >= 1`` with SARSA targets.
    With TorchRL's :class:`~torchrl.objectives.DQNLoss` (which ignores ``"backward_step"``)
    every step is a Bellman step, with the target network's max: that is BackwardDQN, not
    DQBS.

    With ``backward_steps=1`` it is TorchRL's :class:`~torchrl.data.RandomSampler`: any
    storage and data, the same draws, no extra keys, and a ``RandomSampler``'s
    ``state_dict`` loads. Like ``RandomSampler`` it takes no positional argument.

    Every chain (``backward_steps > 1``) carries, per row:

    - ``("next", action_key)``: the action stored at the row's successor, the
      ``a'`` of a SARSA target. Always valid for ``j >= 1``; for step 0 it is
      valid where ``"successor_valid"`` is ``True`` (elsewhere it repeats the
      row's own action);
    - unless ``chain_keys=False``: ``"backward_step"``, the step ``j`` in
      ``[0, backward_steps)``, and the booleans ``"successor_valid"`` and
      ``"chain_restart"``.

    Episodes are read from the storage, which must be a
    :class:`~torchrl.data.TensorStorage` of TensorDicts written in time order (TorchRL's
    default round-robin writer; a writer that writes elsewhere, such as
    ``TensorDictMaxValueWriter``, is refused when sampling). n-step data
    (``MultiStepTransform``) is refused: its ``("next", ...)`` entries are n steps ahead.
    The cost of a chain is O(batch_size), independent of the storage size.

    Keyword Args:
        backward_steps (int): number of steps in a chain, the base step
            included (1 gives plain uniform sampling). Defaults to 3.
        end_key (NestedKey, optional): the end-of-episode flag of a stored transition.
            Defaults to ``("next", "done")``; where the storage has no ``"done"``, its
            ``"terminated"`` and ``"truncated"`` siblings are read instead (OR-ed). ``None``:
            the data has no episode ends.
        end_keys (list of NestedKey, optional): flags OR-ed into the end signal, as
            :class:`~torchrl.data.SliceSampler`'s; absent ones are skipped. Exclusive with
            ``end_key``.
        traj_key (NestedKey, optional): trajectory ids, used where the storage
            holds them (e.g. a collector's). Defaults to
            ``("collector", "traj_ids")``.
        action_key (NestedKey, optional): the action key, read only for chains.
            Defaults to ``"action"``.
        chain_keys (bool, optional): write ``"backward_step"``, ``"successor_valid"`` and
            ``"chain_restart"`` into chains. Defaults to ``True``.
        stepwise (bool, optional): one step of ``batch_size`` rows per :meth:`sample` call
            (see above); a write to the buffer ends the chain being handed out, and a
            ``state_dict`` or ``dumps`` carries it. Defaults to ``False``.

    Where the storage holds neither an end flag nor ``traj_key``, the sampler warns once
    and chains the storage as one trajectory bounded by the write seam.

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
        *,
        backward_steps: int = 3,
        end_key: NestedKey | None = DEFAULT_END_KEY,
        end_keys: list[NestedKey] | None = None,
        traj_key: NestedKey | None = ("collector", "traj_ids"),
        action_key: NestedKey = "action",
        chain_keys: bool = True,
        stepwise: bool = False,
    ) -> None:
        self._init_chain(
            backward_steps, end_key, end_keys, traj_key, action_key, chain_keys, stepwise
        )
        self._uniform = RandomSampler()

    def _stock_sample(self, storage, batch_size):
        return self._uniform.sample(storage, batch_size)

    def _uniform_draw(self, high: int, n: int, device: torch.device) -> torch.Tensor:
        # On the generator's device (the global CPU one without a generator), moved to the data.
        generator = _compat.rng(self)
        drawn = torch.randint(
            high,
            (n,),
            generator=generator,
            device=generator.device if generator is not None else None,
        )
        return drawn.to(device)

    def _draw_base(self, storage, trajectories, n):
        # Uniform over every written position, lanes included.
        return self._uniform_draw(trajectories.size, n, trajectories.device)

    def _draw_exact(self, trajectories, candidates, n):
        return self._uniform_draw(candidates.numel(), n, candidates.device)

    def add(self, index) -> None:
        self._record_write(index)

    def extend(self, index) -> None:
        self._record_write(index)

    def _empty(self) -> None:
        self._newest = None
        self._forget_writes()

    def state_dict(self) -> dict[str, Any]:
        return {"_newest": self._newest, "chain": _copy_chain(self._chain)}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if not set(state_dict) <= {"_newest", "chain"}:
            raise _state_of_another_type(type(self).__name__, state_dict, ("_newest", "chain"))
        # A RandomSampler's state is {}: the newest slot is then read from the storage's cursor.
        self._newest = state_dict.get("_newest")
        self._forget_writes()
        self._chain = _copy_chain(state_dict.get("chain"))

    def dumps(self, path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        with open(path / "backward_sampler.json", "w") as file:
            json.dump({"_newest": self._newest}, file)
        self._dump_chain(path)

    def loads(self, path) -> None:
        with open(Path(path) / "backward_sampler.json") as file:
            self.load_state_dict(json.load(file))
        self._load_chain(path)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(backward_steps={self.backward_steps}, "
            f"end_key={self.end_key!r}, traj_key={self.traj_key!r})"
        )
