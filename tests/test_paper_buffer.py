"""The paper code's buffer rule (buffer=paper_prioritized): lowest-priority eviction and
predecessor pointers, checked on hand-made priorities and on episodes whose observations
code their step (observation = 100 * episode + step, next observation = observation + 1).
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, OneHot, PrioritizedSampler, TensorDictReplayBuffer
from torchrl.modules import QValueActor

from torchrl_dqbs import LaneSampler, PrioritizedBackwardSampler
from torchrl_dqbs.samplers.paper import (
    PREDECESSOR,
    LowestPriorityWriter,
    PaperPrioritizedSampler,
    PaperWeightedSampler,
)
from torchrl_dqbs.train.build import make_losses
from torchrl_dqbs.train.schema import check
from torchrl_dqbs.train.steps import gradient_step


def paper_buffer(size, backward_steps=1, *, alpha=1.0, seed=0, **kwargs):
    sampler = PaperPrioritizedSampler(
        size, alpha, 1.0, 1e-6, backward_steps=backward_steps, **kwargs
    )
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(size),
        sampler=sampler,
        writer=LowestPriorityWriter(sampler),
        generator=torch.Generator().manual_seed(seed),
    )


def observations(rb, slots):
    return rb.storage._storage["observation"][torch.as_tensor(slots)].reshape(-1).long().tolist()


def tree(rb, slots):
    return torch.as_tensor(rb.sampler._sum_tree[torch.as_tensor(slots)]).reshape(-1).tolist()


def set_priorities(rb, priorities):
    """Hand-made priorities, one per slot, written to the sum tree as they are (TorchRL's own
    update: no Algorithm 4 sum, no square root)."""
    priorities = torch.as_tensor(priorities, dtype=torch.float)
    PrioritizedSampler.update_priority(rb.sampler, torch.arange(priorities.numel()), priorities)


# -- eviction ---------------------------------------------------------------------


def test_fills_in_order_before_full(episodes):
    rb = paper_buffer(10)
    assert rb.extend(episodes([3])).tolist() == [0, 1, 2]
    set_priorities(rb, [0.1, 5.0, 0.2])  # low priorities do not matter before the buffer is full
    assert [rb.add(row) for row in episodes([2])] == [3, 4]
    assert rb.extend(episodes([4])).tolist() == [5, 6, 7, 8]
    # an extend that fills the last slot and goes on evicting: slot 9, then the lowest (0)
    assert rb.extend(episodes([2])).tolist() == [9, 0]
    assert len(rb) == 10 and rb.write_count == 11


def test_full_buffer_overwrites_the_lowest_priority_slot(episodes):
    rb = paper_buffer(6)
    rb.extend(episodes([6]))
    set_priorities(rb, [4.0, 3.0, 0.5, 5.0, 2.0, 6.0])
    new = episodes([1, 1, 1])[:1]
    new["observation"][:] = 900
    assert rb.extend(new).tolist() == [2]  # the lowest, 0.5
    assert observations(rb, [2]) == [900]
    assert tree(rb, [2])[0] == pytest.approx(6.0 + 1e-6)  # a new transition: the max priority
    # the next ones take the next lowest: 2.0 (slot 4), then 3.0 (slot 1), in one extend
    assert rb.extend(episodes([2])).tolist() == [4, 1]
    assert len(rb) == 6


def test_ties_take_the_first_slot_and_no_lower_priority_drops_the_transition(episodes):
    rb = paper_buffer(4)
    rb.extend(episodes([4]))
    set_priorities(rb, [2.0, 1.0, 1.0, 2.0])
    assert rb.extend(episodes([1])).tolist() == [1]  # first of the tied lowest, as numpy's argmin
    set_priorities(rb, [2.0, 2.0, 2.0, 2.0])  # none below a new transition's (the max, 2)
    before = rb.storage._storage["observation"].clone()
    assert rb.extend(episodes([2])).tolist() == [-1, -1]  # the paper's buffer drops it
    assert torch.equal(rb.storage._storage["observation"], before) and rb.write_count == 5


# -- pointers -----------------------------------------------------------------------


def assert_true_predecessors(chain, k):
    """Every backward row is the in-episode predecessor of its successor (the row before it
    in its chain, or a restart anchor), and ("next", "action") is that successor's action."""
    steps = chain.reshape(k, -1)
    obs = chain["observation"].reshape(k, -1).long()
    assert (chain["next", "observation"] - chain["observation"] == 1).all()
    for j in range(1, k):
        restart = steps[j]["chain_restart"]
        assert (steps[j]["next", "observation"] == steps[j - 1]["observation"])[~restart].all()
        assert steps[j]["successor_valid"].all()
    # episodes() takes action = step % 2, so a successor's action is (step + 1) % 2
    valid = chain["successor_valid"].reshape(k, -1)
    expected = (obs % 100 + 1) % 2
    assert (chain["next", "action"].reshape(k, -1) == expected)[valid].all()
    assert not steps[0]["chain_restart"].any()


@pytest.mark.parametrize("k", [2, 3, 5])
def test_chains_walk_true_predecessors_through_evictions(k, episodes):
    torch.manual_seed(k)
    rb = paper_buffer(40, k, alpha=0.7, seed=k)
    lengths = [3, 9, 1, 6, 12, 2, 7, 5, 8, 4, 10, 6]
    data = episodes(lengths * 4)
    restarts = 0
    for start in range(0, data.shape[0], 7):  # writes of 7 rows, then sampling and updates
        rb.extend(data[start : start + 7])
        if len(rb) < 4 * k:
            continue
        for _ in range(3):
            chain = rb.sample(4 * k)
            assert_true_predecessors(chain, k)
            restarts += int(chain["chain_restart"].sum())
            chain["td_error"] = torch.rand(4 * k) * 10
            rb.update_tensordict_priority(chain)
    assert rb.write_count == data.shape[0] and restarts  # evictions and episode starts broke chains
    # the storage is no longer in ring order: eviction went by priority
    stored = rb.storage._storage["observation"].reshape(-1)
    assert not (stored.diff() > 0).all()


def test_a_pointer_into_an_overwritten_slot_is_not_followed(episodes):
    rb = paper_buffer(6, 2, squared_td_error=False)
    rb.extend(episodes([6]))  # one episode, steps 0..5 in slots 0..5
    assert rb.storage._storage[PREDECESSOR].tolist() == [-1, 0, 1, 2, 3, 4]
    set_priorities(rb, [5.0, 0.1, 5.0, 5.0, 5.0, 5.0])
    new = episodes([1])
    new["observation"][:] = 700
    new["next", "observation"][:] = 701
    assert rb.extend(new).tolist() == [1]  # step 1's slot now holds another transition
    trajectories = rb.sampler._trajectories(rb.storage)
    previous, valid = trajectories.predecessor(torch.arange(6))
    assert valid.tolist() == [False, False, False, True, True, True]  # step 2 lost its predecessor
    # the stored pointer is still 1, and never followed: chains from step 2 restart
    assert rb.storage._storage[PREDECESSOR][2] == 1
    set_priorities(rb, [1e-6, 1e-6, 1e6, 1e-6, 1e-6, 1e-6])
    chain = rb.sample(2 * 64).reshape(2, 64)
    from_step_2 = chain[0]["observation"].reshape(-1) == 2
    assert from_step_2.sum() > 50
    assert chain[1]["chain_restart"][from_step_2].all()
    assert (
        chain[1]["observation"].reshape(-1) != 700
    ).all()  # 700 starts an episode: never a predecessor
    assert_true_predecessors(chain.reshape(-1), 2)


def test_trajectory_ids_link_interleaved_episodes(episodes):
    rb = paper_buffer(16, 3)
    data = episodes([4, 4])
    order = torch.tensor([0, 4, 1, 5, 2, 6, 3, 7])  # two envs, stepped in turn
    data = data[order]
    data["collector", "traj_ids"] = torch.tensor([0, 1, 0, 1, 0, 1, 0, 1])
    rb.extend(data)
    assert rb.storage._storage[PREDECESSOR][:8].tolist() == [-1, -1, 0, 1, 2, 3, 4, 5]
    assert_true_predecessors(rb.sample(3 * 16), 3)


# -- Algorithm 4 ------------------------------------------------------------------


def test_algorithm_4_sums_deltas_along_the_pointers(episodes):
    rb = paper_buffer(6, 3, squared_td_error=False)
    rb.extend(episodes([3, 3]))  # A: steps 0-2 in slots 0-2; B: steps 0-2 in slots 3-5
    set_priorities(rb, [4.0, 0.2, 5.0, 6.0, 0.1, 7.0])
    c = episodes([3])  # C: steps 0-1 now, step 2 later
    rb.extend(c[:2])  # C goes where B's step 1 (0.1) and A's step 1 (0.2) were
    assert observations(rb, range(6)) == [0, 1, 2, 100, 0, 102]
    c0, c1 = 4, 1
    # deltas of one call are stored first, then each is summed with its k - 1 = 2 predecessors
    rb.update_priority(torch.tensor([c0, c1, 2, 5, 0]), torch.tensor([2.0, 3.0, 7.0, 1.5, 0.5]))
    eps = 1e-6
    assert tree(rb, [c0])[0] == pytest.approx(2.0 + eps)  # C's start: no predecessor
    assert tree(rb, [c1])[0] == pytest.approx(3.0 + 2.0 + eps)  # C1 + C0, through the pointer
    assert tree(rb, [2])[0] == pytest.approx(7.0 + eps)  # A2: its predecessor was overwritten
    assert tree(rb, [5])[0] == pytest.approx(1.5 + eps)  # B2: the same (slot 4 is C0 now)
    assert tree(rb, [0])[0] == pytest.approx(0.5 + eps)
    # three steps: C2, written after C1, sums C2 + C1 + C0 (it goes where A0, 0.5, was)
    slot = int(rb.extend(c[2:]))
    assert slot == 0
    rb.update_priority(torch.tensor([slot]), torch.tensor([1.0]))
    assert tree(rb, [slot])[0] == pytest.approx(1.0 + 3.0 + 2.0 + eps)


# -- backward_steps=1: plain PER with the paper's eviction ---------------------------------


def test_k1_draws_by_priority(episodes):
    rb = paper_buffer(100, 1)
    rb.extend(episodes([50, 50]))
    priorities = torch.ones(100)
    priorities[37] = 1e6
    set_priorities(rb, priorities)
    sample = rb.sample(2000)
    assert (sample["index"] == 37).float().mean() > 0.99
    assert "backward_step" not in sample.keys()  # no chain at k=1


def test_k1_draws_as_torchrl_before_the_buffer_is_full(episodes):
    ours = paper_buffer(64, 1, seed=3)
    standard = TensorDictReplayBuffer(
        storage=LazyTensorStorage(64),
        sampler=PrioritizedBackwardSampler(64, 1.0, 1.0, 1e-6, backward_steps=1),
        generator=torch.Generator().manual_seed(3),
    )
    for rb in (ours, standard):
        rb.extend(episodes([10, 20]))
        set_priorities(rb, torch.arange(30) % 7 + 0.5)
    assert torch.equal(ours.sample(256)["index"], standard.sample(256)["index"])


# -- the paper code's importance weights and new-transition priority ------------------------


def paper_code_factors(priorities, index, beta, steps, alpha=1.0, eps=1e-6):
    """The paper code's weights, written out as its ``sample`` and loss compute them: its
    priorities are |delta| + 1e-6, ``P = p ** alpha / sum(p ** alpha)`` over the N stored,
    ``w = (N P) ** -beta / max(w)`` over each step's rows, and the loss is
    ``mean((w * delta) ** 2)``; returned: each row's factor on its delta ** 2."""
    p = (torch.as_tensor(priorities, dtype=torch.float64) + eps) ** alpha
    probability = p / p.sum()
    w = (p.numel() * probability[index]) ** -beta
    w = w.reshape(steps, -1)
    w = w / w.max(-1, keepdim=True).values
    return (w**2 / w.shape[-1]).reshape(-1)


def ring_buffer(size, backward_steps, *, seed=0):
    """A lane's paper_prioritized buffer: the paper code's weights, no writer (ring order)."""
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(size),
        sampler=PaperWeightedSampler(size, 1.0, 1.0, 1e-6, backward_steps=backward_steps),
        generator=torch.Generator().manual_seed(seed),
    )


@pytest.mark.parametrize("buffer", [paper_buffer, ring_buffer])
@pytest.mark.parametrize("k", [1, 3])
def test_weights_are_the_paper_codes(k, buffer, episodes):
    rb = buffer(40, k, seed=5)
    rb.extend(episodes([12, 12, 12]))
    priorities = torch.arange(36) % 5 * 0.7 + 0.2
    set_priorities(rb, priorities)
    rb.sampler.beta = 0.6
    sample = rb.sample(30)
    expected = paper_code_factors(priorities, sample["index"], 0.6, k)
    torch.testing.assert_close(sample["priority_weight"].double(), expected, rtol=1e-5, atol=0)
    # each step's largest w is 1: its rows' factors sum to at most 1 and at least 1 / n
    per_step = sample["priority_weight"].reshape(k, -1)
    assert (per_step.amax(-1) * per_step.shape[-1]).sub(1).abs().max() < 1e-5


def test_loss_is_the_paper_codes(config, episodes):
    """The trainer's gradient step of its Bellman loss on a paper_prioritized sample takes the
    paper code's mean((w * delta) ** 2), delta worked out by hand from the network."""
    cfg = check(config("buffer=paper_prioritized", "algo=dqn"))
    torch.manual_seed(0)
    actor = QValueActor(torch.nn.Linear(1, 2), in_keys=["observation"], spec=OneHot(2))
    (bellman,) = make_losses(cfg, actor)
    step = gradient_step(torch.optim.SGD(actor.parameters(), lr=0.0), cfg.buffer.loss_reduction)
    rb = paper_buffer(50, 1, seed=2, alpha=0.5)
    data = episodes([10, 15])
    data["action"] = torch.nn.functional.one_hot(data["action"], 2)
    data["next", "terminated"] = data["next", "done"].clone()
    rb.extend(data)
    priorities = torch.arange(25) % 4 + 0.5
    set_priorities(rb, priorities)
    rb.sampler.beta = 0.8
    batch = rb.sample(16)
    net = actor[0].module
    with torch.no_grad():  # the target network is the online one until a copy
        q = net(batch["observation"])[batch["action"].bool()]
        next_max = net(batch["next", "observation"]).max(-1).values
        not_done = 1.0 - batch["next", "terminated"].float().reshape(-1)
        delta = q - (batch["next", "reward"].reshape(-1) + cfg.gamma * not_done * next_max)
    factors = paper_code_factors(priorities, batch["index"], 0.8, 1, alpha=0.5)
    paper_loss = (factors * delta.double() ** 2).sum()
    loss = step(bellman, batch)
    torch.testing.assert_close(loss.double(), paper_loss, rtol=1e-5, atol=0)


def test_new_transitions_get_the_largest_priority_stored(episodes):
    rb = paper_buffer(10)
    rb.extend(episodes([4]))
    set_priorities(rb, [0.5, 9.0, 0.7, 0.3])
    set_priorities(rb, [0.5, 2.0, 0.7, 0.3])  # the largest ever set (9) is no longer stored
    slot = int(rb.extend(episodes([1])))
    assert tree(rb, [slot]) == pytest.approx([2.0 + 1e-6])


# -- the buffer as a whole ---------------------------------------------------------------


def test_checkpoint_round_trip(tmp_path, episodes):
    rb = paper_buffer(12, 3, seed=5)
    rb.extend(episodes([5, 8]))
    set_priorities(rb, torch.rand(12) + 0.1)
    rb.extend(episodes([4]))
    rb.dumps(tmp_path / "buffer")
    loaded = paper_buffer(12, 3, seed=5)
    loaded.loads(tmp_path / "buffer")
    for buffer in (rb, loaded):
        buffer.set_rng(torch.Generator().manual_seed(9))
    assert torch.equal(rb.sample(12)["index"], loaded.sample(12)["index"])
    # the writer's state came back: the next write continues the open episode and evicts alike
    tail = episodes([1, 1, 1, 1, 5])[4:]
    assert torch.equal(rb.extend(tail.clone()), loaded.extend(tail.clone()))
    assert (rb.storage._storage == loaded.storage._storage).all()


def test_refusals(episodes):
    with pytest.raises(ValueError, match="alpha > 0"):
        PaperPrioritizedSampler(8, 0.0, 1.0)
    sampler = PaperPrioritizedSampler(8, 1.0, 1.0, backward_steps=2)
    with pytest.raises(ValueError, match="1-D storage"):
        TensorDictReplayBuffer(
            storage=LazyTensorStorage(8, ndim=2),
            sampler=sampler,
            writer=LowestPriorityWriter(sampler),
        ).extend(TensorDict({"action": torch.zeros(2, 4)}, batch_size=[2, 4]))
    without_writer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(8), sampler=PaperPrioritizedSampler(8, 1.0, 1.0, backward_steps=2)
    )
    without_writer.extend(episodes([8]))
    with pytest.raises(RuntimeError, match="LowestPriorityWriter"):
        without_writer.sample(4)
    with pytest.raises(ValueError, match="LaneSampler walks each lane's ring order"):
        LaneSampler([PaperPrioritizedSampler(8, 1.0, 1.0, backward_steps=2) for _ in range(2)])
    LaneSampler([PaperPrioritizedSampler(8, 1.0, 1.0, backward_steps=1) for _ in range(2)])
