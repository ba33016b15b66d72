"""One DQBS iteration (the paper's Algorithm 1): a Bellman step, then backward steps.

An iteration is ``len(losses)`` gradient steps, step ``j`` with ``losses[j]``, on batches of
``rows`` rows: with ``chain=True`` one chain drawn whole (step 0 is B1, step ``j`` the
predecessors of step ``j - 1``; the sampler's ``backward_steps`` is the number of steps), else
a fresh base batch for each step. The paper's algorithms are settings of these
(docs/design.md):

=================  =====  ======  ============================================
algo               steps  chain   losses
=================  =====  ======  ============================================
dqn                1      no      DQNLoss
multibatch_dqn     k      no      DQNLoss for every step
backward_dqn       k      yes     DQNLoss for every step
dqbs               k      yes     DQNLoss for step 0, SARSALoss for steps >= 1
ebu                1      no      EBULoss, on EpisodeBackwardSampler's stream
=================  =====  ======  ============================================

Library module: imports torch, tensordict, torchrl and numpy only.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer
from torchrl.objectives import LossModule

from torchrl_dqbs.samplers import LaneSampler


def iteration_batches(
    rb: ReplayBuffer, steps: int, rows: int, *, chain: bool
) -> Iterator[TensorDictBase]:
    """The ``steps`` batches of one iteration, in training order.

    A generator, so that a fresh base batch is drawn after the previous step's priorities were
    updated. A chain is drawn whole: where it walks is fixed by B1, whatever the gradient steps
    do. With a :class:`~torchrl_dqbs.samplers.LaneSampler` every lane gets the rows of its own
    run: batches are ``[lanes, rows]``.
    """
    if chain:
        yield from _draw(rb, rows, steps)  # steps[j] = the predecessors of steps[j - 1]
        return
    for _ in range(steps):
        yield from _draw(rb, rows, 1)


def _draw(rb: ReplayBuffer, rows: int, steps: int) -> tuple[TensorDictBase, ...]:
    """One sample of ``steps`` batches of ``rows`` rows (of each lane), split per step."""
    if not isinstance(rb.sampler, LaneSampler):
        return (rb.sample(rows),) if steps == 1 else rb.sample(rows * steps).split(rows)
    lanes = rb.sampler.lanes  # lane-major: [lanes, steps, rows]
    return rb.sample(lanes * steps * rows).reshape(lanes, steps, rows).unbind(1)


def update_priorities(rb: ReplayBuffer, batch: TensorDictBase) -> None:
    """Algorithm 4 after a step: the batch's ``"td_error"`` to the sampler (a no-op for uniform replay)."""
    if not isinstance(rb.sampler, LaneSampler):
        rb.update_tensordict_priority(batch)
    elif rb.sampler.prioritized:  # TorchRL's update_tensordict_priority skips LaneSamplers
        rb.update_priority(batch["index"].reshape(-1, 2), batch["td_error"].reshape(-1))


def dqbs_iteration(
    rb: ReplayBuffer,
    losses: Sequence[LossModule],
    rows: int,
    gradient_step: Callable[[LossModule, TensorDictBase], torch.Tensor],
    *,
    chain: bool,
) -> torch.Tensor:
    """Runs one iteration's gradient steps, step ``j`` with ``losses[j]``; returns their losses
    (detached; ``[steps, lanes]`` for lanes).

    ``gradient_step(loss_module, batch)`` computes the loss, steps the optimizer and writes
    ``"td_error"`` into ``batch``, which then updates the priorities.
    """
    losses_out = []
    batches = iteration_batches(rb, len(losses), rows, chain=chain)
    for step, (loss_module, batch) in enumerate(zip(losses, batches)):
        loss = gradient_step(loss_module, batch)
        if not torch.isfinite(loss).all():  # before its td_error reaches the priorities
            raise FloatingPointError(f"the loss of gradient step {step} is {loss.tolist()}")
        losses_out.append(loss)
        update_priorities(rb, batch)
    return torch.stack(losses_out)
