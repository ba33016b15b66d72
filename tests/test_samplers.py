"""BackwardSampler / PrioritizedBackwardSampler against an independent oracle.

Every stored record names its own episode and step (``episode``, ``step``),
so the truth about predecessors is known without looking at storage slots:
the predecessor of (e, s) is (e, s - 1), and it exists iff that record is
still stored. The samplers only see ``("next", "done")`` (and trajectory ids
where given), so the two are independent.
"""

from __future__ import annotations

import pickle
import tempfile

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from torchrl_dqbs import BackwardSampler, PrioritizedBackwardSampler

torch.set_num_threads(1)

STEP_CODE = 1000  # action = episode * STEP_CODE + step: unique per record


def make_stream(lengths: list[int], lane: int, last_open: bool) -> TensorDict:
    """Episodes of the given lengths, back to back; the last may be unfinished."""
    episode, step, done = [], [], []
    for e, length in enumerate(lengths):
        eid = lane * 100 + e
        episode += [eid] * length
        step += list(range(length))
        done += [False] * (length - 1) + [not (last_open and e == len(lengths) - 1)]
    episode = torch.tensor(episode)
    step = torch.tensor(step)
    return TensorDict(
        {
            "episode": episode,
            "step": step,
            "action": episode * STEP_CODE + step,
            "observation": torch.stack([episode, step], -1).float(),
            ("next", "done"): torch.tensor(done).unsqueeze(-1),
            ("collector", "traj_ids"): episode,
        },
        batch_size=[len(episode)],
    )


def make_storage(kind: str, capacity: int, ndim: int):
    if kind == "memmap":
        return LazyMemmapStorage(capacity, ndim=ndim, scratch_dir=tempfile.mkdtemp())
    return LazyTensorStorage(capacity, ndim=ndim)


def fill(rb, streams: list[TensorDict], chunks: list[int], time_major: bool = False) -> None:
    """Extends the buffer with the lanes' streams in chunks of time steps.

    Lanes go in as ``[lanes, time]`` along ``dim_extend=1``, or ``time_major`` as
    ``[time, lanes]`` along ``dim_extend=0``, the form that takes one step of a batched
    env at a time.
    """
    total = streams[0].shape[0]
    # TorchRL 0.14.1 cannot extend an ndim=2 buffer by one time step at a time along
    # dim_extend=1 (TensorDictReplayBuffer._set_index_in_td mis-shapes the index): lanes get >= 2.
    shortest = 1 if len(streams) == 1 or time_major else 2
    start, c = 0, 0
    while start < total:
        size = max(shortest, chunks[c % len(chunks)])
        c += 1
        end = min(total, start + size)
        if 0 < total - end < shortest:
            end = total
        if len(streams) == 1:
            rb.extend(streams[0][start:end])
        else:
            rb.extend(torch.stack([s[start:end] for s in streams], 1 if time_major else 0))
        start = end


def stored_records(rb) -> set[tuple[int, int]]:
    data = rb.storage[:]
    return set(zip(data["episode"].reshape(-1).tolist(), data["step"].reshape(-1).tolist()))


def check_chain(chain: TensorDict, k: int, stored: set[tuple[int, int]]) -> None:
    """Every row against the oracle."""
    b = chain.shape[0] // k
    steps = chain.reshape(k, b)
    assert (steps["backward_step"] == torch.arange(k).unsqueeze(-1)).all()
    for j in range(k):
        step = steps[j]
        for c in range(b):
            e, s = int(step["episode"][c]), int(step["step"][c])
            assert (e, s) in stored
            next_action = int(step["next", "action"][c])
            successor_stored = (e, s + 1) in stored
            if j == 0:
                assert bool(step["successor_valid"][c]) == successor_stored
                if successor_stored:
                    assert next_action == e * STEP_CODE + s + 1
                continue
            # a backward row is always paired with its true, stored successor
            assert successor_stored, (e, s)
            assert next_action == e * STEP_CODE + s + 1
            later = steps[j - 1]
            le, ls = int(later["episode"][c]), int(later["step"][c])
            if bool(step["chain_restart"][c]):
                # restarts only where the previous row truly has no stored predecessor
                assert (le, ls - 1) not in stored
            else:
                assert (e, s + 1) == (le, ls)


episode_lengths = st.lists(st.integers(1, 9), min_size=1, max_size=12)


@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(
    data=st.data(),
    lanes=st.sampled_from([1, 1, 2, 3]),
    capacity_per_lane=st.integers(2, 40),
    chunks=st.lists(st.integers(1, 11), min_size=1, max_size=4),
    k=st.integers(2, 5),  # k=1 is the stock samplers: tests/test_sampler_contract.py
    b=st.integers(1, 6),
    kind=st.sampled_from(["tensor", "tensor", "memmap"]),
    prioritized=st.booleans(),
    use_traj_key=st.booleans(),
    last_open=st.booleans(),
    time_major=st.booleans(),
)
def test_chains_match_oracle(
    data,
    lanes,
    capacity_per_lane,
    chunks,
    k,
    b,
    kind,
    prioritized,
    use_traj_key,
    last_open,
    time_major,
):
    streams = []
    for lane in range(lanes):
        lengths = data.draw(episode_lengths)
        streams.append(make_stream(lengths, lane, last_open))
    # lanes must be time-aligned: truncate to the shortest stream
    horizon = min(s.shape[0] for s in streams)
    if lanes > 1 and horizon < 2:
        return
    streams = [s[:horizon] for s in streams]
    if not use_traj_key:
        for s in streams:
            del s["collector"]
    ndim = 1 if lanes == 1 else 2
    capacity = capacity_per_lane * lanes
    traj_key = ("collector", "traj_ids") if use_traj_key else None
    if prioritized:
        sampler = PrioritizedBackwardSampler(
            capacity, alpha=0.7, beta=0.5, backward_steps=k, traj_key=traj_key
        )
    else:
        sampler = BackwardSampler(backward_steps=k, traj_key=traj_key)
    rb = TensorDictReplayBuffer(
        storage=make_storage(kind, capacity, ndim),
        sampler=sampler,
        batch_size=k * b,
        dim_extend=(0 if time_major else 1) if ndim == 2 else None,
        generator=torch.Generator().manual_seed(0),
    )
    fill(rb, streams, chunks, time_major)
    stored = stored_records(rb)
    has_predecessor = any((e, s - 1) in stored for e, s in stored)
    if k > 1 and not has_predecessor:
        with pytest.raises(ValueError, match="no stored transition has a predecessor"):
            rb.sample()
        return
    for _ in range(3):
        chain = rb.sample()
        check_chain(chain, k, stored)
        if prioritized:
            weight = chain["priority_weight"]
            assert ((weight > 0) & (weight <= 1)).all()
            chain["td_error"] = torch.rand(chain.shape[0])
            rb.update_tensordict_priority(chain)


def test_fifo_storage_keeps_newest():
    """Eviction is FIFO (the paper's buffer evicted the lowest priority)."""
    sampler = PrioritizedBackwardSampler(8, alpha=1.0, beta=1.0, backward_steps=2)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(8), sampler=sampler, batch_size=2)
    rb.extend(make_stream([5, 3], 0, False))
    # give the oldest records a huge priority: FIFO must still evict them
    rb.update_priority(torch.arange(3), torch.full((3,), 1e6))
    rb.extend(make_stream([4], 1, False))
    stored = stored_records(rb)
    assert stored == {(0, 4), (1, 0), (1, 1), (1, 2)} | {(100, s) for s in range(4)}


# --- the paper code's mistakes (docs/design.md, where we differ), each pinned -----------


def _two_episode_buffer(sampler, capacity=20):
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(capacity), sampler=sampler, batch_size=sampler.backward_steps
    )
    rb.extend(make_stream([3, 4], 0, False))  # slots 0-2 episode 0, 3-6 episode 1
    return rb


@pytest.mark.parametrize("prioritized", [False, True])
def test_never_crosses_episode_start(prioritized):
    """Mistakes 1 and 2: index - 1 (or a pointer map) linking episodes."""
    if prioritized:
        sampler = PrioritizedBackwardSampler(20, alpha=1.0, beta=1.0, backward_steps=2)
    else:
        sampler = BackwardSampler(backward_steps=2)
    rb = _two_episode_buffer(sampler)
    if prioritized:
        # only episode 1's first transition can be a base row
        priority = torch.full((7,), 1e-9)
        priority[3] = 1.0
        rb.update_priority(torch.arange(7), priority)
        sampler.squared_td_error = False
    for _ in range(50):
        chain = rb.sample().reshape(2, 1)
        if int(chain[0]["index"]) == 3:
            # slot 2 is episode 0's last step, not slot 3's predecessor
            assert bool(chain[1]["chain_restart"])
            assert int(chain[1]["episode"]) * STEP_CODE + int(chain[1]["step"]) + 1 == int(
                chain[1]["next", "action"]
            )


def test_slot_zero_does_not_wrap_to_last_slot():
    """Mistake 1: index 0 - 1 wrapping to the last slot of a partially full buffer."""
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(10), sampler=BackwardSampler(backward_steps=2), batch_size=2
    )
    rb.extend(make_stream([6], 0, True))  # one open episode, slots 0-5
    trajectories = rb.sampler._sample_chain(rb.storage, 2)[2]
    walk, ends = trajectories.walk(torch.tensor([0]), back=1)
    assert int(walk[1, 0]) == 5 and bool(ends[1, 0])  # slot 5 is not slot 0's predecessor
    for _ in range(50):
        chain = rb.sample().reshape(2, 1)
        assert int(chain[1]["index"]) != 9


def test_write_seam_is_not_crossed():
    """When full, the oldest slot's ring neighbour is the newest record."""
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(5), sampler=BackwardSampler(backward_steps=2), batch_size=2
    )
    rb.extend(make_stream([7], 0, True))  # one open episode of 7 steps in 5 slots
    # slots: [5, 6, 2, 3, 4]; slot 2 (step 2) is the oldest, slot 1 (step 6) the newest
    trajectories = rb.sampler._sample_chain(rb.storage, 2)[2]
    _, ends = trajectories.walk(torch.arange(5), back=1)
    assert (~ends[1]).tolist() == [True, True, False, True, True]  # has a predecessor
    assert (~ends[0]).tolist() == [True, False, True, True, True]  # has a stored successor


# --- Algorithm 4 on a hand-made chain ---------------------------------------


def _algorithm4_buffer(k):
    sampler = PrioritizedBackwardSampler(10, alpha=0.5, beta=1.0, eps=1e-6, backward_steps=k)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), sampler=sampler, batch_size=k)
    rb.extend(make_stream([3, 4], 0, False))  # episode 0: slots 0-2; episode 1: slots 3-6
    return rb, sampler


def tree_priority(sampler, slot):
    """The raw priority p of a slot, from the sum tree's (p + eps) ** alpha."""
    return sampler._sum_tree[slot] ** (1 / sampler._alpha) - sampler._eps


def test_algorithm4_sums_predecessor_deltas_within_episode():
    rb, sampler = _algorithm4_buffer(k=3)
    delta = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0])
    # squared TD errors in, as DQNLoss/SARSALoss write them
    rb.update_priority(torch.arange(7), delta**2)
    expected = {
        0: 1.0,  # episode start: no predecessors
        1: 2.0 + 1.0,
        2: 3.0 + 2.0 + 1.0,
        3: 4.0,  # not 4 + 3 + 2: slot 2 belongs to episode 0
        4: 5.0 + 4.0,
        5: 6.0 + 5.0 + 4.0,
        6: 7.0 + 6.0 + 5.0,  # only k - 1 = 2 predecessors
    }
    for slot, value in expected.items():
        assert tree_priority(sampler, slot) == pytest.approx(value, rel=1e-4), slot
    # alpha is applied to |delta| sums, not to squared errors: (p + eps) ** 0.5
    assert sampler._sum_tree[6] == pytest.approx((18.0 + 1e-6) ** 0.5, rel=1e-5)


def test_algorithm4_stores_all_deltas_before_summing():
    rb, sampler = _algorithm4_buffer(k=3)
    rb.update_priority(torch.arange(7), torch.ones(7))  # all deltas 1
    # one call updating slot 5 and its predecessor 4: 5's sum sees 4's new delta
    rb.update_priority(torch.tensor([5, 4]), torch.tensor([3.0, 2.0]) ** 2)
    assert tree_priority(sampler, 5) == pytest.approx(3.0 + 2.0 + 1.0, rel=1e-4)
    assert tree_priority(sampler, 4) == pytest.approx(2.0 + 1.0, rel=1e-4)
    # untouched slot 6 keeps its old sum (1 + 1 + 1), as in the paper
    assert tree_priority(sampler, 6) == pytest.approx(3.0, rel=1e-4)


def test_algorithm4_update_is_applied_not_lost():
    """Mistake 3: priority[idx][mask] += ... wrote into a copy."""
    rb, sampler = _algorithm4_buffer(k=2)
    before = sampler._sum_tree[2]
    rb.update_priority(torch.tensor([1, 2]), torch.tensor([4.0, 9.0]))
    assert sampler._sum_tree[2] != before
    assert tree_priority(sampler, 2) == pytest.approx(3.0 + 2.0, rel=1e-4)


def test_new_transitions_get_max_priority_and_zero_delta():
    rb, sampler = _algorithm4_buffer(k=2)
    rb.update_priority(torch.arange(7), torch.full((7,), 25.0))  # |delta| 5, sums <= 10
    rb.extend(make_stream([2], 5, False))  # slots 7, 8
    assert tree_priority(sampler, 7) == pytest.approx(10.0, rel=1e-4)
    assert sampler._delta[7] == 0 and sampler._delta[8] == 0
    # slot 8's sum reads slot 7's (zero) delta, not a stale one
    rb.update_priority(torch.tensor([8]), torch.tensor([1.0]))
    assert tree_priority(sampler, 8) == pytest.approx(1.0, rel=1e-4)


def test_importance_weights_per_row():
    sampler = PrioritizedBackwardSampler(10, alpha=1.0, beta=0.5, backward_steps=2)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), sampler=sampler, batch_size=8)
    rb.extend(make_stream([10], 0, True))
    sampler.squared_td_error = False
    rb.update_priority(torch.arange(10), torch.arange(1.0, 11.0))
    chain = rb.sample()
    # k=2: priority of slot t is delta_t + delta_{t-1}
    raw = torch.tensor([1.0] + [float(2 * t + 1) for t in range(1, 10)])
    p = raw + sampler._eps
    expected = (p[chain["index"]] / p.min()) ** -0.5
    torch.testing.assert_close(chain["priority_weight"], expected.float(), rtol=1e-4, atol=0)


# --- bad input ------------------------------------------------------------


def test_bad_backward_steps():
    with pytest.raises(ValueError, match="backward_steps must be >= 1"):
        BackwardSampler(backward_steps=0)
    with pytest.raises(ValueError, match="backward_steps must be >= 1"):
        PrioritizedBackwardSampler(10, 0.5, 0.5, backward_steps=-1)


def test_batch_size_not_divisible():
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(10), sampler=BackwardSampler(backward_steps=3), batch_size=7
    )
    rb.extend(make_stream([5], 0, False))
    with pytest.raises(
        ValueError, match=r"batch_size \(7\) must be a positive multiple of backward_steps \(3\)"
    ):
        rb.sample()


@pytest.mark.parametrize("prioritized", [False, True])
def test_empty_buffer(prioritized):
    sampler = PrioritizedBackwardSampler(10, 0.5, 0.5) if prioritized else BackwardSampler()
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), sampler=sampler, batch_size=3)
    rb.extend(make_stream([5], 0, False))
    rb.empty()
    with pytest.raises(RuntimeError, match="empty"):
        rb.sample()


def test_no_predecessor_anywhere():
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(10), sampler=BackwardSampler(backward_steps=2), batch_size=2
    )
    rb.extend(make_stream([1, 1, 1], 0, False))
    with pytest.raises(ValueError, match="no stored transition has a predecessor"):
        rb.sample()


def test_missing_action_key():
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(10),
        sampler=BackwardSampler(backward_steps=2, action_key="act"),
        batch_size=2,
    )
    rb.extend(make_stream([5], 0, False))
    with pytest.raises(KeyError, match="act"):
        rb.sample()


# --- persistence ----------------------------------------------------------


def _buffer(prioritized, path=None):
    sampler = (
        PrioritizedBackwardSampler(16, alpha=0.6, beta=0.4, backward_steps=3)
        if prioritized
        else BackwardSampler(backward_steps=3)
    )
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(16),
        sampler=sampler,
        batch_size=6,
        generator=torch.Generator().manual_seed(1),
    )


@pytest.mark.parametrize("prioritized", [False, True])
def test_dumps_loads_round_trip(prioritized, tmp_path):
    rb = _buffer(prioritized)
    rb.extend(make_stream([6, 7, 5], 0, True))  # wraps
    if prioritized:
        chain = rb.sample()
        chain["td_error"] = torch.rand(6) * 5
        rb.update_tensordict_priority(chain)
    rb.dumps(tmp_path / "rb")
    loaded = _buffer(prioritized)
    loaded.loads(tmp_path / "rb")
    if prioritized:
        for slot in range(16):
            assert loaded.sampler._sum_tree[slot] == pytest.approx(rb.sampler._sum_tree[slot])
        torch.testing.assert_close(loaded.sampler._delta, rb.sampler._delta)
    for _ in range(3):
        a, b = rb.sample(), loaded.sample()
        assert (a["index"] == b["index"]).all()
        assert (a["next", "action"] == b["next", "action"]).all()


@pytest.mark.parametrize("prioritized", [False, True])
def test_state_dict_and_pickle_round_trip(prioritized):
    rb = _buffer(prioritized)
    rb.extend(make_stream([6, 7, 5], 0, True))
    if prioritized:
        rb.update_priority(torch.arange(16), torch.rand(16))
    loaded = _buffer(prioritized)
    loaded.load_state_dict(rb.state_dict())
    clone = pickle.loads(pickle.dumps(rb))
    for other in (loaded, clone):
        other.set_rng(torch.Generator().manual_seed(7))
    rb.set_rng(torch.Generator().manual_seed(7))
    a, b, c = rb.sample(), loaded.sample(), clone.sample()
    assert (a["index"] == b["index"]).all() and (a["index"] == c["index"]).all()
    if prioritized:
        torch.testing.assert_close(a["priority_weight"], b["priority_weight"])
        torch.testing.assert_close(a["priority_weight"], c["priority_weight"])


def test_loads_refuses_other_backward_steps(tmp_path):
    rb = _buffer(True)
    rb.extend(make_stream([6], 0, False))
    rb.dumps(tmp_path / "rb")
    other = TensorDictReplayBuffer(
        storage=LazyTensorStorage(16),
        sampler=PrioritizedBackwardSampler(16, alpha=0.6, beta=0.4, backward_steps=2),
        batch_size=6,
    )
    with pytest.raises(ValueError, match="backward_steps=3"):
        other.loads(tmp_path / "rb")


def test_doctests():
    import doctest

    from torchrl_dqbs.samplers import backward, lanes, prioritized

    for module in (backward, prioritized, lanes):
        result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
        assert result.attempted > 0 and result.failed == 0, module.__name__


# --- the fast paths ----------------------------------------------------------


@pytest.mark.parametrize("prioritized", [False, True])
def test_samples_do_not_share_memory(prioritized):
    """Cached constants must not leak into samples a user may modify in place."""
    k, b = 3, 4
    sampler = (
        PrioritizedBackwardSampler(40, alpha=0.7, beta=0.5, backward_steps=k)
        if prioritized
        else BackwardSampler(backward_steps=k)
    )
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(40), sampler=sampler, batch_size=k * b)
    rb.extend(make_stream([9, 3, 12, 5, 7], 0, True))
    stored = stored_records(rb)
    first = rb.sample()
    for key in ("backward_step", ("next", "action"), "successor_valid", "chain_restart", "index"):
        first[key].zero_()
    for _ in range(5):
        check_chain(rb.sample(), k, stored)


def test_restart_anchors_when_predecessors_are_rare():
    """A single transition with a predecessor: rejection rarely finds it, the exact draw must."""
    k, b = 2, 4
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(3000),
        sampler=BackwardSampler(backward_steps=k),
        batch_size=k * b,
        generator=torch.Generator().manual_seed(0),
    )
    rb.extend(make_stream([1] * 1000 + [2] + [1] * 1000, 0, False))
    stored = stored_records(rb)
    for _ in range(5):
        chain = rb.sample()
        check_chain(chain, k, stored)
        steps = chain.reshape(k, b)
        # every chain restarts on the one anchor that has a predecessor
        assert steps[1]["chain_restart"].all()
        assert (steps[1]["step"] == 0).all() and (steps[1]["episode"] == 1000).all()


def test_next_action_of_a_dtype_numpy_lacks():
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(20), sampler=BackwardSampler(backward_steps=3), batch_size=3 * 4
    )
    stream = make_stream([10], 0, True)
    stream["action"] = stream["step"].to(torch.bfloat16)
    rb.extend(stream)
    steps = rb.sample().reshape(3, 4)
    assert steps["next", "action"].dtype == torch.bfloat16
    # one open episode: every backward row's successor is the next step
    assert (steps[1:]["next", "action"] == steps[1:]["action"] + 1).all()
