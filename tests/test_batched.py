"""Batched lanes (``lanes=batched``): each batched part against its per-lane form (values within
float tolerance, random draws in distribution), and whole batched jobs."""

from __future__ import annotations

import copy
import json

import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, OneHot, RandomSampler, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss

from tests.test_fused import batch, learner
from tests.test_trainer import checkpoint_state, config, interrupt_after_checkpoint, returns
from torchrl_dqbs import BackwardSampler, LaneSampler, PrioritizedBackwardSampler, SARSALoss
from torchrl_dqbs.samplers.batched import BatchedLaneSampler
from torchrl_dqbs.train import rundir
from torchrl_dqbs.train.batched import (
    BatchedEGreedyPolicy,
    EvalPoint,
    StackedHardUpdate,
    stacked_network,
)
from torchrl_dqbs.train.build import build, make_actor
from torchrl_dqbs.train.fused import FusedSteps
from torchrl_dqbs.train.loop import evaluate, train_lanes
from torchrl_dqbs.train.schema import ConfigError, check
from torchrl_dqbs.train.steps import lane_loss_steps, loss_steps

SEEDS = [227, 5, 11]
BATCHED = ["lanes=batched", f"seed={SEEDS}".replace(" ", "")]


def lane_net(stacked: nn.Sequential, lane: int, like: nn.Module) -> nn.Module:
    """Lane ``lane`` of a stacked network as a network of its own (a copy of ``like``)."""
    net = copy.deepcopy(like)
    linears = [m for m in net if isinstance(m, nn.Linear)]
    stacked_linears = [m for m in stacked if hasattr(m, "weight")]
    with torch.no_grad():
        for single, layer in zip(linears, stacked_linears, strict=True):
            single.weight.copy_(layer.weight[lane])
            single.bias.copy_(layer.bias[lane])
    return net


@pytest.mark.parametrize("reduction", ["mean", "sum"])
@pytest.mark.parametrize("weights", [False, True])
def test_stacked_steps_are_each_lanes_single_steps(weights, reduction):
    """The stacked network through the loss modules (reduction="none" on [lanes, rows], each
    lane's mean or sum, one backward), Adam(fused=True) over the stacked tensors and the slice
    target copy: every lane's loss, td_error and parameters are its own single run's steps on
    its rows alone, within float tolerance, over a dozen steps of both losses."""
    singles = [learner(seed, adam="fused", reduction=reduction) for seed in SEEDS]
    stacked = stacked_network([net for net, *_ in singles])
    spec = OneHot(3)
    actor = QValueActor(stacked, in_keys=["observation"], spec=spec)
    bellman = DQNLoss(actor, delay_value=True, action_space=spec, reduction="none")
    sarsa = SARSALoss(actor, action_space=spec, reduction="none")
    for loss in (bellman, sarsa):
        loss.make_value_estimator(gamma=0.9)
    update = StackedHardUpdate(bellman)
    step = lane_loss_steps(torch.optim.Adam(stacked.parameters(), lr=1e-2, fused=True), reduction)
    single_steps = [loss_steps(opt) for _, _, _, opt, _ in singles]
    for i in range(12):
        kind = i % 3  # Bellman, SARSA, SARSA: one DQBS iteration
        data = [batch(21, 100 * i + lane, weights) for lane in range(len(SEEDS))]
        lanes = torch.stack([d.clone() for d in data])
        lane_loss = step(sarsa if kind else bellman, lanes)
        for lane, ((net, b, s, _, single_update), single_step) in enumerate(
            zip(singles, single_steps)
        ):
            torch.testing.assert_close(single_step(s if kind else b, data[lane]), lane_loss[lane])
            torch.testing.assert_close(data[lane]["td_error"], lanes[lane]["td_error"])
            for p_single, p_lane in zip(
                net.parameters(), lane_net(stacked, lane, net).parameters(), strict=True
            ):
                torch.testing.assert_close(p_single, p_lane)
            if kind == 2:  # an episode end of every lane: the target copies
                single_update.step()
                update.step(lane)
                for t_single, t_lane in zip(
                    b.target_value_network_params.values(True, True),
                    bellman.target_value_network_params.values(True, True),
                ):
                    torch.testing.assert_close(t_single, t_lane[lane])
    # the lanes really trained apart, and away from their start
    assert not torch.allclose(stacked[0].weight[0], stacked[0].weight[1])


def stacked_learner(written_out: bool, loss_function: str = "l2"):
    """A stacked network of the SEEDS' nets with both losses, Adam(fused=True), the slice
    target copy and its gradient step: written out (``FusedSteps``) or the public one."""
    stacked = stacked_network([learner(seed)[0] for seed in SEEDS])
    spec = OneHot(3)
    actor = QValueActor(stacked, in_keys=["observation"], spec=spec)
    losses = {
        "action_space": spec,
        "loss_function": loss_function,
        "reduction": "mean" if written_out else "none",
    }
    bellman = DQNLoss(actor, delay_value=True, **losses)
    sarsa = SARSALoss(actor, **losses)
    for loss in (bellman, sarsa):
        loss.make_value_estimator(gamma=0.9)
    optimizer = torch.optim.Adam(stacked.parameters(), lr=1e-2, fused=True)
    step = (
        FusedSteps(bellman, sarsa, stacked, optimizer)
        if written_out
        else lane_loss_steps(optimizer)
    )
    return stacked, bellman, sarsa, StackedHardUpdate(bellman), step


@pytest.mark.parametrize("loss_function", ["l2", "smooth_l1"])
@pytest.mark.parametrize("weights", [False, True])
def test_stacked_written_out_steps_are_the_public_steps_bits(weights, loss_function):
    """The written-out steps on the stacked network (``fused=auto``'s batched lanes) against
    the loss modules, one backward and ``Adam(fused=True).step()`` on it (the public batched
    path, the one the distribution check ran): the same bits of every lane's loss, td_error,
    parameters and target, over a dozen steps of both losses."""
    public, written = stacked_learner(False, loss_function), stacked_learner(True, loss_function)
    assert written[-1].layers is not None and written[-1].lanes  # the written-out path runs
    for i in range(12):
        kind = i % 3  # Bellman, SARSA, SARSA: one DQBS iteration
        data = torch.stack([batch(21, 100 * i + lane, weights) for lane in range(len(SEEDS))])
        out = []
        for _, bellman, sarsa, _, step in (public, written):
            lanes = data.clone()
            out.append((step(sarsa if kind else bellman, lanes), lanes["td_error"]))
        assert torch.equal(out[0][0], out[1][0]) and torch.equal(out[0][1], out[1][1])
        if kind == 2:
            for lane in range(len(SEEDS)):
                public[3].step(lane)
                written[3].step(lane)
        for a, b in zip(public[0].parameters(), written[0].parameters(), strict=True):
            assert torch.equal(a, b)
        targets = [learner[1].target_value_network_params for learner in (public, written)]
        for a, b in zip(targets[0].values(True, True), targets[1].values(True, True)):
            assert torch.equal(a, b)
    assert not torch.equal(public[0][0].weight, stacked_learner(False)[0][0].weight)  # trained


def test_each_lane_starts_from_its_single_runs_network():
    parts = build(config(*BATCHED), SEEDS)
    (stacked,) = parts.nets
    for lane, seed in enumerate(SEEDS):
        single = build(config(f"seed={seed}"), [seed]).nets[0]
        own = lane_net(stacked, lane, single)
        for p_single, p_lane in zip(single.parameters(), own.parameters(), strict=True):
            assert torch.equal(p_single, p_lane)


def policy_of(seeds, eps):
    nets = []
    for seed in seeds:
        torch.manual_seed(seed)
        nets.append(nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 3)))
    stacked = stacked_network(nets)
    eps = torch.tensor(eps, dtype=torch.float32)
    policy = BatchedEGreedyPolicy(stacked, eps, torch.Generator().manual_seed(0), OneHot(3))
    return nets, policy


def test_batched_policy_acts_greedily_as_each_lane():
    nets, policy = policy_of(range(5), [0.5] * 5)
    observation = torch.randn(5, 4, generator=torch.Generator().manual_seed(1))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        actions = policy(observation)
    for lane, net in enumerate(nets):
        actor = QValueActor(net, in_keys=["observation"], spec=OneHot(3))
        td = actor(TensorDict({"observation": observation[lane]}, []))
        assert torch.equal(actions[lane], td["action"]), lane
    assert actions.sum(-1).eq(1).all()


def test_batched_policy_explores_with_each_lanes_epsilon():
    """Each lane's action frequencies are EGreedyModule's: (1 - eps) on the greedy action plus
    eps spread uniformly, with that lane's eps (chi-square, one fixed seed)."""
    eps = [0.0, 0.3, 0.8, 1.0]
    nets, policy = policy_of(range(4), eps)
    observation = torch.randn(4, 4, generator=torch.Generator().manual_seed(1))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = policy(observation).argmax(-1)
    draws = 6000
    with set_exploration_type(ExplorationType.RANDOM):
        actions = torch.stack([policy(observation).argmax(-1) for _ in range(draws)])
    for lane, e in enumerate(eps):
        counts = torch.bincount(actions[:, lane], minlength=3).double()
        expected = torch.full((3,), e / 3 * draws, dtype=torch.float64)
        expected[greedy[lane]] += (1 - e) * draws
        if e == 0.0:
            assert counts[greedy[lane]] == draws
            continue
        assert stats.chisquare(counts, expected).pvalue > 1e-3, (lane, counts, expected)
    # the lanes' coins are independent draws, not one coin for all
    explored = actions != greedy
    assert 0 < (explored[:, 1] & explored[:, 2]).float().mean() < explored[:, 1].float().mean()


def test_batched_evaluations_return_each_lanes_evaluate():
    """Queued evaluations, run together (several of one lane among them), return what
    evaluate() returns for each lane's network at its point, with the same episode seeds."""
    cfg = config(*BATCHED, "eval.episodes=3")
    parts = build(cfg, SEEDS)
    (stacked,) = parts.nets
    queue = parts.evaluations
    generator = torch.Generator().manual_seed(3)
    singles = {}
    for lane, number in [(0, 0), (1, 2), (0, 1), (2, 0)]:
        with torch.no_grad():  # a network that balances for a while
            for p in stacked.parameters():
                p.add_(0.3 * torch.randn(p.shape, generator=generator))
        queue.add(EvalPoint(lane, 5 * (number + 1), 100, number, 0.5, 0.0))
        singles[(lane, number)] = lane_net(
            stacked, lane, make_actor(parts.eval_envs[0][0], [64, 64])[0].module
        )
    results = queue.run()
    assert len(queue) == 0 and [(p.lane, p.number) for p, _ in results] == list(singles)
    got = {(p.lane, p.number): r for p, r in results}
    for (lane, number), net in singles.items():
        env, seeded = parts.eval_envs[lane]
        expected = evaluate(env, seeded, net, 3, cfg.eval.gamma, number * 3)
        assert got[(lane, number)] == pytest.approx(expected, rel=1e-12), (lane, number)
    assert len(set(got.values())) > 1


# -- the batched sampler -----------------------------------------------------------


def lane_storage(sampler, lanes=3, steps=40, size=30, seed=0):
    """A [time, lanes] buffer of ``size`` slots per lane, ``steps`` steps written (so the ring
    has wrapped when steps > size); per row its lane, episode and step in the episode."""
    g = torch.Generator().manual_seed(seed)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(size * lanes, ndim=2), sampler=sampler, dim_extend=0
    )
    episode, t = torch.zeros(lanes, dtype=torch.long), torch.zeros(lanes, dtype=torch.long)
    for step in range(steps):
        done = torch.rand(lanes, generator=g) < 0.25
        rb.extend(
            TensorDict(
                {
                    "action": (step * lanes + torch.arange(lanes))[None],
                    "lane": torch.arange(lanes)[None],
                    "episode": episode.clone()[None],
                    "t": t.clone()[None],
                    ("next", "done"): done[None, :, None],
                },
                batch_size=[1, lanes],
            )
        )
        episode, t = episode + done, torch.where(done, 0, t + 1)
    return rb


def test_batched_chains_walk_true_predecessors_within_each_lane():
    k, b, lanes = 4, 8, 3
    rb = lane_storage(
        BatchedLaneSampler(
            [BackwardSampler(backward_steps=k) for _ in range(lanes)],
            torch.Generator().manual_seed(1),
        )
    )
    oldest_action = (40 - 30) * lanes  # step 10 is the oldest of the 40 steps in 30 slots
    restarts = 0
    for _ in range(200):
        chain = rb.sample(lanes * k * b).reshape(lanes, k, b)
        assert (chain["lane"] == torch.arange(lanes)[:, None, None]).all()
        for j in range(1, k):
            row, later = chain[:, j], chain[:, j - 1]
            fresh = row["chain_restart"]
            same = (row["episode"] == later["episode"]) & (row["t"] == later["t"] - 1)
            assert same[~fresh].all(), j  # the true predecessor of step j - 1's row
            # restarted: step j - 1's row had none (an episode's first step, or the oldest)
            first = (later["t"] == 0) | (later["action"] < oldest_action + lanes)
            assert first[fresh].all(), j
            restarts += int(fresh.sum())
            # a backward row's next action is its true successor's (the lane's next step)
            assert torch.equal(row["next", "action"], row["action"] + lanes)
        assert (chain["backward_step"] == torch.arange(k)[None, :, None]).all()
    assert restarts > 0


@pytest.mark.parametrize("k", [1, 3])
def test_batched_anchors_are_uniform_over_each_lanes_slots(k):
    lanes, b, slots = 3, 8, 20  # not full: 20 of 30 slots written
    samplers = [
        BackwardSampler(backward_steps=k) if k > 1 else RandomSampler() for _ in range(lanes)
    ]
    rb = lane_storage(BatchedLaneSampler(samplers, torch.Generator().manual_seed(2)), steps=slots)
    counts = torch.zeros(lanes, slots)
    for _ in range(300):
        index = rb.sample(lanes * k * b)["index"].reshape(lanes, k, b, 2)[:, 0]
        assert (index[..., 1] == torch.arange(lanes)[:, None]).all()
        for lane in range(lanes):
            counts[lane] += torch.bincount(index[lane, :, 0], minlength=slots)
    for lane in range(lanes):
        assert stats.chisquare(counts[lane]).pvalue > 1e-3, counts[lane]


def test_batched_chains_have_the_exact_samplers_distribution():
    """Every step's rows, restarts included, are distributed as LaneSampler's (per lane, one
    sampler and generator each): a chi-square test of homogeneity per lane and step."""
    k, b, lanes = 4, 8, 3

    def counts(sampler):
        rb = lane_storage(sampler)
        total = torch.zeros(lanes, k, 120)
        for _ in range(400):
            chain = rb.sample(lanes * k * b).reshape(lanes, k, b)
            for lane in range(lanes):
                for j in range(k):
                    total[lane, j] += torch.bincount(chain["action"][lane, j], minlength=120)
        return total

    batched = counts(
        BatchedLaneSampler(
            [BackwardSampler(backward_steps=k) for _ in range(lanes)],
            torch.Generator().manual_seed(4),
        )
    )
    exact = counts(
        LaneSampler(
            [BackwardSampler(backward_steps=k) for _ in range(lanes)],
            [torch.Generator().manual_seed(s) for s in range(lanes)],
        )
    )
    for lane in range(lanes):
        for j in range(k):
            table = torch.stack([batched[lane, j], exact[lane, j]])
            table = table[:, table.sum(0) > 0]
            assert stats.chi2_contingency(table.numpy()).pvalue > 1e-3, (lane, j)


def test_batched_sampler_doctest():
    import doctest

    from torchrl_dqbs.samplers import batched

    result = doctest.testmod(batched, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def prioritized_lanes(batched: bool, k: int, lanes: int = 3, seed: int = 6):
    """A lane storage of prioritized lanes (batched, or LaneSampler's per-lane samplers), every
    stored row's priority then set by one update: its squared TD error from its action."""
    samplers = [
        PrioritizedBackwardSampler(30, alpha=0.7, beta=0.4, backward_steps=k) for _ in range(lanes)
    ]
    sampler = (
        BatchedLaneSampler(samplers, torch.Generator().manual_seed(seed))
        if batched
        else LaneSampler(samplers, [torch.Generator().manual_seed(seed + i) for i in range(lanes)])
    )
    rb = lane_storage(sampler, lanes=lanes)
    time, lane = torch.meshgrid(torch.arange(30), torch.arange(lanes), indexing="ij")
    index = torch.stack([time.reshape(-1), lane.reshape(-1)], -1)
    actions = rb.storage[index.unbind(-1)]["action"]
    # |delta| from 1 to 64 (a restart drawn otherwise than by priority shows), and each lane's
    # minimum its own (lane + 1)
    rb.update_priority(index, (4.0 ** (actions % 4) + index[:, 1]) ** 2)
    return rb


def lane_priorities(rb, lanes: int = 3) -> list[torch.Tensor]:
    """Each lane's tree values ``(p + eps) ** alpha`` over its 30 slots, and its minimum."""
    sampler = rb.sampler
    if isinstance(sampler, BatchedLaneSampler):
        time = torch.arange(30)
        return [sampler._tree_values(torch.full_like(time, lane), time) for lane in range(lanes)]
    return [torch.as_tensor(s._sum_tree[torch.arange(30)]) for s in sampler.samplers]


@pytest.mark.parametrize("k", [1, 3])
def test_batched_priorities_are_each_lanes_own(k):
    """Every update (Algorithm 4's sums for chains) and every new write (the lane's maximum
    priority so far) sets the priorities each lane's own sampler sets, to the bit."""
    batched, exact = prioritized_lanes(True, k), prioritized_lanes(False, k)
    # the same arithmetic, but pow's vectorized and scalar loops round alike only within 1 ulp:
    # a lane's rows fall elsewhere in one update of all lanes than in one of its own
    for got, expected in zip(lane_priorities(batched), lane_priorities(exact), strict=True):
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=0)
    # one lane's priorities raised above the rest: its new rows get its maximum, not another's
    for rb in (batched, exact):
        rb.update_priority(torch.tensor([[3, 1], [4, 1]]), torch.tensor([1e6, 4e5]))
        for step in range(5):
            rb.extend(rb.storage[torch.tensor([step]), torch.arange(3)].unsqueeze(0).clone())
    new = lane_priorities(batched)
    for got, expected in zip(new, lane_priorities(exact), strict=True):
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=0)
    assert new[1][10:15].unique().numel() == 1 and new[1][10] > new[0][10]
    exact_max = [s._max_priority[0] for s in exact.sampler.samplers]
    torch.testing.assert_close(batched.sampler._max_priority, torch.stack(exact_max))


@pytest.mark.parametrize("k", [1, 3])
def test_batched_prioritized_draws_have_the_exact_samplers_distribution(k):
    """Rows of every step (restarts included) are distributed as LaneSampler's per-lane draws
    (chi-square test of homogeneity per lane and step), and step 0 as the priorities say
    (goodness of fit); each row's weight is (p_i / p_min) ** -beta with its lane's minimum."""
    b, lanes = 8, 3

    def counts(rb):
        total = torch.zeros(lanes, k, 30)
        for _ in range(500):
            sample = rb.sample(lanes * k * b)
            time = sample["index"][:, 0].reshape(lanes, k, b)
            for lane in range(lanes):
                for j in range(k):
                    total[lane, j] += torch.bincount(time[lane, j], minlength=30)
        return total, sample

    (batched, sample), (exact, _) = (counts(prioritized_lanes(flag, k)) for flag in (True, False))
    values = lane_priorities(prioritized_lanes(True, k))
    for lane in range(lanes):
        for j in range(k):
            table = torch.stack([batched[lane, j], exact[lane, j]])
            table = table[:, table.sum(0) > 0]
            assert stats.chi2_contingency(table.numpy()).pvalue > 1e-3, (lane, j)
        p = values[lane].double() / values[lane].double().sum()
        fit = stats.chisquare(batched[lane, 0].numpy(), (p * batched[lane, 0].sum()).numpy())
        assert fit.pvalue > 1e-3, lane
    time, lane = sample["index"].unbind(-1)
    lowest = torch.stack([v.min() for v in values])
    expected = torch.stack([values[lane_][t] for t, lane_ in zip(time, lane)]) / lowest[lane]
    torch.testing.assert_close(sample["priority_weight"], expected.pow(-0.4))


def test_batched_priorities_survive_state_dict_and_dumps(tmp_path):
    rb = prioritized_lanes(True, 3)
    rb.sampler.beta = 0.25  # as an annealing scheduler left it
    reloaded = [prioritized_lanes(True, 3, seed=99) for _ in range(2)]
    reloaded[0].sampler.load_state_dict(rb.sampler.state_dict())
    rb.sampler.dumps(tmp_path)
    reloaded[1].sampler.loads(tmp_path)
    expected = rb.sample(18)
    for other in reloaded:
        assert all(torch.equal(a, b) for a, b in zip(lane_priorities(other), lane_priorities(rb)))
        got = other.sample(18)
        assert torch.equal(got["index"], expected["index"])
        assert torch.equal(got["priority_weight"], expected["priority_weight"])
        assert torch.equal(other.sampler._delta, rb.sampler._delta)


@pytest.mark.parametrize(
    "samplers, message",
    [
        ([RandomSampler(), BackwardSampler(backward_steps=2)], "lanes of one sampler class"),
        (
            [PrioritizedBackwardSampler(10, 0.5, 1.0), PrioritizedBackwardSampler(10, 0.6, 1.0)],
            "the same settings",
        ),
        (
            [
                PrioritizedBackwardSampler(10, 0.5, 1.0, max_priority_within_buffer=True)
                for _ in range(2)
            ],
            "max_priority_within_buffer=False",
        ),
        ([], "lanes of one sampler class"),
    ],
)
def test_batched_sampler_refuses_lanes_it_cannot_batch(samplers, message):
    with pytest.raises(ValueError, match=message) as refused:
        BatchedLaneSampler(samplers)
    assert "\n" not in str(refused.value)


def test_batched_priorities_refuse_a_storage_longer_than_the_lane_samplers():
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(2 * 50, ndim=2),
        sampler=BatchedLaneSampler([PrioritizedBackwardSampler(30, 0.5, 1.0) for _ in range(2)]),
        dim_extend=0,
    )
    # at the first write, before a slot past max_capacity gets a priority in another lane's
    with pytest.raises(ValueError, match="pass max_capacity=50"):
        rb.extend(TensorDict({"action": torch.zeros(4, 2)}, batch_size=[4, 2]))
    with pytest.raises(ValueError, match="pass max_capacity=50"):
        rb.sample(4)


# -- whole jobs -----------------------------------------------------------------------

JOB = [*BATCHED, "episodes=6", "eval.interval=2"]


@pytest.mark.parametrize("buffer", ["random", "prioritized"])
def test_a_batched_job_resumes_to_its_uninterrupted_eval_csv(buffer, tmp_path, monkeypatch):
    args = [*JOB, f"buffer={buffer}", "algo=dqbs"]
    train_lanes(config(*args), tmp_path / "whole")
    interrupt_after_checkpoint(monkeypatch, rundir, 1)
    with pytest.raises(KeyboardInterrupt):
        train_lanes(config(*args), tmp_path / "cut")
    written = [tmp_path / "cut" / f"seed={s}" for s in SEEDS]
    cut_rows = sum(len(returns(d)) for d in written if (d / "eval.csv").exists())
    # stopped between the first checkpoint and its rows: the checkpoint holds them (its queued
    # evaluations run), eval.csv not yet
    assert cut_rows == 0 < len(checkpoint_state(tmp_path / "cut", "run")["pending"])
    train_lanes(config(*args, "resume=auto"), tmp_path / "cut")
    for seed in SEEDS:
        whole = returns(tmp_path / "whole" / f"seed={seed}")
        assert returns(tmp_path / "cut" / f"seed={seed}") == whole, seed
        assert [int(r[0]) for r in whole] == [2, 4, 6]
        entries = json.loads((tmp_path / "cut" / f"seed={seed}" / "provenance.json").read_text())
        assert [e["mode"] for e in entries] == ["batched lanes"] * 2


@pytest.mark.parametrize(
    "override, message",
    [
        ("buffer=paper_prioritized", "lanes=batched is invalid with buffer=paper_prioritized"),
        ("compile=true", "compile=true is invalid with lanes"),
        ("lanes=fast", "lanes='fast' is invalid: it must be auto, batched or exact"),
    ],
)
def test_batched_lanes_refuse_what_they_cannot_honour(override, message, tmp_path):
    with pytest.raises(ConfigError, match=message) as refused:
        train_lanes(config(*BATCHED, override), tmp_path)
    assert "\n" not in str(refused.value)
    assert not any(tmp_path.iterdir())  # before any work


@pytest.mark.parametrize("buffer", ["random", "prioritized"])
@pytest.mark.parametrize("algo", ["dqn", "dqbs"])
def test_batched_jobs_on_the_written_out_steps_are_the_public_paths_bits(algo, buffer, tmp_path):
    """fused=auto (the written-out steps on the stacked network) and fused=false (the loss
    modules): the same eval.csv in every lane, so the distribution check of the public path's
    batched lanes holds for the default's."""
    args = [*JOB, f"buffer={buffer}", f"algo={algo}"]
    for fused, written_out in (("auto", True), ("false", False)):
        step = build(check(config(*args, f"fused={fused}")), SEEDS).gradient_step
        assert isinstance(step, FusedSteps) is written_out
        train_lanes(config(*args, f"fused={fused}"), tmp_path / fused)
    for seed in SEEDS:
        auto, public = (returns(tmp_path / f / f"seed={seed}") for f in ("auto", "false"))
        assert auto == public and len(auto) == 3, seed
