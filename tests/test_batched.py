"""Batched lanes (``seed=[...]``): each batched part against its per-lane form (values within
float tolerance, random draws in distribution), and whole lanes jobs."""

from __future__ import annotations

import json

import pytest
import torch
from hydra.errors import HydraException
from scipy import stats
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, OneHot, RandomSampler, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, HardUpdate

from torchrl_dqbs import BackwardSampler, LaneSampler, PrioritizedBackwardSampler, SARSALoss
from torchrl_dqbs.lanes import LaneHardUpdate, StackedLinear, stacked_network
from torchrl_dqbs.samplers.batched import BatchedLaneSampler
from torchrl_dqbs.train import rundir
from torchrl_dqbs.train.build import build
from torchrl_dqbs.train.loop import evaluate, train_lanes
from torchrl_dqbs.train.schema import ConfigError, check, config_error
from torchrl_dqbs.train.steps import gradient_step

SEEDS = [227, 5, 11]
LANES = [f"seed={SEEDS}".replace(" ", "")]


def lane_parameters(module: nn.Module, lane: int) -> list[torch.Tensor]:
    """Lane ``lane``'s slices of a stacked network's parameters, in the order of its single
    network's ``parameters()`` (each layer's weight, then its bias)."""
    layers = [m for m in module.modules() if isinstance(m, StackedLinear)]
    assert layers
    return [t[lane] for layer in layers for t in (layer.weight, layer.bias)]


def mlp(seed: int) -> nn.Sequential:
    """A single run's network of plain ``nn.Linear`` layers, initialised from
    ``torch.manual_seed(seed)``."""
    torch.manual_seed(seed)
    return nn.Sequential(
        nn.Linear(4, 16), nn.ReLU(), nn.Linear(16, 16), nn.ReLU(), nn.Linear(16, 3)
    )


def loss_modules(net: nn.Module, loss_function: str) -> tuple[DQNLoss, SARSALoss]:
    """DQNLoss (with its target network) and SARSALoss on ``net``'s QValueActor, built as the
    trainer builds them: reduction="none", TD(0)."""
    spec = OneHot(3)
    actor = QValueActor(net, in_keys=["observation"], spec=spec)
    kwargs = {"action_space": spec, "loss_function": loss_function, "reduction": "none"}
    bellman = DQNLoss(actor, delay_value=True, **kwargs)
    sarsa = SARSALoss(actor, **kwargs)
    for loss in (bellman, sarsa):
        loss.make_value_estimator(gamma=0.9)
    return bellman, sarsa


def batch(b: int, seed: int, weights: bool) -> TensorDict:
    """``b`` random transitions of a 4-feature, 3-action MDP (with importance weights)."""
    g = torch.Generator().manual_seed(seed)
    action = nn.functional.one_hot(torch.randint(3, (b,), generator=g), 3)
    next_action = nn.functional.one_hot(torch.randint(3, (b,), generator=g), 3)
    terminated = torch.rand(b, 1, generator=g) < 0.3
    data = TensorDict(
        {
            "observation": torch.randn(b, 4, generator=g),
            "action": action,
            ("next", "observation"): torch.randn(b, 4, generator=g),
            ("next", "action"): next_action,
            ("next", "reward"): torch.randn(b, 1, generator=g),
            ("next", "terminated"): terminated,
            ("next", "done"): terminated | (torch.rand(b, 1, generator=g) < 0.2),
        },
        batch_size=[b],
    )
    if weights:
        data["priority_weight"] = 0.1 + torch.rand(b, generator=g)
    return data


def own_reduction(loss_module, data: TensorDict, reduction: str) -> torch.Tensor:
    """The loss of ``data`` as ``loss_module`` reduces it itself with ``reduction`` (TorchRL's
    reduction, importance weights included), without a step."""
    loss_module.reduction = reduction
    try:
        with torch.no_grad():
            return loss_module(data.clone())["loss"]
    finally:
        loss_module.reduction = "none"


def flat(params) -> dict[str, torch.Tensor]:
    """A loss module's parameters (or target) as ``{key: a copy}``."""
    return {k: v.detach().clone() for k, v in params.flatten_keys("/").items()}


@pytest.mark.parametrize("reduction", ["mean", "sum"])
@pytest.mark.parametrize("loss_function", ["l2", "smooth_l1"])
@pytest.mark.parametrize("weights", [False, True])
def test_stacked_steps_are_each_lanes_single_steps(weights, loss_function, reduction):
    """The stacked network through the loss modules (reduction="none" on [lanes, rows]) and
    ``gradient_step`` (each lane's mean, weighted mean or sum; one backward; Adam(fused=True)
    over the stacked tensors), and ``LaneHardUpdate``'s slice copies at each lane's own
    episode ends: every lane's loss, td_error, parameters and target are its own single run's
    (plain ``nn.Linear`` network, ``gradient_step`` on ``[rows]``, ``HardUpdate``) on its rows
    alone, within float tolerance, over a dozen steps of both losses."""
    nets = [mlp(seed) for seed in SEEDS]
    singles = []
    for net in nets:
        bellman, sarsa = loss_modules(net, loss_function)
        optimizer = torch.optim.Adam(net.parameters(), lr=1e-2, fused=True)
        update = HardUpdate(bellman, value_network_update_interval=0)
        singles.append((net, bellman, sarsa, gradient_step(optimizer, reduction), update))
    stacked = stacked_network(nets)
    assert stacked is not None
    bellman, sarsa = loss_modules(stacked, loss_function)
    update = LaneHardUpdate(bellman)
    step = gradient_step(torch.optim.Adam(stacked.parameters(), lr=1e-2, fused=True), reduction)
    for i in range(12):
        kind = i % 3  # Bellman, SARSA, SARSA: one DQBS iteration
        data = [batch(21, 100 * i + lane, weights) for lane in range(len(SEEDS))]
        lanes = torch.stack([d.clone() for d in data])  # [lanes, rows]
        lane_loss = step(sarsa if kind else bellman, lanes)
        assert lane_loss.shape == (len(SEEDS),)
        for lane, (net, b, s, single_step, single_update) in enumerate(singles):
            module = s if kind else b
            expected = own_reduction(module, data[lane], reduction)
            loss = single_step(module, data[lane])
            assert loss.shape == ()  # a [rows] batch: a scalar
            torch.testing.assert_close(loss, expected)  # the loss module's own reduction
            torch.testing.assert_close(loss, lane_loss[lane])
            torch.testing.assert_close(data[lane]["td_error"], lanes[lane]["td_error"])
            for p_single, p_lane in zip(
                net.parameters(), lane_parameters(stacked, lane), strict=True
            ):
                torch.testing.assert_close(p_single, p_lane)
            if (i + lane) % 4 == 3:  # the lanes' episodes end apart: each copies its own target
                single_update.step()
                update.step([lane])
        for lane, (_, b, *_) in enumerate(singles):
            single_target = flat(b.target_value_network_params)
            lane_target = flat(bellman.target_value_network_params)
            assert single_target.keys() == lane_target.keys()
            for key, value in single_target.items():
                torch.testing.assert_close(value, lane_target[key][lane])
    # the lanes really trained apart, and away from their start
    assert not torch.allclose(stacked[0].weight[0], stacked[0].weight[1])
    assert not torch.allclose(stacked[0].weight[0], mlp(SEEDS[0])[0].weight)


def test_lane_target_copy_copies_its_lanes_only(config):
    """``LaneHardUpdate.step([i])`` (``Parts.copy_target([i])``) copies lane i's slice of every
    parameter to the target and leaves the other lanes' targets; ``step()`` copies them all;
    the target is a copy, not the online tensors."""
    parts = build(check(config(*LANES)), SEEDS)
    (update,) = parts.target_updates
    assert isinstance(update, LaneHardUpdate)
    loss = update.loss_module
    online = lambda: flat(loss.value_network_params)  # noqa: E731
    target = lambda: flat(loss.target_value_network_params)  # noqa: E731
    initial = target()
    assert initial.keys() == online().keys() and len(initial) == 6
    for key, value in online().items():  # the target starts as the network
        assert torch.equal(initial[key], value)

    def train_on():
        with torch.no_grad():
            for p in parts.actor.parameters():
                p.add_(1.0)

    train_on()
    parts.copy_target([1])
    now = online()
    for key, value in target().items():
        assert torch.equal(value[1], now[key][1]), key
        for lane in (0, 2):
            assert torch.equal(value[lane], initial[key][lane]), (key, lane)
            assert not torch.equal(value[lane], now[key][lane]), (key, lane)
    train_on()  # the network trains on: lane 1's target stays what was copied
    for key, value in target().items():
        assert torch.equal(value[1], now[key][1]), key
    update.step([0, 2])
    latest = online()
    for key, value in target().items():
        assert torch.equal(value[[0, 2]], latest[key][[0, 2]]), key
        assert torch.equal(value[1], now[key][1]), key
    train_on()
    parts.copy_target()
    for key, value in target().items():
        assert torch.equal(value, online()[key]), key


def test_each_lane_starts_from_its_single_runs_network(config):
    parts = build(check(config(*LANES)), SEEDS)
    for lane, seed in enumerate(SEEDS):
        single = build(check(config(f"seed={seed}")), [seed]).actor
        own = lane_parameters(parts.actor, lane)
        for p_single, p_lane in zip(single.parameters(), own, strict=True):
            assert torch.equal(p_single, p_lane), seed
    first_layers = [lane_parameters(parts.actor, lane)[0] for lane in range(len(SEEDS))]
    assert not torch.equal(first_layers[0], first_layers[1])  # each lane its own seed's


def exploration(parts) -> EGreedyModule:
    """The lanes' ``EGreedyModule``, in the collector's policy."""
    (module,) = [m for m in parts.collector.policy.modules() if isinstance(m, EGreedyModule)]
    return module


def test_lanes_policy_acts_greedily_as_each_lane(config):
    """The lanes' policy is TorchRL's QValueActor + EGreedyModule, with one epsilon per lane
    (``Parts.eps``, which the loop decays, is that tensor); its greedy actions are each lane's
    single run's network's argmax."""
    parts = build(check(config(*LANES)), SEEDS)
    module = exploration(parts)
    assert module.eps.shape == (len(SEEDS),)
    torch.testing.assert_close(module.eps, torch.full((len(SEEDS),), 0.8))  # eps_init
    parts.eps[1] = 0.25
    assert module.eps.tolist() == pytest.approx([0.8, 0.25, 0.8])
    singles = [build(check(config(f"seed={seed}")), [seed]).actor for seed in SEEDS]
    g = torch.Generator().manual_seed(1)
    disagreements = 0
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(64):
            observation = 2 * torch.randn(len(SEEDS), 4, generator=g)
            td = TensorDict(observation=observation, batch_size=[len(SEEDS)])
            actions = parts.collector.policy(td)["action"]
            assert actions.shape == (len(SEEDS), 2) and actions.sum(-1).eq(1).all()
            for lane, actor in enumerate(singles):
                own = actor(TensorDict(observation=observation[lane], batch_size=[]))["action"]
                assert torch.equal(actions[lane], own), lane
            # the lanes' networks tell apart: a lane acting by another's would show
            first = [
                a(TensorDict(observation=observation[0], batch_size=[]))["action"] for a in singles
            ]
            disagreements += len({tuple(a.tolist()) for a in first}) > 1
    assert disagreements > 0


@pytest.mark.slow
def test_lanes_policy_explores_with_each_lanes_epsilon(config):
    """Each lane's action frequencies are EGreedyModule's: (1 - eps) on the greedy action plus
    eps spread uniformly over CartPole's 2 actions, with that lane's eps (chi-square, one fixed
    seed); the lanes' coins are independent."""
    seeds, eps = [1, 2, 3, 4], [0.0, 0.3, 0.8, 1.0]
    parts = build(check(config("seed=[1,2,3,4]")), seeds)
    parts.eps.copy_(torch.tensor(eps))
    policy = parts.collector.policy
    observation = torch.randn(4, 4, generator=torch.Generator().manual_seed(1))

    def act() -> torch.Tensor:
        return policy(TensorDict(observation=observation, batch_size=[4]))["action"].argmax(-1)

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = act()
    torch.manual_seed(0)
    draws = 4000
    with set_exploration_type(ExplorationType.RANDOM):
        actions = torch.stack([act() for _ in range(draws)])
    for lane, e in enumerate(eps):
        counts = torch.bincount(actions[:, lane], minlength=2).double()
        expected = torch.full((2,), e / 2 * draws, dtype=torch.float64)
        expected[greedy[lane]] += (1 - e) * draws
        if e == 0.0:
            assert counts[greedy[lane]] == draws
            continue
        assert stats.chisquare(counts, expected).pvalue > 1e-3, (lane, counts, expected)
    explored = actions != greedy
    assert 0 < (explored[:, 1] & explored[:, 2]).float().mean() < explored[:, 1].float().mean()


def test_lanes_evaluations_are_each_lanes_single_evaluation(config):
    """``evaluate`` of lanes (every lane's greedy episodes played at once through the stacked
    actor) returns, for each lane and evaluation number, what a single run's ``evaluate``
    returns with that lane's network, on the same episode seeds; a subset of lanes in another
    order gets each its own."""
    cfg = check(config(*LANES, "eval.episodes=3"))
    parts = build(cfg, SEEDS)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():  # networks that balance for a while, and apart
        for p in parts.actor.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g))
    numbers = [0, 2, 1]
    got = evaluate(parts, [0, 1, 2], numbers, cfg.eval.gamma)
    subset = evaluate(parts, [2, 0], [numbers[2], numbers[0]], cfg.eval.gamma)
    assert subset == [got[2], got[0]]
    for lane, seed in enumerate(SEEDS):
        single = build(check(config(f"seed={seed}", "eval.episodes=3")), [seed])
        with torch.no_grad():
            own = lane_parameters(parts.actor, lane)
            for p_single, p_lane in zip(single.actor.parameters(), own, strict=True):
                p_single.copy_(p_lane)
        (expected,) = evaluate(single, [0], [numbers[lane]], cfg.eval.gamma)
        assert got[lane] == pytest.approx(expected, rel=1e-12), seed
    assert len(set(got)) > 1


@pytest.mark.parametrize("key", ["lanes", "fused"])
def test_removed_lane_keys_are_refused_in_one_line(key, tmp_path, config):
    """``lanes`` and ``fused`` are no longer keys: one line says so, before any work (as an
    added key, and through Hydra's refusal of an override of an absent key)."""
    value = {"lanes": "batched", "fused": "false"}[key]
    with pytest.raises(ConfigError, match=f"^{key} is no longer a config key: ") as refused:
        train_lanes(config(*LANES, f"+{key}={value}"), tmp_path / "run")
    assert "\n" not in str(refused.value)
    assert not (tmp_path / "run").exists()
    with pytest.raises(HydraException) as composed:
        config(*LANES, f"{key}={value}")
    assert str(config_error(composed.value)) == str(refused.value)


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


@pytest.mark.slow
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


@pytest.mark.slow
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

JOB = [*LANES, "episodes=6", "eval.interval=2"]


@pytest.mark.slow
@pytest.mark.parametrize("buffer", ["random", "prioritized"])
def test_a_lanes_job_resumes_to_its_uninterrupted_eval_csv(
    buffer, tmp_path, checkpoint_state, config, interrupt_after_checkpoint, returns
):
    """Killed between its first checkpoint and that batch's eval.csv rows: the checkpoint holds
    the rows, and resume=auto writes them and trains on to the uninterrupted job's eval.csv
    (lanes in distribution are deterministic on one host: same config, same rows)."""
    args = [*JOB, f"buffer={buffer}", "algo=dqbs"]
    train_lanes(config(*args), tmp_path / "whole")
    interrupt_after_checkpoint(rundir, 1)
    with pytest.raises(KeyboardInterrupt):
        train_lanes(config(*args), tmp_path / "cut")
    written = [tmp_path / "cut" / f"seed={s}" for s in SEEDS]
    cut_rows = sum(len(returns(d)) for d in written if (d / "eval.csv").exists())
    # stopped between the first checkpoint and its rows: the checkpoint holds them, eval.csv not
    assert cut_rows == 0 < len(checkpoint_state(tmp_path / "cut", "run")["pending"])
    train_lanes(config(*args, "resume=auto"), tmp_path / "cut")
    for seed in SEEDS:
        whole = returns(tmp_path / "whole" / f"seed={seed}")
        assert returns(tmp_path / "cut" / f"seed={seed}") == whole, seed
        assert [int(r[0]) for r in whole] == [2, 4, 6]
        entries = json.loads((tmp_path / "cut" / f"seed={seed}" / "provenance.json").read_text())
        assert [e["mode"] for e in entries] == ["lanes"] * 2
    assert not (tmp_path / "cut" / "checkpoint").exists()  # complete: nothing to resume
