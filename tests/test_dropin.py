"""The samplers as exact drop-ins for TorchRL's at ``backward_steps=1``, and their refusals.

TorchRL's ``RandomSampler`` and ``PrioritizedSampler`` are the oracle: the same constructor
(positional order and defaults), the same draws after loading a stock sampler's state, the
same handling of a storage larger than ``max_capacity``. A pickled buffer is checked against
the original. Bad inputs are refused with one line naming the argument.
"""

from __future__ import annotations

import copy
import inspect
import pickle

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import (
    LazyTensorStorage,
    ListStorage,
    PrioritizedSampler,
    RandomSampler,
    ReplayBuffer,
    TensorDictReplayBuffer,
)

from torchrl_dqbs import BackwardSampler, LaneSampler, PrioritizedBackwardSampler

# -- the constructors ------------------------------------------------------------------


def positional(cls) -> list[tuple[str, object]]:
    return [
        (p.name, p.default)
        for p in inspect.signature(cls.__init__).parameters.values()
        if p.kind is p.POSITIONAL_OR_KEYWORD and p.name != "self"
    ]


@pytest.mark.parametrize(
    "ours, stock",
    [(BackwardSampler, RandomSampler), (PrioritizedBackwardSampler, PrioritizedSampler)],
)
def test_positional_arguments_are_torchrls_with_its_defaults(ours, stock):
    assert positional(ours) == positional(stock)
    assert inspect.signature(ours.__init__).parameters["backward_steps"].kind is (
        inspect.Parameter.KEYWORD_ONLY
    )


def test_prioritized_positional_call_means_what_it_means_for_torchrl():
    args = (10, 0.7, 0.5, 1e-3, torch.float64, "min", True)
    ours, stock = PrioritizedBackwardSampler(*args, backward_steps=1), PrioritizedSampler(*args)
    for attribute in ("_eps", "dtype", "reduction", "_max_priority_within_buffer"):
        assert getattr(ours, attribute) == getattr(stock, attribute)
    assert PrioritizedBackwardSampler(10, 0.7, 0.5)._eps == PrioritizedSampler(10, 0.7, 0.5)._eps


def test_backward_steps_is_keyword_only():
    with pytest.raises(TypeError, match="positional"):
        BackwardSampler(3)
    with pytest.raises(NotImplementedError, match="dtype 3"):  # the fifth is TorchRL's dtype
        PrioritizedBackwardSampler(10, 0.7, 0.5, 1e-8, 3)


# -- a stock sampler's state loads at k=1 ------------------------------------------------


def tensordict_buffer(sampler, size=30, seed=5, storage=None):
    return TensorDictReplayBuffer(
        storage=storage if storage is not None else LazyTensorStorage(size),
        sampler=sampler,
        batch_size=6,
        generator=torch.Generator().manual_seed(seed),
    )


def test_random_sampler_state_loads_at_k1():
    stock = tensordict_buffer(RandomSampler())
    stock.extend(TensorDict({"x": torch.arange(20.0)}, batch_size=[20]))
    ours = tensordict_buffer(BackwardSampler(backward_steps=1))
    ours.load_state_dict(stock.state_dict())
    for _ in range(3):
        assert torch.equal(ours.sample()["index"], stock.sample()["index"])


def test_prioritized_sampler_state_loads_at_k1():
    def filled(sampler):
        rb = tensordict_buffer(sampler)
        rb.extend(TensorDict({"x": torch.arange(20.0)}, batch_size=[20]))
        return rb

    stock = filled(PrioritizedSampler(30, 0.7, 0.5))
    stock.update_priority(torch.arange(20), torch.linspace(0.1, 3.0, 20))
    ours = filled(PrioritizedBackwardSampler(30, 0.7, 0.5, backward_steps=1))
    ours.load_state_dict(stock.state_dict())
    for _ in range(3):
        a, b = ours.sample(), stock.sample()
        assert torch.equal(a["index"], b["index"])
        torch.testing.assert_close(a["priority_weight"], b["priority_weight"])


# -- storages larger than max_capacity -------------------------------------------------


@pytest.mark.parametrize("squared", [True, False])
def test_storage_larger_than_max_capacity_is_taken_as_torchrl_takes_it(squared):
    def filled(sampler):
        # ListStorage() holds any number of items; the trees have 10 slots
        rb = ReplayBuffer(
            storage=ListStorage(), sampler=sampler, batch_size=4,
            generator=torch.Generator().manual_seed(0),
        )  # fmt: skip
        rb.extend(torch.arange(20))
        return rb

    priority = torch.arange(20.0) + 1
    ours = filled(
        PrioritizedBackwardSampler(10, 0.7, 0.5, backward_steps=1, squared_td_error=squared)
    )
    stock = filled(PrioritizedSampler(10, 0.7, 0.5))
    ours.update_priority(torch.arange(20), priority**2 if squared else priority)
    stock.update_priority(torch.arange(20), priority)
    for _ in range(3):
        (a, info_a), (b, info_b) = ours.sample(return_info=True), stock.sample(return_info=True)
        assert torch.equal(a, b)
        torch.testing.assert_close(info_a["priority_weight"], info_b["priority_weight"])


def test_chains_over_a_storage_larger_than_max_capacity_are_refused(episodes):
    rb = tensordict_buffer(
        PrioritizedBackwardSampler(10, 0.7, 0.5, backward_steps=2), storage=LazyTensorStorage(30)
    )
    rb.extend(episodes([5, 5]))
    with pytest.raises(ValueError, match="max_capacity=10.*max_size=30.*max_capacity=30"):
        rb.sample()
    with pytest.raises(ValueError, match="max_capacity=10.*max_size=30"):
        rb.update_priority(torch.arange(3), torch.ones(3))


# -- a pickled buffer continues as the original -----------------------------------------


def chain_samplers():
    return {
        "uniform": lambda: BackwardSampler(backward_steps=3),
        "stepwise": lambda: BackwardSampler(backward_steps=3, stepwise=True),
        "prioritized": lambda: PrioritizedBackwardSampler(40, 0.7, 0.5, backward_steps=3),
    }


@pytest.mark.parametrize("kind", list(chain_samplers()))
@pytest.mark.parametrize("duplicate", ["pickle", "deepcopy"])
def test_a_pickled_buffer_continues_exactly_as_the_original(kind, duplicate, episodes):
    rb = tensordict_buffer(chain_samplers()[kind](), size=40, seed=0)
    rb.extend(episodes([3, 2, 5, 4, 3]))
    rb.sample(12)  # stepwise: the copy is taken inside a chain
    twin = pickle.loads(pickle.dumps(rb)) if duplicate == "pickle" else copy.deepcopy(rb)
    for writes in ([2, 3, 4, 2], [6, 1, 5]):  # the second wraps the ring
        for buffer in (rb, twin):
            buffer.extend(episodes(writes))
        for _ in range(4):
            a, b = rb.sample(12), twin.sample(12)
            assert torch.equal(a["index"], b["index"])
            assert torch.equal(a["chain_restart"], b["chain_restart"])  # the restart anchors
            if kind == "prioritized":
                for buffer, sample in ((rb, a), (twin, b)):
                    sample["td_error"] = sample["observation"].squeeze(-1) / 100
                    buffer.update_tensordict_priority(sample)


@pytest.mark.parametrize("steps", [(2, 2), (2, 3)])  # alike lanes walk at once, others apart
def test_a_pickled_lane_buffer_continues_exactly_as_the_original(steps):
    def lane_data(t):
        return TensorDict(
            {
                "observation": torch.tensor([[t, 100 + t]], dtype=torch.float32).unsqueeze(-1),
                "action": torch.tensor([[t % 2, (t + 1) % 2]]),
                ("next", "done"): torch.tensor([[t % 5 == 4, t % 7 == 6]]).unsqueeze(-1),
            },
            batch_size=[1, 2],
        )

    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(2 * 30, ndim=2),
        sampler=LaneSampler(
            [BackwardSampler(backward_steps=k) for k in steps],
            [torch.Generator().manual_seed(s) for s in (1, 2)],
        ),
        dim_extend=0,
    )
    for t in range(20):
        rb.extend(lane_data(t))
    rb.sample(12)
    twin = pickle.loads(pickle.dumps(rb))
    for t in range(20, 45):  # wraps the ring
        for buffer in (rb, twin):
            buffer.extend(lane_data(t))
        a, b = rb.sample(12), twin.sample(12)
        assert torch.equal(a["observation"], b["observation"])


# -- refusals --------------------------------------------------------------------------


@pytest.fixture
def prioritized_buffer(episodes):
    """``prioritized_buffer(k)``: a PrioritizedBackwardSampler's buffer holding two episodes."""

    def make(k):
        rb = tensordict_buffer(PrioritizedBackwardSampler(30, 0.7, 0.5, backward_steps=k))
        rb.extend(episodes([5, 5]))
        return rb

    return make


@pytest.mark.parametrize("k", [1, 3])
@pytest.mark.parametrize(
    "index, error, message",
    [
        (torch.tensor([0, -2]), ValueError, "index must be >= 0 \\(or -1.*got -2"),
        (torch.tensor([0.0, 1.7]), TypeError, "index must hold integers.*float32"),
        (1.7, TypeError, "index must hold integers"),
    ],
)
def test_update_priority_refuses_negative_and_float_indices(
    k, index, error, message, prioritized_buffer
):
    rb = prioritized_buffer(k)
    with pytest.raises(error, match=f"PrioritizedBackwardSampler.update_priority: {message}"):
        rb.update_priority(index, torch.ones(torch.as_tensor(index).numel()))


def test_update_priority_skips_minus_one_as_torchrl_does():
    ours = PrioritizedBackwardSampler(10, 0.7, 0.5, backward_steps=1, squared_td_error=False)
    stock = PrioritizedSampler(10, 0.7, 0.5)
    for sampler in (ours, stock):
        sampler.update_priority(torch.tensor([0, -1, 2]), torch.tensor([1.0, 50.0, 3.0]))
    assert ours.default_priority == stock.default_priority == 3.0
    slots = torch.arange(10)
    assert torch.equal(
        torch.as_tensor(ours._sum_tree[slots]), torch.as_tensor(stock._sum_tree[slots])
    )


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"alpha": float("nan")}, "alpha must be a finite number >= 0, got alpha=nan"),
        ({"alpha": -1.0}, "alpha must be a finite number >= 0"),
        ({"beta": float("inf")}, "beta must be a finite number >= 0, got beta=inf"),
        ({"eps": 0.0}, "eps must be a finite number > 0.*got eps=0.0"),
        ({"eps": -1e-3}, "eps must be a finite number > 0"),
    ],
)
def test_prioritized_arguments_are_checked_at_construction(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PrioritizedBackwardSampler(**{"max_capacity": 10, "alpha": 0.7, "beta": 0.5, **kwargs})


def test_lane_sampler_refuses_one_sampler_for_several_lanes():
    sampler = BackwardSampler(backward_steps=2)
    with pytest.raises(ValueError, match="samplers holds one sampler object for several lanes"):
        LaneSampler([sampler, sampler])


@pytest.mark.parametrize("batch_size", [3.0, True, "4", 0])
@pytest.mark.parametrize("kind", ["k1", "chains", "prioritized", "lanes"])
def test_sample_refuses_a_batch_size_that_is_not_a_positive_int(
    batch_size, kind, episodes, prioritized_buffer
):
    if kind == "lanes":
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(2 * 10, ndim=2),
            sampler=LaneSampler([RandomSampler(), RandomSampler()]),
            dim_extend=0,
        )
        rb.extend(TensorDict({"x": torch.zeros(5, 2)}, batch_size=[5, 2]))
        name = "LaneSampler"
    elif kind == "prioritized":
        rb, name = prioritized_buffer(3), "PrioritizedBackwardSampler"
    else:
        rb = tensordict_buffer(BackwardSampler(backward_steps=1 if kind == "k1" else 3))
        rb.extend(episodes([5, 5]))
        name = "BackwardSampler"
    error = ValueError if batch_size == 0 else TypeError
    with pytest.raises(error, match=f"{name}.sample: batch_size must be an int >= 1, got"):
        rb.sample(batch_size)
