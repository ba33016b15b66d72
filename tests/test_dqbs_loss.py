"""DQBSLoss against its oracles: DQNLoss on Bellman batches, SARSALoss on backward ones."""

from __future__ import annotations

import doctest

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import (
    Categorical,
    LazyTensorStorage,
    OneHot,
    RandomSampler,
    TensorDictReplayBuffer,
)
from torchrl.modules import MLP, QValueActor
from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate, ValueEstimators

import torchrl_dqbs
from torchrl_dqbs import (
    BackwardSampler,
    DQBSLoss,
    PrioritizedBackwardSampler,
    SARSALoss,
)
from torchrl_dqbs.objectives import dqbs

N_OBS, N_ACT, GAMMA = 4, 3, 0.9


def make_actor(space):
    spec = OneHot(N_ACT) if space == "one-hot" else Categorical(N_ACT)
    net = MLP(in_features=N_OBS, out_features=N_ACT, num_cells=[16])
    return QValueActor(net, in_keys=["observation"], spec=spec), spec


def make_batch(spec, n=12, step=None, weights=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    terminated = torch.rand(n, 1, generator=g) < 0.3
    td = TensorDict(
        {
            "observation": torch.randn(n, N_OBS, generator=g),
            "action": spec.rand((n,)),
            ("next", "observation"): torch.randn(n, N_OBS, generator=g),
            ("next", "action"): spec.rand((n,)),
            ("next", "reward"): torch.randn(n, 1, generator=g),
            ("next", "terminated"): terminated,
            ("next", "done"): terminated | (torch.rand(n, 1, generator=g) < 0.2),
        },
        [n],
    )
    if step is not None:
        td["backward_step"] = torch.as_tensor(step).expand(n).clone()
    if weights:
        td["priority_weight"] = torch.rand(n, generator=g) + 0.5
    return td


def perturb(actor):
    # Online and target parameters differ, so that each test sees which one a loss used.
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.3 * torch.randn_like(p))


def loss_and_grads(loss_module, batch):
    params = list(loss_module.value_network_params.values(True, True))
    for p in params:
        p.grad = None
    loss = loss_module(batch)["loss"]
    loss.sum().backward()
    return loss.detach(), [p.grad.clone() for p in params]


def assert_same(ours, oracle, batch):
    ours_batch, oracle_batch = batch.clone(), batch.clone()
    loss, grads = loss_and_grads(ours, ours_batch)
    loss_ref, grads_ref = loss_and_grads(oracle, oracle_batch)
    torch.testing.assert_close(loss, loss_ref)
    for g, g_ref in zip(grads, grads_ref, strict=True):
        torch.testing.assert_close(g, g_ref)
    torch.testing.assert_close(ours_batch["td_error"], oracle_batch["td_error"])
    assert ours_batch["td_error"].shape == (batch.numel(), 1)


@pytest.mark.parametrize("space", ["one-hot", "categorical"])
@pytest.mark.parametrize("double_dqn", [False, True])
@pytest.mark.parametrize("weights", [False, True])
def test_bellman_batch_is_dqn_loss(space, double_dqn, weights):
    torch.manual_seed(0)
    actor, spec = make_actor(space)
    kwargs = {"delay_value": True, "double_dqn": double_dqn, "action_space": spec}
    ours, oracle = DQBSLoss(actor, **kwargs), DQNLoss(actor, **kwargs)
    for loss in (ours, oracle):
        loss.make_value_estimator(gamma=GAMMA)
    perturb(actor)  # the target networks keep the initial weights
    assert_same(ours, oracle, make_batch(spec, step=0, weights=weights))


@pytest.mark.parametrize("sampler", ["random", "k1", "no_chain_keys"])
def test_batch_without_a_chain_step_is_refused(sampler):
    """A sampler that writes no "backward_step" would make DQBSLoss train plain DQN."""
    actor, spec = make_actor("one-hot")
    loss = DQBSLoss(actor, delay_value=True, action_space=spec)
    loss.make_value_estimator(gamma=GAMMA)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(40),
        sampler={
            "random": RandomSampler(),
            "k1": BackwardSampler(backward_steps=1),
            "no_chain_keys": BackwardSampler(backward_steps=2, stepwise=True, chain_keys=False),
        }[sampler],
        batch_size=4,
    )
    rb.extend(make_batch(spec))
    with pytest.raises(ValueError, match="no 'backward_step' entry.*plain DQN.*stepwise=True"):
        loss(rb.sample())


@pytest.mark.parametrize("gamma", [0.0, -0.5, 1.5, 5, float("nan")])
@pytest.mark.parametrize("loss_class", ["dqbs", "sarsa"])
def test_gamma_outside_0_1_is_refused(gamma, loss_class):
    actor, spec = make_actor("one-hot")
    loss = (DQBSLoss if loss_class == "dqbs" else SARSALoss)(actor, action_space=spec)
    with pytest.raises(ValueError, match=r"gamma must be in \(0, 1\], got gamma="):
        loss.make_value_estimator(gamma=gamma)
    loss.make_value_estimator(gamma=1.0)  # the bound itself is allowed


@pytest.mark.parametrize("space", ["one-hot", "categorical"])
@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
@pytest.mark.parametrize("weights", [False, True])
@pytest.mark.parametrize("loss_function", ["l2", "smooth_l1"])
def test_backward_batch_is_sarsa_loss_from_the_online_network(
    space, reduction, weights, loss_function
):
    torch.manual_seed(0)
    actor, spec = make_actor(space)
    ours = DQBSLoss(
        actor, delay_value=True, action_space=spec, reduction=reduction, loss_function=loss_function
    )
    oracle = SARSALoss(
        actor,
        delay_value=False,
        action_space=spec,
        reduction=reduction,
        loss_function=loss_function,
    )
    for loss in (ours, oracle):
        loss.make_value_estimator(gamma=GAMMA)
    perturb(actor)  # ours has a stale target network: the SARSA step must not use it
    step = torch.tensor([1, 2] * 6)  # any steps > 0 (lanes may be at different steps)
    assert_same(ours, oracle, make_batch(spec, step=step, weights=weights))


def test_the_sarsa_target_carries_no_gradient_and_differs_from_bellman():
    torch.manual_seed(0)
    actor, spec = make_actor("one-hot")
    loss = DQBSLoss(actor, action_space=spec)
    loss.make_value_estimator(gamma=GAMMA)
    bellman, sarsa = make_batch(spec, step=0), make_batch(spec, step=1)
    assert not torch.allclose(loss(bellman)["loss"], loss(sarsa)["loss"])
    # detached target: d loss / d Q(s', .) = 0, so the gradient is SARSALoss's (tested
    # above) and not that of a residual-gradient loss
    loss(sarsa)["loss"].backward()
    assert all(p.grad is not None for p in actor.parameters())


def test_mixed_batch_raises():
    actor, spec = make_actor("one-hot")
    loss = DQBSLoss(actor, action_space=spec)
    batch = make_batch(spec, step=torch.tensor([0, 1] * 6))
    with pytest.raises(ValueError, match=r"mixes Bellman rows .* stepwise=True"):
        loss(batch)


@pytest.mark.parametrize("steps", [[-1] * 12, [0, -1] * 6, [1, -2] * 6])
def test_negative_backward_step_is_refused(steps):
    # -1 counted as a Bellman row: a batch of them trained as DQN without a word
    actor, spec = make_actor("one-hot")
    loss = DQBSLoss(actor, action_space=spec)
    with pytest.raises(ValueError, match="'backward_step' holds -[12]") as refused:
        loss(make_batch(spec, step=torch.tensor(steps)))
    assert "\n" not in str(refused.value)


def test_unknown_loss_function_is_refused_at_construction():
    actor, spec = make_actor("one-hot")
    with pytest.raises(ValueError, match=r"loss_function='l3'.*'l2', 'l1', 'smooth_l1'") as refused:
        DQBSLoss(actor, action_space=spec, loss_function="l3")
    assert "\n" not in str(refused.value)
    for loss_function in ("l2", "l1", "smooth_l1"):
        assert DQBSLoss(actor, action_space=spec, loss_function=loss_function).loss_function == (
            loss_function
        )


def test_backward_batch_without_next_action_raises():
    actor, spec = make_actor("one-hot")
    loss = DQBSLoss(actor, action_space=spec)
    batch = make_batch(spec, step=1).exclude(("next", "action"))
    with pytest.raises(KeyError, match="next', 'action'"):
        loss(batch)


def test_only_td0():
    actor, spec = make_actor("one-hot")
    loss = DQBSLoss(actor, action_space=spec)
    with pytest.raises(NotImplementedError):
        loss.make_value_estimator(ValueEstimators.TDLambda, gamma=GAMMA, lmbda=0.9)


def test_set_keys_backward_step():
    actor, spec = make_actor("one-hot")
    loss = DQBSLoss(actor, action_space=spec)
    loss.set_keys(backward_step="step_in_chain")
    batch = make_batch(spec, step=torch.tensor([0, 1] * 6)).rename_key_(
        "backward_step", "step_in_chain"
    )
    with pytest.raises(ValueError, match="step_in_chain"):
        loss(batch)


@pytest.mark.parametrize("updater", ["hard", "soft"])
def test_target_updaters_work_unchanged(updater):
    torch.manual_seed(0)
    actor, spec = make_actor("one-hot")
    loss = DQBSLoss(actor, delay_value=True, action_space=spec)
    if updater == "hard":
        update = HardUpdate(loss, value_network_update_interval=2)
    else:
        update = SoftUpdate(loss, tau=0.5)
    target = loss.target_value_network_params.clone()
    perturb(actor)
    online = loss.value_network_params.clone()
    update.step()
    after_one = loss.target_value_network_params.clone()
    if updater == "hard":
        # counts step() calls from 0: with an interval of 2 the copy is at the third
        assert (after_one == target).all()
        update.step()
        assert (loss.target_value_network_params == target).all()
        update.step()
        assert (loss.target_value_network_params == online).all()
    else:
        torch.testing.assert_close(after_one, (target + online) / 2)


@pytest.mark.parametrize("iterations", [1, 2])
def test_target_period_of_m_iterations_is_interval_m_k_minus_1(iterations):
    """docs/port.md's formula, by counting HardUpdate's copies over a recipe-like loop."""
    k = 3
    torch.manual_seed(0)
    actor, spec = make_actor("one-hot")
    loss = DQBSLoss(actor, delay_value=True, action_space=spec)
    loss.make_value_estimator(gamma=GAMMA)
    update = HardUpdate(loss, value_network_update_interval=iterations * k - 1)
    optim = torch.optim.SGD(loss.parameters(), lr=0.1)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100),
        sampler=BackwardSampler(backward_steps=k, stepwise=True),
        batch_size=4,
    )
    rb.extend(make_batch(spec, n=60))
    copies, bellman_steps = [], []
    for step in range(1, 4 * iterations * k + 1):
        batch = rb.sample()
        if int(batch["backward_step"][0]) == 0:
            bellman_steps.append(step)
        optim.zero_grad()
        loss(batch)["loss"].backward()
        optim.step()
        update.step()
        if (loss.target_value_network_params == loss.value_network_params.data).all():
            copies.append(step)
    assert copies == list(range(iterations * k, 4 * iterations * k + 1, iterations * k))
    # each copy comes after the last step of an iteration: the next Bellman step uses it
    assert all(step + 1 in bellman_steps for step in copies[:-1])


def test_prefetch_1_hands_out_each_chain_in_order_across_extends():
    """docs/port.md: with prefetch=1 a step j > 0 always follows step j - 1; after an extend the
    queued draw is the old chain's next step or a new chain's first (timing)."""
    _, spec = make_actor("one-hot")
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(200),
        sampler=BackwardSampler(backward_steps=3, stepwise=True),
        batch_size=4,
        prefetch=1,
    )
    steps = []
    for round in range(6):
        rb.extend(make_batch(spec, n=20, seed=round))
        steps += [int(rb.sample()["backward_step"][0]) for _ in range(round + 2)]
    assert steps[0] == 0
    assert all(now == 0 or now == before + 1 for before, now in zip(steps, steps[1:]))


@pytest.mark.parametrize("prioritized", [False, True])
def test_stepwise_sampler_drives_the_loss(prioritized):
    """One iteration through a stock buffer: step 0 = DQNLoss, steps 1, 2 = SARSALoss."""
    torch.manual_seed(0)
    k, n = 3, 40
    actor, spec = make_actor("categorical")
    ours = DQBSLoss(actor, delay_value=True, action_space=spec)
    bellman = DQNLoss(actor, delay_value=True, action_space=spec)
    sarsa = SARSALoss(actor, action_space=spec)
    for loss in (ours, bellman, sarsa):
        loss.make_value_estimator(gamma=GAMMA)
    perturb(actor)
    sampler = (
        PrioritizedBackwardSampler(n, 0.6, 0.4, backward_steps=k, stepwise=True)
        if prioritized
        else BackwardSampler(backward_steps=k, stepwise=True)
    )
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), sampler=sampler, batch_size=6)
    data = make_batch(spec, n=n).exclude(("next", "action"))
    data["next", "done"][[9, 24, 39]] = True
    rb.extend(data)
    for j in range(2 * k):
        batch = rb.sample()
        assert (batch["backward_step"] == j % k).all()
        assert_same(ours, bellman if j % k == 0 else sarsa, batch)
        ours(batch)
        rb.update_tensordict_priority(batch)  # a no-op for the uniform sampler


def test_exported():
    assert torchrl_dqbs.DQBSLoss is DQBSLoss
    assert "DQBSLoss" in torchrl_dqbs.__all__
    assert issubclass(DQBSLoss, DQNLoss)


def test_docstring_examples_run():
    result = doctest.testmod(dqbs, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
