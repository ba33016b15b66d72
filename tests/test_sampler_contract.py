"""The samplers' contract in other pipelines: a drop-in at backward_steps=1, and never
silently wrong chains whatever the storage, writer or data layout.

TorchRL's own samplers are the oracle for ``backward_steps=1``; hand-built episodes (each
row's observation is its step code, so a predecessor is checkable) for the chains.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import (
    LazyTensorStorage,
    ListStorage,
    PrioritizedSampler,
    RandomSampler,
    ReplayBuffer,
    TensorDictMaxValueWriter,
    TensorDictReplayBuffer,
)
from torchrl.envs.transforms import MultiStepTransform

from torchrl_dqbs import BackwardSampler, LaneSampler, PrioritizedBackwardSampler
from torchrl_dqbs.samplers.batched import BatchedLaneSampler
from torchrl_dqbs.samplers.paper import LowestPriorityWriter, PaperPrioritizedSampler

# -- backward_steps=1 is TorchRL's sampler --------------------------------------


@pytest.mark.parametrize("storage", ["list", "tensor"])
def test_uniform_k1_draws_what_random_sampler_draws(storage):
    def buffer(sampler):
        store = ListStorage(50) if storage == "list" else LazyTensorStorage(50)
        rb = ReplayBuffer(storage=store, sampler=sampler, batch_size=7)
        rb.set_rng(torch.Generator().manual_seed(3))
        rb.extend(torch.arange(40.0))  # plain tensors, no action key, no episode ends
        return rb

    ours, stock = buffer(BackwardSampler(backward_steps=1)), buffer(RandomSampler())
    for _ in range(5):
        (a, info_a), (b, info_b) = ours.sample(return_info=True), stock.sample(return_info=True)
        assert torch.equal(a, b)
        assert info_a.keys() == info_b.keys()


@pytest.mark.parametrize("storage", ["list", "tensor"])
def test_prioritized_k1_is_prioritized_sampler(storage):
    def buffer(sampler):
        store = ListStorage(30) if storage == "list" else LazyTensorStorage(30)
        rb = TensorDictReplayBuffer(
            storage=store, sampler=sampler, batch_size=6, generator=torch.Generator().manual_seed(5)
        )
        rb.extend(TensorDict({"x": torch.arange(20.0)}, batch_size=[20]))
        return rb

    ours = buffer(
        PrioritizedBackwardSampler(30, 0.7, 0.5, backward_steps=1, squared_td_error=False)
    )
    stock = buffer(PrioritizedSampler(30, 0.7, 0.5))
    priority = torch.linspace(0.1, 3.0, 20)
    for rb in (ours, stock):  # without a storage, as TorchRL allows for a 1-D index
        rb.sampler.update_priority(torch.arange(20), priority)
    for _ in range(4):
        a, b = ours.sample(), stock.sample()
        assert set(a.keys(True)) == set(b.keys(True))
        assert torch.equal(a["index"], b["index"])
        torch.testing.assert_close(a["priority_weight"], b["priority_weight"])
        for rb, sample in ((ours, a), (stock, b)):
            sample["td_error"] = sample["x"] / 10 + 0.01
            rb.update_tensordict_priority(sample)


def test_prioritized_k1_squared_convention_takes_the_root():
    ours = PrioritizedBackwardSampler(10, 1.0, 1.0, backward_steps=1)
    stock = PrioritizedSampler(10, 1.0, 1.0)
    ours.update_priority(torch.arange(3), torch.tensor([4.0, 9.0, 16.0]))  # squared TD errors
    stock.update_priority(torch.arange(3), torch.tensor([2.0, 3.0, 4.0]))
    assert ours.default_priority == stock.default_priority == 4.0


def test_chain_without_storage_is_refused():
    sampler = PrioritizedBackwardSampler(10, 1.0, 1.0, backward_steps=2)
    with pytest.raises(RuntimeError, match="needs the storage to find predecessors"):
        sampler.update_priority(torch.arange(3), torch.ones(3))


def test_attached_to_a_filled_storage_priorities_start_as_torchrl_does(episodes):
    storage = LazyTensorStorage(40)
    storage.set(torch.arange(12), episodes([5, 7]))
    ours = PrioritizedBackwardSampler(40, 0.5, 1.0, backward_steps=3)
    rb = TensorDictReplayBuffer(storage=storage, sampler=ours, batch_size=9)
    stock = PrioritizedSampler(40, 0.5, 1.0)
    TensorDictReplayBuffer(storage=storage, sampler=stock)
    assert ours.default_priority == stock.default_priority == 1.0
    # every priority equal: every importance weight is 1
    assert torch.equal(rb.sample()["priority_weight"], torch.ones(9))


# -- never silently wrong chains -------------------------------------------------


def test_episode_ends_without_done_come_from_terminated_or_truncated(
    assert_true_predecessors, episodes
):
    def chains(ends):
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(100),
            sampler=BackwardSampler(backward_steps=3),
            batch_size=30,
            generator=torch.Generator().manual_seed(0),
        )
        rb.extend(episodes([4, 6, 3, 5], ends=ends))
        return [rb.sample() for _ in range(5)]

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an end signal exists: no warning
        with_done, without = chains(("done",)), chains(("terminated", "truncated"))
    for a, b in zip(with_done, without):
        assert torch.equal(a["index"], b["index"])
        assert_true_predecessors(b, 3)


def test_no_end_signal_warns_once(episodes):
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(50), sampler=BackwardSampler(backward_steps=2), batch_size=4
    )
    rb.extend(episodes([10], ends=()))
    with pytest.warns(UserWarning, match="one trajectory"):
        rb.sample()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rb.sample()
    # saying the data has no episode ends is not warned about
    quiet = TensorDictReplayBuffer(
        storage=LazyTensorStorage(50),
        batch_size=4,
        sampler=BackwardSampler(backward_steps=2, end_key=None, traj_key=None),
    )
    quiet.extend(episodes([10], ends=()))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        quiet.sample()


def test_end_keys_union_and_exclusive_with_end_key(assert_true_predecessors, episodes):
    data = episodes([3, 4], ends=())
    data["next", "crashed"] = torch.zeros(7, 1, dtype=torch.bool)
    data["next", "crashed"][2] = True  # the first episode's end
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(20),
        batch_size=8,
        sampler=BackwardSampler(backward_steps=2, end_keys=[("next", "crashed"), ("next", "gone")]),
    )
    rb.extend(data)
    for _ in range(10):
        assert_true_predecessors(rb.sample(), 2)
    with pytest.raises(ValueError, match="exclusive"):
        BackwardSampler(backward_steps=2, end_key="x", end_keys=["y"])


@pytest.mark.parametrize("prioritized", [False, True])
def test_writer_out_of_time_order_is_refused(prioritized, episodes):
    sampler = (
        PrioritizedBackwardSampler(8, 1.0, 1.0, backward_steps=2)
        if prioritized
        else BackwardSampler(backward_steps=2)
    )
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(8),
        sampler=sampler,
        batch_size=4,
        writer=TensorDictMaxValueWriter(rank_key="score"),
    )
    data = episodes([6, 6])
    data["score"] = torch.tensor([5.0, 1, 7, 3, 8, 2, 6, 4, 9, 0.5, 10, 11])
    for row in data.split(1):  # full after 8: the writer replaces the lowest score's slot
        rb.extend(row)
    with pytest.raises(RuntimeError, match="writes in time order"):
        rb.sample()
    # no chain, no claim on the order: the stock behaviour
    drop_in = TensorDictReplayBuffer(
        storage=LazyTensorStorage(8),
        sampler=BackwardSampler(backward_steps=1),
        batch_size=4,
        writer=TensorDictMaxValueWriter(rank_key="score"),
    )
    for row in data.split(1):
        drop_in.extend(row)
    assert drop_in.sample().shape == (4,)


def test_round_robin_wraps_are_in_order(assert_true_predecessors, episodes):
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(7), sampler=BackwardSampler(backward_steps=3), batch_size=6
    )
    data = episodes([5, 9, 4, 8])
    for chunk in data.split([1, 7, 3, 5, 10]):  # wraps inside and between writes
        rb.extend(chunk)
        if len(rb) >= 3:
            assert_true_predecessors(rb.sample(), 3)


def test_n_step_data_is_refused(episodes):
    data = episodes([6, 6])
    data["next", "terminated"] = data["next", "done"].clone()
    data["next", "truncated"] = torch.zeros_like(data["next", "done"])
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(30),
        sampler=BackwardSampler(backward_steps=2),
        batch_size=4,
        transform=MultiStepTransform(n_steps=3, gamma=0.9),
    )
    rb.extend(data)
    rb.extend(data)
    with pytest.raises(ValueError, match="n-step data"):
        rb.sample()


def test_chain_keys_false_writes_only_the_next_action(episodes):
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(30),
        batch_size=6,
        sampler=BackwardSampler(backward_steps=3, chain_keys=False),
    )
    data = episodes([5, 5])
    rb.extend(data)
    sample = rb.sample()
    added = set(sample.keys(True, True)) - set(data.keys(True, True))
    assert added == {("next", "action"), "index"}


@pytest.mark.parametrize("prioritized", [False, True])
def test_stepwise_hands_out_the_chain_one_step_a_call(prioritized, episodes):
    def buffer(stepwise):
        sampler = (
            PrioritizedBackwardSampler(60, 0.6, 0.4, backward_steps=3, stepwise=stepwise)
            if prioritized
            else BackwardSampler(backward_steps=3, stepwise=stepwise)
        )
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(60),
            sampler=sampler,
            generator=torch.Generator().manual_seed(1),
        )
        rb.extend(episodes([7, 9, 5, 8]))
        return rb

    whole, stepwise = buffer(False), buffer(True)
    for _ in range(3):
        chain = whole.sample(15).reshape(3, 5)
        for j in range(3):
            step = stepwise.sample(5)
            assert (step["backward_step"] == j).all()
            for key in ("index", ("next", "action"), "chain_restart"):
                assert torch.equal(step[key], chain[j][key])
            if prioritized:
                torch.testing.assert_close(step["priority_weight"], chain[j]["priority_weight"])
    # a write ends the chain being handed out: the next call starts a new one
    assert (stepwise.sample(5)["backward_step"] == 0).all()
    stepwise.extend(episodes([3]))
    assert (stepwise.sample(5)["backward_step"] == 0).all()


@pytest.mark.parametrize("kind", ["uniform", "prioritized", "paper"])
def test_empty_ends_the_chain_being_handed_out(kind, episodes, assert_true_predecessors):
    """After rb.empty() mid-chain, the next sample starts a chain at step 0 over the new data."""
    if kind == "paper":
        sampler = PaperPrioritizedSampler(60, 0.6, 0.4, backward_steps=3, stepwise=True)
        writer = {"writer": LowestPriorityWriter(sampler)}
    else:
        sampler = (
            PrioritizedBackwardSampler(60, 0.6, 0.4, backward_steps=3, stepwise=True)
            if kind == "prioritized"
            else BackwardSampler(backward_steps=3, stepwise=True)
        )
        writer = {}
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(60),
        sampler=sampler,
        generator=torch.Generator().manual_seed(1),
        **writer,
    )
    rb.extend(episodes([7, 9, 5, 8]))
    assert (rb.sample(5)["backward_step"] == 0).all()  # a chain in progress
    rb.empty()
    assert rb.state_dict()["_sampler"]["chain"] is None  # forgotten, not only overwritten
    new = episodes([6, 6])
    for key in ("observation", ("next", "observation")):
        new[key] += 1000  # observation = 1000 + 100 * episode + step: the new data's
    rb.extend(new)
    steps = [rb.sample(5) for _ in range(3)]
    assert [s["backward_step"].unique().tolist() for s in steps] == [[0], [1], [2]]
    assert all((s["index"] < 12).all() and (s["observation"] >= 1000).all() for s in steps)
    assert_true_predecessors(torch.cat(steps), 3)


@pytest.mark.parametrize("how", ["state_dict", "dumps"])
@pytest.mark.parametrize("prioritized", [False, True])
def test_a_state_taken_mid_chain_goes_on_with_the_chain(prioritized, how, tmp_path, episodes):
    # the state dropped the chain in progress: the loaded buffer handed out a new step 0
    def buffer():
        sampler = (
            PrioritizedBackwardSampler(60, 0.6, 0.4, backward_steps=3, stepwise=True)
            if prioritized
            else BackwardSampler(backward_steps=3, stepwise=True)
        )
        return TensorDictReplayBuffer(
            storage=LazyTensorStorage(60),
            sampler=sampler,
            generator=torch.Generator().manual_seed(1),
        )

    rb, loaded = buffer(), buffer()
    rb.extend(episodes([7, 9, 5, 8]))
    assert (rb.sample(5)["backward_step"] == 0).all()
    if how == "state_dict":
        state = rb.state_dict()
        # the chain is plain tensors and containers (a BackwardSampler's whole state is)
        part = state["_sampler"] if not prioritized else state["_sampler"]["chain"]
        buffer_file = tmp_path / "part.pt"
        torch.save(part, buffer_file)
        part = torch.load(buffer_file, weights_only=True)
        state["_sampler"] = part if not prioritized else {**state["_sampler"], "chain": part}
        loaded.load_state_dict(state)
    else:
        rb.dumps(tmp_path / "rb")
        loaded.loads(tmp_path / "rb")
    for step in [1, 2, 0, 1]:  # the chain's steps 1 and 2, then the next chain's
        ours, theirs = rb.sample(5), loaded.sample(5)
        assert (theirs["backward_step"] == step).all()
        for key in ("index", ("next", "action"), "chain_restart", "successor_valid"):
            assert torch.equal(theirs[key], ours[key])
        if prioritized:
            assert torch.equal(theirs["priority_weight"], ours["priority_weight"])


@pytest.mark.parametrize("end_key", [("next", "done"), ["next", "done"], "x", None])
@pytest.mark.parametrize("prioritized", [False, True])
def test_end_key_and_end_keys_are_exclusive_whatever_the_end_key(prioritized, end_key):
    # end_key=("next", "done") (its default, passed) beside end_keys was dropped without a word
    sampler_class, args = (
        (PrioritizedBackwardSampler, (20, 0.6, 0.4)) if prioritized else (BackwardSampler, ())
    )
    with pytest.raises(ValueError, match="end_key and end_keys are exclusive") as refused:
        sampler_class(*args, end_key=end_key, end_keys=[("next", "crashed")])
    assert "\n" not in str(refused.value)
    assert sampler_class(*args, end_keys=[("next", "crashed")]).end_keys == (("next", "crashed"),)
    assert sampler_class(*args, end_key=end_key).end_key == (
        tuple(end_key) if isinstance(end_key, list) else end_key
    )


@pytest.mark.parametrize("prioritized", [False, True])
def test_chains_over_a_meta_storage_are_refused(prioritized, episodes):
    # torch.nonzero's NotImplementedError; a chain reads the data, which "meta" does not hold
    def buffer(k):
        sampler = (
            PrioritizedBackwardSampler(40, 0.6, 0.4, backward_steps=k)
            if prioritized
            else BackwardSampler(backward_steps=k)
        )
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(40, device="meta"), sampler=sampler, batch_size=6
        )
        rb.extend(episodes([7, 9]))
        return rb

    with pytest.raises(ValueError, match="device 'meta'") as refused:
        buffer(3).sample()
    assert "\n" not in str(refused.value)
    assert buffer(1).sample().device == torch.device("meta")  # as TorchRL's samplers sample


def test_chains_refuse_a_write_past_max_capacity(episodes):
    # an IndexError from the write (a stored delta past max_capacity)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(20),
        sampler=PrioritizedBackwardSampler(10, 0.6, 0.4, backward_steps=3),
        batch_size=6,
    )
    rb.extend(episodes([4, 4]))  # within max_capacity: written (sampling refuses it)
    message = r"max_capacity=10\) over a storage of max_size=20 \(15 transitions written\)"
    with pytest.raises(ValueError, match=message) as refused:
        rb.extend(episodes([7]))  # 15 rows: past slot 9
    assert "\n" not in str(refused.value)


SAMPLERS = {
    "BackwardSampler": lambda: BackwardSampler(backward_steps=3, stepwise=True),
    "PrioritizedBackwardSampler": lambda: PrioritizedBackwardSampler(40, 0.6, 0.4),
    "LaneSampler": lambda: LaneSampler([BackwardSampler() for _ in range(2)]),
    "BatchedLaneSampler": lambda: BatchedLaneSampler(
        [PrioritizedBackwardSampler(20, 0.6, 0.4) for _ in range(2)]
    ),
}


@pytest.mark.parametrize("loader, source", [(a, b) for a in SAMPLERS for b in SAMPLERS if a != b])
def test_a_state_of_another_sampler_type_is_refused(loader, source):
    # KeyError '_alpha' / 'lanes', or (BackwardSampler) a state loaded that is not its own
    with pytest.raises(ValueError, match=f"{loader}.load_state_dict: the state is of another"):
        SAMPLERS[loader]().load_state_dict(SAMPLERS[source]().state_dict())
    with pytest.raises(ValueError) as refused:
        SAMPLERS[loader]().load_state_dict(SAMPLERS[source]().state_dict())
    assert "\n" not in str(refused.value)
    SAMPLERS[loader]().load_state_dict(SAMPLERS[loader]().state_dict())  # its own loads


@pytest.mark.parametrize(
    "sampler, stock",
    [
        (lambda: BackwardSampler(), RandomSampler),
        (
            lambda: PrioritizedBackwardSampler(40, 0.6, 0.4),
            lambda: PrioritizedSampler(40, 0.6, 0.4),
        ),
    ],
)
def test_the_stock_samplers_state_still_loads(sampler, stock):
    sampler().load_state_dict(stock().state_dict())
