"""Chains over a storage on any device: the index arithmetic runs on the storage's device,
and a storage there gives the chains (and priorities) a CPU storage gives.

On the CPU the arithmetic runs on numpy views of the tensors; a storage elsewhere runs it in
torch, which the ``torch`` cases force on the CPU, so that CI (without a GPU) checks that
path against the numpy one. The CUDA cases run where a CUDA device is present and are
skipped elsewhere.
"""

from __future__ import annotations

import contextlib

import pytest
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_dqbs import BackwardSampler, PrioritizedBackwardSampler
from torchrl_dqbs.samplers import _chains, prioritized

DEVICES = [
    "cpu",
    "torch",  # a CPU storage, its chains' index arithmetic in torch as on a GPU
    pytest.param(
        "cuda",
        marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here"),
    ),
]


@contextlib.contextmanager
def arithmetic(device):
    """What a ``DEVICES`` case's buffer runs in: for "torch", no numpy views of its columns
    (a buffer reads them at its first chain or update, so it runs all its calls in this)."""
    if device != "torch":
        yield
        return
    with pytest.MonkeyPatch.context() as patch:
        for module in (_chains, prioritized):
            patch.setattr(module, "_host", lambda values: None)
        yield


def storage_device(device):
    return "cpu" if device == "torch" else device


@pytest.fixture
def buffer(episodes):
    """``buffer(device, prioritized, stepwise=False)``: a backward sampler's buffer on
    ``device`` holding 53 transitions of six episodes (the ring wraps)."""

    def make(device, prioritized, stepwise=False):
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

    return make


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("prioritized", [False, True])
def test_chains_on_the_storage_device_are_the_cpu_chains(
    device, prioritized, assert_true_predecessors, buffer
):
    on_device, on_cpu = buffer(storage_device(device), prioritized), buffer("cpu", prioritized)
    for _ in range(4):
        with arithmetic(device):
            chain = on_device.sample(24)
        reference = on_cpu.sample(24)
        for key in ("backward_step", "chain_restart", ("next", "action"), "index"):
            assert chain[key].device.type == torch.device(storage_device(device)).type, key
            assert torch.equal(chain[key].cpu(), reference[key]), key
        assert_true_predecessors(chain.cpu(), 3)
        if prioritized:
            torch.testing.assert_close(chain["priority_weight"].cpu(), reference["priority_weight"])
            for rb, sample in ((on_device, chain), (on_cpu, reference)):
                sample["td_error"] = (sample["observation"].squeeze(-1) % 7) / 3 + 0.1
                with arithmetic(device if rb is on_device else "cpu"):
                    rb.update_tensordict_priority(sample)
    walked = on_device.sampler._trajectories(on_device.storage, on_device.sampler.action_key)
    assert walked.host == (device == "cpu")
    if prioritized:  # Algorithm 4's sums as each path set them (_sum_tree: no public reader)
        index = list(range(len(on_cpu)))
        assert (
            on_device.sampler._sum_tree[index].tolist() == on_cpu.sampler._sum_tree[index].tolist()
        )


@pytest.mark.parametrize("device", DEVICES)
def test_stepwise_on_the_storage_device(device, buffer):
    with arithmetic(device):
        rb = buffer(storage_device(device), prioritized=True, stepwise=True)
        steps = [rb.sample(6) for _ in range(3)]
    assert rb.sampler._trajectories(rb.storage, "action").host == (device == "cpu")
    assert [int(s["backward_step"].unique()) for s in steps] == [0, 1, 2]
    for later, earlier in zip(steps[1:], steps):
        moved = ~later["chain_restart"]
        assert (later["next", "observation"] == earlier["observation"])[moved].all()
