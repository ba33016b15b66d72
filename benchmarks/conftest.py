"""Replay data and buffers the benchmarks share: CartPole-like transitions in episodes of 10-200
steps, in buffers filled to capacity and wrapped by half (the write seam sits mid-buffer).

    OMP_NUM_THREADS=1 python -m pytest benchmarks/
"""

from __future__ import annotations

import logging

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

torch.set_num_threads(1)
logging.getLogger("torchrl").setLevel(logging.WARNING)  # no storage-init chatter


def cartpole_like(n: int, seed: int) -> TensorDict:
    """``n`` transitions in episodes of random lengths 10-200, done at each episode's end."""
    generator = torch.Generator().manual_seed(seed)
    lengths = torch.randint(10, 201, (n // 10 + 1,), generator=generator)
    done = torch.zeros(int(lengths.sum()), 1, dtype=torch.bool)
    done[lengths.cumsum(0) - 1] = True
    obs = torch.randn(n + 1, 4, generator=generator)
    action = torch.nn.functional.one_hot(torch.randint(2, (n,), generator=generator), 2)
    return TensorDict(
        {
            "observation": obs[:-1],
            "action": action,
            "next": {
                "observation": obs[1:],
                "reward": torch.ones(n, 1),
                "done": done[:n],
                "terminated": done[:n].clone(),
            },
        },
        batch_size=[n],
    )


@pytest.fixture(scope="session")
def transitions():
    """``transitions(n)``: :func:`cartpole_like` of ``n`` rows, made once per session."""
    made = {}

    def get(n: int) -> TensorDict:
        if n not in made:
            made[n] = cartpole_like(n, seed=n)
        return made[n]

    return get


@pytest.fixture
def filled_buffer(transitions):
    """``filled_buffer(sampler, size, batch_size)``: a ``TensorDictReplayBuffer`` over a
    ``LazyTensorStorage(size)`` that ``size + size // 2`` transitions filled and wrapped."""

    def make(sampler, size: int, batch_size: int) -> TensorDictReplayBuffer:
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(size),
            sampler=sampler,
            batch_size=batch_size,
            generator=torch.Generator().manual_seed(0),
        )
        data = transitions(size + size // 2)
        rb.extend(data[:size])
        rb.extend(data[size:])
        assert len(rb) == size
        return rb

    return make
