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
from torchrl_dqbs import BackwardSampler, LaneSampler, SARSALoss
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


def test_batched_sampler_refuses_prioritized_lanes():
    from torchrl_dqbs import PrioritizedBackwardSampler

    with pytest.raises(ValueError, match="prioritized lanes: LaneSampler"):
        BatchedLaneSampler([PrioritizedBackwardSampler(10, 0.5, 1.0) for _ in range(2)])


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
