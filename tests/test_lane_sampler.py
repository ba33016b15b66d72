"""LaneSampler: a lane of a shared ndim=2 buffer draws what a buffer of its own would.

The oracle is the run's own buffer: one TensorDictReplayBuffer per lane, holding
that lane's column alone, with the same sampler kind and the same seed. Both get
the same writes and the same priority updates; every sample must agree exactly.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer

from torchrl_dqbs import BackwardSampler, LaneSampler, PrioritizedBackwardSampler
from torchrl_dqbs.samplers.batched import BatchedLaneSampler

LANES, CAPACITY = 3, 40


def make_sampler(kind: str):
    if kind == "random":
        return RandomSampler()
    if kind == "backward":
        return BackwardSampler(backward_steps=3)
    steps = 1 if kind == "prioritized_dqn" else 3
    return PrioritizedBackwardSampler(CAPACITY, alpha=0.7, beta=0.4, backward_steps=steps)


def step(t: int, done: torch.Tensor) -> TensorDict:
    """Step t of every lane: action codes lane and time, so rows can be told apart."""
    return TensorDict(
        {
            "action": (torch.arange(LANES) * 10_000 + t).unsqueeze(0),
            "observation": torch.randn(1, LANES, 2),
            ("next", "done"): done.view(1, LANES, 1),
        },
        batch_size=[1, LANES],
    )


@pytest.mark.parametrize("kind", ["random", "backward", "prioritized", "prioritized_dqn"])
def test_each_lane_samples_as_its_own_buffer(kind):
    seeds = [7, 11, 13]
    shared = TensorDictReplayBuffer(
        storage=LazyTensorStorage(CAPACITY * LANES, ndim=2),
        sampler=LaneSampler(
            [make_sampler(kind) for _ in seeds], [torch.Generator().manual_seed(s) for s in seeds]
        ),
        dim_extend=0,
    )
    own = [
        TensorDictReplayBuffer(
            storage=LazyTensorStorage(CAPACITY),
            sampler=make_sampler(kind),
            generator=torch.Generator().manual_seed(s),
        )
        for s in seeds
    ]
    episodes = torch.Generator().manual_seed(0)
    rows = 6 if kind in ("backward", "prioritized") else 4  # a chain: 3 steps of 2 rows
    for t in range(130):  # past the capacity: the ring wraps three times
        data = step(t, torch.rand(LANES, generator=episodes) < 0.15)
        shared.extend(data)
        for lane, rb in enumerate(own):
            rb.extend(data[0, lane : lane + 1])
        if t < 10:
            continue
        sample = shared.sample(rows * LANES).reshape(LANES, rows)
        for lane, rb in enumerate(own):
            expected = rb.sample(rows)
            got = sample[lane]
            assert torch.equal(got["action"], expected["action"]), (t, lane)
            assert torch.equal(got["index"][:, 1], torch.full((rows,), lane))
            for key in set(expected.keys(True, True)) - {"index"}:
                assert torch.equal(got[key], expected[key]), (t, lane, key)
        if kind.startswith("prioritized"):
            # The same new |delta| for the same rows, both ways, the rows in any order (a row
            # drawn twice keeps the delta it gets last): each lane's own buffer gets its rows
            # in the order they come in the shared update.
            index = sample["index"].reshape(-1, 2)
            td_error = (sample["action"] % 97).float().reshape(-1)
            order = torch.randperm(len(index), generator=episodes)
            index, td_error = index[order], td_error[order]
            shared.update_priority(index, td_error)
            for lane, rb in enumerate(own):
                mine = index[:, 1] == lane
                rb.update_priority(index[mine, 0], td_error[mine])


def test_beta_reaches_every_lane():
    sampler = LaneSampler([make_sampler("prioritized") for _ in range(LANES)])
    sampler.beta = 0.25
    assert [s.beta for s in sampler.samplers] == [0.25] * LANES


def test_wrong_storage_is_refused():
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(10), sampler=LaneSampler([RandomSampler(), RandomSampler()])
    )
    with pytest.raises(ValueError, match="ndim=2 TensorStorage of \\[time, 2\\]"):
        rb.extend(TensorDict({"action": torch.arange(4)}, [4]))


def test_dumps_loads_round_trip(tmp_path):
    def make(seeds):
        return TensorDictReplayBuffer(
            storage=LazyTensorStorage(CAPACITY * LANES, ndim=2),
            sampler=LaneSampler(
                [make_sampler("prioritized") for _ in range(LANES)],
                [torch.Generator().manual_seed(s) for s in seeds],
            ),
            dim_extend=0,
        )

    rb = make(range(LANES))
    for t in range(60):
        rb.extend(step(t, torch.tensor([t % 7 == 6, t % 5 == 4, False])))
    sample = rb.sample(6 * LANES)
    rb.update_priority(sample["index"].reshape(-1, 2), torch.arange(18.0))
    rb.dumps(tmp_path)
    loaded = make(range(100, 100 + LANES))  # other generators: the dump carries the lanes' draws
    loaded.loads(tmp_path)
    for _ in range(3):
        assert torch.equal(rb.sample(6 * LANES)["index"], loaded.sample(6 * LANES)["index"])
    state = rb.sampler.state_dict()
    rb.sample(6 * LANES)
    expected = rb.sample(6 * LANES)["index"]
    loaded.sample(6 * LANES)  # drawn ahead of the state ...
    loaded.sampler.load_state_dict(state)  # ... which carries the generators too
    loaded.sample(6 * LANES)
    assert torch.equal(loaded.sample(6 * LANES)["index"], expected)


def lane_samplers(kind: str, n: int) -> list:
    if kind == "prioritized":  # max_capacity: the time slots of a 60-slot storage over 2 lanes
        return [PrioritizedBackwardSampler(30, alpha=0.7, beta=0.4) for _ in range(n)]
    return [make_sampler(kind) for _ in range(n)]


@pytest.mark.parametrize("n", [2, 4])
@pytest.mark.parametrize("kind", ["random", "backward", "prioritized"])
@pytest.mark.parametrize("sampler_class", [LaneSampler, BatchedLaneSampler])
def test_a_storage_of_other_lanes_is_refused(sampler_class, kind, n):
    # BatchedLaneSampler: 2 uniform lanes over 3 never drew lane 2, chains of 2 or 4 lanes
    # returned 36 rows for 24 or 48
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(20 * LANES, ndim=2),
        sampler=sampler_class(lane_samplers(kind, n)),
        dim_extend=0,
    )
    message = rf"ndim=2 TensorStorage of \[time, {n}\] .*batch size \(20, 3\)"
    with pytest.raises(ValueError, match=message) as refused:  # at the first write
        rb.extend(TensorDict({"action": torch.zeros(20, LANES)}, batch_size=[20, LANES]))
    assert "\n" not in str(refused.value)
    with pytest.raises(ValueError, match=message):
        rb.sample(n * 6)


@pytest.mark.parametrize("kind", ["random", "backward", "prioritized"])
@pytest.mark.parametrize("sampler_class", [LaneSampler, BatchedLaneSampler])
def test_an_ndim1_storage_is_refused(sampler_class, kind):
    # BatchedLaneSampler: "not enough values to unpack (expected 2, got 1)"
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(60), sampler=sampler_class(lane_samplers(kind, LANES))
    )
    with pytest.raises(ValueError, match=r"ndim=2 TensorStorage of \[time, 3\].*got ndim=1"):
        rb.extend(TensorDict({"action": torch.arange(20)}, [20]))
    with pytest.raises(ValueError, match=r"ndim=2 TensorStorage of \[time, 3\].*got ndim=1"):
        rb.sample(9)
