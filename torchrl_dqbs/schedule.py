"""One DQBS iteration (the paper's Algorithm 1): a Bellman step, then backward steps.

The four algorithms (docs/design.md) differ only in which batches an
iteration trains on and which loss each batch gets:

=================  ==========================  ==========================================
algo               batches (in order)          loss of step j
=================  ==========================  ==========================================
dqn                one of ``batch_size`` rows  Bellman
multibatch_dqn     k fresh base batches        Bellman
backward_dqn       one chain: B1, then the     Bellman
                   predecessors of each step
dqbs               the same chain              Bellman for j = 0, SARSA for j >= 1
=================  ==========================  ==========================================

Library module: imports torch, tensordict, torchrl and numpy only.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer
from torchrl.objectives import LossModule

from torchrl_dqbs.samplers import LaneSampler

ALGOS = ("dqn", "multibatch_dqn", "backward_dqn", "dqbs")
CHAIN_ALGOS = ("backward_dqn", "dqbs")


def iteration_batches(
    rb: ReplayBuffer, algo: str, backward_steps: int, batch_size: int
) -> Iterator[TensorDictBase]:
    """The batches of one iteration, in training order.

    A generator, so that ``multibatch_dqn`` draws each base batch after the
    previous step's priorities were updated. A chain is drawn whole: where it
    walks is fixed by B1, whatever the gradient steps do. With a
    :class:`~torchrl_dqbs.samplers.LaneSampler` every lane gets the rows of its own
    run: batches are ``[lanes, rows]``.
    """
    if algo == "dqn":
        yield from _draw(rb, batch_size, 1)
        return
    rows = batch_size // backward_steps
    if algo == "multibatch_dqn":
        for _ in range(backward_steps):
            yield from _draw(rb, rows, 1)
        return
    # steps[0] = B1, steps[j] = the predecessors of steps[j - 1]
    yield from _draw(rb, rows, backward_steps)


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
    elif (
        rb.sampler.prioritized
    ):  # TorchRL's update_tensordict_priority skips non-PrioritizedSamplers
        rb.update_priority(batch["index"].reshape(-1, 2), batch["td_error"].reshape(-1))


def dqbs_iteration(
    rb: ReplayBuffer,
    algo: str,
    backward_steps: int,
    batch_size: int,
    bellman_loss: LossModule,
    sarsa_loss: LossModule,
    gradient_step: Callable[[LossModule, TensorDictBase], torch.Tensor],
) -> torch.Tensor:
    """Runs one iteration's gradient steps; returns their losses (detached; ``[steps, lanes]`` for lanes).

    ``gradient_step(loss_module, batch)`` computes the loss, steps the
    optimizer and writes ``"td_error"`` (:func:`~torchrl_dqbs.train.fused.loss_steps`
    or :class:`~torchrl_dqbs.train.fused.FusedSteps`).
    """
    losses = []
    for step, batch in enumerate(iteration_batches(rb, algo, backward_steps, batch_size)):
        loss_module = sarsa_loss if algo == "dqbs" and step > 0 else bellman_loss
        loss = gradient_step(loss_module, batch)
        if not torch.isfinite(loss).all():  # before its td_error reaches the priorities
            raise FloatingPointError(f"the loss of gradient step {step} is {loss.tolist()}")
        losses.append(loss)
        update_priorities(rb, batch)
    return torch.stack(losses)
