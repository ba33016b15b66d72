"""Chain sampling and priority updates against TorchRL's stock samplers, at buffer sizes 1e3-1e6.

``rb.sample()`` end to end on a ``TensorDictReplayBuffer``: a chain of 3 steps x 64 rows
(``BackwardSampler``, ``PrioritizedBackwardSampler``) against ``RandomSampler`` and
``PrioritizedSampler`` drawing the same 192 rows; ``rb.update_priority`` of those rows (for a
chain, the paper's Algorithm 4: each row's priority plus its predecessors' deltas). Each group
is one buffer size; pytest-benchmark's table gives each contender's time and, in brackets,
its ratio to the group's fastest.

    OMP_NUM_THREADS=1 python -m pytest benchmarks/test_sampler_benchmark.py
"""

from __future__ import annotations

import pytest
import torch
from torchrl.data import PrioritizedSampler, RandomSampler

from torchrl_dqbs import BackwardSampler, PrioritizedBackwardSampler

SIZES = [1_000, 10_000, 100_000, 1_000_000]
K, ROWS = 3, 64  # backward_steps, rows per chain step
ALPHA, BETA = 0.5, 0.4
SAMPLERS = {
    "BackwardSampler": lambda size: BackwardSampler(backward_steps=K),
    "RandomSampler": lambda size: RandomSampler(),
    "PrioritizedBackwardSampler": lambda size: PrioritizedBackwardSampler(
        size, ALPHA, BETA, backward_steps=K
    ),
    "PrioritizedSampler": lambda size: PrioritizedSampler(size, ALPHA, BETA),
}
PRIORITIZED = ["PrioritizedBackwardSampler", "PrioritizedSampler"]


@pytest.mark.parametrize("sampler", list(SAMPLERS))
@pytest.mark.parametrize("size", SIZES)
def test_sample(benchmark, filled_buffer, size, sampler):
    rb = filled_buffer(SAMPLERS[sampler](size), size, K * ROWS)
    sample = rb.sample()
    assert sample.batch_size == (K * ROWS,)
    if "Backward" in sampler:  # a whole chain, step-major
        assert sample["backward_step"].view(K, ROWS).eq(torch.arange(K)[:, None]).all()
    benchmark.group = f"sample {K} x {ROWS} rows, buffer of 1e{len(str(size)) - 1} transitions"
    benchmark(rb.sample)


@pytest.mark.parametrize("sampler", PRIORITIZED)
@pytest.mark.parametrize("size", SIZES)
def test_priority_update(benchmark, filled_buffer, size, sampler):
    rb = filled_buffer(SAMPLERS[sampler](size), size, K * ROWS)
    index = rb.sample()["index"]
    priority = torch.rand(K * ROWS, generator=torch.Generator().manual_seed(size)) + 0.1
    benchmark.group = f"update {K * ROWS} priorities, buffer of 1e{len(str(size)) - 1} transitions"
    benchmark(rb.update_priority, index, priority)
