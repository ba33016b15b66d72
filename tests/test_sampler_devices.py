"""Chains over a storage on any device: the index arithmetic runs on the storage's device,
and a storage there gives the chains (and priorities) a CPU storage gives.

The CUDA cases run where a CUDA device is present and are skipped elsewhere.
"""

from __future__ import annotations

import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from tests.test_sampler_contract import assert_true_predecessors, episodes
from torchrl_dqbs import BackwardSampler, PrioritizedBackwardSampler

DEVICES = [
    "cpu",
    pytest.param(
        "cuda",
        marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here"),
    ),
]


def buffer(device, prioritized, stepwise=False):
    sampler = (
        PrioritizedBackwardSampler(50, 0.6, 0.4, backward_steps=3, stepwise=stepwise)
        if prioritized
        else BackwardSampler(backward_steps=3, stepwise=stepwise)
    )
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(50, device=device),
        sampler=sampler,
        generator=torch.Generator().manual_seed(7),
    )
    data = episodes([9, 4, 12, 7, 15, 6])  # 53 transitions: the ring wraps
    for chunk in data.split(10):
        rb.extend(chunk)
    return rb


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("prioritized", [False, True])
def test_chains_on_the_storage_device_are_the_cpu_chains(device, prioritized):
    on_device, on_cpu = buffer(device, prioritized), buffer("cpu", prioritized)
    for _ in range(4):
        chain, reference = on_device.sample(24), on_cpu.sample(24)
        for key in ("backward_step", "chain_restart", ("next", "action"), "index"):
            assert chain[key].device.type == torch.device(device).type, key
            assert torch.equal(chain[key].cpu(), reference[key]), key
        assert_true_predecessors(chain.cpu(), 3)
        if prioritized:
            torch.testing.assert_close(chain["priority_weight"].cpu(), reference["priority_weight"])
            for rb, sample in ((on_device, chain), (on_cpu, reference)):
                sample["td_error"] = (sample["observation"].squeeze(-1) % 7) / 3 + 0.1
                rb.update_tensordict_priority(sample)


@pytest.mark.parametrize("device", DEVICES)
def test_stepwise_on_the_storage_device(device):
    rb = buffer(device, prioritized=True, stepwise=True)
    steps = [rb.sample(6) for _ in range(3)]
    assert [int(s["backward_step"].unique()) for s in steps] == [0, 1, 2]
    for later, earlier in zip(steps[1:], steps):
        moved = ~later["chain_restart"]
        assert (later["next", "observation"] == earlier["observation"])[moved].all()
