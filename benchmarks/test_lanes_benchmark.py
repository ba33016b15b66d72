"""Lanes: N runs in one ``[time, lanes]`` buffer against N buffers of their own.

The trainer's chain (3 steps x 21 rows a lane) from N lanes of 4,000 stored CartPole-like
steps each (a lane holds 100,000): ``BatchedLaneSampler`` (the trainer's: all lanes in one
draw), ``LaneSampler`` (each lane its own sampler and generator) and N separate
``TensorDictReplayBuffer``s. Then a priority update of one chain step's rows of every lane
(prioritized lanes, Algorithm 4), as the trainer makes after each gradient step.

    OMP_NUM_THREADS=1 python -m pytest benchmarks/test_lanes_benchmark.py
"""

from __future__ import annotations

import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_dqbs import BackwardSampler, LaneSampler, PrioritizedBackwardSampler
from torchrl_dqbs.samplers.batched import BatchedLaneSampler

LANES = [4, 16]
K, ROWS = 3, 21  # backward_steps, rows per chain step and lane
CAPACITY, FILL = 100_000, 4_000  # steps a lane holds, steps it has stored
KINDS = ["BatchedLaneSampler", "LaneSampler", "separate buffers"]


def _sampler(prioritized: bool):
    if prioritized:
        return PrioritizedBackwardSampler(CAPACITY, 0.5, 0.4, backward_steps=K)
    return BackwardSampler(backward_steps=K)


def _buffers(kind: str, lanes: int, prioritized: bool, transitions):
    """One lanes buffer, or ``lanes`` buffers of one lane each, over the same data."""
    data = torch.stack([transitions(FILL + lane)[:FILL] for lane in range(lanes)], dim=1)
    if kind == "separate buffers":
        buffers = []
        for lane in range(lanes):
            rb = TensorDictReplayBuffer(
                storage=LazyTensorStorage(CAPACITY),
                sampler=_sampler(prioritized),
                generator=torch.Generator().manual_seed(lane),
            )
            rb.extend(data[:, lane])
            buffers.append(rb)
        return buffers
    samplers = [_sampler(prioritized) for _ in range(lanes)]
    if kind == "LaneSampler":
        sampler = LaneSampler(samplers, [torch.Generator().manual_seed(i) for i in range(lanes)])
    else:
        sampler = BatchedLaneSampler(samplers, torch.Generator().manual_seed(0))
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(CAPACITY * lanes, ndim=2), sampler=sampler, dim_extend=0
    )
    rb.extend(data)
    return [rb]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("lanes", LANES)
def test_lane_sample(benchmark, transitions, lanes, kind):
    buffers = _buffers(kind, lanes, False, transitions)
    rows = lanes * K * ROWS // len(buffers)

    def sample():
        return [rb.sample(rows) for rb in buffers]

    chains = torch.cat([c.reshape(-1, K, ROWS) for c in sample()])  # lane, step, row
    assert chains.shape == (lanes, K, ROWS)
    moved = ~chains[:, 1]["chain_restart"]  # step 1's rows precede step 0's
    assert (chains[:, 1]["next", "observation"] == chains[:, 0]["observation"])[moved].all()
    benchmark.group = f"{lanes:2} lanes: sample a chain of {K} x {ROWS} rows from each"
    benchmark(sample)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("lanes", LANES)
def test_lane_priority_update(benchmark, transitions, lanes, kind):
    buffers = _buffers(kind, lanes, True, transitions)
    rows = lanes * K * ROWS // len(buffers)
    # the first chain step's rows of every lane, as after the trainer's Bellman step
    updates = []
    for i, rb in enumerate(buffers):
        step = rb.sample(rows).reshape(-1, K, ROWS)[:, 0].reshape(-1)
        priority = torch.rand(step.numel(), generator=torch.Generator().manual_seed(i)) + 0.1
        updates.append((rb, step["index"], priority))

    def update():
        for rb, index, priority in updates:
            rb.update_priority(index, priority)

    benchmark.group = f"{lanes:2} lanes: update {ROWS} priorities in each"
    benchmark(update)
