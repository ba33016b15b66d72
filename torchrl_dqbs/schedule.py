"""One DQBS iteration (the paper's Algorithm 1): a Bellman step, then backward steps.

The four algorithms of DESIGN.md section 3 differ only in which batches an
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
"""
from __future__ import annotations

from collections.abc import Callable, Iterator

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer
from torchrl.objectives import LossModule

ALGOS = ("dqn", "multibatch_dqn", "backward_dqn", "dqbs")
CHAIN_ALGOS = ("backward_dqn", "dqbs")


def iteration_batches(
    rb: ReplayBuffer, algo: str, backward_steps: int, batch_size: int
) -> Iterator[TensorDictBase]:
    """The batches of one iteration, in training order.

    A generator, so that ``multibatch_dqn`` draws each base batch after the
    previous step's priorities were updated. A chain is drawn whole: where it
    walks is fixed by B1, whatever the gradient steps do.
    """
    if algo == "dqn":
        yield rb.sample(batch_size)
        return
    rows = batch_size // backward_steps
    if algo == "multibatch_dqn":
        for _ in range(backward_steps):
            yield rb.sample(rows)
        return
    # steps[0] = B1, steps[j] = the predecessors of steps[j - 1]
    yield from rb.sample(rows * backward_steps).split(rows)


def dqbs_iteration(
    rb: ReplayBuffer,
    algo: str,
    backward_steps: int,
    batch_size: int,
    bellman_loss: LossModule,
    sarsa_loss: LossModule,
    gradient_step: Callable[[LossModule, TensorDictBase], torch.Tensor],
) -> torch.Tensor:
    """Runs one iteration's gradient steps; returns their losses (detached).

    ``gradient_step(loss_module, batch)`` computes the loss, steps the
    optimizer and writes ``"td_error"`` (:func:`~torchrl_dqbs.fused.loss_steps`
    or :class:`~torchrl_dqbs.fused.FusedSteps`).
    """
    losses = []
    for step, batch in enumerate(iteration_batches(rb, algo, backward_steps, batch_size)):
        loss_module = sarsa_loss if algo == "dqbs" and step > 0 else bellman_loss
        loss = gradient_step(loss_module, batch)
        if not torch.isfinite(loss):  # before its td_error reaches the priorities
            raise FloatingPointError(f"the loss of gradient step {step} is {loss.item()}")
        losses.append(loss)
        # Algorithm 4 after every step (a no-op for uniform replay)
        rb.update_tensordict_priority(batch)
    return torch.stack(losses)
